"""Reading a whole file a user named, with the engine's messages, and writing one whole
(engine/file_bytes.cpp)."""
import errno
import itertools
import mmap
import os
import stat
import tempfile


class RefusedInput(SystemExit):
    """A command's input refused: "error: MESSAGE" and, through ref.py's main, exit status 2, as
    `scalehp` exits on bad input (a command run some other way exits 1 with the same line)."""

    def __init__(self, message):
        super().__init__(f"error: {message}")


class KeyTwice(ValueError):
    """A JSON object that gives a key twice (json.loads' object_pairs_hook unique_keys)."""


def unique_keys(pairs):
    """An object_pairs_hook for json.loads: the object, or KeyTwice("'K' is given twice in one
    object") for a key given twice, whose last value json.loads (like nlohmann::json) keeps
    without a word. engine/json_parse.h's parse_json, in its words."""
    obj = {}
    for k, v in pairs:
        if k in obj:
            raise KeyTwice(f"'{terminal_text(k)}' is given twice in one object")
        obj[k] = v
    return obj


def terminal_text(text):
    """`text` as a terminal may show it: valid UTF-8 kept, control characters (C0, DEL, C1) and
    bytes that are not UTF-8 (a name's undecodable bytes, as surrogateescape keeps them) written
    as \\xNN. engine/error.h's terminal_text, rule for rule."""
    try:
        b = text.encode("utf-8", "surrogateescape")
    except UnicodeEncodeError:  # a lone surrogate of another kind: its bytes, which are not UTF-8
        b = text.encode("utf-8", "surrogatepass")
    out, i = [], 0
    while i < len(b):
        c = b[i]
        if c < 0x80:
            out.append(f"\\x{c:02x}" if c < 0x20 or c == 0x7F else chr(c))
            i += 1
            continue
        n = 2 if 0xC2 <= c <= 0xDF else 3 if 0xE0 <= c <= 0xEF else 4 if 0xF0 <= c <= 0xF4 else 0
        try:  # the strict decoder refuses overlong forms, surrogates and code points past U+10FFFF
            ch = b[i:i + n].decode("utf-8") if n and i + n <= len(b) else ""
        except UnicodeDecodeError:
            ch = ""
        if len(ch) != 1:
            out.append(f"\\x{c:02x}")
            i += 1
            continue
        out.append("".join(f"\\x{x:02x}" for x in b[i:i + n]) if ord(ch) <= 0x9F else ch)
        i += n
    return "".join(out)


def os_error_text(e):
    """An OSError in the engine's words, "PATH: REASON" ("out/a.npy: No space left on device"),
    not Python's "[Errno 28] No space left on device: 'out/a.npy'"."""
    reason = e.strerror or str(e)
    names = [n for n in (e.filename, e.filename2) if n is not None]
    names = [os.fsdecode(n) if isinstance(n, bytes) else str(n) for n in names]
    return f"{' -> '.join(names)}: {reason}" if names else reason


def make_out_dir(path, flag="--out"):
    """Creates the output directory `path` (and its parents) unless it is there: RefusedInput
    "--out PATH: cannot create the directory: REASON" where it cannot be (scalehp infer's words),
    a file of that name among the reasons ("Not a directory")."""
    if os.path.islink(path) and not os.path.exists(path):  # "Not a directory" was no reason
        raise RefusedInput(f"{flag} {path}: cannot create the directory: a broken symbolic link "
                           f"(to {os.readlink(path)})")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        reason = os.strerror(errno.ENOTDIR) if isinstance(e, FileExistsError) else e.strerror or str(e)
        raise RefusedInput(f"{flag} {path}: cannot create the directory: {reason}") from None


def read_file_bytes(path, what, error=ValueError):
    """The file's bytes, or `error` (a ValueError) in the engine's words: "PATH: is a directory,
    not a model file", "PATH: cannot open the image file: No such file or directory". A file
    over 2 GiB is refused by its size before it is read, and a stream after 2 GiB."""
    with _open_for_reading(path, what, error) as f:
        return _read_open_file(f, path, what, error)


def map_file_bytes(path, what, error=ValueError):
    """The file's bytes as a read-only buffer: a regular file mapped into memory (its pages
    read as they are touched, none copied), anything else (a pipe, a device) read as
    read_file_bytes reads it. engine/file_bytes.cpp's map_file_bytes."""
    with _open_for_reading(path, what, error) as f:
        try:
            st = os.fstat(f.fileno())
            if stat.S_ISREG(st.st_mode) and st.st_size > 0:
                return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):
            pass  # no mapping to be had: read as a stream is
        return _read_open_file(f, path, what, error)


def _open_for_reading(path, what, error):
    if os.path.isdir(path):
        raise error(f"{path}: is a directory, not {'an' if what[0] in 'aeiou' else 'a'} {what}")
    try:
        return open(path, "rb")
    except OSError as e:
        raise error(f"{path}: cannot open the {what}: {e.strerror}") from None


def _read_open_file(f, path, what, error):
    try:
        if f.seekable():  # as much as its end says: a device such as /dev/zero ends at 0
            size = f.seek(0, os.SEEK_END)
            if size > MAX_STREAM_BYTES:
                raise error(f"{path}: {size} bytes, more than the 2 GiB read for the {what}")
            f.seek(0)
            return f.read(size)
        # Not seekable (a pipe: `cat hand.jpg | ref.py infer --image /dev/stdin`): read to its
        # end, up to the engine's bound, so that an endless stream is refused, not read until
        # memory runs out.
        chunks, total = [], 0
        while chunk := f.read(1 << 20):
            chunks.append(chunk)
            total += len(chunk)
            if total > MAX_STREAM_BYTES:
                raise error(f"{path}: more than 2 GiB read from a stream, too much for the {what}")
        return b"".join(chunks)
    except OSError as e:
        raise error(f"{path}: cannot read the {what}: {e.strerror}") from None


MAX_STREAM_BYTES = 2 << 30  # engine/file_bytes.h's kMaxFileBytes


def write_file_whole(path, dump):
    """dump(f) writes the file's bytes to the binary file f. Whole or not at all: into a file
    beside it (beside the one a link names) that has a name only once written (O_TMPFILE), then
    renamed over it, so that a full disk never leaves a cut file in place of the previous one
    and a run killed midway leaves nothing; where the file system has no unnamed files, into a
    named temporary, removed on failure. A path that is not a regular file (a pipe,
    /dev/stdout) is written as it is. The engine's write_file_bytes does the same, and so is a
    failure worded: an OSError "cannot write PATH: REASON", naming `path`, not the temporary."""
    try:
        _write_file_whole(path, dump)
    except OSError as e:
        raise OSError(e.errno, f"cannot write {path}: {e.strerror or e}") from None


def _write_file_whole(path, dump):
    if os.path.exists(path) and not os.path.isfile(path):
        with open(path, "wb") as f:
            dump(f)
        return
    real = os.path.realpath(path)
    folder = os.path.dirname(real)
    if _write_unnamed(folder, real, dump):
        return
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(real) + ".", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            dump(f)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, real)
    except BaseException:
        os.unlink(tmp)
        raise


def _write_unnamed(folder, real, dump):
    """write_file_whole through an O_TMPFILE file; False where that is not to be had (no
    O_TMPFILE, a file system without unnamed files, no /proc), nothing written then."""
    if not hasattr(os, "O_TMPFILE") or not os.path.isdir("/proc/self/fd"):
        return False
    try:
        fd = os.open(folder, os.O_TMPFILE | os.O_WRONLY | os.O_CLOEXEC, 0o666)  # umask applies
    except OSError:
        return False  # the named way says why, where it fails too
    with os.fdopen(fd, "wb") as f:
        dump(f)
        f.flush()
        # linkat(/proc/self/fd, "N", ..., AT_SYMLINK_FOLLOW): os.link makes it linkat only when
        # given a directory descriptor, and link() would link the /proc entry itself
        proc = os.open("/proc/self/fd", os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            if not os.path.lexists(real):
                try:
                    os.link(str(fd), real, src_dir_fd=proc, follow_symlinks=True)
                    return True
                except FileExistsError:  # made meanwhile: renamed over, as below
                    pass
            tmp = f"{real}.{os.getpid()}.{next(_unnamed_writes)}.tmp"
            os.link(str(fd), tmp, src_dir_fd=proc, follow_symlinks=True)
        finally:
            os.close(proc)
    try:
        os.replace(tmp, real)
    except BaseException:
        os.unlink(tmp)
        raise
    return True


_unnamed_writes = itertools.count()


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask
