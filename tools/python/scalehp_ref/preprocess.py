"""Preprocessing of SPEC section 2."""
import math

import cv2
import numpy as np
import torch

MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def load_rgb(path):
    """RGB uint8 [H,W,3]. Refuses what the engine refuses (docs/DECISIONS.md): an empty file and
    a JPEG without its end-of-image marker, which OpenCV would fill with grey and only warn."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise ValueError(f"cannot read image '{path}': {e.strerror}") from None
    if not data:
        raise ValueError(f"{path}: the image file is empty")
    if data[:3] == b"\xff\xd8\xff" and b"\xff\xd9" not in data[-4096:]:
        raise ValueError(f"{path}: truncated JPEG (no end-of-image marker)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not an image OpenCV can decode, or a corrupt/truncated one")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


MIN_FOCAL_PER_LONG_EDGE, MAX_FOCAL_PER_LONG_EDGE, MAX_PIXEL_ASPECT = 0.05, 100.0, 4.0


def check_intrinsics(K, width, height):
    """The engine's test of usable intrinsics for a width x height image (ValueError if not)."""
    fx, fy, cx, cy = float(K[0][0]), float(K[1][1]), float(K[0][2]), float(K[1][2])
    if not all(np.isfinite([fx, fy, cx, cy])):
        raise ValueError("intrinsics must be finite numbers")
    if fx <= 0 or fy <= 0:
        raise ValueError("focal lengths fx, fy must be positive")
    long_edge = max(width, height)  # the engine's bounds, engine/image.h

    def view_deg(focal_per_long_edge):
        return math.degrees(2 * math.atan(0.5 / focal_per_long_edge))

    for name, f in (("fx", fx), ("fy", fy)):
        if not MIN_FOCAL_PER_LONG_EDGE * long_edge <= f <= MAX_FOCAL_PER_LONG_EDGE * long_edge:
            raise ValueError(f"focal length {name} = {f:g} px is absurd for a {width}x{height} image: it "
                             f"must lie between {MIN_FOCAL_PER_LONG_EDGE:g} and {MAX_FOCAL_PER_LONG_EDGE:g} "
                             f"times the long edge (a field of view of {view_deg(MIN_FOCAL_PER_LONG_EDGE):.0f} "
                             f"to {view_deg(MAX_FOCAL_PER_LONG_EDGE):.2f} degrees)")
    if fx > MAX_PIXEL_ASPECT * fy or fy > MAX_PIXEL_ASPECT * fx:
        raise ValueError(f"pixel aspect fx/fy = {fx / fy:g} is absurd (it must lie between "
                         f"1/{MAX_PIXEL_ASPECT:g} and {MAX_PIXEL_ASPECT:g})")
    if not (-width <= cx <= 2.0 * width and -height <= cy <= 2.0 * height):
        raise ValueError(f"principal point ({cx:g}, {cy:g}) lies far outside the {width}x{height} image")


def resize_ratio(h, w, long_edge):
    return long_edge / float(max(h, w))


def preprocess(rgb, long_edge):
    """rgb uint8 [H,W,3] -> (tensor [3,h,w], ratio). The resized size is round(W*r), round(H*r)."""
    h, w = rgb.shape[:2]
    r = resize_ratio(h, w, long_edge)
    nw, nh = max(1, int(round(w * r))), max(1, int(round(h * r)))
    if (nw, nh) != (w, h):
        rgb = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR)
    x = (rgb.astype(np.float32) / 255.0 - MEAN) / STD
    rx, ry = nw / w, nh / h
    return torch.from_numpy(x.transpose(2, 0, 1).copy()), (rx, ry)


def resize_K(K, rx, ry):
    """Intrinsics of the resized image by the pixel-centre convention u' = (u+0.5)*r - 0.5."""
    K2 = np.array(K, dtype=np.float64).copy()
    K2[0, 0] *= rx
    K2[1, 1] *= ry
    K2[0, 2] = (K2[0, 2] + 0.5) * rx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * ry - 0.5
    return K2
