"""A small stick-figure hand dataset writer (same layout as the project's datasets), used by the
tests: random metric hands with random articulation, drawn as coloured bones on noise."""
import json
import os

import cv2
import numpy as np

from .data import project_np

# Canonical right hand (metres): finger base offsets from the wrist and phalanx lengths.
_BASES = np.array([[0.025, 0.015, 0.0], [0.022, 0.075, 0.0], [0.0, 0.08, 0.0],
                   [-0.018, 0.075, 0.0], [-0.033, 0.065, 0.0]])
_LENS = np.array([[0.035, 0.03, 0.025], [0.04, 0.025, 0.02], [0.045, 0.028, 0.022],
                  [0.04, 0.026, 0.02], [0.032, 0.02, 0.018]])
_DIRS = np.array([[0.8, 0.6, 0.0], [0.15, 1.0, 0.0], [0.0, 1.0, 0.0], [-0.1, 1.0, 0.0],
                  [-0.25, 1.0, 0.0]])


def _rot(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array([[a*a+b*b-c*c-d*d, 2*(b*c-a*d), 2*(b*d+a*c)],
                     [2*(b*c+a*d), a*a-b*b+c*c-d*d, 2*(c*d-a*b)],
                     [2*(b*d-a*c), 2*(c*d+a*b), a*a-b*b-c*c+d*d]])


def random_hand(rng, size_factor):
    j = np.zeros((21, 3))
    for f in range(5):
        base = _BASES[f] * size_factor
        j[1 + 4 * f] = base
        d = _DIRS[f] / np.linalg.norm(_DIRS[f])
        bend = rng.uniform(0, 1.2)
        p = base
        for k in range(3):
            ang = bend * (k + 1) / 2
            dk = d * np.cos(ang) + np.array([0, 0, -1.0]) * np.sin(ang)
            p = p + dk * _LENS[f, k] * size_factor
            j[2 + 4 * f + k] = p
    return j


def write_dataset(out, n, seed, size=(128, 96), hands_per_image=(1, 1)):
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(out, "rgb"), exist_ok=True)
    w, h = size
    Ks, xyzs, hands_all = [], [], []
    cols = (np.array([[255, 80, 80], [80, 255, 80], [80, 80, 255], [255, 255, 80], [80, 255, 255]]))
    for i in range(n):
        f = rng.uniform(0.9, 1.3) * w
        K = np.array([[f, 0, w / 2 - 0.5 + rng.uniform(-3, 3)], [0, f, h / 2 - 0.5 + rng.uniform(-3, 3)],
                      [0, 0, 1]])
        img = (rng.random((h, w, 3)) * 90).astype(np.uint8)
        hands = []
        for _ in range(rng.integers(hands_per_image[0], hands_per_image[1] + 1)):
            for _try in range(20):
                rel = random_hand(rng, rng.uniform(0.8, 1.2)) @ _rot(rng).T
                t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.35, 0.5)])
                xyz = rel - rel.mean(0) + t
                uv = project_np(K, xyz)
                if uv.min() > 2 and uv[:, 0].max() < w - 3 and uv[:, 1].max() < h - 3:
                    break
            for fi in range(5):
                chain = [0] + [1 + 4 * fi + k for k in range(4)]
                for a, b in zip(chain, chain[1:]):
                    cv2.line(img, tuple(int(round(v)) for v in uv[a]),
                             tuple(int(round(v)) for v in uv[b]), tuple(int(c) for c in cols[fi]), 2)
            lo, hi = uv.min(0) - 3, uv.max(0) + 3
            hands.append({"xyz": xyz.tolist(), "uv": uv.tolist(),
                          "box": [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])],
                          "scale": 0.0, "side": "right", "visible": True})
        cv2.imwrite(os.path.join(out, "rgb", f"{i:08d}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        Ks.append(K.tolist())
        xyzs.append(hands[0]["xyz"])
        hands_all.append(hands)
    for name, obj in (("K.json", Ks), ("xyz.json", xyzs), ("hands.json", hands_all),
                      ("meta.json", {"generator": "scalehp_ref.stickdata", "seed": seed, "count": n})):
        with open(os.path.join(out, name), "w") as fh:
            json.dump(obj, fh)
