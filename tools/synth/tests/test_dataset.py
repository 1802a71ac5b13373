"""The written dataset and the command line: layout, projection, determinism, errors."""
import hashlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np
import pytest

from conftest import GENERATE, run_generate
from synth import camera


def _load(d, name):
    with open(os.path.join(d, name)) as f:
        return json.load(f)


def test_layout_and_projection_consistency(small_dataset):
    d = small_dataset
    Ks, xyz, hands, meta = (_load(d, n) for n in ("K.json", "xyz.json", "hands.json", "meta.json"))
    assert len(Ks) == len(xyz) == len(hands) == meta["count"] == 16
    assert meta["seed"] == 7 and meta["version"]
    n_hands = 0
    for i in range(16):
        img = cv2.imread(os.path.join(d, "rgb", f"{i:08d}.jpg"))
        assert img is not None
        h, w = img.shape[:2]
        assert meta["image_sizes"][i] == [w, h]
        assert 224 <= max(w, h) <= 640
        K = np.asarray(Ks[i])
        assert K.shape == (3, 3) and K[2].tolist() == [0, 0, 1] and K[0, 1] == K[1, 0] == 0
        assert 0.1 * w < K[0, 2] < 0.9 * w and 0.1 * h < K[1, 2] < 0.9 * h
        if hands[i]:
            assert xyz[i] == hands[i][0]["xyz"]        # xyz.json holds the first hand
        else:
            assert xyz[i] is None
        for a in hands[i]:
            n_hands += 1
            P = np.asarray(a["xyz"])
            assert P.shape == (21, 3) and (P[:, 2] > 0.05).all()
            uv = np.asarray(a["uv"])
            assert uv.shape == (21, 2)
            # u = fx x / z + cx with integer u at pixel centres (SPEC section 2)
            assert np.abs(uv - camera.project(P, K)).max() < 1e-4
            assert a["side"] in ("left", "right") and len(a["visible"]) == 21
            bones = [(0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11), (11, 12),
                     (0, 13), (13, 14), (14, 15), (15, 16)]
            s = np.mean([np.linalg.norm(P[i] - P[j]) for i, j in bones])
            assert abs(s - a["scale"]) < 1e-6 and 0.025 < s < 0.045
            x0, y0, x1, y1 = a["box"]
            assert -0.5 <= x0 < x1 <= w - 0.5 and -0.5 <= y0 < y1 <= h - 0.5
            # hands sit between 0.25 and 1.2 m (the wrist, give or take the slide in front)
            assert 0.2 < P[0, 2] < 1.25
    assert n_hands >= 10


def _digest(d):
    out = {}
    for root, _, files in os.walk(d):
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, d)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def test_same_seed_gives_identical_files(tmp_path):
    args = ["--count", 6, "--size", 224, "--quiet"]
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        r = run_generate("--out", tmp_path / name, "--seed", seed, *args)
        assert r.returncode == 0, r.stderr
    a, b, c = (_digest(tmp_path / n) for n in "abc")
    assert len(a) == 6 + 4 and a == b
    assert a["rgb/00000000.jpg"] != c["rgb/00000000.jpg"] and a["hands.json"] != c["hands.json"]


def test_parallel_jobs_give_the_same_files(tmp_path):
    r1 = run_generate("--out", tmp_path / "a", "--seed", 5, "--count", 8, "--size", 224, "--quiet")
    r2 = run_generate("--out", tmp_path / "b", "--seed", 5, "--count", 8, "--size", 224, "--quiet",
                      "--jobs", 2)
    assert r1.returncode == 0 and r2.returncode == 0, r1.stderr + r2.stderr
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")


def test_no_more_workers_than_images_are_started(tmp_path, monkeypatch):
    """--jobs 64 for two images forked 64 processes (58 still alive after 1.5 s)."""
    import concurrent.futures
    from synth import dataset
    started = []
    real = concurrent.futures.ProcessPoolExecutor

    def pool(max_workers=None, *args, **kwargs):
        started.append(max_workers)
        return real(max_workers, *args, **kwargs)

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", pool)
    dataset.write_dataset(str(tmp_path / "d"), 2, seed=1, long_edge=64, jobs=64, progress=False)
    assert started == [2]


def test_size_square_hands_progress_and_preview(tmp_path):
    out, prev = tmp_path / "d", tmp_path / "sheet.png"
    r = run_generate("--out", out, "--seed", 1, "--count", 5, "--size", 300, "--square",
                     "--hands", "1-2", "--preview", prev)
    assert r.returncode == 0, r.stderr
    assert "img/s" in r.stderr and "5 images in" in r.stderr
    meta = _load(out, "meta.json")
    assert all(s == [300, 300] for s in meta["image_sizes"])
    hands = _load(out, "hands.json")
    assert all(1 <= len(h) <= 2 for h in hands)
    sheet = cv2.imread(str(prev))
    assert sheet is not None and sheet.shape[0] >= 192


@pytest.mark.parametrize("args,needle", [
    ([], "--out"),
    (["--out", "X", "--count", "0", "--seed", "1"], "--count"),
    (["--out", "X", "--count", "abc", "--seed", "1"], "--count"),
    (["--out", "X", "--count", "2", "--seed", "-4"], "--seed"),
    (["--out", "X", "--count", "2", "--seed", "1", "--size", "8"], "--size"),
    (["--out", "X", "--count", "2", "--seed", "1", "--hands", "3-1"], "--hands"),
    (["--out", "X", "--count", "2", "--seed", "1", "--hands", "1-5"],
     "argument --hands: needs 0 <= MIN <= MAX <= 3, got '1-5'"),
    # "-1-2" was taken for an option: argparse's "expected one argument"
    (["--out", "X", "--count", "2", "--seed", "1", "--hands", "-1-2"],
     "argument --hands: wants MIN-MAX (e.g. 1-3), got '-1-2'"),
    (["--out", "X", "--count", "2", "--seed", "1", "--preview", "p.jpg"], "--preview"),
    # counts in ASCII digits, in the words of ref.py and scalehp: int() took "1_0" as ten
    (["--out", "X", "--count", "1_0", "--seed", "1"], "argument --count: needs a whole number >= 1, got '1_0'"),
    (["--out", "X", "--count", "5.0", "--seed", "1"], "argument --count: needs a whole number >= 1, got '5.0'"),
    (["--out", "X", "--count", "2", "--seed", "\uff11"], "argument --seed: needs a whole number >= 0"),
    (["--out", "X", "--count", "2", "--seed", "1", "--jobs", "0"], "argument --jobs: needs a whole number >= 1"),
    # the pixel range in the same words (64.0 was "needs a whole number >= 1"), a count's bound
    (["--out", "X", "--count", "2", "--seed", "1", "--size", "64.0"], "argument --size: needs a whole number >= 32"),
    (["--out", "X", "--count", "2", "--seed", "1", "--size", "5000"], "argument --size: needs a whole number <= 4096"),
    (["--out", "X", "--count", "2", "--seed", "1", "--jobs", "5000"], "argument --jobs: needs a whole number <= 1024"),
    (["--out", "X", "--count", "10000000000000000", "--seed", "1"],
     "argument --count: needs a whole number <= 1000000000000000"),
    # a preview that cannot be written is refused before the images, not after them
    (["--out", "X", "--count", "2", "--seed", "1", "--preview", "NOWHERE/p.png"],
     "none/p.png': cannot write the file: No such file or directory"),
    (["--out", "X", "--count", "2", "--seed", "1", "--preview", "DIR.png"], "cannot write the file: Is a directory"),
    (["--out", "X", "--count", "2", "--seed", "1", "--bogus"], "--bogus"),
])
def test_bad_arguments_give_a_clear_error(tmp_path, args, needle):
    (tmp_path / "DIR.png").mkdir()
    args = [str(tmp_path / "o") if a == "X" else a.replace("NOWHERE", str(tmp_path / "none"))
            .replace("DIR.png", str(tmp_path / "DIR.png")) for a in args]
    r = run_generate(*args)
    assert r.returncode == 2
    assert "error" in r.stderr and needle in r.stderr and "Traceback" not in r.stderr
    assert not os.path.exists(tmp_path / "o")


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_help_to_a_standard_output_that_cannot_be_written_is_one_error_line():
    """`--help > /dev/full` ended in argparse's traceback (and Python's second one at exit)."""
    with open("/dev/full", "w") as full:
        r = subprocess.run([sys.executable, GENERATE, "--help"], stdout=full, stderr=subprocess.PIPE,
                           text=True, timeout=60)
    assert r.returncode == 1
    assert r.stderr == "generate.py: error: could not write standard output: No space left on device\n"


def test_output_path_that_is_a_file_is_an_error(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = run_generate("--out", f, "--count", 1, "--seed", 1)
    assert r.returncode == 2 and "not a directory" in r.stderr
    # below a file: said as scalehp infer says it, not as Python's "[Errno 20] ...: 'PATH'"
    r = run_generate("--out", f / "d", "--count", 1, "--seed", 1)
    assert r.returncode == 2, r.stderr
    assert r.stderr == f"generate.py: error: --out '{f / 'd'}': cannot create the directory: Not a directory\n"


def test_output_directory_of_other_files_is_refused(tmp_path):
    # --out / or --out ~ would have written K.json, hands.json, ... among the files there.
    d = tmp_path / "home"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    (d / "hands.json").write_text("mine too")
    r = run_generate("--out", d, "--count", 1, "--seed", 1)
    assert r.returncode == 2 and "is not empty" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert (d / "hands.json").read_text() == "mine too" and not (d / "rgb").exists()
    # an interrupted run (rgb/ alone) and an earlier dataset, with a file beside it, are replaced
    (d / "notes.txt").unlink()
    (d / "hands.json").unlink()
    (d / "rgb").mkdir()
    assert run_generate("--out", d, "--count", 1, "--seed", 1).returncode == 0
    (d / "notes.txt").write_text("mine")
    r = run_generate("--out", d, "--count", 2, "--seed", 1)
    assert r.returncode == 0, r.stderr
    assert len(_load(d, "K.json")) == 2 and (d / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("name,count", [("one_hand", 1), ("two_hands", 2), ("three_hands", 3)])
def test_bundled_samples_are_consistent(name, count):
    d = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__))))), "models", "samples")
    img = cv2.imread(os.path.join(d, name + ".jpg"))
    assert img is not None
    h, w = img.shape[:2]
    K = np.asarray(_load(d, name + "_K.json"))
    hands = _load(d, name + "_hands.json")
    assert K.shape == (3, 3) and len(hands) == count
    for a in hands:
        assert np.abs(np.asarray(a["uv"]) - camera.project(np.asarray(a["xyz"]), K)).max() < 1e-4
        x0, y0, x1, y1 = a["box"]
        assert -0.5 <= x0 < x1 <= w - 0.5 and -0.5 <= y0 < y1 <= h - 0.5
        assert sum(a["visible"]) >= 8


def _stopped_at(monkeypatch, out, count, index, **kwargs):
    """write_dataset into out, stopped as Ctrl-C stops it when image `index` is drawn."""
    from synth import dataset
    work = dataset._work

    def draw(task):
        if task[1] == index:
            raise KeyboardInterrupt
        return work(task)

    monkeypatch.setattr(dataset, "_work", draw)
    with pytest.raises(KeyboardInterrupt):
        dataset.write_dataset(str(out), count, progress=False, **kwargs)
    monkeypatch.setattr(dataset, "_work", work)


def test_rerun_into_the_same_directory_replaces_the_dataset(tmp_path):
    out = tmp_path / "d"
    assert run_generate("--out", out, "--seed", 2, "--count", 5, "--size", 224, "--quiet").returncode == 0
    assert run_generate("--out", out, "--seed", 2, "--count", 3, "--size", 224, "--quiet").returncode == 0
    assert sorted(os.listdir(out / "rgb")) == [f"{i:08d}.jpg" for i in range(3)]
    assert len(_load(out, "K.json")) == 3


def test_a_replacement_stopped_midway_leaves_no_lists_beside_the_new_images(tmp_path, monkeypatch):
    """Replacing a dataset wrote its images over the old ones and its lists at the end: stopped
    midway (Ctrl-C, a full disk), the directory held the old K.json and hands.json beside new
    images, which the engine and the reference read without a word. The lists now go first."""
    from synth import dataset
    sys.path.insert(0, os.path.join(os.path.dirname(GENERATE), "..", "python"))
    from scalehp_ref.data import HandDataset
    out = tmp_path / "d"
    dataset.write_dataset(str(out), 4, seed=1, long_edge=96, progress=False)
    assert len(HandDataset(str(out))) == 4
    _stopped_at(monkeypatch, out, 4, 2, seed=2, long_edge=96)
    assert sorted(os.listdir(out)) == ["partial.jsonl", "rgb"]  # new images and old, no lists
    with pytest.raises(ValueError, match="no K.json"):
        HandDataset(str(out))
    # and the directory is still one the tool replaces
    assert run_generate("--out", out, "--count", 2, "--seed", 3, "--size", 96, "--quiet").returncode == 0
    assert len(_load(out, "K.json")) == 2


def test_a_run_stopped_midway_goes_on_from_its_last_whole_image(tmp_path, monkeypatch):
    """A run stopped midway used to leave nothing it could go on from: the same command drew
    every image again (12000 images at the default sizes are ~16 min on one core). It now
    goes on from the journal, and the files are those of a run never stopped."""
    from synth import dataset
    args = ["--seed", 6, "--size", 96, "--quiet"]
    assert run_generate("--out", tmp_path / "whole", "--count", 9, *args).returncode == 0
    out = tmp_path / "d"
    work, drawn = dataset._work, []

    def stop_at(n):
        def draw(task):
            if task[1] == n:
                raise KeyboardInterrupt
            drawn.append(task[1])
            return work(task)
        return draw

    monkeypatch.setattr(dataset, "_work", stop_at(6))
    with pytest.raises(KeyboardInterrupt):
        dataset.write_dataset(str(out), 9, seed=6, long_edge=96, progress=False)
    journal = out / "partial.jsonl"
    assert sorted(os.listdir(out)) == ["partial.jsonl", "rgb"]
    assert len(journal.read_text().splitlines()) == 1 + 6
    # A kill cuts the last line short, and a damaged image is drawn again with all after it.
    with open(journal, "r+b") as f:
        f.truncate(os.path.getsize(journal) - 9)
    with open(out / "rgb" / "00000004.jpg", "r+b") as f:
        f.seek(300)
        byte = f.read(1)
        f.seek(300)
        f.write(bytes([byte[0] ^ 1]))
    # Going on in-process draws only the images not yet whole on disk.
    drawn.clear()
    monkeypatch.setattr(dataset, "_work", stop_at(7))
    with pytest.raises(KeyboardInterrupt):
        dataset.write_dataset(str(out), 9, seed=6, long_edge=96, progress=False)
    assert drawn == [4, 5, 6]
    monkeypatch.setattr(dataset, "_work", work)
    # The command, with other jobs and a progress bar, finishes it.
    r = run_generate("--out", out, "--count", 9, "--seed", 6, "--size", 96, "--jobs", 2)
    assert r.returncode == 0, r.stderr
    assert r.stderr.startswith("resuming an interrupted run: 7 of 9 images are already written\n")
    assert r.stderr.splitlines()[-1].startswith("2 images in") and "7 written before" in r.stderr
    assert _digest(out) == _digest(tmp_path / "whole")  # partial.jsonl is gone, too

    # A journal of other arguments is not gone on from: a fresh run replaces its images.
    monkeypatch.setattr(dataset, "_work", stop_at(5))
    with pytest.raises(KeyboardInterrupt):
        dataset.write_dataset(str(out), 9, seed=6, long_edge=64, progress=False)
    drawn.clear()
    monkeypatch.setattr(dataset, "_work", stop_at(99))
    dataset.write_dataset(str(out), 9, seed=6, long_edge=96, progress=False)
    assert drawn == list(range(9)) and _digest(out) == _digest(tmp_path / "whole")
    # Nor is one that is not JSON.
    monkeypatch.setattr(dataset, "_work", stop_at(3))
    with pytest.raises(KeyboardInterrupt):
        dataset.write_dataset(str(out), 4, seed=6, long_edge=96, progress=False)
    journal.write_bytes(b"\x00garbage\n" + journal.read_bytes())
    drawn.clear()
    monkeypatch.setattr(dataset, "_work", stop_at(99))
    dataset.write_dataset(str(out), 4, seed=6, long_edge=96, progress=False)
    assert drawn == list(range(4))


def test_ctrl_c_stops_every_worker_with_one_line(tmp_path):
    """A terminal's Ctrl-C reaches every process of its group, the workers of --jobs too: they
    died with a traceback each, and the pool then waited for their images forever (a run of
    20000 images had not exited 300 s after it)."""
    out = tmp_path / "d"
    p = subprocess.Popen([sys.executable, GENERATE, "--out", str(out), "--count", "5000", "--seed",
                          "1", "--size", "64", "--jobs", "2", "--quiet"],
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    journal = out / "partial.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not journal.exists() or
                                           len(journal.read_text().splitlines()) < 1 + 20):
        time.sleep(0.05)
    t0 = time.monotonic()
    os.killpg(p.pid, signal.SIGINT)  # as a terminal sends it: to the whole process group
    try:
        err = p.communicate(timeout=30)[1]
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        raise
    assert time.monotonic() - t0 < 10
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.count("generate.py: stopped") == 1, err
    done = len(journal.read_text().splitlines()) - 1
    assert 20 <= done < 5000
    assert run_generate("--out", out, "--count", done + 3, "--seed", 1, "--size", 64).stderr \
        .startswith(f"resuming an interrupted run: {done} of {done + 3} images are already written")


def _workers_of(pid):
    """The child processes of pid (its --jobs workers), from /proc."""
    kids = set()
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            kids.update(int(k) for k in f.read().split())
    return kids


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="needs Linux's /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_kill_of_the_run_stops_its_workers_and_the_same_command_goes_on(tmp_path, sig):
    """A `kill` of a --jobs 2 run (to it alone, not its group) left both workers drawing images
    for no one, holding --out's lock: the same command was then refused as "being written by
    another run" until they were found and killed by hand. SIGTERM now stops the run as Ctrl-C
    does (exit 143, one line), and the workers die with the run whatever ends it."""
    out = tmp_path / "d"
    args = ["--out", str(out), "--count", "5000", "--seed", "1", "--size", "64", "--jobs", "2", "--quiet"]
    p = subprocess.Popen([sys.executable, GENERATE, *args], stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    journal = out / "partial.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not journal.exists() or
                                           len(journal.read_text().splitlines()) < 1 + 20):
        time.sleep(0.05)
    workers = _workers_of(p.pid)
    assert len(workers) == 2, workers
    os.kill(p.pid, sig)
    try:
        err = p.communicate(timeout=30)[1]
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        raise
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.05)
    left = [w for w in workers if _alive(w)]
    for w in left:
        os.kill(w, signal.SIGKILL)
    assert not left, "workers outlived the run"
    assert p.returncode == 128 + sig if sig == signal.SIGTERM else p.returncode == -sig, (p.returncode, err)
    if sig == signal.SIGTERM:
        assert "Traceback" not in err and err.count("generate.py: stopped") == 1, err
    done = len(journal.read_text().splitlines()) - 1
    r = run_generate("--out", out, "--count", done + 3, "--seed", 1, "--size", 64, "--jobs", 2)
    assert r.returncode == 0 and r.stderr.startswith(
        f"resuming an interrupted run: {done} of {done + 3} images are already written"), r.stderr


def test_an_out_that_cannot_be_made_or_written_is_named(tmp_path):
    """A broken link as --out said "cannot create the directory: File exists"; a directory the
    run may not write into said "OUT/rgb: Permission denied", exit 1."""
    link = tmp_path / "link"
    os.symlink(str(tmp_path / "gone"), str(link))
    r = run_generate("--out", link, "--count", 1, "--seed", 1, "--size", 32)
    assert r.returncode == 2 and r.stderr == (f"generate.py: error: --out '{link}': cannot create the directory: "
                                              f"a broken symbolic link (to {tmp_path / 'gone'})\n"), r.stderr
    # where another user can reach it (pytest's folders are its owner's alone)
    top = tempfile.mkdtemp(prefix="synth-ro-")
    try:
        os.chmod(top, 0o755)
        ro = os.path.join(top, "ro")
        os.mkdir(ro, 0o555)
        os.chmod(ro, 0o555)
        cmd = [sys.executable, GENERATE, "--out", ro, "--count", "1", "--seed", "1", "--size", "32"]
        if os.geteuid() == 0:  # root writes anywhere: run as nobody
            if not shutil.which("setpriv"):
                pytest.skip("root, and no setpriv to run as another user")
            cmd = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"] + cmd
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and r.stderr == (f"generate.py: error: --out '{ro}': cannot write into the "
                                                  "directory: Permission denied\n"), r.stderr
    finally:
        shutil.rmtree(top)


def test_progress_writes_lines_to_a_log_and_redraws_on_a_terminal():
    from synth.dataset import Progress

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    log = io.StringIO()
    bar = Progress(1000, stream=log)
    for done in range(1, 1001):
        bar.update(done)
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 10 and lines[0].startswith("[###") and "100/1000" in lines[0]
    assert lines[-2].startswith("[") and "900/1000" in lines[-2]
    assert lines[-1].startswith("1000 images in")

    term = Terminal()
    bar = Progress(3, stream=term)
    for done in range(1, 4):
        bar.update(done, force=True)
    text = term.getvalue()
    assert text.count("\r") == 3 and text.endswith("img/s of CPU time)\n")
    assert text.splitlines()[-1].startswith("3 images in")


def test_help_says_what_the_tool_does_and_the_size_range():
    r = run_generate("--help")
    assert r.returncode == 0
    assert "Generate a synthetic metric-hand dataset in FreiHAND's layout." in r.stdout
    assert "32-4096" in r.stdout


def test_a_directory_in_the_datasets_layout_that_it_did_not_write_is_refused(tmp_path):
    """The check read names only: a FreiHAND export in the same layout (rgb/, K.json, xyz.json)
    was overwritten with exit 0, its images beyond --count deleted; so were a user's photos in
    rgb/."""
    d = tmp_path / "export"
    (d / "rgb").mkdir(parents=True)
    for i in range(5):
        (d / "rgb" / f"{i:08d}.jpg").write_bytes(b"theirs %d" % i)
    (d / "K.json").write_text("[]")
    (d / "xyz.json").write_text("[]")
    before = _digest(d)
    r = run_generate("--out", d, "--count", 2, "--seed", 1, "--size", 64, "--quiet")
    assert r.returncode == 2, r.stderr
    assert r.stderr == (f"generate.py: error: --out '{d}' is not empty and holds neither a dataset "
                        "of this tool (meta.json) nor an interrupted run (partial.jsonl): give a "
                        "new or empty directory, or one it wrote\n")
    assert _digest(d) == before
    # a run killed as it wrote its first journal: an empty rgb/ and the journal's temporary file
    fresh = tmp_path / "fresh"
    (fresh / "rgb").mkdir(parents=True)
    (fresh / "partial.jsonl.tmp").write_text('{"generator": "scalehp-sy')
    assert run_generate("--out", fresh, "--count", 1, "--seed", 1, "--size", 64).returncode == 0
    (d / "K.json").unlink()  # the user's photos alone
    (d / "xyz.json").unlink()
    before = _digest(d)
    assert run_generate("--out", d, "--count", 2, "--seed", 1, "--size", 64).returncode == 2
    assert _digest(d) == before


def test_an_interrupted_run_beside_other_files_goes_on(tmp_path, monkeypatch):
    """A replacement deleted meta.json before it wrote its journal: stopped midway, a directory
    that also held its own --preview sheet was then refused as one of other files."""
    d = tmp_path / "d"
    # the preview in the --out that the run makes (it was refused: "No such file or directory")
    r = run_generate("--out", d, "--count", 3, "--seed", 1, "--size", 64, "--quiet",
                     "--preview", d / "sheet.png")
    assert r.returncode == 0, r.stderr
    assert cv2.imread(str(d / "sheet.png")) is not None
    _stopped_at(monkeypatch, d, 6, 4, seed=2, long_edge=64)
    assert sorted(os.listdir(d)) == ["partial.jsonl", "rgb", "sheet.png"]
    r = run_generate("--out", d, "--count", 6, "--seed", 2, "--size", 64, "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stderr == "resuming an interrupted run: 4 of 6 images are already written\n"
    whole = tmp_path / "whole"
    assert run_generate("--out", whole, "--count", 6, "--seed", 2, "--size", 64).returncode == 0
    os.remove(d / "sheet.png")
    assert _digest(d) == _digest(whole)


def test_a_journal_of_other_arguments_is_said_and_a_damaged_one_drawn_again(tmp_path, monkeypatch):
    """A forgotten --size threw the work of an interrupted run away without a word, and a
    journal line that parsed but lacked its K ended the next run in a KeyError."""
    d = tmp_path / "d"
    _stopped_at(monkeypatch, d, 8, 5, seed=9, long_edge=64)
    r = run_generate("--out", d, "--count", 3, "--seed", 10, "--size", 65, "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stderr == (f"{d / 'partial.jsonl'} is of an interrupted run with other arguments "
                        "(--seed 9, not 10; --size 64, not 65): its images are drawn again\n")
    _stopped_at(monkeypatch, d, 8, 5, seed=9, long_edge=64)
    journal = d / "partial.jsonl"
    lines = journal.read_text().splitlines()
    entry = json.loads(lines[3])  # image 2
    del entry["K"]
    lines[3] = json.dumps(entry)
    journal.write_text("\n".join(lines) + "\n")
    r = run_generate("--out", d, "--count", 8, "--seed", 9, "--size", 64, "--quiet")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr == "resuming an interrupted run: 2 of 8 images are already written\n"
    whole = tmp_path / "whole"
    assert run_generate("--out", whole, "--count", 8, "--seed", 9, "--size", 64).returncode == 0
    assert _digest(d) == _digest(whole)


def test_a_second_run_into_the_same_directory_is_refused_while_one_writes(tmp_path):
    """Two runs into one --out left one's lists beside the other's images, and the run whose
    data was lost exited 0."""
    import fcntl
    d = tmp_path / "d"
    d.mkdir()
    fd = os.open(d, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # as a run of the tool holds it
        r = run_generate("--out", d, "--count", 2, "--seed", 1, "--size", 64, "--quiet")
    finally:
        os.close(fd)
    assert r.returncode == 1
    assert r.stderr == f"generate.py: error: --out '{d}' is being written by another run of this tool\n"
    assert os.listdir(d) == []
    assert run_generate("--out", d, "--count", 2, "--seed", 1, "--size", 64).returncode == 0


def _children(pid):
    """The processes whose parent is pid, from /proc (pgrep is procps', which a bare Debian lacks)."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    after_name = f.read().rsplit(")", 1)[1].split()  # state, ppid, ...
            except OSError:  # gone meanwhile
                continue
            if int(after_name[1]) == pid:
                found.append(int(entry))
    return found


def test_a_killed_worker_ends_the_run_with_an_error_it_goes_on_from(tmp_path):
    """One worker of --jobs 2 killed (as the out-of-memory killer does) left the run waiting
    forever for its image, at 1% CPU."""
    d = tmp_path / "d"
    p = subprocess.Popen([sys.executable, GENERATE, "--out", str(d), "--count", "3000", "--seed",
                          "1", "--size", "64", "--jobs", "2", "--quiet"],
                         stderr=subprocess.PIPE, text=True)
    journal = d / "partial.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not journal.exists() or
                                           len(journal.read_text().splitlines()) < 10):
        time.sleep(0.05)
    children = _children(p.pid)
    assert children, "no worker processes"
    os.kill(children[0], signal.SIGKILL)
    try:
        err = p.communicate(timeout=60)[1]
    except subprocess.TimeoutExpired:
        p.kill()
        raise
    assert p.returncode == 1, err
    assert re.fullmatch(r"generate\.py: error: a worker process was killed before it finished image "
                        r"[0-9]+ \(out of memory\? try fewer --jobs\); the same command goes on "
                        r"from the last image written\n", err), err
    done = len(journal.read_text().splitlines()) - 1
    assert 10 <= done < 3000
    r = run_generate("--out", d, "--count", done + 2, "--seed", 1, "--size", 64, "--jobs", 2)
    assert r.returncode == 0, r.stderr
    assert r.stderr.startswith(f"resuming an interrupted run: {done} of {done + 2} images")


def test_hands_min_is_met_or_the_run_says_it_cannot_be(tmp_path):
    """--hands 3-3 at 32 px kept the 20th draw of an image even when it held fewer than 3 hands
    (7 of 300 images, meta.json still saying [3, 3])."""
    d = tmp_path / "d"
    r = run_generate("--out", d, "--count", 70, "--seed", 4, "--size", 32, "--hands", "3-3", "--quiet")
    assert r.returncode == 0, r.stderr
    assert [len(h) for h in _load(d, "hands.json")] == [3] * 70


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_a_write_that_fails_names_its_file():
    """A full disk said "generate.py: error: No space left on device", naming no file."""
    from synth import dataset
    with pytest.raises(OSError) as e:
        dataset.write_file("/dev/full", b"x")
    assert e.value.filename == "/dev/full" and e.value.strerror == "No space left on device"
