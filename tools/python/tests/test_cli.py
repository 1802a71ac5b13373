"""ref.py subcommands end to end: golden, infer, eval, train (resume), export and average."""
import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
REF = os.path.join(os.path.dirname(HERE), "ref.py")
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(HERE)))
GOLDEN = os.path.join(ROOT, "tests", "data", "golden", "tiny")
ENV = dict(os.environ, OMP_NUM_THREADS="1")


def run(*args, check=True, env=None):
    p = subprocess.run(["/usr/bin/python3", REF, *args], capture_output=True, text=True,
                       env=dict(ENV, **(env or {})), timeout=240)
    if check:
        assert p.returncode == 0, p.stderr
    return p


def test_committed_golden_matches_the_reference(tmp_path):
    run("golden", "--out", str(tmp_path / "g"))
    with open(os.path.join(GOLDEN, "golden.json")) as f:
        committed = json.load(f)
    with open(tmp_path / "g" / "golden.json") as f:
        fresh = json.load(f)
    assert committed["tensors"] == fresh["tensors"]
    assert len(committed["hands"]) == len(fresh["hands"]) > 0
    for name in committed["tensors"]:
        a = np.load(os.path.join(GOLDEN, f"{name}.npy"))
        b = np.load(tmp_path / "g" / f"{name}.npy")
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5, err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)


def test_float64_golden_refines_the_float32_one(tmp_path):
    """--float64: the same pass in double precision, written as float32 files: the same
    selections and hands, every tensor within float32 noise of the committed set but not all
    bit-equal to it, and the image the directory needs for `scalehp parity --golden`."""
    with open(os.path.join(GOLDEN, "golden.json")) as f:
        committed = json.load(f)
    K = committed["K"]
    out = tmp_path / "g64"
    run("golden", "--out", str(out), "--model", os.path.join(GOLDEN, "model.safetensors"),
        "--image", os.path.join(GOLDEN, "image.png"), "--float64",
        "--K", f"{K[0][0]},{K[1][1]},{K[0][2]},{K[1][2]}")
    with open(out / "golden.json") as f:
        fresh = json.load(f)
    assert fresh["precision"] == "float64" and committed.get("precision", "float32") == "float32"
    assert fresh["tensors"] == committed["tensors"]
    import cv2
    assert np.array_equal(cv2.imread(str(out / "image.png")), cv2.imread(os.path.join(GOLDEN, "image.png")))
    differ = 0
    for name in committed["tensors"]:
        a = np.load(os.path.join(GOLDEN, f"{name}.npy"))
        b = np.load(out / f"{name}.npy")
        assert b.dtype == a.dtype, name
        if a.dtype.kind == "f":
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5, err_msg=name)
            differ += int(not np.array_equal(a, b))
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)
    assert differ > 10


def test_infer_prints_spec_fields_and_rejects_bad_input(tmp_path):
    import cv2
    model = os.path.join(GOLDEN, "model.safetensors")
    img = os.path.join(GOLDEN, "image.png")
    out = json.loads(run("infer", "--model", model, "--image", img, "--K", "130,130,58.5,37").stdout)
    assert out["hands"]
    # scalehp infer --json's object for one image (ref.py wrote "hands" alone)
    h, w = cv2.imread(img).shape[:2]
    assert list(out) == ["image", "width", "height", "hands"] and (out["image"], out["width"], out["height"]) == \
        (img, w, h), {k: v for k, v in out.items() if k != "hands"}
    for h in out["hands"]:  # a degenerate hand's metric pose is null, as scalehp infer writes it
        metric = h["degenerate"] and (h["root_cam"], h["joints_cam"]) == (None, None) or \
            not h["degenerate"] and len(h["root_cam"]) == 3 and len(h["joints_cam"]) == 21
        assert metric, h
        for k, n in (("box", 4), ("joints_2d", 21), ("joints_rel", 21)):
            assert len(h[k]) == n
        assert 0 <= h["score"] <= 1 and isinstance(h["degenerate"], bool)
    for h in out["hands"]:  # the engine's extra field, from the hand's own joints
        own = 0 if h["degenerate"] else sum(1 for q in h["joints_cam"] if q[2] <= 0)
        assert h["joints_behind_camera"] == own
    bad = run("infer", "--model", model, "--image", img, "--K", "1,2,3", check=False)
    assert bad.returncode == 2 and "fx,fy,cx,cy" in bad.stderr
    (tmp_path / "x.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{}")
    bad = run("infer", "--model", str(tmp_path / "x.safetensors"), "--image", img, "--K", "1,1,1,1",
              check=False)
    assert bad.returncode == 2 and "error:" in bad.stderr and "Traceback" not in bad.stderr
    # what the engine refuses, the reference refuses too: absurd intrinsics, bad images
    for K, msg in (("130,130,nan,37", "--K must hold finite"), ("0,130,58.5,37", "positive"),
                   ("130,130,5000,37", "principal point"), ("1e30,130,58.5,37", "focal length fx"),
                   ("130,5,58.5,37", "focal length fy"), ("130,30,58.5,37", "pixel aspect"),
                   ("-130,130,58.5,37", "positive"), ("130,130,-500,37", "principal point")):
        bad = run("infer", "--model", model, "--image", img, "--K", K, check=False)
        assert bad.returncode == 2 and msg in bad.stderr and "Traceback" not in bad.stderr, K
    jpg = cv2.imencode(".jpg", cv2.imread(img))[1].tobytes()
    for name, data, msg in (("cut.jpg", jpg[:len(jpg) // 2], "truncated JPEG"), ("empty.png", b"", "empty"),
                            ("noise.png", bytes(range(256)) * 4, "OpenCV can decode")):
        (tmp_path / name).write_bytes(data)
        bad = run("infer", "--model", model, "--image", str(tmp_path / name), "--K", "130,130,58.5,37",
                  check=False)
        assert bad.returncode == 2 and msg in bad.stderr and "Traceback" not in bad.stderr, name


def test_train_resumes_exports_and_evaluates(tmp_path):
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 6, seed=2, size=(96, 72))
    # Seed 1: after 2 detector steps some query must overlap a hand by IoU 0.1 for stage 2 to
    # have hands; at the default seed none does since the fusion block's fix (seeds 1-5 do).
    args = ["train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "run"), "--config", "tiny",
            "--batch", "2", "--hand-batch", "4", "--seed", "1"]
    run(*args, "--det-steps", "2", "--hand-steps", "0")
    # stage 2's budget may change on a resume until stage 2 has begun
    p = run(*args, "--det-steps", "2", "--hand-steps", "2", "--export", str(tmp_path / "m.safetensors"))
    assert "resuming" in p.stdout and "[hand] step 2" in p.stdout
    p = run("export", "--checkpoint", str(tmp_path / "run" / "last.pt"), "--out", str(tmp_path / "e.safetensors"),
            "--fp16")
    assert os.path.getsize(tmp_path / "e.safetensors") < os.path.getsize(tmp_path / "m.safetensors")
    res = json.loads(run("eval", "--model", str(tmp_path / "m.safetensors"), "--data", str(tmp_path / "d"),
                         "--json", "--box-threshold", "0").stdout)
    for k in ("cs_mpjpe_mm", "r_mpjpe_mm", "pa_mpjpe_mm", "root_l2_mm", "root_abs_x_mm", "root_abs_y_mm",
              "root_abs_z_mm", "auc_0_50mm", "count", "det_recall", "scale_l1_mm"):
        assert k in res
    assert 0 <= res["det_recall"] <= 1
    out = run("eval", "--model", str(tmp_path / "m.safetensors"), "--data", str(tmp_path / "d"),
              "--json", "--oracle-boxes").stdout
    orc = json.loads(out, parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))
    assert orc["det_recall"] == 1.0 and orc["count"] == 6  # one hand per stick image
    by_size = [orc[f"det_recall_{c}"] for c in ("small", "medium", "large")]
    # a size class without hands is null (scalehp eval's JSON), and these images lack some
    assert any(r == 1.0 for r in by_size) and None in by_size and all(r in (1.0, None) for r in by_size)
    # --gt-parts: the ground truth's parts in place of the predicted ones before the solve
    ev = ["eval", "--model", str(tmp_path / "m.safetensors"), "--data", str(tmp_path / "d"), "--json",
          "--oracle-boxes", "--gt-parts"]
    allgt = json.loads(run(*ev, "2d,3d,scale").stdout)
    assert allgt["cs_mpjpe_mm"] < 0.05 and allgt["scale_l1_mm"] == 0 and allgt["j2d_px"] == 0
    layout = json.loads(run(*ev, "2d,3d").stdout)  # only the scale is the model's
    assert layout["pa_mpjpe_mm"] < 0.05 and layout["cs_mpjpe_mm"] > 0.05
    assert abs(layout["scale_l1_mm"] - orc["scale_l1_mm"]) < 1e-6
    assert orc["cs_mpjpe_mm"] > 1.0  # the untrained model's own parts are far off
    bad = run(*ev, "2d,pose", check=False)
    assert bad.returncode == 2 and "unknown part 'pose'" in bad.stderr
    for parts in (",", "2d,", "2d,,3d"):  # was taken as no part, or as 2d, 3d
        bad = run(*ev, parts, check=False)
        assert bad.returncode == 2 and bad.stderr == (f"error: --gt-parts: an empty part in '{parts}' "
                                                      "(choose from 2d, 3d, scale)\n"), bad.stderr
    cal = run("calibrate", "--model", str(tmp_path / "m.safetensors"), "--data", str(tmp_path / "d"),
              "--limit", "3").stdout
    assert "best_f1_threshold" in cal and sum(ln.startswith("threshold ") for ln in cal.splitlines()) == 12
    for ln in cal.splitlines()[:-1]:  # no box kept at a threshold: precision n/a
        assert re.fullmatch(r"threshold \d\.\d\d recall \d\.\d{3} precision (\d\.\d{3}|n/a) f1 \d\.\d{3}", ln), ln


def test_ctrl_c_and_sigterm_stop_training_at_a_step_with_a_checkpoint_there(tmp_path):
    """Ctrl-C stopped `train` with a traceback from wherever it was, and the run kept only its
    last periodic checkpoint (every 50 detector steps). A first Ctrl-C or SIGTERM now lets the
    step end, saves the checkpoint there and exits 128 + the signal's number; the same command
    goes on from that step."""
    import signal
    import time
    import torch
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 4, seed=3, size=(96, 72))
    out = tmp_path / "run"
    args = ["/usr/bin/python3", REF, "train", "--data", str(tmp_path / "d"), "--out", str(out),
            "--config", "tiny", "--batch", "2", "--hand-batch", "2", "--hand-steps", "0"]
    for sig, rc, name in ((signal.SIGINT, 130, "Ctrl-C"), (signal.SIGTERM, 143, "SIGTERM")):
        log = tmp_path / f"{name}.log"
        with open(log, "w") as fh:
            p = subprocess.Popen([*args, "--det-steps", "100000"], stdout=fh,
                                 stderr=subprocess.PIPE, text=True, env=ENV, start_new_session=True)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and log.read_text().count("[det] step ") < 2:
                time.sleep(0.05)
            os.killpg(p.pid, sig)  # as a terminal sends Ctrl-C: to the whole group
            try:
                err = p.communicate(timeout=60)[1]
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                raise
        assert p.returncode == rc and "Traceback" not in err, err
        step = torch.load(str(out / "last.pt"))["step"]
        logged = [int(ln.split()[2]) for ln in log.read_text().splitlines() if ln.startswith("[det] step ")]
        assert step >= logged[-1] >= 20  # the step it stopped at, not the last periodic one
        assert err.strip() == (f"{name}: stopped at stage det step {step}; {out / 'last.pt'} holds it: "
                               "the same command goes on from there"), err
        assert f"{name}: stopping at the end of this step" in log.read_text()
    # the same command goes on from the step it stopped at (stopped again once it has logged)
    log = tmp_path / "resumed.log"
    with open(log, "w") as fh:
        p = subprocess.Popen([*args, "--det-steps", "100000"], stdout=fh, stderr=subprocess.PIPE, text=True,
                             env=ENV, start_new_session=True)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and "[det] step " not in log.read_text():
            time.sleep(0.05)
        os.killpg(p.pid, signal.SIGINT)
        p.communicate(timeout=60)
    text = log.read_text()
    assert f"resuming from {out / 'last.pt'}: stage det step {step}" in text
    assert int(text.split("[det] step ")[1].split()[0]) > step, text


def test_a_resumed_run_trains_the_model_an_unbroken_run_trains(tmp_path):
    """A resumed run restarted the batch sampler's random stream (and torch's): it drew other
    batches than the unbroken run from there on, so stopping a run changed the model it made.
    Checkpoints now keep both streams' states from before the step they hold. Killed after a
    periodic checkpoint of stage 1, or stopped by Ctrl-C in stage 2, then resumed: the weights
    are the unbroken run's, bit for bit."""
    import signal
    import time
    import torch
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 4, seed=3, size=(96, 72))
    args = ["train", "--data", str(tmp_path / "d"), "--config", "tiny", "--batch", "2", "--hand-batch", "2",
            "--det-steps", "70", "--hand-steps", "20", "--threads", "1"]
    run(*args, "--out", str(tmp_path / "whole"))
    whole = torch.load(str(tmp_path / "whole" / "last.pt"))["model"]
    for sig, after, stage, name in ((signal.SIGKILL, "[det] step 60 ", "det", "killed"),
                                    (signal.SIGINT, "[hand] step 10 ", "hand", "stopped")):
        out, log = tmp_path / name, tmp_path / f"{name}.log"
        with open(log, "w") as fh:
            p = subprocess.Popen(["/usr/bin/python3", REF, *args, "--out", str(out)], stdout=fh,
                                 stderr=subprocess.STDOUT, env=ENV, start_new_session=True)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and after not in log.read_text():
                time.sleep(0.01)
            os.killpg(p.pid, sig)
            p.wait(timeout=60)
        ckpt = torch.load(str(out / "last.pt"))
        assert ckpt["stage"] == stage and 0 < ckpt["step"], (name, ckpt["stage"], ckpt["step"])
        assert "resuming" in run(*args, "--out", str(out)).stdout
        resumed = torch.load(str(out / "last.pt"))["model"]
        assert all(torch.equal(whole[k], resumed[k]) for k in whole), name


def test_a_signal_outside_the_steps_stops_at_once_and_a_second_one_too():
    from scalehp_ref.train import StopRequest
    stop = StopRequest()
    with pytest.raises(KeyboardInterrupt):  # loading the data, caching the detector's memory
        stop(2, None)
    stop.in_steps = True
    stop(15, None)
    assert stop.requested == "SIGTERM" and stop.signum == 15
    with pytest.raises(KeyboardInterrupt):
        stop(2, None)


def test_a_run_directory_with_a_damaged_checkpoint_is_refused_by_name(tmp_path):
    """OUT/last.pt is where train resumes: one that is cut, foreign or of a run with other
    options is one line naming it and what to do, not a traceback, and is left in place."""
    import torch
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 3, seed=8, size=(96, 72))
    common = ["train", "--data", str(tmp_path / "d"), "--config", "tiny", "--batch", "2",
              "--hand-batch", "2", "--det-steps", "1", "--hand-steps", "0"]
    run(*common, "--out", str(tmp_path / "heat"), "--heatmap", "0.5")
    whole = (tmp_path / "heat" / "last.pt").read_bytes()
    cases = (("cut", whole[:len(whole) // 2], "not a training checkpoint"),
             ("empty", b"", "not a training checkpoint"),
             ("noise", bytes(range(256)) * 8, "not a training checkpoint"),
             ("foreign", None, "not a training checkpoint (no opt/stage/step/extra)"),
             # pickle's "invalid load key '\xe8'" for a model file given where a checkpoint goes
             ("model", open(os.path.join(GOLDEN, "model.safetensors"), "rb").read(),
              "a model file, not a training checkpoint (export writes model files from the checkpoints "
              "train writes)"))
    for name, data, msg in cases:
        (tmp_path / name).mkdir()
        ckpt = tmp_path / name / "last.pt"
        if data is None:
            torch.save({"model": {}, "cfg": {}}, str(ckpt))
        else:
            ckpt.write_bytes(data)
        before = ckpt.read_bytes()
        bad = run(*common, "--out", str(tmp_path / name), check=False)
        assert bad.returncode == 2 and f"{ckpt}: {msg}" in bad.stderr and "remove it, or give another --out" \
            in bad.stderr and "Traceback" not in bad.stderr, (name, bad.stderr)
        assert ckpt.read_bytes() == before, name
    # a --heatmap run resumed without it (its checkpoint carries the training-only head)
    bad = run(*common, "--out", str(tmp_path / "heat"), check=False)
    assert bad.returncode == 2 and bad.stderr == (
        f"error: {tmp_path / 'heat' / 'last.pt'} was started with --heatmap 0.5; this command gives --heatmap 0: "
        "resume with the options the run was started with, or use a new --out\n"), bad.stderr
    assert "resuming" in run(*common, "--out", str(tmp_path / "heat"), "--heatmap", "0.5").stdout


def test_a_checkpoint_whose_weights_do_not_fit_is_refused_by_export_and_init(tmp_path):
    """export, train --init-from and --init-detector ended in load_state_dict's traceback for a
    checkpoint whose weights do not fit its configuration (a tensor of another shape, one
    missing, a list for the model) and a resumed run in a TypeError for a step that is not a
    number; export wrote a model with NaN weights, which both tools then refuse, and --init-from
    and --init-detector trained from them, blaming diverged weights or an untrained detector.
    Each is now one line naming the file, exit 2, and no model file or run folder is written."""
    import torch
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 2, seed=8, size=(96, 72))
    common = ["train", "--data", str(tmp_path / "d"), "--batch", "2", "--det-steps", "1", "--hand-steps", "0"]
    run(*common, "--config", "tiny", "--out", str(tmp_path / "run"))
    good = torch.load(str(tmp_path / "run" / "last.pt"))
    name = next(iter(good["model"]))

    def variant(label, edit):
        state = torch.load(str(tmp_path / "run" / "last.pt"))
        edit(state)
        path = tmp_path / f"{label}.pt"
        torch.save(state, str(path))
        return path

    shape = variant("shape", lambda s: s["model"].__setitem__(name, s["model"][name].flatten()[:1].clone()))
    missing = variant("missing", lambda s: s["model"].pop(name))
    listed = variant("listed", lambda s: s.__setitem__("model", list(s["model"].values())))
    floats = [k for k, v in good["model"].items() if v.is_floating_point()]
    nan = variant("nan", lambda s: s["model"][floats[0]].fill_(float("nan")))
    hand = [k for k in floats if k.startswith("hand_decoder.") and good["model"][k].numel() > 1][-1]
    inf = variant("inf", lambda s: s["model"][hand].view(-1)[1:].fill_(float("-inf")))
    for ckpt, said in ((shape, "does not fit the model of its own configuration (Error(s) in loading state_dict"),
                       (missing, "does not fit the model of its own configuration"),
                       (listed, ": not a training checkpoint (its model is a list, not tensors by name)")):
        out = tmp_path / "x.safetensors"
        for args in (["export", "--checkpoint", str(ckpt), "--out", str(out)],
                     [*common, "--out", str(tmp_path / f"init_{ckpt.stem}"), "--init-from", str(ckpt)],
                     [*common, "--out", str(tmp_path / f"det_{ckpt.stem}"), "--init-detector", str(ckpt)]):
            bad = run(*args, check=False)
            assert bad.returncode == 2 and "Traceback" not in bad.stderr, (args, bad.stderr)
            assert bad.stderr.startswith(f"error: {ckpt}") and said.replace("model of", "detector of"
                                                                             if "--init-detector" in args else
                                                                             "model of") in bad.stderr, bad.stderr
        assert not out.exists()
    bad = run("export", "--checkpoint", str(nan), "--out", str(tmp_path / "x.safetensors"), check=False)
    assert bad.returncode == 2 and "not written: tensor" in bad.stderr and "holds a non-finite value" in bad.stderr, \
        bad.stderr
    assert not (tmp_path / "x.safetensors").exists()
    for ckpt, name, at in ((nan, floats[0], 0), (inf, hand, 1)):
        for option in ("--init-from", "--init-detector"):
            bad = run(*common, "--out", str(tmp_path / "from"), option, str(ckpt), check=False)
            assert bad.returncode == 2 and bad.stderr == \
                f"error: {ckpt}: tensor {name} holds a non-finite value at flat index {at}\n", bad.stderr
            assert not (tmp_path / "from").exists()
    (tmp_path / "step").mkdir()
    torch.save(dict(good, step="x"), str(tmp_path / "step" / "last.pt"))
    bad = run(*common, "--out", str(tmp_path / "step"), check=False)
    assert bad.returncode == 2 and "last.pt: not a training checkpoint (stage 'hand', step 'x')" in bad.stderr, \
        bad.stderr


def test_golden_files_are_written_whole_or_the_run_fails_naming_the_file(tmp_path):
    """golden said "wrote golden files" and exit 0 where image.png could not be written
    (cv2.imwrite's False was not looked at)."""
    (tmp_path / "g" / "image.png").mkdir(parents=True)
    (tmp_path / "g" / "golden.json").write_text("{}")  # an earlier golden run's directory
    bad = run("golden", "--out", str(tmp_path / "g"), check=False)
    assert bad.returncode == 1 and bad.stderr == f"error: cannot write {tmp_path / 'g' / 'image.png'}: Is a directory\n", \
        bad.stderr
    assert "wrote golden files" not in bad.stdout


def test_golden_writes_only_into_a_directory_of_its_own(tmp_path):
    """`golden --out DIR` replaced DIR/model.safetensors, a trained model there, with random
    weights (the README's layout: train --export RUN/model.safetensors, then golden --out RUN),
    and `--model DIR/model.safetensors` re-exported an fp16 file over itself as float32."""
    import hashlib
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    shutil.copy(os.path.join(GOLDEN, "model.safetensors"), run_dir / "model.safetensors")
    digest = hashlib.sha256((run_dir / "model.safetensors").read_bytes()).hexdigest()
    bad = run("golden", "--out", str(run_dir), check=False)
    assert bad.returncode == 2 and bad.stderr == (
        f"error: --out {run_dir}: not empty and holds no golden.json of an earlier golden run: give "
        "a new or empty directory, or one golden wrote\n"), bad.stderr
    assert os.listdir(run_dir) == ["model.safetensors"]
    g = tmp_path / "g"
    run("golden", "--out", str(g))
    run("golden", "--out", str(g), "--seed", "6")  # its own directory: written again
    bad = run("golden", "--out", str(g), "--model", str(g / "model.safetensors"), check=False)
    assert bad.returncode == 2 and bad.stderr == (
        f"error: --model {g / 'model.safetensors'}: is the file golden writes its model to "
        "(re-exported as float32): copy it out of --out first\n"), bad.stderr
    assert hashlib.sha256((run_dir / "model.safetensors").read_bytes()).hexdigest() == digest


def test_golden_without_K_takes_its_focal_length_from_the_long_edge(tmp_path):
    """The default K's focal length was 1.1 times the width, which check_intrinsics refused for
    a tall image ("focal length fx = 1.1 px is absurd" for a 1x500 one)."""
    import cv2
    cv2.imwrite(str(tmp_path / "tall.png"), np.full((500, 1, 3), 128, np.uint8))
    run("golden", "--out", str(tmp_path / "g"), "--image", str(tmp_path / "tall.png"))
    with open(tmp_path / "g" / "golden.json") as f:
        fresh = json.load(f)
    assert fresh["image_size"] == [1, 500] and fresh["K"] == [[550.0, 0.0, 0.0], [0.0, 550.0, 249.5], [0.0, 0.0, 1.0]]


def test_a_run_directory_in_use_by_another_run_is_refused(tmp_path):
    """Two `train` runs given one --out took turns overwriting last.pt. The second is refused
    while the first holds OUT/.lock, and runs once it is free."""
    import fcntl
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 2, seed=4, size=(96, 72))
    train = ["train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--config", "tiny", "--batch", "2",
             "--det-steps", "1", "--hand-steps", "0"]
    (tmp_path / "r").mkdir()
    with open(tmp_path / "r" / ".lock", "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        held.write("pid 4242\n")
        held.flush()
        bad = run(*train, check=False)
        assert bad.returncode != 0 and f"{tmp_path / 'r'} is in use by another ref.py train (pid 4242)" in bad.stderr, \
            bad.stderr
        assert "[det]" not in bad.stdout and not (tmp_path / "r" / "last.pt").exists()
    assert "[det] step 1" in run(*train).stdout


def test_an_export_that_cannot_be_written_fails_before_training(tmp_path):
    """`train --export FILE` wrote FILE after the last step: a typo in its directory cost the
    whole run's time before the error. It is checked first; a failure at the end still says
    where the trained model is."""
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 2, seed=4, size=(96, 72))
    train = ["train", "--data", str(tmp_path / "d"), "--config", "tiny", "--batch", "2", "--det-steps", "1",
             "--hand-steps", "0"]
    (tmp_path / "dir").mkdir()
    for export, msg in ((tmp_path / "none" / "m.safetensors", "no directory " + str(tmp_path / "none")),
                        (tmp_path / "dir", "is a directory (name the model file)")):
        bad = run(*train, "--out", str(tmp_path / "r"), "--export", str(export), check=False)
        assert bad.returncode == 2 and f"--export {export}: {msg}" in bad.stderr, bad.stderr
        assert "[det]" not in bad.stdout and not (tmp_path / "r" / "last.pt").exists(), bad.stdout
    # The README's command: the model file in the run folder, which the run makes.
    good = run(*train, "--out", str(tmp_path / "new"), "--export", str(tmp_path / "new" / "m.safetensors"))
    assert (tmp_path / "new" / "m.safetensors").stat().st_size > 0, good.stdout


def test_every_option_of_every_subcommand_says_what_it_does():
    import argparse
    import sys
    sys.path.insert(0, os.path.dirname(REF))
    import ref
    subs = [a for a in ref.parser()._actions if isinstance(a, argparse._SubParsersAction)][0]
    assert set(subs.choices) == {"train", "export", "average", "eval", "calibrate", "infer", "golden"}
    for name, sub in subs.choices.items():
        for action in sub._actions:
            assert action.help and action.help.strip(), (name, action.option_strings or action.dest)
            if action.default not in (None, False, 0.0, argparse.SUPPRESS) and action.required is False:
                # a default that is not "off" is said, so that --help shows what a run does
                assert "default" in action.help, (name, action.option_strings, action.default)
    # the text itself: argparse renders every help string (a stray % would fail here)
    for name in subs.choices:
        assert run(name, "--help").stdout.count("default") >= 1, name


def test_an_abbreviated_option_is_refused_as_scalehp_refuses_it(tmp_path):
    """argparse took a prefix of an option for the option (--mod for --model, --js for --json,
    --thread for --threads), where scalehp refuses an option it does not know."""
    import argparse
    import sys
    sys.path.insert(0, os.path.dirname(REF))
    import ref
    p = ref.parser()
    subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)][0]
    assert not p.allow_abbrev and not any(sub.allow_abbrev for sub in subs.choices.values())
    model, img = os.path.join(GOLDEN, "model.safetensors"), os.path.join(GOLDEN, "image.png")
    infer = ["infer", "--image", img, "--K", "130,130,58.5,37"]
    for args, said in (([*infer, "--mod", model], "the following arguments are required: --model"),
                       ([*infer, "--model", model, "--thread", "1"], "unrecognized arguments: --thread 1"),
                       (["eval", "--model", model, "--data", str(tmp_path), "--js"], "unrecognized arguments: --js")):
        bad = run(*args, check=False)
        assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].endswith(f"error: {said}") \
            and not bad.stdout, (args, bad.stderr)


def test_eval_names_the_bad_file_of_a_broken_dataset(tmp_path):
    import shutil
    from scalehp_ref.stickdata import write_dataset
    model = os.path.join(GOLDEN, "model.safetensors")  # a small random-weight model
    write_dataset(str(tmp_path / "d"), 3, seed=4, size=(96, 72))

    def broken(name, edit):
        d = tmp_path / name
        shutil.copytree(tmp_path / "d", d)
        edit(d)
        return run("eval", "--model", model, "--data", str(d), "--json", check=False)

    def cut(f):
        f.write_text(f.read_text()[:len(f.read_text()) // 2])

    for name, edit, msg in (
            ("cut_hands", lambda d: cut(d / "hands.json"), "hands.json: malformed JSON"),
            ("cut_K", lambda d: cut(d / "K.json"), "K.json: malformed JSON"),
            ("empty_hands", lambda d: (d / "hands.json").write_text(""), "hands.json: the JSON file is empty"),
            # a device that never ends was read until memory ran out; it reads as empty, as in the engine
            ("zero_K", lambda d: (os.remove(d / "K.json"), os.symlink("/dev/zero", d / "K.json")),
             "K.json: the JSON file is empty"),
            ("few_K", lambda d: (d / "K.json").write_text(json.dumps(json.loads((d / "K.json").read_text())[:2])),
             "2 intrinsics but 3 annotations"),
            ("no_image", lambda d: os.remove(d / "rgb" / "00000001.jpg"), "00000001.jpg"),
            ("cut_image", lambda d: (d / "rgb" / "00000002.jpg").write_bytes(
                (d / "rgb" / "00000002.jpg").read_bytes()[:300]), "00000002.jpg")):
        bad = broken(name, edit)
        assert bad.returncode == 2 and msg in bad.stderr and "Traceback" not in bad.stderr, (name, bad.stderr)
    # train reads the same files: one line, not a traceback
    train = ("train", "--config", "tiny", "--det-steps", "1", "--batch", "2", "--hand-batch", "2")
    bad = run(*train, "--data", str(tmp_path / "cut_image"), "--out", str(tmp_path / "r1"), check=False)
    assert bad.returncode == 2 and "00000002.jpg" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
    # a dataset without a hand is refused with a reason before stage 1 when stage 2 will run
    nohands = tmp_path / "nohands"
    shutil.copytree(tmp_path / "d", nohands)
    (nohands / "hands.json").write_text(json.dumps([[] for _ in range(3)]))
    bad = run(*train, "--hand-steps", "1", "--data", str(nohands), "--out", str(tmp_path / "r2"), check=False)
    assert bad.returncode == 2 and "[det]" not in bad.stdout and "no training hand" in bad.stderr \
        and "(does hands.json list any?)" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr


def test_every_subcommand_words_its_bad_input(tmp_path):
    model = os.path.join(GOLDEN, "model.safetensors")
    image = os.path.join(GOLDEN, "image.png")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint" * 64)
    for args, msg in (
            (("export", "--checkpoint", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "e")),
             "not a training checkpoint"),
            (("export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "e")),
             "none.pt"),
            (("golden", "--out", str(tmp_path / "g"), "--K", "1,2"), "fx,fy,cx,cy"),
            (("golden", "--out", str(tmp_path / "g"), "--model", model, "--image", image, "--K", "1,1,1,1"),
             "focal length fx"),
            (("golden", "--out", str(tmp_path / "g"), "--model", str(tmp_path / "junk.pt")), "junk.pt"),
            (("calibrate", "--model", model, "--data", str(tmp_path / "none")), "none: no such directory"),
            (("infer", "--model", model, "--image", image, "--K", "130,130,58,37", "--threads", "0"),
             "--threads: needs a whole number >= 1"),
            (("eval", "--model", model, "--data", str(tmp_path), "--limit", "0"), "--limit: needs a whole number >= 1"),
            # seeds NumPy can take: -1 was its "expected non-negative integer", 10^23 a traceback
            (("golden", "--out", str(tmp_path / "g"), "--seed", "-1"), "--seed: needs a whole number >= 0, got '-1'"),
            (("golden", "--out", str(tmp_path / "g"), "--seed", "1" + "0" * 23),
             "--seed: needs a whole number <= 4294967295"),
            (("train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--seed", "4294967296"),
             "--seed: needs a whole number <= 4294967295, got '4294967296'"),
            (("calibrate", "--model", model, "--data", str(tmp_path), "--limit", "0"), "--limit: needs a whole number >= 1")):
        bad = run(*args, check=False)
        assert bad.returncode == 2 and msg in bad.stderr and "Traceback" not in bad.stderr, (args, bad.stderr)


def test_folders_and_files_that_cannot_be_made_are_named(tmp_path):
    """An --out that cannot be made, a checkpoint that is not a file and a model file that cannot
    be written, each in one line of scalehp's words: Python's "[Errno 17] File exists: 'x'" said
    neither what was wanted nor why, and a write's failure named its temporary file. A --data
    that is no dataset leaves no empty run folder behind."""
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 2, seed=3, size=(96, 72))
    model = os.path.join(GOLDEN, "model.safetensors")
    copy = shutil.copy(model, tmp_path / "d" / "copy.safetensors")  # average refuses one file twice
    blocker = tmp_path / "file"
    blocker.write_text("x")
    not_a_dir = "cannot create the directory: Not a directory"
    link = tmp_path / "link"
    os.symlink(str(tmp_path / "gone"), str(link))
    for args, code, line in (
            (("golden", "--out", str(blocker)), 2, f"error: --out {blocker}: {not_a_dir}"),
            (("golden", "--out", str(blocker / "g")), 2, f"error: --out {blocker / 'g'}: {not_a_dir}"),
            (("golden", "--out", str(link)), 2,
             f"error: --out {link}: cannot create the directory: a broken symbolic link (to {tmp_path / 'gone'})"),
            (("train", "--data", str(tmp_path / "d"), "--out", str(blocker)), 2, f"error: --out {blocker}: {not_a_dir}"),
            (("train", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "run")), 2,
             f"error: {tmp_path / 'none'}: no such directory"),
            (("export", "--checkpoint", str(tmp_path), "--out", str(tmp_path / "e")), 2,
             f"error: {tmp_path}: is a directory, not a training checkpoint"),
            (("export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "e")), 2,
             f"error: {tmp_path / 'none.pt'}: cannot read the training checkpoint: No such file or directory"),
            (("average", "--out", str(tmp_path / "no" / "m.safetensors"), model, str(copy)), 1,
             f"error: cannot write {tmp_path / 'no' / 'm.safetensors'}: No such file or directory")):
        p = run(*args, check=False)
        assert p.returncode == code and p.stderr.strip().splitlines()[-1] == line, (args, p.stderr)
        assert "Traceback" not in p.stderr and "Errno" not in p.stderr, (args, p.stderr)
    assert not (tmp_path / "run").exists()
    assert sorted(os.listdir(tmp_path)) == ["d", "file", "link"]  # no temporary left by the failed write


def test_an_input_too_small_to_train_is_refused_before_the_run(tmp_path):
    """--long-edge 64 passed the configuration's check (one cell of the coarsest stage, 32 px)
    and failed a step into the run in torch's words ("Expected more than 1 value per channel
    when training"), where a batch held one image: the extra level is one pixel up to 64 px."""
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 2, seed=3, size=(96, 72))
    for edge in ("48", "64"):
        bad = run("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--config", "tiny",
                  "--long-edge", edge, "--det-steps", "1", "--hand-steps", "0", "--batch", "1", check=False)
        assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1] == (
            f"error: an input of {edge} px (--long-edge) is too small to train this configuration's detector: its "
            "extra level is one pixel at 64 px and below, where GroupNorm has one value; train at 65 px or more"), \
            bad.stderr
        assert not (tmp_path / "r").exists()
    ok = run("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--config", "tiny",
             "--long-edge", "65", "--det-steps", "1", "--hand-steps", "0", "--batch", "1")
    assert "[det] step 1 " in ok.stdout
    # without stage 1 (the detector frozen, in inference) 64 px is taken
    run("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r64"), "--config", "tiny",
        "--long-edge", "64", "--det-steps", "0", "--hand-steps", "0")


def test_init_detector_brings_its_configuration(tmp_path):
    from scalehp_ref.model_io import load_model
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 4, seed=5, size=(96, 72))
    common = ["--data", str(tmp_path / "d"), "--batch", "2", "--hand-batch", "4"]
    run("train", *common, "--config", "tiny", "--out", str(tmp_path / "det"), "--det-steps", "1", "--hand-steps", "0",
        "--out-indices", "0,1,2", "--long-edge", "80")
    p = run("train", *common, "--out", str(tmp_path / "abl"), "--init-detector",
            str(tmp_path / "det" / "last.pt"), "--scale-token", "none", "--hand-steps", "1",
            "--export", str(tmp_path / "abl.safetensors"))
    assert "detector initialised" in p.stdout and "[det]" not in p.stdout
    cfg = load_model(str(tmp_path / "abl.safetensors")).cfg
    assert cfg["backbone"]["out_indices"] == [0, 1, 2] and cfg["input"]["long_edge"] == 80
    assert cfg["hand"]["scale_token"] == "none"
    bad = run("train", *common, "--out", str(tmp_path / "bad"), "--out-indices", "3,1", check=False)
    assert bad.returncode == 2 and "out_indices" in bad.stderr
    # --init-stage 1: the reused detector trains further in stage 1 first
    p = run("train", *common, "--out", str(tmp_path / "s1"), "--init-detector",
            str(tmp_path / "det" / "last.pt"), "--init-stage", "1", "--det-steps", "1",
            "--hand-steps", "1", "--joint", "0.5")
    assert "training from stage 1" in p.stdout and "[det] step 1 " in p.stdout
    bad = run("train", *common, "--out", str(tmp_path / "bad2"), "--init-stage", "1", check=False)
    assert bad.returncode == 2 and "--init-stage" in bad.stderr
    bad = run("train", *common, "--out", str(tmp_path / "bad3"), "--init-detector", str(tmp_path / "det" / "last.pt"),
              "--init-from", str(tmp_path / "det" / "last.pt"), check=False)
    assert bad.returncode == 2 and "exclusive" in bad.stderr
    # --config beside a source was ignored (the run took SRC's) and recorded as the run's
    for option in ("--init-detector", "--init-from"):
        bad = run("train", *common, "--out", str(tmp_path / "bad4"), "--config", "tiny", option,
                  str(tmp_path / "det" / "last.pt"), check=False)
        assert bad.returncode == 2 and bad.stderr == (
            f"error: --config tiny does not apply with {option}: the run takes the configuration of "
            f"{tmp_path / 'det' / 'last.pt'}; leave --config out\n"), bad.stderr
    # each refused before its run folder was made
    assert not any((tmp_path / d).exists() for d in ("bad", "bad2", "bad3", "bad4"))


def test_init_from_names_what_it_is_given_when_that_is_no_file(tmp_path):
    """--init-from /dev/zero, a directory or a broken link all said "no such file"."""
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 2, seed=8, size=(96, 72))
    (tmp_path / "dir").mkdir()
    os.symlink(str(tmp_path / "gone"), str(tmp_path / "link"))
    for src, said in ((tmp_path / "none.pt", "no such file"),
                      (tmp_path / "dir", "is a directory, not a training checkpoint or model file"),
                      (tmp_path / "link", "a broken symbolic link"),
                      ("/dev/zero", "not a regular file (a device or a pipe), not a training checkpoint or model file")):
        for option in ("--init-from", "--init-detector"):
            bad = run("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r"), option, str(src),
                      check=False)
            assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1] == f"error: {src}: {said}", \
                (option, src, bad.stderr)
            assert not (tmp_path / "r").exists()  # made before the source was read


def test_init_from_trains_the_whole_model_further(tmp_path):
    import torch
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 4, seed=6, size=(96, 72))
    common = ["--data", str(tmp_path / "d"), "--config", "tiny", "--batch", "2", "--hand-batch", "4",
              "--long-edge", "80"]
    run("train", *common, "--out", str(tmp_path / "a"), "--det-steps", "1", "--hand-steps", "1")
    src = torch.load(str(tmp_path / "a" / "last.pt"))
    # zero steps in both stages: the new run's checkpoint is the source model, unchanged
    p = run("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "b"), "--init-from",
            str(tmp_path / "a" / "last.pt"), "--det-steps", "0", "--hand-steps", "0")
    assert "model initialised" in p.stdout
    got = torch.load(str(tmp_path / "b" / "last.pt"))
    assert got["cfg"]["input"]["long_edge"] == 80
    hand = [k for k in src["model"] if k.startswith("hand_decoder.")]
    assert hand and all(torch.equal(got["model"][k], src["model"][k]) for k in src["model"])
    bad = run("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "c"), "--init-from",
              str(tmp_path / "a" / "last.pt"), "--init-detector", str(tmp_path / "a" / "last.pt"),
              check=False)
    assert bad.returncode == 2 and "exclusive" in bad.stderr
    # a model file (a shipped model) starts a run as well: same weights, same configuration
    run("export", "--checkpoint", str(tmp_path / "a" / "last.pt"), "--out", str(tmp_path / "a.safetensors"))
    p = run("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "f"), "--init-from",
            str(tmp_path / "a.safetensors"), "--det-steps", "0", "--hand-steps", "0")
    assert "model initialised" in p.stdout
    got = torch.load(str(tmp_path / "f" / "last.pt"))
    assert got["cfg"] == src["cfg"] and set(got["model"]) == set(src["model"])
    assert all(torch.equal(got["model"][k], src["model"][k]) for k in src["model"])
    (tmp_path / "junk.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{bad")
    (tmp_path / "junk.pt").write_bytes(b"PK\x03\x04 not a zip")
    for junk in ("junk.safetensors", "junk.pt", "missing.pt"):
        bad = run("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "j"), "--init-from",
                  str(tmp_path / junk), check=False)
        assert bad.returncode == 2 and junk in bad.stderr and "Traceback" not in bad.stderr
    # --init-stage 2: the detector stays as it was, the reused hand decoder trains further
    p = run("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "h"), "--init-from",
            str(tmp_path / "a" / "last.pt"), "--init-stage", "2", "--det-steps", "5",
            "--hand-steps", "2", "--hand-batch", "4")
    assert "training from stage 2" in p.stdout and "[det]" not in p.stdout and "[hand] step 2 " in p.stdout
    got = torch.load(str(tmp_path / "h" / "last.pt"))
    det = [k for k in src["model"] if k.startswith("detector.")]
    assert det and all(torch.equal(got["model"][k], src["model"][k]) for k in det)
    assert any(not torch.equal(got["model"][k], src["model"][k]) for k in hand)
    # --box-threshold goes into the exported file, also when the run resumes finished
    from scalehp_ref.model_io import load_model
    resume = ["train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "h"), "--init-from",
              str(tmp_path / "a" / "last.pt"), "--init-stage", "2", "--det-steps", "5", "--hand-steps", "2",
              "--hand-batch", "4"]
    run(*resume, "--box-threshold", "0.2", "--export", str(tmp_path / "h.safetensors"))
    assert load_model(str(tmp_path / "h.safetensors")).cfg["box_threshold"] == 0.2
    bad = run(*resume, "--box-threshold", "1.5", check=False)
    assert bad.returncode == 2 and "--box-threshold" in bad.stderr


def test_train_rejects_bad_weights_rates_and_budgets(tmp_path):
    # Each was accepted before: a negative weight trained the term backwards, a budget of -5
    # minutes or NaN skipped its stage silently, --hand-lr 0 trained nothing.
    for flag, value, msg in (("--cam-loss", "-1", "must be a weight >= 0"),
                             ("--pa-loss", "-1", "must be a weight >= 0"),
                             ("--joint", "-1", "must be a weight >= 0"),
                             ("--heatmap", "nan", "expected a finite number"),
                             ("--lr", "0", "must be > 0"),
                             ("--hand-lr", "-1e-4", "must be > 0"),
                             ("--det-minutes", "-5", "must be > 0"),
                             ("--hand-minutes", "inf", "expected a finite number"),
                             ("--hand-cache-images", "0", "needs a whole number >= 1"),
                             ("--limit", "0", "needs a whole number >= 1")):
        bad = run("train", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "r"), flag, value,
                  check=False)
        assert bad.returncode == 2 and f"argument {flag}: {msg}" in bad.stderr \
            and "Traceback" not in bad.stderr, (flag, bad.stderr)


def test_eval_of_no_hands_is_undefined_not_zero(tmp_path):
    # Images without ground-truth hands: recall and every error are null (NaN), not 0 (recall
    # was 0.0 and the AUC 0.0); no hand to calibrate recall on is an error, and so is a
    # dataset without images for eval, calibrate and train (train ended in an IndexError).
    from scalehp_ref.stickdata import write_dataset
    model = os.path.join(GOLDEN, "model.safetensors")
    d = tmp_path / "d"
    write_dataset(str(d), 2, seed=4, size=(96, 72))
    (d / "hands.json").write_text(json.dumps([[], []]))
    res = json.loads(run("eval", "--model", model, "--data", str(d), "--json").stdout)
    for k in ("det_recall", "auc_0_50mm", "cs_mpjpe_mm", "pa_mpjpe_mm", "scale_l1_mm", "j2d_px"):
        assert res[k] is None, (k, res[k])
    text = run("eval", "--model", model, "--data", str(d)).stdout
    # n/a, as in scalehp eval's table; it said "nan"
    assert "det_recall       n/a" in text and "auc_0_50mm       n/a" in text and "nan" not in text, text
    bad = run("calibrate", "--model", model, "--data", str(d), check=False)
    assert bad.returncode == 2 and "recall is undefined" in bad.stderr, bad.stderr
    (d / "K.json").write_text("[]")
    (d / "hands.json").write_text("[]")
    for args in (("eval", "--model", model), ("calibrate", "--model", model),
                 ("train", "--config", "tiny", "--out", str(tmp_path / "r"))):
        bad = run(*args, "--data", str(d), check=False)
        assert bad.returncode == 2 and "no images to" in bad.stderr and "Traceback" not in bad.stderr, \
            (args, bad.stderr)


def test_train_sampler_choices_are_the_samplers_modes():
    # ref.py imports the trainer lazily, so it spells the choices out; they must stay in step.
    from scalehp_ref.train import HandSampler
    out = run("train", "--help").stdout
    assert "  --hand-sampler {" + ",".join(HandSampler.MODES) + "}" in out  # the options list
    p = run("train", "--data", "x", "--out", "y", "--hand-sampler", "shuffle", check=False)
    assert p.returncode == 2 and "invalid choice: 'shuffle'" in p.stderr


def test_warns_when_blas_threads_oversubscribe_the_cores():
    from ref import blas_oversubscription as f
    assert f(2, {"OPENBLAS_NUM_THREADS": "2"}, cores=2).startswith("OPENBLAS_NUM_THREADS=2 beside --threads 2")
    assert f(1, {"OPENBLAS_NUM_THREADS": "2"}, cores=2) is None  # fits the cores
    assert f(4, {"OPENBLAS_NUM_THREADS": "1"}, cores=2) is None  # one BLAS thread: no second pool
    assert f(2, {}, cores=2) is None and f(2, {"OPENBLAS_NUM_THREADS": "x"}, cores=2) is None
    assert f(None, {"OPENBLAS_NUM_THREADS": "8"}, cores=2) is None  # a command without --threads
    model = os.path.join(GOLDEN, "model.safetensors")
    img = os.path.join(GOLDEN, "image.png")
    args = ("infer", "--model", model, "--image", img, "--K", "130,130,58.5,37")
    cores = os.cpu_count() or 1
    p = run(*args, "--threads", "2", env={"OPENBLAS_NUM_THREADS": str(cores)})
    assert json.loads(p.stdout)["hands"] is not None
    assert f"warning: OPENBLAS_NUM_THREADS={cores} beside --threads 2" in p.stderr
    p = run(*args, env={"OPENBLAS_NUM_THREADS": "1"})
    assert "warning" not in p.stderr, p.stderr


def test_average_writes_a_model_file_and_rejects_bad_input(tmp_path):
    import torch
    from scalehp_ref.config import get_config
    from scalehp_ref.model import ScaleHP
    from scalehp_ref.model_io import export_model, load_model
    paths = []
    for seed in (4, 5):
        torch.manual_seed(seed)
        paths.append(str(tmp_path / f"m{seed}.safetensors"))
        export_model(ScaleHP(get_config("tiny")), paths[-1])
    out = tmp_path / "mean.safetensors"
    p = run("average", *paths, "--out", str(out), "--box-threshold", "0.25")
    assert "the mean of 2 model files" in p.stdout
    m = load_model(out)
    assert m.cfg["box_threshold"] == 0.25
    p = run("average", paths[0], "--out", str(tmp_path / "x.safetensors"), check=False)
    assert p.returncode == 2 and "at least two" in p.stderr
    p = run("average", paths[0], str(tmp_path / "missing.safetensors"), "--out",
            str(tmp_path / "x.safetensors"), check=False)
    assert p.returncode == 2 and "missing.safetensors" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "x.safetensors").exists()
    # the same file twice was "the mean of 2 model files"; an --out among the inputs replaced it
    twice = tmp_path / "twice.safetensors"
    for a, b, said in ((paths[0], paths[0], f"{paths[0]}: given twice"),
                       (paths[0], os.path.join(os.path.dirname(paths[0]), ".", os.path.basename(paths[0])),
                        f": the same file as {paths[0]}")):
        p = run("average", a, b, "--out", str(twice), check=False)
        assert p.returncode == 2 and said in p.stderr and "give each model file once" in p.stderr, p.stderr
        assert not twice.exists()
    before = open(paths[1], "rb").read()
    p = run("average", paths[0], paths[1], "--out", paths[1], check=False)
    assert p.returncode == 2 and p.stderr == (f"error: --out {paths[1]}: is the input {paths[1]}, which the "
                                              "mean would replace: give another file\n"), p.stderr
    assert open(paths[1], "rb").read() == before


def test_eval_refuses_ground_truth_behind_the_camera(tmp_path):
    # A ground-truth joint at z <= 0 cannot be in the camera frame (another frame, flipped axes):
    # eval names the hand and the joint instead of measuring against it, as `scalehp eval` does.
    from scalehp_ref.stickdata import write_dataset
    model = os.path.join(GOLDEN, "model.safetensors")
    d = tmp_path / "d"
    write_dataset(str(d), 2, seed=4, size=(96, 72))
    hands = json.loads((d / "hands.json").read_text())
    good = json.loads(json.dumps(hands))
    i = next(i for i, h in enumerate(hands) if h)
    hands[i][0]["xyz"][5][2] = -0.2
    (d / "hands.json").write_text(json.dumps(hands))
    bad = run("eval", "--model", model, "--data", str(d), check=False)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr, bad.stderr
    assert f"hands.json: [{i}][0].xyz[5]: z = -0.2 m puts a ground-truth joint behind the camera" \
        in bad.stderr, bad.stderr
    # and a malformed entry is named, not a KeyError, IndexError or AttributeError traceback
    for edit, said in ((lambda h: h.pop("uv"), "missing 'uv'"),
                       (lambda h: h.update(box=[1, 2, 3]), ".box: expected 4 numbers"),
                       (lambda h: h.update(uv=h["uv"][:20]), ".uv: expected 21 rows of 2 numbers, got 20")):
        hands = json.loads(json.dumps(good))
        edit(hands[i][0])
        (d / "hands.json").write_text(json.dumps(hands))
        bad = run("eval", "--model", model, "--data", str(d), check=False)
        assert bad.returncode == 2 and "Traceback" not in bad.stderr, bad.stderr
        assert f"hands.json: [{i}][0]" in bad.stderr and said in bad.stderr, (said, bad.stderr)


def test_eval_and_calibrate_report_progress_on_stderr(tmp_path):
    # Minutes-long evals printed nothing with --json; the progress goes to stderr, so stdout
    # stays one JSON document.
    from scalehp_ref.stickdata import write_dataset
    model = os.path.join(GOLDEN, "model.safetensors")
    d = tmp_path / "d"
    write_dataset(str(d), 3, seed=4, size=(96, 72))
    r = run("eval", "--model", model, "--data", str(d), "--json")
    assert "det_recall" in json.loads(r.stdout)  # stdout is the JSON alone
    assert "eval  3 images in" in r.stderr and "img/s" in r.stderr, r.stderr
    r = run("calibrate", "--model", model, "--data", str(d))
    assert "calibrate  3 images in" in r.stderr and "best_f1_threshold" in r.stdout, r.stderr


def test_calibrate_recommends_no_threshold_where_none_finds_a_hand(tmp_path):
    """With F1 0 at every threshold, argmax recommended the lowest, 0.05."""
    from scalehp_ref.stickdata import write_dataset
    model = os.path.join(GOLDEN, "model.safetensors")
    d = tmp_path / "d"
    write_dataset(str(d), 2, seed=4, size=(96, 72))
    hands = json.loads((d / "hands.json").read_text())
    for image in hands:
        for h in image:
            h["box"] = [-0.5, -0.5, 0.5, 0.5]  # one pixel in a corner: no box overlaps it by half
    (d / "hands.json").write_text(json.dumps(hands))
    r = run("calibrate", "--model", model, "--data", str(d))
    assert all(" f1 0.000" in line for line in r.stdout.splitlines()[:-1]), r.stdout
    assert r.stdout.splitlines()[-1] == "best_f1_threshold n/a"
    assert r.stderr.endswith("calibrate: no threshold keeps a box that matches a ground-truth hand "
                             "(F1 0 at every one), so none is recommended\n"), r.stderr


def test_calibrate_refuses_a_model_that_overflows_as_eval_does(tmp_path):
    """calibrate ran the detector without predict's finite-output check: a model whose float32
    arithmetic overflows (NaN scores) printed recall 0 at every threshold, exit 0."""
    from scalehp_ref.model_io import read_model, write_model
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 2, seed=4, size=(96, 72))
    tensors, cfg = read_model(os.path.join(GOLDEN, "model.safetensors"))
    tensors["backbone.0.layers.0.blocks.0.attn.proj.weight"].view(-1)[0] = 3e38
    write_model(str(tmp_path / "over.safetensors"), tensors, cfg)
    said = []
    for cmd in ("eval", "calibrate"):
        bad = run(cmd, "--model", str(tmp_path / "over.safetensors"), "--data", str(tmp_path / "d"), check=False)
        assert bad.returncode == 2 and "Traceback" not in bad.stderr and "threshold" not in bad.stdout, bad.stderr
        said.append(bad.stderr.strip().splitlines()[-1])
    assert said[0] == said[1] and said[0].startswith(f"error: {tmp_path / 'd' / 'rgb' / '00000000.jpg'}: the model's ") \
        and said[0].endswith("its arithmetic overflows float32 on this input (a corrupt or diverged model file?)"), said


def test_a_diverging_train_run_is_one_line_of_error(tmp_path):
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 4, seed=3, size=(96, 72))
    p = run("train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "run"), "--config", "tiny",
            "--batch", "2", "--det-steps", "20", "--hand-steps", "0", "--lr", "1e6", check=False)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    assert ("error: stage det, step 1: the model's decoder logits are not finite: its weights have "
            "diverged (a lower learning rate?). No checkpoint was written yet") in p.stderr, p.stderr


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_output_that_cannot_be_written_is_one_error_line(tmp_path):
    """A full disk under stdout: `--help` ended in argparse's traceback; a command's output is
    one error line too, scalehp's. Both exit 1."""
    from scalehp_ref.stickdata import write_dataset
    write_dataset(str(tmp_path / "d"), 2, seed=3, size=(96, 72))
    model = os.path.join(GOLDEN, "model.safetensors")
    for args in (["--help"], ["eval", "--help"],
                 ["infer", "--model", model, "--image", os.path.join(GOLDEN, "image.png"), "--K", "129.8,129.8,58.5,37"],
                 ["eval", "--model", model, "--data", str(tmp_path / "d"), "--json"]):
        with open("/dev/full", "w") as full:
            p = subprocess.run(["/usr/bin/python3", REF, *args], stdout=full, stderr=subprocess.PIPE, text=True,
                               env=ENV, timeout=240)
        assert p.returncode == 1, (args, p.stderr)
        assert p.stderr.strip().splitlines()[-1] == "error: could not write standard output: No space left on device", \
            (args, p.stderr)
        assert "Traceback" not in p.stderr and "Exception ignored" not in p.stderr, (args, p.stderr)
