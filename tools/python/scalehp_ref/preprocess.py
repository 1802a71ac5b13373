"""Preprocessing of SPEC section 2."""
import cv2
import numpy as np
import torch

MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def load_rgb(path):
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read image '{path}'")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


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
