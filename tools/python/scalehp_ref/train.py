"""Two-stage trainer: stage 'det' trains the detector, stage 'hand' trains the hand decoder on
a frozen detector (its outputs are computed once per image and cached). Resumable."""
import contextlib
import copy
import math
import os
import random
import signal
import sys
import threading
import time

import cv2
import numpy as np
import torch

from .config import DEFAULT_CONFIG, get_config, validate_config
from .data import HandDataset, check_dataset, prepare_sample
from .detector import box_cxcywh_to_xyxy, box_iou
from .files import RefusedInput, make_out_dir, os_error_text, write_file_whole
from .losses import detection_loss, hand_loss, joint_heatmap_loss
from .layers import MLP
from .preprocess import MEAN, STD


def log(msg, fh=None):
    print(msg, flush=True)


class ShapeBuckets:
    """Indices grouped by a shape (batches must not mix shapes); draw() picks a group in
    proportion to its size, then bs of its indices with replacement, so that every index is
    equally likely and every batch full."""

    def __init__(self, shapes):
        self.groups = {}
        for i, shape in enumerate(shapes):
            self.groups.setdefault(tuple(shape), []).append(i)
        self.keys = list(self.groups)
        self.weights = [len(self.groups[k]) for k in self.keys]

    def draw(self, bs, rng):
        pool = self.groups[rng.choices(self.keys, self.weights)[0]]
        return [pool[rng.randrange(len(pool))] for _ in range(bs)]


class Prepared:
    """Images resized to the model input (uint8) and targets, held in memory."""

    def __init__(self, root, long_edge, limit=None):
        ds = HandDataset(root, limit, purpose="train on")
        self.items = []
        for i in range(len(ds)):
            s = ds.sample(i)
            p = prepare_sample(s, long_edge)
            h, w = s["rgb"].shape[:2]
            r = long_edge / max(h, w)
            small = cv2.resize(s["rgb"], (max(1, round(w * r)), max(1, round(h * r))),
                               interpolation=cv2.INTER_LINEAR) if r != 1 else s["rgb"]
            p["rgb_small"] = torch.from_numpy(np.ascontiguousarray(small))
            del p["x"]
            self.items.append(p)
        self.buckets = ShapeBuckets(it["rgb_small"].shape for it in self.items)

    def batch_indices(self, bs, rng):
        return self.buckets.draw(bs, rng)

    def images(self, idx):
        x = torch.stack([self.items[i]["rgb_small"] for i in idx]).float() / 255.0
        x = (x - torch.from_numpy(MEAN)) / torch.from_numpy(STD)
        return x.permute(0, 3, 1, 2).contiguous()

    def gt_boxes(self, idx):
        return boxes_of([self.items[i] for i in idx])

    def batch(self, idx, aug=None, rng=None):
        """Network input [B,3,H,W] and, per image, what the losses need of it ({"K", "size",
        "targets"}), augmented by `aug` (an Augment) when it is given and does something."""
        x = self.images(idx)
        items = [{"K": self.items[i]["K"], "size": self.items[i]["size"],
                  "targets": self.items[i]["targets"]} for i in idx]
        if aug is not None and aug.active():
            x, items = aug.apply(x, items, rng)
        return x, items


def boxes_of(items):
    """The ground-truth boxes (normalized cx, cy, w, h) of each image's targets."""
    return [torch.tensor(np.array([t["box"] for t in it["targets"]]).reshape(-1, 4),
                         dtype=torch.float32) for it in items]


class Augment:
    """Training-time geometry of a batch: a horizontal flip with probability `flip`, and a zoom
    by a factor drawn log-uniformly from `zoom` = (lo, hi) at a random offset (in: a crop of the
    image, see sample; out: the image inside a mean-colour border), the same factor for both
    axes. In normalized image coordinates (0..1 across the pixels' edges) each axis maps as
    n' = a n + c. The image, boxes, 2D joints, 3D joints and intrinsics change together (a flip
    mirrors the hand, X -> -X, and the principal point), so projecting the new 3D joints through
    the new K gives the new 2D joints exactly and the hand loss's solve stays consistent."""

    def __init__(self, flip=0.0, zoom=(1.0, 1.0)):
        lo, hi = zoom
        if not (0.0 <= flip <= 1.0):
            raise ValueError(f"flip probability must be in [0, 1], got {flip}")
        if not (0.1 <= lo <= hi <= 10.0):
            raise ValueError(f"zoom range must satisfy 0.1 <= lo <= hi <= 10, got {lo}, {hi}")
        self.flip, self.zoom = flip, (lo, hi)

    def active(self):
        return self.flip > 0 or self.zoom != (1.0, 1.0)

    def sample(self, rng, item=None):
        """(ax, cx, ay, cy): one image's map. A zoom in keeps one of the image's hands, drawn at
        random, wholly in view where it fits (the offset is drawn from the range that does)."""
        lo, hi = self.zoom
        z = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        rx, ry = [min(0.0, 1 - z), max(0.0, 1 - z)], [min(0.0, 1 - z), max(0.0, 1 - z)]
        if z > 1 and item is not None and item["targets"]:
            b = item["targets"][rng.randrange(len(item["targets"]))]["box"]
            for r, (ctr, ext) in ((rx, (b[0], b[2])), (ry, (b[1], b[3]))):
                keep = [max(r[0], -z * (ctr - ext / 2)), min(r[1], 1 - z * (ctr + ext / 2))]
                if keep[0] <= keep[1]:
                    r[:] = keep
        cx, cy = rng.uniform(*rx), rng.uniform(*ry)
        ax = z
        if rng.random() < self.flip:
            ax, cx = -z, 1 - cx  # n' = 1 - (z n + c)
        return ax, cx, z, cy

    def apply(self, x, items, rng):
        maps = [self.sample(rng, it) for it in items]
        theta = torch.tensor([[[1 / ax, 0.0, (1 - 2 * cx) / ax - 1], [0.0, 1 / ay, (1 - 2 * cy) / ay - 1]]
                              for ax, cx, ay, cy in maps], dtype=x.dtype)
        grid = torch.nn.functional.affine_grid(theta, list(x.shape), align_corners=False)
        # zero padding is the mean colour: x is already normalized
        x = torch.nn.functional.grid_sample(x, grid, mode="bilinear", padding_mode="zeros",
                                            align_corners=False)
        return x, [transform_item(it, *m) for it, m in zip(items, maps)]


def transform_item(item, ax, cx, ay, cy, keep_frac=0.5, pose_frac=0.9):
    """One image's K and targets under the map n' = a n + c per axis (a < 0 on x: a mirror).
    A hand keeps its detection target while at least keep_frac of its box stays in the image
    (the box is clipped), and its hand-loss target ("pose") while pose_frac does and no joint
    in view leaves it."""
    w, h = item["size"]
    K = np.array(item["K"], dtype=np.float64)
    sx = 1.0 if ax > 0 else -1.0
    K2 = K.copy()
    # u' + 0.5 = w (a (u + 0.5) / w + c), with X' = sx X (so a fx X = |a| fx X')
    K2[0, 0] = abs(ax) * K[0, 0]
    K2[0, 1] = ax * K[0, 1]
    K2[0, 2] = ax * (K[0, 2] + 0.5) + cx * w - 0.5
    K2[1, 1] = ay * K[1, 1]
    K2[1, 2] = ay * (K[1, 2] + 0.5) + cy * h - 0.5
    a, c = np.array([ax, ay]), np.array([cx, cy])
    mirror = np.array([sx, 1.0, 1.0])
    inside = lambda q: ((q >= 0) & (q <= 1)).all(-1)
    out = []
    for t in item["targets"]:
        b = t["box"]
        lo = np.array([b[0] - b[2] / 2, b[1] - b[3] / 2]) * a + c
        hi = np.array([b[0] + b[2] / 2, b[1] + b[3] / 2]) * a + c
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        clo, chi = np.clip(lo, 0, 1), np.clip(hi, 0, 1)
        size = chi - clo
        if size.min() < 1e-3:
            continue
        frac = size.prod() / max(1e-12, (hi - lo).prod())
        if frac < keep_frac:
            continue
        uv = t["uv_n"] * a + c
        lost = (inside(t["uv_n"]) & ~inside(uv)).any()  # a joint the map moved out of view
        out.append({"box": np.concatenate([(clo + chi) / 2, size]), "uv_n": uv,
                    "xyz": t["xyz"] * mirror,
                    "pose": bool(t.get("pose", True) and frac >= pose_frac and not lost)})
    return {"K": K2, "size": item["size"], "targets": out}


def cosine_lr(base, step, progress, warmup=50, floor=0.05):
    """Linear warm-up over `warmup` steps, then cosine decay over progress in [0, 1]."""
    if step < warmup:
        return base * (step + 1) / warmup
    return base * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


class Budget:
    """Training progress by steps or by wall time (whichever ends first); resumable: a run
    resumed at step `start` after `elapsed` seconds goes on where it stopped, and its ETA
    counts from there."""

    def __init__(self, steps, minutes, elapsed=0.0, start=0):
        self.steps, self.seconds = steps, (minutes * 60 if minutes else None)
        self.elapsed0, self.t0 = elapsed, time.time()
        self.progress0 = self.progress(start)

    def elapsed(self):
        return self.elapsed0 + time.time() - self.t0

    def progress(self, step):
        if self.steps <= 0:
            return 1.0  # a stage of zero steps has nothing to do (no hand cache is built)
        p = step / self.steps
        if self.seconds:
            p = max(p, self.elapsed() / self.seconds)
        return p

    def eta(self, step):
        el = time.time() - self.t0
        if step <= 0 or el <= 0:
            return float("nan")
        p = self.progress(step)
        rate = (p - self.progress0) / el
        return (1 - p) / rate if rate else float("nan")


class TrainingDiverged(RuntimeError):
    """The weights or the loss stopped being finite; the checkpoint on disk is from before."""


class TrainingOutOfMemory(RuntimeError):
    """A step, the data or the hand cache did not fit in memory; the message names the option
    that lowers it."""


def is_out_of_memory(e):
    """Whether e is an allocation failure: Python's MemoryError, torch's OutOfMemoryError, or
    the RuntimeError of torch's CPU allocator ("DefaultCPUAllocator: can't allocate memory")."""
    oom = getattr(torch, "OutOfMemoryError", MemoryError)
    return isinstance(e, (MemoryError, oom)) or (
        isinstance(e, RuntimeError) and ("can't allocate memory" in str(e) or "out of memory" in str(e)))


@contextlib.contextmanager
def out_of_memory_names(what, option, ckpt=None):
    """An allocation failure inside as TrainingOutOfMemory: "WHAT: out of memory (torch's
    reason): lower OPTION", and what the checkpoint on disk holds."""
    try:
        yield
    except (MemoryError, RuntimeError) as e:
        if not is_out_of_memory(e):
            raise
        reason = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        raise TrainingOutOfMemory(f"{what}: out of memory ({reason}): lower {option}. "
                                  f"{kept_checkpoint(ckpt)}") from None


class TrainingStopped(RuntimeError):
    """Ctrl-C or SIGTERM stopped the run between two steps; the checkpoint holds that step."""

    def __init__(self, message, signum):
        super().__init__(message)
        self.signum = signum


class StopRequest:
    """The SIGINT and SIGTERM handler of a run. During a stage's steps the first signal lets the
    step end, and the stage saves a checkpoint there and stops (StageRun.going); anywhere else
    (loading the data, caching the detector's memory), or a second time, it stops at once, and
    the checkpoint on disk is the last one saved."""

    def __init__(self):
        self.in_steps = False
        self.requested = None  # the name of the signal that asked
        self.signum = 0

    def __call__(self, signum, frame):
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        if self.in_steps and not self.requested:
            self.requested, self.signum = name, signum
            log(f"{name}: stopping at the end of this step, with a checkpoint ({name} again "
                "stops at once)")
            return
        raise KeyboardInterrupt


STOP = StopRequest()


def kept_checkpoint(ckpt):
    """What a diverged run leaves to resume from, for its error message."""
    if not ckpt or not os.path.exists(ckpt):
        return "No checkpoint was written yet"
    st = torch.load(ckpt)
    return f"{ckpt} (stage {st['stage']}, step {st['step']}) is from before and can be resumed"


class UpdateGuard:
    """Skips an update whose loss or gradient norm is not finite (the weights stay as they
    were) and stops the run after `limit` such steps in a row: one bad batch is survivable,
    a run of them means the training has diverged."""

    def __init__(self, stage, ckpt=None, limit=5):
        self.stage, self.ckpt, self.limit, self.in_a_row = stage, ckpt, limit, 0

    def ok(self, step, loss, grad_norm):
        if math.isfinite(float(loss)) and math.isfinite(float(grad_norm)):
            self.in_a_row = 0
            return True
        self.in_a_row += 1
        log(f"[{self.stage}] step {step}: loss {float(loss):.4g}, gradient norm "
            f"{float(grad_norm):.4g}: not finite, update skipped")
        if self.in_a_row >= self.limit:
            raise TrainingDiverged(
                f"stage {self.stage}, step {step}: {self.in_a_row} updates in a row had a loss or "
                f"gradient that is not finite; the training has diverged (a lower learning rate?). "
                f"{kept_checkpoint(self.ckpt)}")
        return False


def require_finite_outputs(stage, step, tensors, ckpt=None):
    """Stops a run whose forward pass is no longer finite: the weights themselves have blown
    up (finite, but overflowing float32), which no skipped update repairs."""
    for name, t in tensors.items():
        if not bool(torch.isfinite(t).all()):
            raise TrainingDiverged(
                f"stage {stage}, step {step}: the model's {name} are not finite: its weights have "
                f"diverged (a lower learning rate?). {kept_checkpoint(ckpt)}")


CHECKPOINT_KEYS = ("model", "opt", "stage", "step", "cfg", "extra")  # save_ckpt's ("options" is newer)


def save_ckpt(path, model, opt, stage, step, extra=None, options=None):
    """Atomic checkpoint (files.write_file_whole). Weights that are not finite are refused, so
    that the checkpoint on disk stays one a run can resume from. `options`: the run's
    (run_options), which a resumed run must repeat."""
    weights = model.state_dict()
    for name, t in weights.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise TrainingDiverged(f"stage {stage}, step {step}: {name} holds values that are not "
                                   f"finite, so it is not saved. {kept_checkpoint(path)}")
    state = {"model": weights, "opt": opt.state_dict() if opt else None,
             "stage": stage, "step": step, "cfg": model.cfg, "extra": extra or {}}
    if options is not None:
        state["options"] = options
    write_file_whole(path, lambda f: torch.save(state, f))


def load_checkpoint(path, keys=("cfg", "model"), advice=""):
    """A training checkpoint (save_ckpt's dict) holding at least `keys`; RefusedInput naming the
    file, with `advice` after the reason, if it is none (a damaged or foreign file)."""
    if os.path.isdir(path):
        raise RefusedInput(f"{path}: is a directory, not a training checkpoint{advice}")
    try:
        with open(path, "rb") as f:
            head = f.read(9)
    except OSError as e:  # one that is not there, or cannot be read
        raise RefusedInput(f"{path}: cannot read the training checkpoint: {e.strerror or e}{advice}") from None
    # A model file (8-byte header length, then its JSON header) said pickle's "invalid load key".
    if len(head) == 9 and head[8:9] == b"{":
        raise RefusedInput(f"{path}: a model file, not a training checkpoint (export writes model files "
                           f"from the checkpoints train writes){advice}")
    try:
        state = torch.load(path)
    except Exception as e:  # noqa: BLE001 - pickle and zip errors, and a cut file's "Invalid argument"
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise RefusedInput(f"{path}: not a training checkpoint ({reason}){advice}") from None
    missing = [k for k in keys if k not in state] if isinstance(state, dict) else list(keys)
    if missing:
        raise RefusedInput(f"{path}: not a training checkpoint (no {'/'.join(missing)}){advice}")
    # what the callers read of it: a configuration and tensors by name, a stage and a step count
    if "cfg" in keys and not isinstance(state["cfg"], dict):
        raise RefusedInput(f"{path}: not a training checkpoint (its cfg is a {type(state['cfg']).__name__}){advice}")
    if "model" in keys and not isinstance(state["model"], dict):
        raise RefusedInput(f"{path}: not a training checkpoint (its model is a {type(state['model']).__name__}, "
                           f"not tensors by name){advice}")
    if "step" in keys:
        stage, step = state.get("stage"), state["step"]
        if stage not in ("det", "hand") or not isinstance(step, int) or isinstance(step, bool) or step < 0:
            raise RefusedInput(f"{path}: not a training checkpoint (stage {stage!r}, step {step!r}){advice}")
    return state


def load_weights(module, weights, path, what, advice="", strict=True):
    """module.load_state_dict(weights, strict) of weights by name (load_checkpoint's or
    load_source's), or RefusedInput naming path where they do not fit `what` (other names or
    shapes: another configuration, a damaged or foreign file), with `advice` after the reason."""
    try:
        module.load_state_dict(weights, strict=strict)
    except (RuntimeError, TypeError, ValueError, AttributeError) as e:
        first = [line.strip() for line in str(e).strip().splitlines()]
        raise RefusedInput(f"{path} does not fit {what} ({' '.join(first[:2])[:300]}){advice}") from None


def log_step(stage, step, budget, loss, terms, opt, rate, unit, eta):
    """One progress line of a training stage: loss terms, learning rate, rate and ETA."""
    log(f"[{stage}] step {step} ({100 * min(1, budget.progress(step)):.1f}%) loss {loss:.4f} "
        + " ".join(f"{k} {v:.4f}" for k, v in terms.items())
        + f" lr {opt.param_groups[0]['lr']:.2e} {rate:.1f} {unit}/s ETA {eta / 60:.1f} min")


class StageRun:
    """The bookkeeping both training stages share around their own forward pass and loss: the
    budget and its learning-rate schedule (base `lr`), the guarded update, progress lines, and
    checkpoints (one every `ckpt_every` steps, written once the next step's forward pass has
    shown the weights finite, and one at the end)."""

    def __init__(self, stage, unit, model, opt, lr, budget, ckpt, ckpt_every, log_every, rng=None,
                 options=None):
        self.stage, self.unit, self.model, self.opt, self.budget = stage, unit, model, opt, budget
        self.lr, self.ckpt, self.ckpt_every, self.log_every = lr, ckpt, ckpt_every, log_every
        self.guard, self.save_due = UpdateGuard(stage, ckpt), False
        self.t0, self.seen, self.hist = time.time(), 0, []
        self.rng, self.rng_before_step, self.options = rng, None, options

    def going(self, step):
        """Whether step `step` is within the budget; if it is, the optimizer gets the step's
        learning rate."""
        # A checkpoint of step `step` is written after its batch is drawn (save_if_due): it
        # keeps the random state from before, so that a resumed run draws that batch again.
        self.rng_before_step = random_state(self.rng)
        if STOP.requested:
            STOP.in_steps = False
            if self.ckpt:
                self.save(step)
                where = f"{self.ckpt} holds it: the same command goes on from there"
            else:
                where = "no checkpoint is kept (no --out)"
            raise TrainingStopped(f"{STOP.requested}: stopped at stage {self.stage} step {step}; "
                                  f"{where}", STOP.signum)
        progress = self.budget.progress(step)
        if progress >= 1.0:
            STOP.in_steps = False
            return False
        STOP.in_steps = True
        for g in self.opt.param_groups:
            g["lr"] = cosine_lr(self.lr, step, progress)
        return True

    def save(self, step, rng_state=None):
        save_ckpt(self.ckpt, self.model, self.opt, self.stage, step,
                  {"elapsed": self.budget.elapsed(), "random": rng_state or self.rng_before_step},
                  self.options)

    def save_if_due(self, step):
        if self.save_due:
            self.save(step)

    def update(self, step, loss, params, max_norm, count, terms):
        """Backward and the guarded optimizer step for step `step` (`count` images or hands),
        then its progress line and checkpoints. Returns the next step."""
        self.opt.zero_grad()
        loss.backward()
        if self.guard.ok(step, loss, torch.nn.utils.clip_grad_norm_(params, max_norm)):
            self.opt.step()
            self.hist.append(float(loss))
        self.seen += count
        step += 1
        done = self.budget.progress(step) >= 1.0
        if step % self.log_every == 0 or done:
            ips = self.seen / (time.time() - self.t0)
            recent = self.hist[-self.log_every:]
            mean = np.mean(recent) if recent else float("nan")  # all skipped: nan
            log_step(self.stage, step, self.budget, mean, terms, self.opt, ips, self.unit,
                     self.budget.eta(step))
        if self.ckpt and done:
            self.save(step, random_state(self.rng))
        self.save_due = bool(self.ckpt) and step % self.ckpt_every == 0 and not done
        return step


def random_state(rng):
    """The batch sampler's and torch's random states, for a checkpoint: a run resumed from it
    draws what the unbroken run would have (restore_random_state)."""
    return {"python": rng.getstate() if rng is not None else None, "torch": torch.get_rng_state()}


def restore_random_state(rng, state):
    if state is None:  # a checkpoint from before they were kept: the streams start afresh
        return
    if rng is not None and state["python"] is not None:
        rng.setstate(state["python"])
    torch.set_rng_state(state["torch"])


def load_optimizer(opt, state, ckpt, stage):
    """The checkpoint's optimizer state, or RefusedInput where its parameter groups do not fit
    the stage's (a checkpoint from before options were kept, resumed with another --joint or
    --heatmap: torch's "parameter group that doesn't match the size")."""
    try:
        opt.load_state_dict(state)
    except ValueError as e:
        raise RefusedInput(f"{ckpt}: its optimizer state does not fit this command's stage {stage} ({e}): "
                           "resume with the options the run was started with (--joint, --heatmap), or "
                           "use a new --out") from None


def loss_3d_from(cfg):
    return min(2, cfg["hand"]["layers"] - 1)


def joint_hand_loss(model, out, items, matches, cam=0.0, pa=0.0):
    """Hand loss of the queries the last decoder layer matched to ground-truth hands, with the
    hand decoder on the live detector outputs (gradients reach the detector). `items` are the
    batch's images as Prepared.batch gives them; hands an augmentation has cut ("pose" false)
    are left out. None when the batch has no such matched hand. `cam`, `pa`: hand_loss's
    cam_weight and pa_weight."""
    rows, qs, hands = [], [], []
    for b, (qi, gi) in enumerate(matches):
        item = items[b]
        for q, g in zip(qi.tolist(), gi.tolist()):
            if not item["targets"][g].get("pose", True):
                continue
            rows.append(b)
            qs.append(q)
            hands.append(hand_record(item, item["targets"][g]))
    if not rows:
        return None, {}
    rows_t, qs_t = torch.tensor(rows), torch.tensor(qs)
    q = out["hs"][-1][rows_t, qs_t]
    ref = out["refs"][-1][rows_t, qs_t].detach()
    t = hand_target_tensors(hands)
    outs = model.hand_decoder(q, ref, out["memory"][rows_t], out["shapes"])
    return hand_loss(outs, t["uv_n"], t["xyz"], t["K"], t["size"], t["area"],
                     model.cfg["hand"]["scale_prior_m"], loss_3d_from(model.cfg), cam, pa)


def attach_heatmap_head(model):
    """Training-only head on the detector memory (kept in checkpoints, never exported):
    per-joint heatmap logits from each stride-8 memory token."""
    d, nj = model.cfg["hidden_dim"], model.cfg["hand"]["num_joints"]
    model.aux_heatmap = MLP(d, d, nj, 2)
    torch.nn.init.constant_(model.aux_heatmap.layers[-1].bias, -4.0)  # start near "no joint here"
    return model.aux_heatmap


def heatmap_term(model, out, items):
    h, w = out["shapes"][0]
    logits = model.aux_heatmap(out["memory"][:, :h * w])
    nj = model.cfg["hand"]["num_joints"]
    uv = [torch.tensor(np.array([t["uv_n"] for t in it["targets"]]).reshape(-1, nj, 2))
          for it in items]
    return joint_heatmap_loss(logits, (h, w), uv)


def train_detector(model, data, steps, bs, lr, ckpt, start=0, opt_state=None, log_every=10,
                   ckpt_every=50, rng=None, minutes=None, elapsed=0.0, joint=0.0, heatmap=0.0,
                   aug=None, cam=0.0, pa=0.0, options=None):
    """Stage 'det'. With joint > 0 the hand decoder trains with it on the matched queries, its
    loss weighted by `joint`, so the backbone and encoder also learn what the joints need.
    `aug` (an Augment) changes every batch's geometry; `cam` weights the hand loss's
    camera-space term and `pa` its Procrustes term (losses.hand_loss); `options` go into its
    checkpoints (save_ckpt)."""
    det = model.detector
    det.train()
    params = list(det.parameters())
    if joint > 0:
        model.hand_decoder.train()
        params += list(model.hand_decoder.parameters())
    if heatmap > 0:
        params += list(model.aux_heatmap.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    if opt_state:
        load_optimizer(opt, opt_state, ckpt, "det")
    if aug is not None and aug.active():
        log(f"augmentation: flip {aug.flip:g}, zoom {aug.zoom[0]:g}-{aug.zoom[1]:g}")
    step = start
    run = StageRun("det", "img", model, opt, lr, Budget(steps, minutes, elapsed, start), ckpt,
                   ckpt_every, log_every, rng, options)
    while run.going(step):
        idx = data.batch_indices(bs, rng)
        x, items = data.batch(idx, aug, rng)
        out = det(x)
        require_finite_outputs("det", step, {"decoder logits": out["logits"][-1],
                                             "decoder boxes": out["boxes"][-1]}, ckpt)
        run.save_if_due(step)
        matches = [] if joint > 0 else None
        loss, terms = detection_loss(out, boxes_of(items), matches)
        if joint > 0:
            hl, hterms = joint_hand_loss(model, out, items, matches, cam, pa)
            if hl is not None:
                loss = loss + joint * hl
                terms.update(hterms)
        if heatmap > 0:
            hm = heatmap_term(model, out, items)
            loss = loss + heatmap * hm
            terms["heatmap"] = float(hm)
        step = run.update(step, loss, params, 0.1, bs, terms)
    return run.hist


def best_iou_queries(boxes, gt, min_iou):
    """For every ground-truth box the query whose final box overlaps it most (IoU >= min_iou)."""
    if gt.shape[0] == 0:
        return [], []
    iou = box_iou(box_cxcywh_to_xyxy(boxes), box_cxcywh_to_xyxy(gt))[0]  # [Q, G]
    best, q = iou.max(0)
    keep = [g for g in range(gt.shape[0]) if float(best[g]) >= min_iou]
    return [int(q[g]) for g in keep], keep


@torch.no_grad()
def build_hand_cache(model, data, bs=8, limit=None, min_iou=0.1, progress_every=None,
                     release=False):
    """Runs the frozen detector once per image; gives every ground-truth hand the query whose
    box overlaps it most (as the kept detection would at inference) and keeps the instance
    state, its box and the targets. Hands no query overlaps by min_iou are skipped. With
    progress_every, logs the images done, the rate and the ETA every that many images. With
    release, drops each image from `data` once it is cached (the hand stage needs only the
    cache), so that the images and the cache are not both held in memory at their full size."""
    det = model.detector
    det.eval()
    mem, inst = [], []
    n = len(data.items) if limit is None else min(limit, len(data.items))
    t0, next_report = time.time(), progress_every
    for start in range(0, n, bs):
        if next_report and start >= next_report:
            rate = start / max(time.time() - t0, 1e-9)
            log(f"[cache] {start}/{n} images ({100 * start / n:.1f}%) {len(inst)} hands "
                f"{rate:.1f} img/s ETA {(n - start) / rate / 60:.1f} min")
            next_report += progress_every
        idx = list(range(start, min(n, start + bs)))
        shapes_ok = len({tuple(data.items[i]["rgb_small"].shape) for i in idx}) == 1
        groups = [idx] if shapes_ok else [[i] for i in idx]
        for g in groups:
            out = det(data.images(g))
            gtb = data.gt_boxes(g)
            for b, i in enumerate(g):
                mem.append((out["memory"][b].half(), out["shapes"]))
                qi, gi = best_iou_queries(out["boxes"][-1][b], gtb[b], min_iou)
                for q, gidx in zip(qi, gi):
                    t = data.items[i]["targets"][gidx]
                    inst.append({"mem": len(mem) - 1, "q": out["hs"][-1][b, q].clone(),
                                 "ref": out["refs"][-1][b, q].clone(),
                                 **hand_record(data.items[i], t)})
            if release:
                for i in g:
                    data.items[i]["rgb_small"] = None
    return mem, inst


def hand_record(item, target):
    """What the hand loss needs of one ground-truth hand of a prepared image."""
    return {"uv_n": target["uv_n"], "xyz": target["xyz"], "K": item["K"], "size": item["size"],
            "box": target["box"]}


def hand_target_tensors(hands):
    """hand_record dicts -> the batched float32 targets of hand_loss (area: normalized box area)."""
    t = lambda k: torch.tensor(np.array([h[k] for h in hands]), dtype=torch.float32)
    box = t("box")
    return {"uv_n": t("uv_n"), "xyz": t("xyz"), "K": t("K"), "size": t("size"),
            "area": box[:, 2] * box[:, 3]}


def hand_batch(mem, inst, idx):
    items = [inst[i] for i in idx]
    groups = {}
    for n, it in enumerate(items):
        groups.setdefault(tuple(mem[it["mem"]][1]), []).append(n)
    shapes = max(groups, key=lambda k: len(groups[k]))
    items = [items[n] for n in groups[shapes]]
    return {"mem": torch.stack([mem[it["mem"]][0] for it in items]).float(),
            "shapes": [tuple(s) for s in shapes],
            "q": torch.stack([it["q"] for it in items]), "ref": torch.stack([it["ref"] for it in items]),
            **hand_target_tensors(items)}


class HandSampler:
    """Draws the cached hands of a stage-2 batch. The hands of one batch must share a memory
    shape (the images' aspect ratios differ). "bucket" draws a shape with probability
    proportional to its hand count, then bs hands of that shape: every batch is full and every
    hand is equally likely. "draw" (runs 1-12) draws bs hands at random and keeps those of
    the shape most of them have: with the generator's five aspect ratios a batch of 16 keeps ~5,
    and hands of the rarer shapes are trained on less often."""

    MODES = ("bucket", "draw")

    def __init__(self, mem, inst, mode="bucket"):
        if mode not in self.MODES:
            raise ValueError(f"hand sampler must be one of {', '.join(self.MODES)}, got {mode!r}")
        self.mode, self.n = mode, len(inst)
        self.buckets = ShapeBuckets(mem[it["mem"]][1] for it in inst)

    def __call__(self, bs, rng):
        if self.mode == "draw":
            return [rng.randrange(self.n) for _ in range(bs)]
        return self.buckets.draw(bs, rng)


def train_hand(model, mem, inst, steps, bs, lr, ckpt, start=0, opt_state=None, log_every=10,
               ckpt_every=100, rng=None, minutes=None, elapsed=0.0, cam=0.0, sampler="bucket",
               pa=0.0, options=None):
    hd = model.hand_decoder
    hd.train()
    for p in model.detector.parameters():
        p.requires_grad_(False)
    opt = torch.optim.AdamW(hd.parameters(), lr=lr, weight_decay=1e-4)
    if opt_state:
        load_optimizer(opt, opt_state, ckpt, "hand")
    l3 = loss_3d_from(model.cfg)
    prior = model.cfg["hand"]["scale_prior_m"]
    budget = Budget(steps, minutes, elapsed, start)
    step = start
    draw = HandSampler(mem, inst, sampler)
    params = list(hd.parameters())
    run = StageRun("hand", "hands", model, opt, lr, budget, ckpt, ckpt_every, log_every, rng, options)
    while run.going(step):
        b = hand_batch(mem, inst, draw(bs, rng))
        outs = hd(b["q"], b["ref"], b["mem"], b["shapes"])
        require_finite_outputs("hand", step, {"2D joints": outs[-1]["j2d"],
                                              "3D joints": outs[-1]["j3d"]}, ckpt)
        run.save_if_due(step)
        loss, terms = hand_loss(outs, b["uv_n"], b["xyz"], b["K"], b["size"], b["area"], prior, l3,
                                cam, pa)
        step = run.update(step, loss, params, 1.0, b["q"].shape[0], terms)
    return run.hist


def config_from_args(cfg, args):
    """The named configuration with the command line's overrides applied (a fresh run only: a
    resumed run keeps its checkpoint's configuration)."""
    if args.scale_token:
        cfg["hand"]["scale_token"] = args.scale_token
    if args.scale_prior is not None:
        cfg["hand"]["scale_prior_m"] = args.scale_prior
    if args.long_edge:
        cfg["input"]["long_edge"] = args.long_edge
    if args.out_indices:
        try:
            idx = [int(v) for v in args.out_indices.split(",")]
        except ValueError:
            raise ValueError(f"--out-indices: expected comma-separated stage indices, got "
                             f"{args.out_indices!r}") from None
        cfg["backbone"]["out_indices"] = idx
        cfg["num_feature_levels"] = len(idx) + 1
    return validate_config(cfg)


def augment_from_args(args):
    """The detector stage's Augment from --flip and --zoom (None when both are off). ref.py's
    argparse types have read and range-checked them: --zoom is a (LO, HI) pair or None."""
    try:
        aug = Augment(args.flip, args.zoom or (1.0, 1.0))
    except ValueError as e:
        raise RefusedInput(f"--flip/--zoom: {e}") from None
    return aug if aug.active() else None


def init_weights(model, weights):
    """--init-from's weights for `model`: the source's training-only heads (aux_*, kept in a
    --heatmap run's checkpoint, never exported) are dropped, and those `model` has (this run's
    --heatmap) taken from the source where it has them, else left as initialised."""
    own = {k: v for k, v in weights.items() if not k.startswith("aux_")}
    for k, v in model.state_dict().items():
        if k.startswith("aux_"):
            own[k] = weights.get(k, v)
    return own


def load_source(path):
    """The model a run starts from (--init-from, --init-detector): a training checkpoint or a
    model file (SPEC 8), as {"cfg", "model"} with the training module's parameter names. A model
    file holds what the engine runs (F32 or F16 tensors, no optimizer), so a shipped model can be
    trained further."""
    if not os.path.isfile(path):  # said apart: /dev/zero or a directory read "no such file"
        if not os.path.lexists(path):
            raise RefusedInput(f"{path}: no such file")
        if os.path.isdir(path):
            raise RefusedInput(f"{path}: is a directory, not a training checkpoint or model file")
        if not os.path.exists(path):
            raise RefusedInput(f"{path}: a broken symbolic link")
        raise RefusedInput(f"{path}: not a regular file (a device or a pipe), not a training checkpoint or "
                           "model file")
    from .model_io import ModelFileError, check_finite, load_model
    with open(path, "rb") as fh:
        head = fh.read(8)
    if path.endswith(".safetensors") or (len(head) == 8 and head[:2] != b"PK"):
        try:
            model = load_model(path)
        except ModelFileError as e:
            raise RefusedInput(str(e)) from None
        # load_model has cast an F16 file's tensors to the parameters' own dtypes
        return {"cfg": copy.deepcopy(model.cfg), "model": dict(model.state_dict())}
    state = load_checkpoint(path)
    # A weight that is not finite is refused by name, as a model file's is (and export refuses
    # to write it): a run from it stopped once the data had loaded, blaming diverged weights or
    # an untrained detector.
    for name, t in state["model"].items():
        if isinstance(t, torch.Tensor) and t.is_floating_point():
            try:
                check_finite(path, name, t)
            except ModelFileError as e:
                raise RefusedInput(str(e)) from None
    return state


# ref.py train's options as a checkpoint keeps them (run_options) and a resumed run must repeat
# them: those of the model, the data and stage 1's schedule always; stage 2's (HAND_OPTIONS)
# once stage 2 has taken a step, as they take effect only then. FREE_OPTIONS may differ: they
# change neither the weights nor the schedule (--box-threshold is inference's alone), and
# --data is a path, which a moved dataset changes (a note says so).
RUN_OPTIONS = ("config", "scale_token", "scale_prior", "long_edge", "out_indices", "init_detector",
               "init_from", "init_stage", "seed", "limit", "det_steps", "det_minutes", "batch", "lr",
               "joint", "heatmap", "cam_loss", "pa_loss", "flip", "zoom")
HAND_OPTIONS = ("hand_steps", "hand_minutes", "hand_batch", "hand_lr", "hand_sampler",
                "hand_cache_images")
FREE_OPTIONS = ("data", "out", "threads", "box_threshold", "export", "fp16")
PATH_OPTIONS = ("data", "init_detector", "init_from")


def run_options(args):
    """The options a checkpoint keeps of its run: RUN_OPTIONS, HAND_OPTIONS and --data, paths
    made absolute (a resume from another folder gives the same run)."""
    opts = {}
    for name in (*RUN_OPTIONS, *HAND_OPTIONS, "data"):
        v = getattr(args, name)
        if name == "config" and v is None and not (args.init_from or args.init_detector):
            v = DEFAULT_CONFIG  # the one used: a run given --config small is the same run
        elif name in PATH_OPTIONS and v is not None:
            v = os.path.abspath(v)
        elif name == "zoom" and v is not None:
            v = tuple(v)
        opts[name] = v
    return opts


def option_text(name, value):
    """An option as the command line gives it: "--lr 0.0001", "no --init-from"."""
    flag = "--" + name.replace("_", "-")
    if value is None:
        return f"no {flag}"
    num = lambda v: (f"{v:g}" if float(f"{v:g}") == v else repr(v)) if isinstance(v, float) else str(v)
    return f"{flag} {','.join(num(v) for v in value) if isinstance(value, (tuple, list)) else num(value)}"


def check_resumed_options(ckpt, state, args):
    """A resumed run goes on with the options it was started with: each that this command
    gives otherwise is refused, all of them named with both values (they changed the model,
    or the schedule mid-way, or ended in torch's optimizer error after the data had loaded).
    A checkpoint of an older ref.py keeps none: only its heatmap head tells an option."""
    stored = state.get("options")
    if stored is None:
        heat = any(k.startswith("aux_") for k in state["model"])
        if heat != (args.heatmap > 0):
            was = ("--heatmap (its checkpoint holds the heatmap head)" if heat else
                   "no --heatmap (its checkpoint holds no heatmap head)")
            raise RefusedInput(f"{ckpt} was started with {was}; this command gives "
                               f"{option_text('heatmap', args.heatmap)}: resume with the options the run "
                               "was started with, or use a new --out")
        print(f"note: {ckpt} keeps no record of its run's options (an older ref.py wrote it): "
              "this command's are taken for them", file=sys.stderr)
        return
    given = run_options(args)
    names = list(RUN_OPTIONS)
    if state["stage"] == "hand" and state["step"] > 0:
        names += HAND_OPTIONS
    if any(stored.get(n) or given[n] for n in ("init_from", "init_detector")):
        # a run from a source takes its configuration, not --config's: an older ref.py recorded
        # --config's default there (or the one given, unused); a source given or left out is
        # named itself
        names.remove("config")
    differ = [n for n in names if n in stored and stored[n] != given[n]]
    if differ:
        raise RefusedInput(f"{ckpt} was started with {', '.join(option_text(n, stored[n]) for n in differ)}; "
                           f"this command gives {', '.join(option_text(n, given[n]) for n in differ)}: "
                           "resume with the options the run was started with, or use a new --out")
    if stored.get("data") not in (None, given["data"]):
        print(f"note: {ckpt} was started with --data {stored['data']}; this command gives --data "
              f"{args.data}, taken for the same dataset (moved)", file=sys.stderr)


def fresh_config(args, src):
    """A fresh run's configuration: a reused detector brings its own (input size, levels), and
    the command line's overrides apply on top of it."""
    try:
        return config_from_args(copy.deepcopy(src["cfg"]) if src else get_config(args.config or DEFAULT_CONFIG),
                                args)
    except ValueError as e:
        raise RefusedInput(str(e)) from None


def check_detector_trains_at(cfg):
    """The extra level (a stride-2 convolution of the coarsest one) is one pixel up to twice the
    coarsest stride: a batch of one image then gives its GroupNorm one value per group, which
    torch refuses in training ("Expected more than 1 value per channel when training"), a step
    into stage 1. Stage 2 runs the detector frozen, and the engine and inference take it."""
    bb, long_edge = cfg["backbone"], cfg["input"]["long_edge"]
    one_pixel = 2 * (bb["patch_size"] << max(bb["out_indices"]))
    if long_edge <= one_pixel:
        raise RefusedInput(f"an input of {long_edge} px (--long-edge) is too small to train this configuration's "
                           f"detector: its extra level is one pixel at {one_pixel} px and below, where GroupNorm "
                           f"has one value; train at {one_pixel + 1} px or more")


def lock_run_dir(out):
    """An exclusive lock on OUT/.lock for as long as the returned file is open: a second run
    given the same --out (a resume typed in another terminal) would overwrite the first's
    last.pt step by step, each resuming from the other's checkpoints. It is refused by name."""
    import fcntl
    make_out_dir(out)
    fh = open(os.path.join(out, ".lock"), "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        who = fh.read().strip() or "another process"
        fh.close()
        raise SystemExit(f"error: {out} is in use by another ref.py train ({who}): two runs in one --out "
                         f"would overwrite each other's last.pt; wait for it, or give another --out") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"pid {os.getpid()}\n")
    fh.flush()
    return fh


def run(args):
    """One `ref.py train` run. Ctrl-C or SIGTERM stops it at the end of a step, with a
    checkpoint there (StopRequest)."""
    if threading.current_thread() is not threading.main_thread():  # signals reach only it
        return _run(args)
    STOP.in_steps, STOP.requested, STOP.signum = False, None, 0
    previous = {s: signal.signal(s, STOP) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _run(args)
    finally:
        STOP.in_steps = False
        for s, handler in previous.items():
            signal.signal(s, handler)


def _run(args):
    from .model import ScaleHP
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    aug = augment_from_args(args)  # before the data load, so a bad value fails at once
    if args.export:
        check_export_path(args.export, args.out)
    rng = random.Random(args.seed)
    # What a fresh run can be refused for is checked before --out is made: a mistyped --data,
    # --init-from or --out-indices leaves no empty run folder behind.
    check_dataset(args.data)
    if args.init_detector and args.init_from:
        raise RefusedInput("--init-detector and --init-from are exclusive")
    if args.init_stage is not None and not (args.init_detector or args.init_from):
        raise RefusedInput("--init-stage goes with --init-detector or --init-from")
    init_stage = args.init_stage or (1 if args.init_from else 2)
    init = args.init_detector or args.init_from
    if args.config is not None and init:  # it was ignored, and recorded as the run's
        flag = "--init-from" if args.init_from else "--init-detector"
        raise RefusedInput(f"--config {args.config} does not apply with {flag}: the run takes the configuration "
                           f"of {init}; leave --config out")
    ckpt = os.path.join(args.out, "last.pt")
    src = cfg = None
    if not os.path.lexists(ckpt):
        src = load_source(init) if init else None
        cfg = fresh_config(args, src)
        if (not init or init_stage == 1) and args.det_steps > 0:  # stage 1 trains
            check_detector_trains_at(cfg)
    lock = lock_run_dir(args.out)  # noqa: F841 - held until the run returns
    # where the run resumes from: save_ckpt writes it whole, but it may have been damaged or
    # copied in since (or written by another run between the check above and the lock)
    afresh = "; it is where this run would resume from: remove it, or give another --out"
    state = load_checkpoint(ckpt, CHECKPOINT_KEYS, afresh) if os.path.exists(ckpt) else None
    if state:  # before the data load: a run of other options is said at once
        check_resumed_options(ckpt, state, args)
    options = run_options(args)
    if state:
        src, cfg = None, state["cfg"]
    elif cfg is None:  # a broken link in place of last.pt, removed since
        src = load_source(init) if init else None
        cfg = fresh_config(args, src)
    if args.box_threshold is not None:
        # inference only, so it may change on a resumed run too
        cfg["box_threshold"] = args.box_threshold
    model = ScaleHP(cfg)
    if args.heatmap > 0:
        attach_heatmap_head(model)
    stage, step = "det", 0
    if state:
        # not fitting: the run was started with other options (--heatmap), or the file was changed
        load_weights(model, state["model"], ckpt, "this run's model",
                     f"{afresh}; or resume with the options the run was started with")
        stage, step = state["stage"], state["step"]
        log(f"resuming from {ckpt}: stage {stage} step {step}")
    if src and args.init_from:
        # the whole model, trained further from the chosen stage with a fresh optimizer and
        # schedule
        load_weights(model, init_weights(model, src["model"]), args.init_from,
                     "the model of its own configuration")
        stage = "det" if init_stage == 1 else "hand"
        log(f"model initialised from {args.init_from} (training from stage {init_stage})")
    elif src:
        det_only = {k[len("detector."):]: v for k, v in src["model"].items() if k.startswith("detector.")}
        load_weights(model.detector, det_only, args.init_detector, "the detector of its own configuration")
        stage, step = ("det" if init_stage == 1 else "hand"), 0
        log(f"detector initialised from {args.init_detector} (training from stage {init_stage})")
    t_load = time.time()
    with out_of_memory_names(f"loading {args.data}", "--limit (images held in memory)", ckpt):
        data = Prepared(args.data, cfg["input"]["long_edge"], args.limit)
    log(f"loaded {len(data.items)} images from {args.data} in {time.time() - t_load:.0f} s")
    opt_state = state["opt"] if state else None
    elapsed = state["extra"].get("elapsed", 0.0) if state else 0.0
    if state:
        restore_random_state(rng, state["extra"].get("random"))
    det_done = stage != "det" or Budget(args.det_steps, args.det_minutes, elapsed).progress(step) >= 1
    hand_runs = (Budget(args.hand_steps, args.hand_minutes, elapsed).progress(step) < 1 if stage == "hand"
                 else Budget(args.hand_steps, args.hand_minutes).progress(0) < 1)
    cached = len(data.items) if args.hand_cache_images is None else min(args.hand_cache_images, len(data.items))
    if hand_runs and not any(data.items[i]["targets"] for i in range(cached)):
        # said after stage 1 it cost the whole stage: the ground truth alone tells
        raise RefusedInput(no_stage2_hands(args.data, f"its {cached} image{'s' * (cached != 1)}",
                                           NO_HANDS_LISTED))
    if not det_done:
        with out_of_memory_names(f"stage det with --batch {args.batch}", "--batch", ckpt):
            train_detector(model, data, args.det_steps, args.batch, args.lr, ckpt, step, opt_state,
                           rng=rng, minutes=args.det_minutes, elapsed=elapsed, joint=args.joint,
                           heatmap=args.heatmap, aug=aug, cam=args.cam_loss, pa=args.pa_loss,
                           options=options)
    if stage == "det":
        stage, step, opt_state, elapsed = "hand", 0, None, 0.0
        if ckpt:
            save_ckpt(ckpt, model, None, "hand", 0, {"elapsed": 0.0, "random": random_state(rng)}, options)
    if Budget(args.hand_steps, args.hand_minutes, elapsed).progress(step) < 1:
        t_c = time.time()
        with out_of_memory_names("the hand cache", "--hand-cache-images (images cached for stage 2)", ckpt):
            mem, inst = build_hand_cache(model, data, limit=args.hand_cache_images,
                                         progress_every=500, release=True)
        gt = sum(len(data.items[i]["targets"]) for i in range(len(mem)))
        log(f"hand cache: {len(inst)} hands from {len(mem)} images in {time.time() - t_c:.0f} s")
        if not inst:
            why = (NO_HANDS_LISTED if gt == 0 else
                   f"no detector query overlaps any of the {gt} ground-truth hand{'s' * (gt != 1)} in them by IoU 0.1: the "
                   f"detector is not trained enough (more --det-steps, or --init-detector a trained one)")
            raise RefusedInput(no_stage2_hands(args.data, f"the detector's memory of {len(mem)} images", why))
        with out_of_memory_names(f"stage hand with --hand-batch {args.hand_batch}", "--hand-batch", ckpt):
            train_hand(model, mem, inst, args.hand_steps, args.hand_batch, args.hand_lr, ckpt, step,
                       opt_state, rng=rng, minutes=args.hand_minutes, elapsed=elapsed, cam=args.cam_loss,
                       sampler=args.hand_sampler, pa=args.pa_loss, options=options)
    if args.export:
        from .model_io import export_model
        model.eval()
        try:
            export_model(model, args.export, fp16=args.fp16)
        except (OSError, MemoryError, RuntimeError) as e:  # the run is not lost: its checkpoint holds the model
            if not isinstance(e, OSError) and not is_out_of_memory(e):
                raise
            why = os_error_text(e) if isinstance(e, OSError) else "out of memory"
            raise SystemExit(f"error: --export: {why}; the trained model is in "
                             f"{ckpt}: `ref.py export --checkpoint {ckpt} --out FILE` writes it") from None
        log(f"exported {args.export}")
    return model


NO_HANDS_LISTED = "none of their images lists a ground-truth hand (does hands.json list any?)"


def no_stage2_hands(data, where, why):
    """The refusal of a stage 2 without a hand to train on: where, and why there is none."""
    holds = "holds" if where.startswith("the ") else "hold"
    return f"{data}: {where} {holds} no training hand for stage 2: {why}; --hand-steps 0 skips stage 2"


def same_path(a, b):
    """Whether a and b name one file, or would once made: os.path.samefile where both exist (a
    hard link, another spelling), their resolved paths otherwise."""
    try:
        if os.path.exists(a) and os.path.exists(b):
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def refuse_replacing_checkpoint(path, flag, ckpt=None):
    """A model file written to `path` must not replace a training checkpoint: `ckpt` (the one
    exported, or the run's own), or any other the file already is (torch.save's zip)."""
    if ckpt is not None and same_path(path, ckpt):
        raise RefusedInput(f"{flag} {path}: is the training checkpoint {ckpt}, which the model file "
                           "would replace: give another file")
    if os.path.basename(path) == ".lock" and os.path.isfile(os.path.join(os.path.dirname(path), "last.pt")):
        # replaced by a rename, the lock a running run holds would be on a file no other run sees
        raise RefusedInput(f"{flag} {path}: is a training run's lock file: give another file")
    if not os.path.isfile(path):  # not there, or a pipe or device, which holds no checkpoint
        return
    if is_training_checkpoint(path):
        raise RefusedInput(f"{flag} {path}: is a training checkpoint, which the model file would "
                           "replace: give another file")


def is_training_checkpoint(path):
    """Whether the file is what torch.save writes: a zip archive holding a data.pkl (any other
    zip, an .npz or an archive, is not one)."""
    import zipfile
    try:
        with zipfile.ZipFile(path) as z:
            return any(n == "data.pkl" or n.endswith("/data.pkl") for n in z.namelist())
    except (OSError, zipfile.BadZipFile, ValueError):  # not readable, or not a zip
        return False


def check_export_path(path, out):
    """--export's file must be writable where it is named: checked before a run of hours rather
    than after it. Its folder may be the run's --out, which the run makes. It must not be a
    file the run keeps there (its checkpoint, its lock) or another training checkpoint."""
    if same_path(path, os.path.join(out, ".lock")):
        raise RefusedInput(f"--export {path}: is the run's lock file: give another file")
    refuse_replacing_checkpoint(path, "--export", os.path.join(out, "last.pt"))
    d = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise RefusedInput(f"--export {path}: is a directory (name the model file)")
    if d == os.path.abspath(out) and not os.path.exists(d):
        return  # made with the run folder; a folder that cannot be made is refused as --out
    if not os.path.isdir(d):
        raise RefusedInput(f"--export {path}: no directory {d}")
    if not os.access(d, os.W_OK) or (os.path.exists(path) and not os.access(path, os.W_OK)):
        raise RefusedInput(f"--export {path}: cannot be written (permission denied)")
