"""Dataset reading: the FreiHAND layout (rgb/%08d.jpg, K.json, xyz.json) plus the project's
hands.json (per image a list of hands with xyz, uv, box, scale, side, visible)."""
import json
import math
import os
import stat

import numpy as np
import torch

from .files import KeyTwice, read_file_bytes, unique_keys
from .preprocess import load_rgb, preprocess
from .solver import imr_scale


def _load_json(path):
    """A dataset's JSON file, UTF-8 with or without the byte-order mark an editor on Windows
    writes (nlohmann::json, the engine's reader, skips it too). NaN and Infinity, which
    Python's json reads, are refused as the engine refuses them (non_json_number), and so is
    a number too large for a double (1e999), which it reads as inf, and an object that gives a
    key twice, whose last value both parsers keep without a word (engine/json_parse.h)."""
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a directory, expected a JSON file")
    raw = read_file_bytes(path, "JSON file")  # bounded: an endless stream was read until memory ran out
    if not raw:
        raise ValueError(f"{path}: the JSON file is empty")

    def refuse_constant(_):
        raise ValueError(f"{path}: malformed JSON: {non_json_number(raw)}")

    def finite(text):  # 1e999, which Python's json reads as inf; nlohmann's words
        v = float(text)
        if math.isinf(v):
            raise ValueError(f"{path}: malformed JSON: number overflow parsing '{text}'")
        return v

    def number(text):  # an integer as nlohmann reads one: beyond 64 bits a double, or overflow
        v = int(text) if len(text) <= 20 else None  # int() refuses 4300 digits and more
        return v if v is not None and -2**63 <= v < 2**64 else finite(text)

    try:
        return json.loads(raw.decode("utf-8-sig"), parse_constant=refuse_constant, parse_float=finite,
                          parse_int=number, object_pairs_hook=unique_keys)
    except KeyTwice as e:
        raise ValueError(f"{path}: {e}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: malformed JSON ({e})") from None
    except RecursionError:  # Python's parser recurses; the engine's does not
        raise ValueError(f"{path}: malformed JSON (nested too deeply to read)") from None


def non_json_number(raw):
    """The first NaN, Infinity or -Infinity outside a string of the bytes raw, with its line and
    column (of bytes, from 1), or "": JSON has no such numbers, but json.dump writes them for
    floats that are not finite. engine/hand_json.cpp's non_json_number, rule for rule."""
    in_string, i = False, 0
    while i < len(raw):
        c = raw[i:i + 1]
        if in_string:
            if c == b"\\":
                i += 1
            elif c == b'"':
                in_string = False
        elif c == b'"':
            in_string = True
        else:
            for word in (b"-Infinity", b"Infinity", b"NaN"):
                if raw.startswith(word, i):
                    line = raw.count(b"\n", 0, i) + 1
                    column = i - (raw.rfind(b"\n", 0, i) + 1) + 1
                    return (f"{word.decode()} at line {line}, column {column} is not a JSON number "
                            "(json.dump writes it for a float that is not finite)")
        i += 1
    return ""


def check_data_dir(d):
    """A dataset directory that is not one, or cannot be listed, said so first (as scalehp
    eval says it), rather than as "no K.json"."""
    if not os.path.exists(d):
        raise ValueError(f"{d}: no such directory")
    if not os.path.isdir(d):
        raise ValueError(f"{d}: not a directory (a dataset is a folder)")
    try:
        os.listdir(d)
    except OSError as e:
        raise ValueError(f"{d}: cannot read the directory: {e.strerror}") from None


def annotation_file(d, what):
    """The dataset's `what` file ("K" or "xyz"): in d, what.json, training_what.json or
    evaluation_what.json; else, for a split folder of a FreiHAND download (FreiHAND_pub_v2/
    evaluation), the parent's evaluation_what.json. None if there is none (the engine's rule,
    tools/scalehp/eval_model.cpp)."""
    for n in (f"{what}.json", f"training_{what}.json", f"evaluation_{what}.json"):
        p = os.path.join(d, n)
        if os.path.exists(p):
            return p
    full = os.path.abspath(d)  # `--data .` inside the split folder had no name to look for
    split = os.path.basename(full)
    p = os.path.join(os.path.dirname(full), f"{split}_{what}.json")
    return p if split and os.path.exists(p) else None


def refuse_freihand_root(d):
    """A FreiHAND download's root holds its splits' annotations but their images in
    training/rgb and evaluation/rgb: say which folder to pass instead of failing on rgb/."""
    if os.path.isdir(os.path.join(d, "rgb")):
        return
    splits = [s for s in ("evaluation", "training") if os.path.isdir(os.path.join(d, s, "rgb"))]
    if splits:
        raise ValueError(f"{d}: a FreiHAND download, whose images are in "
                         f"{' and '.join(s + '/rgb' for s in splits)}: pass "
                         f"{' or '.join(os.path.join(d, s) for s in splits)}")


def _check_pinhole(M, at):
    """A dataset's K as the engine reads it (engine/hand_json.cpp intrinsics), with its words,
    so that both tools refuse a bad entry on reading the file, not at its image."""
    fx, fy = M[0, 0], M[1, 1]
    if not (fx > 0 and fy > 0):
        raise ValueError(f"{at}: focal lengths must be positive (fx = {fx:.6f}, fy = {fy:.6f})")
    tol = 1e-9 * max(fx, fy)
    if abs(M[0, 1]) > tol or abs(M[1, 0]) > tol or M[2, 0] != 0 or M[2, 1] != 0 or M[2, 2] != 1:
        raise ValueError(f"{at}: expected a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew, last row 0 0 1)")


def _kind(v):
    """The name nlohmann::json's type_name() gives a JSON value, for messages worded as the
    engine's (engine/hand_json.cpp)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    return {dict: "object", list: "array", str: "string"}.get(type(v), "number")


def _list(v, at):
    """v if it is a JSON list, else the engine's "expected a list, got KIND"."""
    if not isinstance(v, list):
        raise ValueError(f"{at}: expected a list, got {_kind(v)}")
    return v


def _array(v, shape, at):
    """v as a float64 array of the given shape ((n,) or (rows, columns)) of JSON numbers, or a
    ValueError naming at and the element, element by element as the engine reads it
    (engine/hand_json.cpp vector and matrix, in their words): a number written as a string,
    or true, is refused, not converted."""
    what = f"rows of {shape[1]} numbers" if len(shape) > 1 else "numbers"
    if not isinstance(v, list):
        raise ValueError(f"{at}: expected {shape[0]} {what}, got {_kind(v)}")
    if len(v) != shape[0]:
        raise ValueError(f"{at}: expected {shape[0]} {what}, got {len(v)}")
    if len(shape) > 1:
        return np.stack([_array(row, shape[1:], f"{at}[{r}]") for r, row in enumerate(v)])
    for c, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ValueError(f"{at}[{c}]: expected a number, got {_kind(x)}")
    a = np.asarray(v, dtype=np.float64)
    if not np.isfinite(a).all():  # JSON's numbers are finite once read (_load_json)
        raise ValueError(f"{at}[{int(np.argmin(np.isfinite(a)))}]: number is not finite")
    return a


# No image is this many pixels wide: a pixel coordinate (a box corner, a 2D joint) beyond it is
# refused, where 1e300 made a box's area inf and its IoU NaN (a miss), and a 2D error inf.
# engine/hand_json.h kMaxPixelCoordinate.
MAX_PIXEL_COORDINATE = 1e7


def _check_pixels(a, at):
    """The first element of a (a [21, 2] or [4] array) beyond MAX_PIXEL_COORDINATE, refused in
    the engine's json_io::check_pixels words."""
    far = np.abs(a) > MAX_PIXEL_COORDINATE
    if far.any():
        idx = np.unravel_index(int(np.argmax(far.ravel())), a.shape)
        raise ValueError(f"{at}{''.join(f'[{i}]' for i in idx)}: {a[idx]:g} px is beyond any image "
                         "(a pixel coordinate is within 1e+07 of 0)")


# No hand's IMR bones average more than this many metres (a person's, about 0.03): joints beyond it
# are in another unit, most often millimetres. engine/metrics.h kMaxHandScale. Nor less than
# MIN_HAND_SCALE (kMinHandScale): such joints all but coincide, and the unit-scale joints divide by it.
MAX_HAND_SCALE = 1.0
MIN_HAND_SCALE = 1e-3


def _check_xyz(v, at):
    """A ground-truth hand's 21 joints; one at z <= 0 cannot be in the camera frame (a file in
    another frame, or with flipped axes), one whose IMR bones average more than MAX_HAND_SCALE
    is in another unit, and one below MIN_HAND_SCALE has joints that all but coincide: metrics
    against any of them would mean nothing. The engine's
    check_gt_joints (tools/scalehp/eval_model.cpp)."""
    xyz = _array(v, (21, 3), at)
    if (xyz[:, 2] <= 0).any():
        j = int(np.argmax(xyz[:, 2] <= 0))
        raise ValueError(f"{at}[{j}]: z = {xyz[j, 2]:g} m puts a ground-truth joint behind the "
                         "camera (joints are metres in the camera frame)")
    s = float(imr_scale(torch.from_numpy(xyz)))
    if s > MAX_HAND_SCALE:
        raise ValueError(f"{at}: a hand whose IMR bones average {s:.3g} m is no hand: joints are metres in the "
                         "camera frame (millimetres?)")
    if not s >= MIN_HAND_SCALE:
        raise ValueError(f"{at}: a hand whose IMR bones average {s:.3g} m is no hand: its joints all but coincide")


def _check_hand(h, at):
    """One hands.json entry: an object with xyz [21, 3], uv [21, 2] and box [4]."""
    if not isinstance(h, dict):
        raise ValueError(f"{at}: expected an object")
    if h.get("visible", True) is False:  # not read (sample() leaves it out), as in scalehp eval
        return
    for key in ("xyz", "uv", "box"):
        if key not in h:
            raise ValueError(f"{at}: missing '{key}'")
    _check_xyz(h["xyz"], f"{at}.xyz")
    _check_pixels(_array(h["uv"], (21, 2), f"{at}.uv"), f"{at}.uv")
    x0, y0, x1, y1 = box = _array(h["box"], (4,), f"{at}.box")
    _check_pixels(box, f"{at}.box")
    if not (x1 > x0 and y1 > y0):  # scalehp eval's words: IoU 0 made such a hand a miss
        raise ValueError(f"{at}.box: must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0 (a hand covers pixels)")


def _refuse_special_file(path):
    """A dataset's image that is a FIFO, a socket or a device is refused: reading it would wait
    for a writer that may never come (a FIFO), or read forever (/dev/zero). infer reads one a
    user names; a dataset's images are files. tools/scalehp/eval_model.cpp's refuse_special_file."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return  # the reader says why
    kind = ("a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else
            "a device" if stat.S_ISBLK(mode) or stat.S_ISCHR(mode) else None)
    if kind:
        raise ValueError(f"{path}: {kind}, not an image file (a dataset's images are files)")


def project_np(K, xyz):
    K = np.asarray(K, dtype=np.float64)
    xyz = np.asarray(xyz, dtype=np.float64)
    return np.stack([K[0, 0] * xyz[:, 0] / xyz[:, 2] + K[0, 2],
                     K[1, 1] * xyz[:, 1] / xyz[:, 2] + K[1, 2]], -1)


def check_dataset(root):
    """The K file of the dataset directory root; ValueError where root is not a dataset's
    directory (not one, a FreiHAND download's root, no K file), before anything is read."""
    check_data_dir(root)
    refuse_freihand_root(root)
    kp = annotation_file(root, "K")
    if kp is None:
        # generate.py writes K.json last, and keeps partial.jsonl until it has (docs/SYNTH.md)
        if os.path.isfile(os.path.join(root, "partial.jsonl")):
            raise ValueError(f"{root}: no K.json: generate.py was stopped while it wrote this "
                             "dataset (its partial.jsonl is there); the same generate.py "
                             "command finishes it")
        raise ValueError(f"{root}: no K.json")
    return kp


class HandDataset:
    """Lists samples: image path, K (3x3), hands (list of dict xyz [21,3], uv [21,2], box)."""

    def __init__(self, root, limit=None, purpose="read"):
        """The first limit images of the dataset at root (all without a limit); a dataset
        without images is refused, the message naming what they were for (purpose)."""
        self.root = root
        kp = self.K_path = check_dataset(root)
        # Every entry is read and checked, whatever the limit, as scalehp eval reads them.
        self.K = _list(_load_json(kp), kp)
        for i, K in enumerate(self.K):
            _check_pinhole(_array(K, (3, 3), f"{kp}: [{i}]"), f"{kp}: [{i}]")
        hp = os.path.join(root, "hands.json")
        self.hands_path = None  # where the boxes come from, when a file gives them
        if os.path.exists(hp):
            self.hands_path = hp
            self.hands = _load_json(hp)
            if not isinstance(self.hands, list):
                raise ValueError(f"{hp}: expected a list (one entry per image)")
            for i, hands in enumerate(self.hands):
                if not isinstance(hands, list):
                    raise ValueError(f"{hp}: [{i}]: expected a list of hands")
                for k, h in enumerate(hands):
                    _check_hand(h, f"{hp}: [{i}][{k}]")
        else:
            xp = annotation_file(root, "xyz")
            if xp is None:
                raise ValueError(f"{root}: neither hands.json nor xyz.json")
            xyz = _list(_load_json(xp), xp)
            for i, x in enumerate(xyz):
                if x is None:  # engine/hand_json.cpp load_xyz_list, in its words
                    raise ValueError(f"{xp}: [{i}]: null, an image without a hand: this list holds one hand per "
                                     "sample (a synthetic dataset's xyz.json has null where its hands.json has no "
                                     "hand, and eval --data DIR reads hands.json)")
                _array(x, (21, 3), f"{xp}: [{i}]")
            for i, x in enumerate(xyz[:len(self.K)]):
                _check_xyz(x, f"{xp}: [{i}]")
            if len(xyz) != len(self.K):
                raise ValueError(f"{xp}: {len(xyz)} poses but {len(self.K)} intrinsics")
            self.hands = []
            for K, x in zip(self.K, xyz):
                uv = project_np(K, x)
                lo, hi = uv.min(0), uv.max(0)
                m = 0.15 * (hi - lo).max()
                self.hands.append([{"xyz": x, "uv": uv.tolist(),
                                    "box": [lo[0] - m, lo[1] - m, hi[0] + m, hi[1] + m]}])
        if len(self.hands) != len(self.K):
            raise ValueError(f"{root}: {len(self.K)} intrinsics but {len(self.hands)} annotations")
        self.n = len(self.K) if limit is None else min(limit, len(self.K))
        if self.n == 0:
            raise ValueError(f"{root}: no images to {purpose} (its K.json lists none)")
        self._check_images()

    def _check_images(self):
        """Each image can be opened, before the first is read: one missing near the end of
        FreiHAND's 32560 was found after all those before it. scalehp eval's check_images_open,
        in its words."""
        for i in range(self.n):
            path = self.image_path(i)
            _refuse_special_file(path)  # first: opening a FIFO waits for a writer
            if os.path.isdir(path):
                raise ValueError(f"{path}: is a directory, not an image file")
            try:
                os.close(os.open(path, os.O_RDONLY))
            except OSError as e:
                raise ValueError(f"{path}: cannot open the image file: {e.strerror}") from None

    def __len__(self):
        return self.n

    def image_path(self, i):
        return os.path.join(self.root, "rgb", f"{i:08d}.jpg")

    def sample(self, i):
        _refuse_special_file(self.image_path(i))
        rgb = load_rgb(self.image_path(i))
        h_img, w_img = rgb.shape[:2]
        hands = []
        for k, h in enumerate(self.hands[i]):
            if h.get("visible", True) is False:
                continue
            x0, y0, x1, y1 = box = np.asarray(h["box"], dtype=np.float64)
            if self.hands_path and not (x0 < w_img - 0.5 and x1 > -0.5 and y0 < h_img - 0.5 and y1 > -0.5):
                # scalehp eval's words: no detector finds such a hand
                raise ValueError(f"{self.hands_path}: [{i}][{k}].box: lies wholly outside its "
                                 f"{w_img}x{h_img} image")
            hands.append({"xyz": np.asarray(h["xyz"], dtype=np.float64),
                          "uv": np.asarray(h["uv"], dtype=np.float64), "box": box})
        return {"rgb": rgb, "K": np.asarray(self.K[i], dtype=np.float64), "hands": hands}


def prepare_sample(s, long_edge):
    """Network input and normalized targets of one sample."""
    h, w = s["rgb"].shape[:2]
    x, _ = preprocess(s["rgb"], long_edge)
    tg = []
    for hd in s["hands"]:
        b = hd["box"]
        x0, y0, x1, y1 = (b[0] + 0.5) / w, (b[1] + 0.5) / h, (b[2] + 0.5) / w, (b[3] + 0.5) / h
        x0, x1 = np.clip([x0, x1], 0, 1)
        y0, y1 = np.clip([y0, y1], 0, 1)
        if x1 - x0 < 1e-3 or y1 - y0 < 1e-3:
            continue
        tg.append({"box": np.array([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0]),
                   "uv_n": (hd["uv"] + 0.5) / np.array([w, h]),
                   "xyz": hd["xyz"]})
    return {"x": x, "K": s["K"], "size": (w, h), "targets": tg}
