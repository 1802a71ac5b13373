#!/usr/bin/python3
"""Generate a synthetic metric-hand dataset in FreiHAND's layout.

  /usr/bin/python3 tools/synth/generate.py --out DIR --count N --seed S [--size PX] [--square]
      [--hands MIN-MAX] [--jobs J] [--preview FILE.png]

Writes DIR/rgb/%08d.jpg, DIR/K.json, DIR/xyz.json, DIR/hands.json and DIR/meta.json
(docs/SYNTH.md describes them). The same arguments give byte-identical files. A run stopped
midway goes on from its last image when run again with the same --out, --seed, --size,
--square and --hands.
"""
import argparse
import json
import os
import re
import signal
import sys
import threading

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import cv2  # noqa: E402

from synth import dataset  # noqa: E402


class ArgError(Exception):
    pass


class Parser(argparse.ArgumentParser):
    def error(self, message):
        raise ArgError(message)


def _whole(least, most=10**15):
    """argparse type of a count: [+-] ASCII digits with spaces or tabs around them, within
    least..most, read and refused as ref.py's int_at_least and scalehp's parse_count do, in
    their words. int() took "1_0" (ten) and other scripts' digits."""
    def parse(text):
        digits = re.fullmatch(r"[ \t]*[+-]?[0-9]+[ \t]*", text)
        if digits and int(text) > most:
            raise argparse.ArgumentTypeError(f"needs a whole number <= {most}, got '{text}'")
        if not digits or int(text) < least:
            raise argparse.ArgumentTypeError(f"needs a whole number >= {least}, got '{text}'")
        return int(text)
    return parse


def _hands(text):
    m = re.fullmatch(r"([0-9]+)(?:-([0-9]+))?", text.strip(" \t"))
    if not m:
        raise argparse.ArgumentTypeError(f"wants MIN-MAX (e.g. 1-3), got '{text}'")
    lo, hi = int(m[1]), int(m[2] if m[2] is not None else m[1])
    if not 0 <= lo <= hi <= 3:
        raise argparse.ArgumentTypeError(f"needs 0 <= MIN <= MAX <= 3, got '{text}'")
    return lo, hi


def parse(argv):
    p = Parser(prog="generate.py", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True,
                   help="output directory (created; an earlier dataset of this tool there is "
                        "replaced, an interrupted run with the same arguments resumed, any other "
                        "directory that is not empty refused)")
    p.add_argument("--count", required=True, type=_whole(1), help="number of images")
    p.add_argument("--seed", required=True, type=_whole(0), help="random seed (non-negative)")
    p.add_argument("--size", type=_whole(32, 4096), default=None,
                   help="fix the long image edge to PX pixels, 32-4096 (default: random in 224-640); "
                        "the aspect ratio still varies unless --square")
    p.add_argument("--square", action="store_true", help="square images (PX x PX with --size)")
    p.add_argument("--hands", type=_hands, default=(0, 3),
                   help="hands per image, MIN-MAX within 0-3 (default 0-3)")
    p.add_argument("--jobs", type=_whole(1, 1024), default=1,
                   help="worker processes (default 1; at most one per image)")
    p.add_argument("--preview", default=None, help="write a contact sheet PNG with the skeletons")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    # "--hands -1-2" read "-1-2" as an option ("expected one argument"): the value is joined
    # to its option, so that the range is refused in the range's words.
    argv = list(argv)
    for i in range(len(argv) - 1):
        if argv[i] == "--hands":
            argv[i:i + 2] = [f"--hands={argv[i + 1]}"]
            break
    a = p.parse_args(argv)
    if a.preview is not None and not a.preview.lower().endswith(".png"):
        raise ArgError(f"--preview must name a .png file, got '{a.preview}'")
    if a.preview is not None:
        # Before the images, not after them: a preview that cannot be written failed a run
        # at its end, the dataset written.
        folder = os.path.dirname(a.preview) or "."
        made = os.path.abspath(folder) == os.path.abspath(a.out)  # --out, made before the images
        reason = (None if made and not os.path.exists(folder) else
                  "No such file or directory" if not os.path.exists(folder) else
                  "Not a directory" if not os.path.isdir(folder) else
                  "Permission denied" if not os.access(folder, os.W_OK | os.X_OK) else
                  "Is a directory" if os.path.isdir(a.preview) else None)
        if reason:
            raise ArgError(f"--preview '{a.preview}': cannot write the file: {reason}")
    if os.path.exists(a.out) and not os.path.isdir(a.out):
        raise ArgError(f"--out '{a.out}' exists and is not a directory")
    if os.path.isdir(a.out) and not _may_replace(a.out):
        # Writing K.json, hands.json, ... among someone else's files would overwrite theirs.
        raise ArgError(f"--out '{a.out}' is not empty and holds neither a dataset of this tool "
                       f"(meta.json) nor an interrupted run ({dataset.JOURNAL}): give a new or "
                       "empty directory, or one it wrote")
    return a


def _may_replace(d):
    """Whether directory d may receive a dataset: it is empty (an empty rgb/ aside), or it holds
    this tool's mark: the meta.json of a dataset it wrote, or the journal of a run it did not
    finish. Names alone are no mark: a FreiHAND export in the same layout (rgb/, K.json,
    xyz.json) was overwritten, its images beyond --count deleted."""
    # A run killed while it wrote its first journal leaves that journal's temporary file.
    entries = [e for e in os.listdir(d) if e != dataset.JOURNAL + ".tmp"]
    if not entries or (entries == ["rgb"] and os.path.isdir(os.path.join(d, "rgb"))
                       and not os.listdir(os.path.join(d, "rgb"))):
        return True
    if (dataset.journal_header_in(d) or {}).get("generator") == dataset.GENERATOR:
        return True
    try:
        with open(os.path.join(d, "meta.json")) as f:
            return json.load(f).get("generator") == dataset.GENERATOR
    except (OSError, ValueError, AttributeError, RecursionError):
        return False


def main(argv=None):
    try:
        a = parse(sys.argv[1:] if argv is None else argv)
    except ArgError as e:
        sys.stderr.write(f"generate.py: error: {e}\n")
        return 2
    except OSError as e:  # --help to a standard output that cannot be written (a full disk)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nothing left to flush at exit
        sys.stderr.write(f"generate.py: error: could not write standard output: {e.strerror or e}\n")
        return 1
    cv2.setNumThreads(1)
    try:
        os.makedirs(a.out, exist_ok=True)
    except OSError as e:
        why = e.strerror
        if os.path.islink(a.out) and not os.path.exists(a.out):  # it said "File exists"
            why = f"a broken symbolic link (to {os.readlink(a.out)})"
        sys.stderr.write(f"generate.py: error: --out '{a.out}': cannot create the directory: {why}\n")
        return 2
    if not os.access(a.out, os.W_OK | os.X_OK):  # said as "OUT/rgb: Permission denied", exit 1
        sys.stderr.write(f"generate.py: error: --out '{a.out}': cannot write into the directory: "
                         "Permission denied\n")
        return 2
    # SIGTERM (a plain `kill`) stops the run as Ctrl-C does: the workers too, the journal whole,
    # exit 143. It ended the process at once, and with --jobs its workers went on.
    stopped_by = [signal.SIGINT]

    def terminate(signum, _frame):
        stopped_by[0] = signum
        raise KeyboardInterrupt

    in_main = threading.current_thread() is threading.main_thread()  # where signals can be caught
    previous = signal.signal(signal.SIGTERM, terminate) if in_main else None
    try:
        dataset.write_dataset(a.out, a.count, a.seed, a.size, a.square, a.hands, a.jobs,
                              a.preview, progress=not a.quiet)
    except OSError as e:  # "PATH: REASON", not "[Errno 28] REASON: 'PATH'"
        where = f"{os.fsdecode(e.filename)}: " if isinstance(e.filename, (str, bytes)) else ""
        sys.stderr.write(f"generate.py: error: {where}{e.strerror or e}\n")
        return 1
    except ValueError as e:
        sys.stderr.write(f"generate.py: error: {e}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write(f"\ngenerate.py: stopped; the same command goes on from the last image "
                         f"written ({os.path.join(a.out, dataset.JOURNAL)} lists them)\n")
        return 128 + stopped_by[0]
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)
    return 0


if __name__ == "__main__":
    sys.exit(main())
