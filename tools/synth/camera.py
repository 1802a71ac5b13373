"""Cameras: image size, intrinsics, projection and where hands are placed in the view.

Pixel convention (SPEC section 2): integer pixel coordinates are pixel centres,
u = fx * x / z + cx, v = fy * y / z + cy.
"""
import numpy as np

LONG_EDGE_RANGE = (224, 640)
ASPECTS = (1.0, 0.8, 0.75, 2.0 / 3.0, 0.5625)  # short / long edge
PORTRAIT_PROB = 0.35
FOV_RANGE_DEG = (35.0, 95.0)      # field of view across the long edge, wide to narrow
PRINCIPAL_STD = 0.05              # principal point offset, fraction of the image size
PRINCIPAL_MAX = 0.15
ASPECT_JITTER = 0.02              # fy / fx - 1
DEPTH_RANGE = (0.25, 1.2)         # wrist depth, metres
HAND_EXTENT = 5.0                 # hand extent in units of s* (wrist to middle tip ~ 4.9)
MIN_HAND_PX = 24.0                # smallest projected hand extent
MAX_HAND_FRAC = 1.0               # largest projected hand extent, fraction of the short edge


def sample_size(rng, long_edge=None, square=False):
    """(width, height) in pixels."""
    L = int(long_edge) if long_edge else int(rng.integers(LONG_EDGE_RANGE[0], LONG_EDGE_RANGE[1] + 1))
    a = 1.0 if square else float(ASPECTS[rng.integers(len(ASPECTS))])
    S = max(16, int(round(L * a)))
    return (S, L) if (rng.random() < PORTRAIT_PROB and not square) else (L, S)


def sample_intrinsics(rng, width, height):
    """3x3 K with a focal length from wide to narrow and an off-centre principal point."""
    long_edge = max(width, height)
    fov = np.radians(rng.uniform(*FOV_RANGE_DEG))
    fx = 0.5 * long_edge / np.tan(0.5 * fov)
    fy = fx * (1.0 + rng.uniform(-ASPECT_JITTER, ASPECT_JITTER))
    off = np.clip(rng.normal(0.0, PRINCIPAL_STD, 2), -PRINCIPAL_MAX, PRINCIPAL_MAX)
    cx = 0.5 * (width - 1) + off[0] * width
    cy = 0.5 * (height - 1) + off[1] * height
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return np.round(K, 4)


def project(xyz, K):
    """N x 3 camera points (metres) to N x 2 pixel coordinates."""
    xyz = np.asarray(xyz, dtype=np.float64)
    u = K[0, 0] * xyz[:, 0] / xyz[:, 2] + K[0, 2]
    v = K[1, 1] * xyz[:, 1] / xyz[:, 2] + K[1, 2]
    return np.stack([u, v], axis=1)


def backproject(u, v, z, K):
    """Camera point at depth z seen at pixel (u, v)."""
    return np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])


def depth_range(K, width, height, scale):
    """Wrist depths at which a hand of this s* projects to a useful size in this camera."""
    f = 0.5 * (K[0, 0] + K[1, 1])
    extent = HAND_EXTENT * scale
    z_near = f * extent / (MAX_HAND_FRAC * min(width, height))
    z_far = f * extent / MIN_HAND_PX
    lo, hi = max(DEPTH_RANGE[0], z_near), min(DEPTH_RANGE[1], z_far)
    if lo > hi:  # no depth satisfies both: keep the depth range, nearest to the size limits
        lo = hi = float(np.clip(z_near if z_near > DEPTH_RANGE[1] else z_far, *DEPTH_RANGE))
    return lo, hi


def sample_depth(rng, lo, hi):
    """Log-uniform depth in [lo, hi]."""
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
