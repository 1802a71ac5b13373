#!/usr/bin/python3
"""ScaleHP PyTorch reference: train, export, average, eval, calibrate, infer, golden."""
import argparse
import json
import math
import os
import re
import sys

# Debian's torch does its matrix products through libblas.so.3; with OpenBLAS behind it
# (libopenblas0-pthread, installed by tools/setup.sh) training runs ~4x faster than with the
# reference BLAS. One BLAS thread: --threads sets torch's own pool, and a second pool of
# OpenBLAS threads competing with it was slower on 2 cores. Read when the library loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from scalehp_ref.files import RefusedInput, os_error_text, terminal_text  # noqa: E402 - torch-free, as the rest is imported late


def blas_oversubscription(threads, env=None, cores=None):
    """The warning for torch's --threads pool beside a multi-threaded OpenBLAS pool that
    together ask for more threads than there are cores, or None when they fit."""
    env = os.environ if env is None else env
    try:
        blas = int(env.get("OPENBLAS_NUM_THREADS", "1"))
    except ValueError:
        return None
    cores = cores or os.cpu_count() or 1
    if threads is None or blas <= 1 or threads * blas <= cores:
        return None
    return (f"OPENBLAS_NUM_THREADS={blas} beside --threads {threads} asks for {threads * blas} "
            f"threads on {cores} cores; the two pools compete and run several times slower "
            f"(the stage-2 hand cache: 7 against 25 img/s with 2 and 2 on 2 cores). "
            f"Unset it or set it to 1: --threads alone sets the threads")


DECIMAL = re.compile(r"[ \t]*[+-]?((\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|inf|infinity|nan)[ \t]*",
                     re.IGNORECASE | re.ASCII)


def decimal(s):
    """A number as both tools read one from the command line (tools/scalehp's parse_decimal):
    [+-] digits [. digits] [e [+-] digits], or inf, infinity, nan, with spaces or tabs around
    it. Python's float also takes "1_000" and other scripts' digits, which scalehp refuses."""
    if not DECIMAL.fullmatch(s):
        raise ValueError(s)
    return float(s)


def parse_K(s):
    try:
        fx, fy, cx, cy = (decimal(v) for v in s.split(","))
    except ValueError:
        raise RefusedInput(f"--K must be fx,fy,cx,cy (four numbers), got '{s}'")
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise RefusedInput(f"--K must hold finite numbers, got '{s}'")
    return [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]


def int_at_least(lo, most=10**15):
    """argparse type of a count or size option: an integer >= lo, read and refused as
    tools/scalehp's parse_count reads a count: [+-] ASCII digits with spaces or tabs around
    them (int() takes "1_000" and "５" too; "5.0" is not a count), at most `most`."""
    def parse(s):
        digits = re.fullmatch(r"[ \t]*[+-]?[0-9]+[ \t]*", s)
        if digits and int(s) > most:
            raise argparse.ArgumentTypeError(f"needs a whole number <= {most}, got '{s}'")
        if not digits or int(s) < lo:
            raise argparse.ArgumentTypeError(f"needs a whole number >= {lo}, got '{s}'")
        return int(s)
    return parse


# torch.set_num_threads takes a C int: 2^31 was a RuntimeError and 2^32 + 1 wrapped to 1 thread.
MAX_THREADS = 1024
thread_count = int_at_least(1, MAX_THREADS)

# A batch past these ends in the allocator: the small configuration needs about 35 MiB an image
# in stage 1 (with --joint) and 8 MiB a hand in stage 2, so either bound is ~35 or 64 GiB; a
# larger configuration runs out of memory sooner, and says which option to lower.
MAX_BATCH, MAX_HAND_BATCH = 1024, 8192

# A seed seeds torch, Python's random and NumPy, whose generators take 0 to 2^32 - 1: -1 was
# NumPy's "expected non-negative integer", 10^23 torch's "Overflow when unpacking long".
seed_number = int_at_least(0, 2**32 - 1)


def finite_number(s):
    """argparse type of a real-valued option: a finite number."""
    try:
        v = decimal(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {s}")
    return v


def loss_weight(s):
    """argparse type of a loss weight: a finite number >= 0 (0: the term is off)."""
    v = finite_number(s)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be a weight >= 0, got {s}")
    return v


def positive_number(s):
    """argparse type of a learning rate or a time budget: a finite number > 0."""
    v = finite_number(s)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {s}")
    return v


def probability(s):
    """argparse type of --flip: a probability in [0, 1]."""
    v = finite_number(s)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1], got {s}")
    return v


def zoom_range(s):
    """argparse type of --zoom LO,HI: two numbers (read as decimal reads one) with
    0.1 <= LO <= HI <= 10, as (LO, HI)."""
    try:
        lo, hi = (decimal(v) for v in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI (e.g. 1,2), got {s!r}") from None
    if not 0.1 <= lo <= hi <= 10.0:  # NaN fails it too
        raise argparse.ArgumentTypeError(f"needs 0.1 <= LO <= HI <= 10, got {s}")
    return lo, hi


def score_threshold(s):
    """argparse type of every --box-threshold: a score in [0, 1)."""
    v = finite_number(s)
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {s}")
    return v


def cmd_train(a):
    from scalehp_ref.train import TrainingDiverged, TrainingOutOfMemory, TrainingStopped, kept_checkpoint, run
    try:
        run(a)
    except (TrainingDiverged, TrainingOutOfMemory) as e:
        raise SystemExit(f"error: {e}") from None
    except TrainingStopped as e:  # exit status 128 + the signal's number, as the shell's
        print(terminal_text(str(e)), file=sys.stderr)
        raise SystemExit(128 + e.signum) from None
    except KeyboardInterrupt:  # outside the steps, or a second signal: no checkpoint of its own
        ckpt = os.path.join(a.out, "last.pt")
        print(terminal_text(f"stopped; {kept_checkpoint(ckpt)}"), file=sys.stderr)
        raise SystemExit(130) from None


def untrained_stage_note(state, ckpt, out):
    """The note of an export whose checkpoint's run has not begun stage 2 (stopped in stage det,
    or at its end with --hand-steps 0): a detector-only model file is legitimate, but its hand
    decoder is not what stage 2 trains. None for a checkpoint in stage 2's steps."""
    stage, step = state.get("stage"), state.get("step")
    if stage not in ("det", "hand") or (stage == "hand" and step != 0):
        return None
    opts = state.get("options") or {}
    if stage == "det":
        of = f" of {opts['det_steps']}" if opts.get("det_steps") else ""
        reached = f"stopped in stage det at step {step}{of}"
    else:
        reached = "is at the end of stage det (stage hand, step 0)"
    hand = ("trained only jointly with the detector (--joint), not by stage 2" if opts.get("joint")
            else "--init-from's, not trained further by stage 2" if opts.get("init_from")
            else "untrained (random weights)")
    return (f"note: {ckpt} {reached}: stage 2 has not run, so {out} is a detector-only model file "
            f"whose hand decoder is {hand}")


def cmd_export(a):
    from scalehp_ref.train import load_checkpoint, load_weights, refuse_replacing_checkpoint
    from scalehp_ref.model import ScaleHP
    from scalehp_ref.model_io import export_model
    refuse_replacing_checkpoint(a.out, "--out", a.checkpoint)
    state = load_checkpoint(a.checkpoint)
    cfg = state["cfg"]
    if a.box_threshold is not None:
        cfg["box_threshold"] = a.box_threshold
    try:
        m = ScaleHP(cfg)
    except (ValueError, KeyError, TypeError) as e:
        raise RefusedInput(f"{a.checkpoint}: {e}") from None
    # Training-only heads (the auxiliary joint heatmap) are not part of the model file.
    load_weights(m, {k: v for k, v in state["model"].items() if not k.startswith("aux_")}, a.checkpoint,
                 "the model of its own configuration")
    export_model(m, a.out, fp16=a.fp16)
    note = untrained_stage_note(state, a.checkpoint, a.out)  # once the file is written, not above an error
    if note:
        print(terminal_text(note), file=sys.stderr)
    print(f"wrote {a.out} ({os.path.getsize(a.out)} bytes)")


GT_PARTS = ("2d", "3d", "scale")


def parse_gt_parts(s):
    if s is None:
        return set()
    parts = s.split(",")
    if "" in parts:  # "," was taken as no part, the diagnosis silently off (scalehp eval's words)
        raise RefusedInput(f"--gt-parts: an empty part in '{s}' (choose from {', '.join(GT_PARTS)})")
    bad = [v for v in parts if v not in GT_PARTS]
    if bad:
        raise RefusedInput(f"--gt-parts: unknown part {bad[0]!r} (choose from {', '.join(GT_PARTS)})")
    return set(parts)


def substitute_gt(hand, gt, K, parts):
    """The hand's camera-space joints re-solved (SPEC 6) with the ground truth's 2D joints,
    unit-scale relative 3D joints and/or scale in place of the predicted ones."""
    import numpy as np
    import torch
    from scalehp_ref.losses import hand_targets
    from scalehp_ref.solver import joints_behind_camera, solve
    uv, j3d_gt, s_gt = hand_targets(torch.tensor(gt["uv"], dtype=torch.float64),
                                    torch.tensor(gt["xyz"], dtype=torch.float64)[None])
    j2d = uv if "2d" in parts else torch.tensor(hand["joints_2d"], dtype=torch.float64)
    j3d = j3d_gt[0] if "3d" in parts else torch.tensor(hand["joints_rel"], dtype=torch.float64)
    scale = s_gt if "scale" in parts else torch.tensor([hand["scale"]], dtype=torch.float64)
    sol = solve(torch.tensor(np.asarray(K), dtype=torch.float64)[None], j2d[None], j3d[None], scale)
    return {**hand, "joints_2d": j2d.tolist(), "joints_rel": j3d.tolist(), "scale": float(scale[0]),
            "joints_cam": sol["joints_cam"][0].tolist(), "degenerate": bool(sol["degenerate"][0]),
            "joints_behind_camera": int(joints_behind_camera(sol["joints_cam"], sol["degenerate"])[0])}


def progress_bar(what, total):
    """The generator's progress on stderr (stdout may be JSON): a bar on a terminal, a line per
    tenth of the images in a log, and the rate at the end."""
    tools = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if tools not in sys.path:
        sys.path.append(tools)  # after ref.py's own folder: only `synth` is wanted from here
    from synth.dataset import Progress
    return Progress(total, cpu=False, label=what)


def evaluate(model, data_dir, limit=None, progress=False, oracle=False, gt_parts=()):
    """Metrics over a dataset. gt_parts (a diagnosis, never a result): the parts of every matched
    hand replaced by the ground truth's before the solve, to show which stream limits CS-MPJPE."""
    import numpy as np
    import torch
    from scalehp_ref.data import HandDataset
    from scalehp_ref.metrics import SIZE_CLASSES, match_boxes, pose_errors, size_class, summarize
    from scalehp_ref.preprocess import check_intrinsics
    from scalehp_ref.solver import imr_scale
    ds = HandDataset(data_dir, limit, purpose="evaluate")
    records = []
    by_size = {c: [0, 0] for c in SIZE_CLASSES}  # ground-truth hands, found hands
    bar = progress_bar("eval", len(ds)) if progress else None
    for i in range(len(ds)):
        s = ds.sample(i)
        oracle_boxes = [g["box"] for g in s["hands"]] if oracle else None
        try:  # absurd intrinsics: say which entry of the K file, and its image, as scalehp eval says
            check_intrinsics(s["K"], s["rgb"].shape[1], s["rgb"].shape[0])
        except ValueError as e:
            raise ValueError(f"{ds.K_path} [{i}] (rgb/{i:08d}.jpg): {e}") from None
        try:  # a model that overflows on this image: say which image
            hands = (model.predict(s["rgb"], s["K"], oracle_boxes=oracle_boxes)
                     if s["hands"] or not oracle else [])
        except ValueError as e:
            raise ValueError(f"{ds.image_path(i)}: {e}") from None
        # with oracle boxes, hand g is the one decoded for ground-truth box g
        match = (range(len(s["hands"])) if oracle
                 else match_boxes([g["box"] for g in s["hands"]], [h["box"] for h in hands]))
        for gt, bi in zip(s["hands"], match):
            size = by_size[size_class(gt["box"])]
            size[0] += 1
            if bi < 0:
                continue
            size[1] += 1
            h = hands[bi]
            if gt_parts:
                h = substitute_gt(h, gt, s["K"], gt_parts)
            pred = np.array(h["joints_cam"])
            e = pose_errors(gt["xyz"], pred)
            s_gt = float(imr_scale(torch.tensor(gt["xyz"])[None])[0])
            with np.errstate(over="ignore"):  # ground truth of 1e300 px: inf, as in the engine, unsaid
                e2d = np.linalg.norm(np.array(h["joints_2d"]) - gt["uv"], axis=-1).mean()
            records.append((e, abs(h["scale"] - s_gt), e2d, h["degenerate"],
                            h["joints_behind_camera"] > 0))
        if bar:
            bar.update(i + 1)
    return summarize(records, by_size, images=len(ds))


def cmd_eval(a):
    import torch
    from scalehp_ref.model_io import load_model
    torch.set_num_threads(a.threads)
    m = load_model(a.model)
    if a.box_threshold is not None:
        m.cfg["box_threshold"] = a.box_threshold
    parts = parse_gt_parts(a.gt_parts)
    res = evaluate(m, a.data, a.limit, progress=True, oracle=a.oracle_boxes, gt_parts=parts)
    if a.json:  # strict JSON, as scalehp eval writes it: a metric without hands is null, not NaN
        res = {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in res.items()}
        print(json.dumps(res, indent=1, sort_keys=True, allow_nan=False))
    else:
        for k in sorted(res):  # a metric with nothing to measure is n/a, as in scalehp eval's table
            v = res[k]
            if isinstance(v, list) or v is None and k.startswith("pck_"):  # curves: --json has them
                print(f"{k:16s} {'n/a' if v is None else f'{len(v)} values (--json)'}")
                continue
            print(f"{k:16s} {'n/a' if math.isnan(v) else f'{v:.4f}'}" if isinstance(v, float) else f"{k:16s} {v}")


def parse_K_size(s):
    """--K-size "W,H" (or "WxH"): the image size the intrinsics were given for."""
    parts = s.replace("x", ",", 1).split(",") if "," in s or "x" in s else []
    # ASCII digits, spaces or tabs around them (scalehp's parse_K_size): str.isdigit also takes
    # "²" and other scripts' digits, some of which int() then refuses
    if len(parts) != 2 or not all(re.fullmatch(r"[ \t]*[0-9]{1,7}[ \t]*", p) and 1 <= int(p) <= 1000000
                                  for p in parts):
        raise RefusedInput(f"--K-size must be W,H (two whole numbers of pixels, 1 to 1000000), got '{s}'")
    return int(parts[0]), int(parts[1])


def K_for_size(K, at, width, height):
    """K, given for a calibration of `at` = (W, H), for a width x height image: scaled by the
    pixel-centre convention where the aspects agree to 1% (the rounding of a downscale), refused
    where they do not (a crop, or a portrait image of a landscape calibration). The rule and the
    message are `scalehp infer --K-size`'s."""
    from scalehp_ref.preprocess import resize_K
    if at == (width, height):
        return K
    want, got = at[0] / at[1], width / height
    if abs(got / want - 1) > 0.01:
        raise ValueError(f"K is for {at[0]}x{at[1]} (aspect {want:.3f}) and the image is {width}x{height} "
                         f"(aspect {got:.3f}): not a scaled copy (cropped, or turned by its EXIF "
                         "orientation?), so K cannot be scaled to it; give its own K")
    print(f"note: K scaled from {at[0]}x{at[1]} to {width}x{height}", file=sys.stderr)
    return resize_K(K, width / at[0], height / at[1]).tolist()


def cmd_infer(a):
    import torch
    from scalehp_ref.model_io import load_model
    from scalehp_ref.preprocess import check_intrinsics, load_rgb
    torch.set_num_threads(a.threads)
    K = parse_K(a.K)
    at = parse_K_size(a.K_size) if a.K_size is not None else None
    m = load_model(a.model)
    rgb = load_rgb(a.image)
    if at is not None:
        try:
            K = K_for_size(K, at, rgb.shape[1], rgb.shape[0])
        except ValueError as e:
            raise RefusedInput(f"{a.image}: --K with --K-size: {e}") from None
    try:  # named as scalehp infer names it: the image, then where K came from
        check_intrinsics(K, rgb.shape[1], rgb.shape[0])
    except ValueError as e:
        raise RefusedInput(f"{a.image}: --K: {e}") from None
    hands = m.predict(rgb, K)
    for h in hands:  # a degenerate hand has no metric pose: null, as scalehp infer writes it
        if h["degenerate"]:
            h["root_cam"] = h["joints_cam"] = None
    # scalehp infer's object for one image: its name as given (/dev/stdin for -), its size as
    # shown, then the hands
    print(json.dumps({"image": a.image, "width": int(rgb.shape[1]), "height": int(rgb.shape[0]), "hands": hands},
                     indent=1))


def cmd_calibrate(a):
    import numpy as np
    import torch
    from scalehp_ref.data import HandDataset
    from scalehp_ref.detector import box_cxcywh_to_xyxy, nms
    from scalehp_ref.metrics import match_boxes
    from scalehp_ref.model_io import load_model
    from scalehp_ref.preprocess import preprocess
    torch.set_num_threads(a.threads)
    m = load_model(a.model)
    ds = HandDataset(a.data, a.limit, purpose="calibrate on")
    ths = [0.05 * k for k in range(1, 13)]
    tp, npred, ngt = np.zeros(len(ths)), np.zeros(len(ths)), 0
    bar = progress_bar("calibrate", len(ds))
    for i in range(len(ds)):
        s = ds.sample(i)
        h, w = s["rgb"].shape[:2]
        x, _ = preprocess(s["rgb"], m.cfg["input"]["long_edge"])
        with torch.no_grad():
            det = m.detector(x[None])
        try:  # a model that overflows on this image: said, as eval says it (its NaN scores kept no box)
            m.require_finite_detections(det)
        except ValueError as e:
            raise ValueError(f"{ds.image_path(i)}: {e}") from None
        sc = det["logits"][-1][0].sigmoid().max(-1)[0]
        bx = box_cxcywh_to_xyxy(det["boxes"][-1][0])
        ngt += len(s["hands"])
        for k, t in enumerate(ths):
            cand = [j for j in range(len(sc)) if float(sc[j]) >= t]
            keep = [cand[j] for j in nms(bx[cand], sc[cand], m.cfg["nms_iou"])] if cand else []
            keep = keep[: m.cfg["max_hands"]]
            boxes = [(bx[j].numpy() * np.array([w, h, w, h]) - 0.5) for j in keep]
            npred[k] += len(boxes)
            tp[k] += sum(j >= 0 for j in match_boxes([g["box"] for g in s["hands"]], boxes))
        bar.update(i + 1)
    if ngt == 0:
        raise ValueError(f"{a.data}: no ground-truth hand in its first {len(ds)} images, so recall "
                         "is undefined")
    rec = tp / ngt
    prec = tp / np.maximum(npred, 1)
    f1 = 2 * prec * rec / np.maximum(prec + rec, 1e-9)
    for k, t in enumerate(ths):  # no box kept at t: its precision is undefined
        p = f"{prec[k]:.3f}" if npred[k] else "n/a"
        print(f"threshold {t:.2f} recall {rec[k]:.3f} precision {p} f1 {f1[k]:.3f}")
    if not f1.any():  # argmax of zeros recommended the lowest threshold
        print("best_f1_threshold n/a")
        sys.stderr.write("calibrate: no threshold keeps a box that matches a ground-truth hand "
                         "(F1 0 at every one), so none is recommended\n")
        return
    print(f"best_f1_threshold {ths[int(np.argmax(f1))]:.2f}")


def same_file(a, b):
    """Whether paths a and b name one file (a link, ./a, a hard link): both must exist."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_average_paths(models, out):
    """A file given twice would count twice in the mean, and an --out that is one of the inputs
    is overwritten: both are refused before any file is read."""
    for i, path in enumerate(models):
        first = next((m for m in models[:i] if same_file(m, path)), None)
        if first is not None:
            said = "given twice" if first == path else f"the same file as {first}"
            raise RefusedInput(f"{path}: {said} (it would count twice in the mean): give each model file once")
    hit = next((m for m in models if same_file(m, out)), None)
    if hit is not None:
        raise RefusedInput(f"--out {out}: is the input {hit}, which the mean would replace: give another file")


def cmd_average(a):
    from scalehp_ref.model_io import average_models, export_model
    check_average_paths(a.models, a.out)
    model = average_models(a.models, box_threshold=a.box_threshold)
    export_model(model, a.out, fp16=a.fp16)
    print(f"wrote {a.out} ({os.path.getsize(a.out)} bytes), the mean of {len(a.models)} model files")


def cmd_golden(a):
    from scalehp_ref.golden import write_golden
    if a.K is not None:
        parse_K(a.K)
    # golden writes model.safetensors, image.png, golden.json and a .npy per tensor: into a
    # directory of other files it replaced a model of the same name with random weights.
    if os.path.isdir(a.out) and os.listdir(a.out) and not os.path.isfile(os.path.join(a.out, "golden.json")):
        raise RefusedInput(f"--out {a.out}: not empty and holds no golden.json of an earlier golden "
                           "run: give a new or empty directory, or one golden wrote")
    written = os.path.join(a.out, "model.safetensors")
    if a.model and os.path.isfile(written) and os.path.isfile(a.model) and os.path.samefile(a.model, written):
        raise RefusedInput(f"--model {a.model}: is the file golden writes its model to (re-exported "
                           "as float32): copy it out of --out first")
    write_golden(a.out, a.config, a.seed, a.image, a.K, a.model, a.float64)
    print(f"wrote golden files to {a.out}")


def join_negative_values(argv):
    """`--K -5,500,64,48` as `--K=-5,500,64,48`, `--hand-lr -1e-4` as `--hand-lr=-1e-4`:
    argparse takes a value that starts with '-' and is not one plain decimal number for an
    option, and would answer "expected one argument" where the option's own check has a
    clearer message."""
    out = []
    for i, arg in enumerate(argv):
        prev = argv[i - 1] if i > 0 else ""
        if prev.startswith("--") and "=" not in prev and len(arg) > 1 and arg[0] == "-" \
                and (arg[1].isdigit() or arg[1] == "."):
            out[-1] = prev + "=" + arg
        else:
            out.append(arg)
    return out


DATA_HELP = ("dataset directory in generate.py's layout (K.json, hands.json or xyz.json, rgb/), "
             "or a FreiHAND download's split folder (FreiHAND_pub_v2/evaluation)")
THREADS_HELP = f"torch's CPU threads (default %(default)s, at most {MAX_THREADS})"


def parser():
    """ref.py's command line: a subcommand per task, every option with its help."""
    from scalehp_ref.config import CONFIGS, DEFAULT_CONFIG, SCALE_TOKEN_VARIANTS
    # No abbreviated options (--mod for --model), here or in a subcommand: scalehp refuses an
    # option it does not know, and a prefix can come to name another option as options are added
    p = argparse.ArgumentParser(prog="ref.py", description=__doc__, allow_abbrev=False)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", allow_abbrev=False, help="train (resumable) the detector, then the hand decoder",
                       description="Train stage 1 (the detector) then stage 2 (the hand decoder on "
                                   "the frozen detector's memory), checkpointing OUT/last.pt; run "
                                   "again with the same --out to resume. Ctrl-C or SIGTERM stops "
                                   "it at the end of a step, with a checkpoint there. "
                                   "models/TRAINING.md logs "
                                   "the bundled model's runs.")
    t.add_argument("--data", required=True, help=DATA_HELP)
    t.add_argument("--out", required=True,
                   help="run directory (checkpoint last.pt; one run at a time, by OUT/.lock)")
    # None where not given: beside --init-from or --init-detector, which bring SRC's, it is refused
    t.add_argument("--config", default=None, choices=tuple(CONFIGS),
                   help=f"architecture (default {DEFAULT_CONFIG}, the bundled model's; --init-from and "
                        "--init-detector take SRC's)")
    t.add_argument("--scale-token", default=None, choices=SCALE_TOKEN_VARIANTS,
                   help="how the hand decoder's scale token and joint queries attend to each other "
                        "(Table 7's variants; default: the configuration's, bidirectional)")
    t.add_argument("--scale-prior", type=positive_number, default=None, metavar="METRES",
                   help="the scale head's prior in metres, the hand scale it predicts at zero output "
                        "(default: the configuration's)")
    t.add_argument("--long-edge", type=int_at_least(1), default=None, metavar="PX",
                   help="the model input's long edge in pixels (default: the configuration's)")
    t.add_argument("--out-indices", default=None,
                   help="backbone stages that feed the encoder, e.g. 0,1,2 for a stride-4 level "
                        "(the extra level is added on top)")
    t.add_argument("--det-steps", type=int_at_least(0), default=2000,
                   help="optimizer steps of the detector stage (default %(default)s)")
    t.add_argument("--hand-steps", type=int_at_least(0), default=2000,
                   help="optimizer steps of the hand decoder stage (default %(default)s)")
    t.add_argument("--det-minutes", type=positive_number, default=None,
                   help="wall-time budget of the detector stage (ends at steps or minutes)")
    t.add_argument("--hand-minutes", type=positive_number, default=None,
                   help="wall-time budget of the hand decoder stage (ends at steps or minutes)")
    t.add_argument("--hand-cache-images", type=int_at_least(1), default=None,
                   help="images whose frozen-detector outputs feed the hand stage (default all)")
    t.add_argument("--batch", type=int_at_least(1, MAX_BATCH), default=8,
                   help=f"images per detector step (default %(default)s, at most {MAX_BATCH})")
    t.add_argument("--hand-batch", type=int_at_least(1, MAX_HAND_BATCH), default=32,
                   help=f"hands per hand decoder step (default %(default)s, at most {MAX_HAND_BATCH})")
    t.add_argument("--hand-sampler", choices=("bucket", "draw"), default="bucket",
                   help="stage-2 batches: bs hands of one memory shape (bucket), or bs drawn "
                        "hands of which those of the commonest shape are kept (draw, runs 1-12; default "
                        "%(default)s)")
    t.add_argument("--lr", type=positive_number, default=2e-4,
                   help="the detector stage's peak AdamW learning rate (default %(default)s)")
    t.add_argument("--hand-lr", type=positive_number, default=3e-4,
                   help="the hand decoder stage's peak AdamW learning rate (default %(default)s)")
    t.add_argument("--limit", type=int_at_least(1), default=None, metavar="N",
                   help="train on the first N images only (default all)")
    t.add_argument("--threads", type=thread_count, default=1, help=THREADS_HELP)
    t.add_argument("--seed", type=seed_number, default=21,
                   help="seed of the initial weights and the batches (default %(default)s)")
    t.add_argument("--joint", type=loss_weight, default=0.0,
                   help="weight of the hand loss trained jointly in the detector stage (0: off)")
    t.add_argument("--heatmap", type=loss_weight, default=0.0,
                   help="weight of an auxiliary per-joint heatmap loss on the stride-8 memory in "
                        "the detector stage (a training-only head, not exported; 0: off)")
    t.add_argument("--cam-loss", type=loss_weight, default=0.0,
                   help="weight of a camera-space term in the hand loss, beyond SPEC 9: the solved "
                        "joints' L1 distance from the true ones over the true root depth (0: off)")
    t.add_argument("--pa-loss", type=loss_weight, default=0.0,
                   help="weight of a Procrustes term in the hand loss, beyond SPEC 9: the unit-scale "
                        "3D joints' mean distance from the true ones after similarity alignment "
                        "(0: off)")
    t.add_argument("--flip", type=probability, default=0.0,
                   help="detector stage: probability of mirroring a training image (the hand, its "
                        "3D joints and K with it; 0: off)")
    t.add_argument("--zoom", type=zoom_range, default=None, metavar="LO,HI",
                   help="detector stage: zoom every training image by a factor drawn log-uniformly "
                        "from [LO, HI] (above 1 a crop, below 1 a mean-colour border; K follows)")
    t.add_argument("--init-detector", default=None,
                   help="checkpoint or model file whose detector (and configuration) to reuse")
    t.add_argument("--init-stage", type=int, choices=(1, 2), default=None,
                   help="the stage to start from. With --init-detector (default 2): 1 trains the "
                        "reused detector further, with a fresh hand decoder when --joint is set. "
                        "With --init-from (default 1): 2 keeps the detector frozen and trains the "
                        "reused hand decoder further")
    t.add_argument("--init-from", default=None,
                   help="checkpoint or model file (e.g. models/scalehp-small.safetensors) whose whole "
                        "model (and configuration) to train further, from stage 1 (or 2, see "
                        "--init-stage)")
    t.add_argument("--box-threshold", type=score_threshold, default=None,
                   help="score threshold kept in the run's configuration, and so in --export's file "
                        "(the configuration's own otherwise; it does not change training)")
    t.add_argument("--export", default=None, metavar="FILE", help="write the model file at the end")
    t.add_argument("--fp16", action="store_true", help="--export's weights in float16")
    t.set_defaults(fn=cmd_train)
    e = sub.add_parser("export", allow_abbrev=False, help="checkpoint -> model file")
    e.add_argument("--checkpoint", required=True, help="a training checkpoint (a run's last.pt)")
    e.add_argument("--out", required=True, help="the model file to write (SPEC's safetensors layout)")
    e.add_argument("--fp16", action="store_true", help="weights in float16 (half the file)")
    e.add_argument("--box-threshold", type=score_threshold, default=None,
                   help="the file's score threshold (default: the checkpoint's)")
    e.set_defaults(fn=cmd_export)
    s = sub.add_parser("average", allow_abbrev=False, help="uniform average of model files of one configuration "
                                       "(runs trained further from one model file)")
    s.add_argument("models", nargs="+", metavar="MODEL", help="model files (at least two)")
    s.add_argument("--out", required=True, help="the model file to write")
    s.add_argument("--fp16", action="store_true", help="weights in float16 (half the file)")
    s.add_argument("--box-threshold", type=score_threshold, default=None,
                   help="score threshold of the output (default: the inputs' own)")
    s.set_defaults(fn=cmd_average)
    v = sub.add_parser("eval", allow_abbrev=False, help="metrics on a dataset")
    v.add_argument("--model", required=True, help="model file")
    v.add_argument("--data", required=True, help=DATA_HELP)
    v.add_argument("--json", action="store_true", help="the metrics as one JSON object, as scalehp eval --json")
    v.add_argument("--limit", type=int_at_least(1), default=None, help="the first N images only")
    v.add_argument("--box-threshold", type=score_threshold, default=None,
                   help="score threshold of the detections (default: the model file's)")
    v.add_argument("--oracle-boxes", action="store_true",
                   help="decode every ground-truth hand from the query overlapping its box most "
                        "(isolates the hand decoder; det_recall is then 1 by construction)")
    v.add_argument("--gt-parts", default=None, metavar="PARTS",
                   help="diagnosis: comma-separated parts of 2d,3d,scale of every matched hand "
                        "replaced by the ground truth's before the solve (which stream limits "
                        "CS-MPJPE)")
    v.add_argument("--threads", type=thread_count, default=1, help=THREADS_HELP)
    v.set_defaults(fn=cmd_eval)
    c = sub.add_parser("calibrate", allow_abbrev=False, help="detection recall/precision over score thresholds")
    c.add_argument("--model", required=True, help="model file")
    c.add_argument("--data", required=True, help=DATA_HELP)
    c.add_argument("--limit", type=int_at_least(1), default=200,
                   help="the first N images (default %(default)s)")
    c.add_argument("--threads", type=thread_count, default=1, help=THREADS_HELP)
    c.set_defaults(fn=cmd_calibrate)
    i = sub.add_parser("infer", allow_abbrev=False, help="hands of one image as JSON")
    i.add_argument("--model", required=True, help="model file")
    i.add_argument("--image", required=True,
                   help="image file (JPEG, PNG, ...; EXIF orientation applied); - for standard input")
    i.add_argument("--K", required=True, help="fx,fy,cx,cy, in the pixels of the image as shown "
                                             "(its EXIF orientation applied)")
    i.add_argument("--K-size", default=None, metavar="W,H",
                   help="K is for a W x H image (a full-resolution calibration): scaled to the "
                        "image when their aspects agree to 1%%, else refused (as scalehp infer)")
    i.add_argument("--threads", type=thread_count, default=1, help=THREADS_HELP)
    i.set_defaults(fn=cmd_infer)
    g = sub.add_parser("golden", allow_abbrev=False, help="inputs, intermediates and outputs (.npy) of one forward")
    g.add_argument("--out", required=True, help="directory for the .npy files and their index, golden.json")
    g.add_argument("--config", default="tiny", choices=tuple(CONFIGS),
                   help="architecture of the random weights (default %(default)s; a --model file "
                        "brings its own)")
    g.add_argument("--seed", type=seed_number, default=5,
                   help="seed of the random weights and image (default %(default)s)")
    g.add_argument("--model", default=None, help="model file (default: random weights)")
    g.add_argument("--image", default=None, help="image (default: a seeded random image)")
    g.add_argument("--K", default=None, help="fx,fy,cx,cy (default from the image size)")
    g.add_argument("--float64", action="store_true",
                   help="compute in double precision (files stay float32): the arbiter between "
                        "two float32 backends, e.g. for scalehp parity --golden")
    g.set_defaults(fn=cmd_golden)
    return p


class StdoutError(Exception):
    """A write to standard output failed (a full disk, /dev/full): not an input's fault."""


class CheckedStdout:
    """sys.stdout, its write and flush failures raised as StdoutError, so that they are told
    apart from a file that cannot be written. A closed pipe stays a BrokenPipeError."""

    def __init__(self, f):
        self._f = f

    def _checked(self, fn, *args):
        try:
            return fn(*args)
        except BrokenPipeError:
            raise
        except OSError as e:
            raise StdoutError(e.strerror or str(e)) from None

    def write(self, text):
        return self._checked(self._f.write, text)

    def flush(self):
        return self._checked(self._f.flush)

    def __getattr__(self, name):
        return getattr(self._f, name)


def stdin_path(path, flag, what):
    """path, or /dev/stdin for "-": standard input, refused where it is a terminal (the run would
    wait for a file to be typed), in tools/scalehp's stdin_path's words."""
    if path != "-":
        return path
    if os.isatty(0):
        raise RefusedInput(f"{flag}: standard input is a terminal: pipe the {what} into it, or name its file")
    return "/dev/stdin"


def stdin_inputs(a):
    """--model - and --image - as standard input, in the subcommands that take them; not both."""
    model, image = getattr(a, "model", None), getattr(a, "image", None)
    if model == "-" and image == "-":
        raise RefusedInput("--image - and --model - would both read standard input: name one's file")
    if model is not None:
        a.model = stdin_path(model, "--model -", "model")
    if image is not None:  # infer's words are scalehp infer's for its IMAGE -
        a.image = stdin_path(image, "-" if a.fn is cmd_infer else "--image -", "image")


def refuse_empty_values(p, args):
    """An option's empty value would read as the option left out, or as a file named "": refused
    as scalehp refuses it (tools/scalehp/model_cli.cpp option_value), in argparse's form."""
    subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    if not args or not subs or args[0] not in subs[0].choices:
        return
    sub = subs[0].choices[args[0]]
    for option, value in zip(args[1:], args[2:]):
        action = sub._option_string_actions.get(option)
        if action is not None and action.nargs != 0 and value == "":
            sub.error(f"argument {option}: needs a value, got an empty one")


def main(argv=None):
    p = parser()
    stdout, sys.stdout = sys.stdout, CheckedStdout(sys.stdout)
    try:
        args = join_negative_values(sys.argv[1:] if argv is None else list(argv))
        refuse_empty_values(p, args)
        a = p.parse_args(args)
        warning = blas_oversubscription(getattr(a, "threads", None))
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
        stdin_inputs(a)
        a.fn(a)
        sys.stdout.flush()  # what is still buffered fails here, not unseen at exit
    except BrokenPipeError:  # stdout closed early (`| head`): stop quietly, as a filter does
        os.dup2(os.open(os.devnull, os.O_WRONLY), stdout.fileno())
        sys.exit(1)
    except StdoutError as e:  # as scalehp says it
        os.dup2(os.open(os.devnull, os.O_WRONLY), stdout.fileno())  # nothing left to flush at exit
        raise SystemExit(terminal_text(f"error: could not write standard output: {e}")) from None
    except RefusedInput as e:  # bad input, refused by name: exit status 2, as scalehp's
        print(terminal_text(str(e.code)), file=sys.stderr)
        raise SystemExit(2) from None
    except ValueError as e:  # bad input: a missing or malformed file, ModelFileError too
        print(terminal_text(f"error: {e}"), file=sys.stderr)
        raise SystemExit(2) from None
    except OSError as e:  # a file that cannot be written, a device that fails
        raise SystemExit(terminal_text(f"error: {os_error_text(e)}")) from None
    except KeyboardInterrupt:  # Ctrl-C: one line, not a traceback
        print("stopped (Ctrl-C)", file=sys.stderr)
        raise SystemExit(130) from None
    finally:
        sys.stdout = stdout


if __name__ == "__main__":
    main()
