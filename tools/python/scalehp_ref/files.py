"""Reading a whole file a user named, with the engine's messages, and writing one whole
(engine/file_bytes.cpp)."""
import os
import tempfile


class RefusedInput(SystemExit):
    """A command's input refused: "error: MESSAGE" and, through ref.py's main, exit status 2, as
    `scalehp` exits on bad input (a command run some other way exits 1 with the same line)."""

    def __init__(self, message):
        super().__init__(f"error: {message}")


def read_file_bytes(path, what, error=ValueError):
    """The file's bytes, or `error` (a ValueError) in the engine's words: "PATH: is a directory,
    not a model file", "PATH: cannot open the image file: No such file or directory"."""
    if os.path.isdir(path):
        raise error(f"{path}: is a directory, not {'an' if what[0] in 'aeiou' else 'a'} {what}")
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise error(f"{path}: cannot open the {what}: {e.strerror}") from None


def write_file_whole(path, dump):
    """dump(f) writes the file's bytes to the binary file f. Whole or not at all: into a
    temporary beside the file (the one a link names), renamed over it once written and closed,
    so that a full disk never leaves a cut file in place of the previous one; the temporary is
    removed on failure. A path that is not a regular file (a pipe, /dev/stdout) is written as
    it is."""
    if os.path.exists(path) and not os.path.isfile(path):
        with open(path, "wb") as f:
            dump(f)
        return
    real = os.path.realpath(path)
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(real) + ".", suffix=".tmp", dir=os.path.dirname(real))
    try:
        with os.fdopen(fd, "wb") as f:
            dump(f)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, real)
    except BaseException:
        os.unlink(tmp)
        raise


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask
