"""Writing a dataset: per-image generation from (seed, index), files, contact sheet."""
import collections
import fcntl
import itertools
import json
import os
import signal
import sys
import time
import zlib

import cv2
import numpy as np

from . import appearance, camera, scene

VERSION = "1.4"  # 1.4: --hands MIN is always met (docs/SYNTH.md, "Versions")
MOST_DRAWS = 1000  # of one image's scene, before --hands MIN is said to be out of reach
GENERATOR = "scalehp-synth"  # meta.json "generator": marks a directory this tool may replace


def image_rng(seed, index):
    """Independent generator of image `index`: the same (seed, index) gives the same image."""
    return np.random.default_rng([int(seed), int(index), 0x5CA1E])


def generate_one(seed, index, long_edge=None, square=False, hands=(0, 3)):
    """JPEG bytes, K (3x3 list), hand annotations and (width, height) of image `index`."""
    rng = image_rng(seed, index)
    w, h = camera.sample_size(rng, long_edge, square)
    K = camera.sample_intrinsics(rng, w, h)
    n = scene.sample_hand_count(rng, *hands)
    # Redrawn while a hand asked for by --hands MIN ended up hidden or outside the view. The
    # draws after the 20th are of version 1.4: 1.3 kept the 20th, short of MIN.
    for _ in range(MOST_DRAWS):
        img, ann, _, _ = scene.make_sample(rng, w, h, K, n)
        if len(ann) >= hands[0]:
            break
    else:
        raise ValueError(f"image {index}: {MOST_DRAWS} draws of {n} hands at {w}x{h} px left fewer "
                         f"than {hands[0]} in view; ask for fewer with --hands, or a larger --size")
    jpg, _ = appearance.encode_jpeg(rng, img)
    return jpg, K.tolist(), ann, (w, h)


def _json_line(obj):
    return json.dumps(obj, separators=(",", ":")) + "\n"


def _dump(path, obj):
    write_file(path, _json_line(obj).encode())


class Progress:
    """Progress with images per second on stderr: a bar redrawn in place on a terminal; one
    line per tenth of the work otherwise, so a log file stays readable (as the engine's
    engine/progress.cpp does)."""

    def __init__(self, total, stream=sys.stderr, cpu=True, label="", start=0):
        self.total, self.stream = total, stream
        self.start = start  # done before this process began (a resumed run): not in the rate
        self.lead = f"{label}  " if label else ""  # names the work when several tools share a log
        self.t0 = time.monotonic()
        self.c0 = time.process_time() if cpu else None
        self.last = -1.0
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.last_tenth = 10 * start // max(total, 1)

    def update(self, done, force=False):
        now = time.monotonic()
        if self.tty:
            if not force and now - self.last < 0.2 and done < self.total:
                return
        else:
            tenth = 10 * done // max(self.total, 1)
            if not force and tenth == self.last_tenth and done < self.total:
                return
            self.last_tenth = tenth
        self.last = now
        el = max(now - self.t0, 1e-9)
        rate = (done - self.start) / el
        width = 30
        fill = int(width * done / max(self.total, 1))
        eta = (self.total - done) / rate if rate > 0 else 0.0
        start, end = ("\r", "") if self.tty else ("", "\n")
        if self.tty or done < self.total:
            self.stream.write(f"{start}{self.lead}[{'#' * fill}{'.' * (width - fill)}] {done}/{self.total} "
                              f"{rate:6.1f} img/s  eta {eta:5.0f}s{end}")
        if done >= self.total:
            cpu = ""
            if self.c0 is not None:  # this process's own CPU time: the rate on one free core
                cpu_s = max(time.process_time() - self.c0, 1e-9)
                cpu = f", {(done - self.start) / cpu_s:.1f} img/s of CPU time"
            lead = "\n" if self.tty else ""  # ends the bar's line on a terminal
            before = f", {self.start} written before" if self.start else ""
            self.stream.write(f"{lead}{self.lead}{done - self.start} images in {el:.2f}s "
                              f"({rate:.1f} img/s{cpu}){before}\n")
        self.stream.flush()
        return rate


def _work(args):
    return generate_one(*args)


def _worker_init(parent):
    # The workers ignore Ctrl-C and SIGTERM (a group's, from a terminal or `timeout`): the run
    # stops them, with one message, not one each.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # And die with it: a `kill` of the run (SIGKILL too) left them drawing images for no one,
    # holding --out's lock, so that the same command was refused as "being written by another
    # run". Linux's PR_SET_PDEATHSIG, then a check for a run that died before it was set.
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: only the check below
        pass
    if os.getppid() != parent:
        os._exit(1)
    cv2.setNumThreads(1)


def parameters():
    """The distribution constants, recorded in meta.json."""
    from . import hand
    return {
        "scale": {"adult_mean_m": hand.SCALE_ADULT_MEAN, "adult_std_m": hand.SCALE_ADULT_STD,
                  "adult_range_m": list(hand.SCALE_ADULT_RANGE),
                  "small_prob": hand.SCALE_SMALL_PROB, "small_range_m": list(hand.SCALE_SMALL_RANGE),
                  "bone_jitter_std": hand.BONE_JITTER_STD},
        "pose_classes": dict(zip(hand.POSE_CLASSES, hand.POSE_PROBS)),
        "camera": {"long_edge_px": list(camera.LONG_EDGE_RANGE), "aspects": list(camera.ASPECTS),
                   "fov_long_edge_deg": list(camera.FOV_RANGE_DEG),
                   "principal_std": camera.PRINCIPAL_STD, "depth_m": list(camera.DEPTH_RANGE),
                   "min_hand_px": camera.MIN_HAND_PX},
        "scene": {"hand_count_probs": list(scene.HAND_COUNT_PROBS),
                  "truncated_prob": scene.TRUNCATED_PROB, "overlap_prob": scene.OVERLAP_PROB,
                  "other_side_prob": scene.OTHER_SIDE_PROB,
                  "arm_prob": scene.ARM_PROB, "occluder_prob": scene.OCCLUDER_PROB,
                  "clutter_mean": scene.CLUTTER_MEAN, "min_hand_pixels": scene.MIN_HAND_PIXELS,
                  "visibility_tolerance": scene.VIS_TOLERANCE},
    }


ANNOTATION_FILES = ("meta.json", "K.json", "xyz.json", "hands.json")
JOURNAL = "partial.jsonl"  # a run not yet finished: its arguments, then a line per image written


def _image_name(out, i):
    return os.path.join(out, "rgb", f"{i:08d}.jpg")


def _journal_header(seed, long_edge, square, hands):
    """What an image depends on besides its index: a run with these may go on from another's."""
    return {"generator": GENERATOR, "version": VERSION, "seed": seed, "long_edge": long_edge,
            "square": square, "hands_per_image": list(hands)}


def journal_header_in(out):
    """The arguments line of the journal in `out`, or None when there is none (or its first
    line was cut short before it was whole)."""
    try:
        with open(os.path.join(out, JOURNAL), "rb") as f:
            header = json.loads(f.readline())
    except (OSError, ValueError):
        return None
    return header if isinstance(header, dict) else None


def _entry_ok(e, index):
    """Whether a journal line is one this tool wrote for image `index`: a line that parses but
    lacks K (an edited or damaged journal) ended the resumed run in a KeyError."""
    return (isinstance(e, dict) and e.get("index") == index and isinstance(e.get("bytes"), int)
            and isinstance(e.get("crc32"), int) and isinstance(e.get("K"), list)
            and len(e["K"]) == 3 and isinstance(e.get("hands"), list)
            and isinstance(e.get("size"), list) and len(e["size"]) == 2)


def _written_before(out):
    """The images the interrupted run whose journal is in `out` left there (the caller has
    checked its arguments line), as journal entries in index order: the longest prefix whose
    files are there whole (size and CRC-32 as the journal has them)."""
    with open(os.path.join(out, JOURNAL), "rb") as f:
        lines = f.read().split(b"\n")
    entries = []
    for line in lines[1:]:
        try:
            e = json.loads(line)
            if not _entry_ok(e, len(entries)):
                break
            with open(_image_name(out, e["index"]), "rb") as f:
                data = f.read()
        except (ValueError, OSError):  # the last line cut short by a kill, an image gone
            break
        if len(data) != e["bytes"] or zlib.crc32(data) != e["crc32"]:
            break
        entries.append(e)
    return entries


OPTION_OF = {"seed": "--seed", "long_edge": "--size", "square": "--square",
             "hands_per_image": "--hands", "version": "generator version"}


def _arguments_apart(old, new):
    """What differs between two journal headers, in the command's words: "--size 256, not 257"."""
    said = []
    for key, option in OPTION_OF.items():
        if old.get(key) != new.get(key):
            value = lambda v: "-".join(map(str, v)) if isinstance(v, list) else "none" if v is None else v
            said.append(f"{option} {value(old.get(key))}, not {value(new.get(key))}")
    return "; ".join(said) or "another generator"


def write_file(path, data):
    """Write `data` to `path`; an OSError names the path (a full disk's did not)."""
    try:
        with open(path, "wb") as f:
            f.write(data)
    except OSError as e:
        raise OSError(e.errno, e.strerror, path) from None


class _Journal:
    """partial.jsonl: the arguments, then a line per image written. An OSError names it."""

    def __init__(self, out, header, entries):
        # Rewritten with the entries kept, so that a line cut short by a kill is not followed by
        # the new ones; whole, through a rename, so that the directory always holds the old
        # journal or the new one (either marks it as this tool's).
        self.path = os.path.join(out, JOURNAL)
        try:
            self.file = open(self.path + ".tmp", "w")
            self.file.write("".join(_json_line(x) for x in [header, *entries]))
            self.file.flush()
            os.replace(self.path + ".tmp", self.path)
        except OSError as e:
            raise OSError(e.errno, e.strerror, self.path) from None

    def add(self, entry):
        try:
            self.file.write(_json_line(entry))
            self.file.flush()
        except OSError as e:
            raise OSError(e.errno, e.strerror, self.path) from None

    def close(self):
        self.file.close()


class WorkerDied(ValueError):
    pass


class _Workers:
    """_work over `tasks` in `jobs` processes, the results in task order, at most 4 per worker
    drawn ahead (a list of every task was 100 GB for --count 10^9). A worker that is killed
    (the out-of-memory killer) ends the run with an error: multiprocessing.Pool waited forever
    for its image."""

    def __init__(self, tasks, jobs):
        import concurrent.futures
        import multiprocessing as mp
        self.tasks, self.ahead = iter(tasks), 4 * jobs
        self.pool = concurrent.futures.ProcessPoolExecutor(
            jobs, mp_context=mp.get_context("fork"), initializer=_worker_init, initargs=(os.getpid(),))
        self.queue = collections.deque()

    def __iter__(self):
        from concurrent.futures.process import BrokenProcessPool
        for task in itertools.islice(self.tasks, self.ahead):
            self.queue.append((task, self.pool.submit(_work, task)))
        while self.queue:
            task, future = self.queue.popleft()
            try:
                result = future.result()
            except BrokenProcessPool:
                raise WorkerDied(f"a worker process was killed before it finished image {task[1]} "
                                 "(out of memory? try fewer --jobs); the same command goes on from "
                                 "the last image written") from None
            following = next(self.tasks, None)
            if following is not None:
                self.queue.append((following, self.pool.submit(_work, following)))
            yield result

    def close(self, finished):
        if not finished:
            # shutdown() lets the workers finish the images they hold; a run stopped by Ctrl-C,
            # a full disk or a dead worker stops them now. The executor names its processes
            # only in this attribute.
            for process in list((getattr(self.pool, "_processes", None) or {}).values()):
                process.kill()  # they ignore SIGTERM
        self.pool.shutdown(wait=True, cancel_futures=True)


class Busy(ValueError):
    pass


def _lock(out):
    """An exclusive lock on directory `out` for this run: two runs into one directory left one
    run's lists beside the other's images, the run whose data was lost with exit status 0."""
    fd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise Busy(f"--out '{out}' is being written by another run of this tool") from None
    return fd


def write_dataset(out, count, seed, long_edge=None, square=False, hands=(0, 3), jobs=1,
                  preview=None, progress=True):
    """Generate `count` images into directory `out`; returns the measured images per second.

    A run stopped midway (Ctrl-C, a kill, a full disk) leaves partial.jsonl, a line per image
    it wrote; a run with the same seed, size, square and hands into the same directory goes on
    from the first image that line does not cover, whatever its count and jobs, and writes
    the same files an uninterrupted run would have."""
    cv2.setNumThreads(1)      # OpenCV's own threads could reorder float sums between runs
    os.makedirs(out, exist_ok=True)
    lock = _lock(out)
    try:
        return _write_locked(out, count, seed, long_edge, square, hands, jobs, preview, progress)
    finally:
        os.close(lock)


def _write_locked(out, count, seed, long_edge, square, hands, jobs, preview, progress):
    rgb = os.path.join(out, "rgb")
    os.makedirs(rgb, exist_ok=True)
    header = _journal_header(seed, long_edge, square, hands)
    old = journal_header_in(out)
    before = _written_before(out)[:count] if old == header else []
    if before:
        sys.stderr.write(f"resuming an interrupted run: {len(before)} of {count} images are "
                         "already written\n")
    elif old is not None and old != header:
        # A forgotten --size lost hours of a resumable run without a word.
        sys.stderr.write(f"{os.path.join(out, JOURNAL)} is of an interrupted run with other "
                         f"arguments ({_arguments_apart(old, header)}): its images are drawn "
                         "again\n")
    # The new journal first: the directory is marked as this tool's before an earlier
    # dataset's meta.json goes.
    journal = _Journal(out, header, before)
    # An earlier dataset's lists go next: a replacement stopped midway (Ctrl-C, a full disk)
    # must not leave them beside images they do not describe. Its K.json is written last.
    for name in ANNOTATION_FILES:
        if os.path.isfile(os.path.join(out, name)):
            os.remove(os.path.join(out, name))
    # Images of an earlier, longer run into the same directory would not match the new lists.
    for f in os.listdir(rgb):
        stem, ext = os.path.splitext(f)
        if ext == ".jpg" and len(stem) == 8 and stem.isdigit() and int(stem) >= count:
            os.remove(os.path.join(rgb, f))
    Ks = [e["K"] for e in before]
    anns = [e["hands"] for e in before]
    sizes = [e["size"] for e in before]
    bar = Progress(count, cpu=jobs == 1, start=len(before)) if progress else None
    left = count - len(before)
    tasks = ((seed, i, long_edge, square, hands) for i in range(len(before), count))
    t0 = time.monotonic()
    # no more workers than images left (--jobs 64 for two images forked 64)
    workers = _Workers(tasks, min(jobs, left)) if jobs > 1 and left > 1 else None
    finished = False
    try:
        for i, (jpg, K, ann, size) in enumerate(workers or map(_work, tasks), start=len(before)):
            write_file(_image_name(out, i), jpg)
            # The image is whole on disk before its line is: a line always describes its file.
            journal.add({"index": i, "bytes": len(jpg), "crc32": zlib.crc32(jpg),
                         "K": K, "hands": ann, "size": list(size)})
            Ks.append(K)
            anns.append(ann)
            sizes.append(list(size))
            if bar:
                bar.update(i + 1)
        finished = True
    finally:
        journal.close()
        if workers is not None:
            workers.close(finished)
    if bar and not left:
        bar.update(count, force=True)
    rate = left / max(time.monotonic() - t0, 1e-9)
    # K.json last: a dataset without it is refused by every reader, so one cut short by a
    # full disk here is never read with another run's lists
    _dump(os.path.join(out, "hands.json"), anns)
    _dump(os.path.join(out, "xyz.json"), [a[0]["xyz"] if a else None for a in anns])
    _dump(os.path.join(out, "K.json"), Ks)
    meta = {"generator": GENERATOR, "version": VERSION, "seed": seed, "count": count,
            "long_edge": long_edge, "square": square, "hands_per_image": list(hands),
            "image_sizes": sizes, "parameters": parameters()}
    _dump(os.path.join(out, "meta.json"), meta)
    os.remove(os.path.join(out, JOURNAL))
    if preview:
        contact_sheet(out, preview)
    return rate


FINGER_COLOURS = [(255, 255, 255), (255, 80, 80), (80, 255, 80), (80, 160, 255),
                  (255, 220, 60), (230, 90, 255)]  # wrist, thumb, index, middle, ring, little


def draw_skeleton(img_bgr, ann, scale=1.0):
    """Draw one hand annotation (bones, joints: filled visible, hollow hidden, box)."""
    from .hand import BONES
    uv = (np.asarray(ann["uv"]) + 0.5) * scale - 0.5   # pixel centres of the resized image
    p = lambda j: (int(round(uv[j, 0] * 16)), int(round(uv[j, 1] * 16)))
    for a, b in BONES:
        c = FINGER_COLOURS[1 + (b - 1) // 4][::-1]
        cv2.line(img_bgr, p(a), p(b), c, 1, cv2.LINE_AA, shift=4)
    for j in range(21):
        c = FINGER_COLOURS[0 if j == 0 else 1 + (j - 1) // 4][::-1]
        cv2.circle(img_bgr, p(j), 2 * 16, c, -1 if ann["visible"][j] else 1, cv2.LINE_AA, shift=4)
    x0, y0, x1, y1 = [(v + 0.5) * scale - 0.5 for v in ann["box"]]
    cv2.rectangle(img_bgr, (int(x0), int(y0)), (int(x1), int(y1)), (0, 255, 255), 1)


def contact_sheet(out, path, max_images=36, tile=192):
    """PNG grid of the first images of dataset `out` with their skeletons drawn."""
    with open(os.path.join(out, "hands.json")) as f:
        anns = json.load(f)
    n = min(len(anns), max_images)
    if n == 0:
        raise ValueError("no images to preview")
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    sheet = np.full((rows * tile, cols * tile, 3), 40, np.uint8)
    for i in range(n):
        img = cv2.imread(os.path.join(out, "rgb", f"{i:08d}.jpg"))
        s = tile / max(img.shape[:2])
        img = cv2.resize(img, (int(round(img.shape[1] * s)), int(round(img.shape[0] * s))),
                         interpolation=cv2.INTER_AREA)
        for a in anns[i]:
            draw_skeleton(img, a, s)
        r, c = divmod(i, cols)
        sheet[r * tile:r * tile + img.shape[0], c * tile:c * tile + img.shape[1]] = img
    ok, png = cv2.imencode(".png", sheet)
    if not ok:
        raise ValueError(f"cannot encode the preview {path}")
    write_file(path, png.tobytes())  # an OSError names the path and the reason, as cv2.imwrite does not
