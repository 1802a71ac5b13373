"""The hand model: a 21-joint skeleton in FreiHAND order, its size and its articulation.

Coordinates of the hand frame (right hand): x points to the radial side (towards the thumb),
y distally (wrist towards the middle knuckle), z to the palmar side (x cross y). A left hand is
the mirror image (x -> -x) of a right hand. All lengths are metres.
"""
import numpy as np

# FreiHAND joint order: 0 wrist; thumb 1-4; index 5-8; middle 9-12; ring 13-16; little 17-20.
BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10),
         (10, 11), (11, 12), (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18),
         (18, 19), (19, 20)]
# SPEC section 6: the IMR bones whose mean length is the metric scale s*.
IMR_BONES = [(0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11), (11, 12), (0, 13),
             (13, 14), (14, 15), (15, 16)]

# Anatomical template of an adult hand (mm, rescaled afterwards to the sampled s*).
# Fingers: wrist->MCP length, its angle from the y axis towards x (deg), palmar offset of the
# knuckle (mm), then proximal, middle and distal phalanx (the distal one to the finger tip).
FINGERS = {  # name: (first joint, wrist->MCP, angle, knuckle z, P, M, D)
    "index": (5, 80.0, 17.0, 0.0, 42.0, 25.0, 22.0),
    "middle": (9, 78.0, 0.0, -1.0, 46.0, 29.0, 24.0),
    "ring": (13, 74.0, -13.0, 1.0, 43.0, 28.0, 24.0),
    "little": (17, 69.0, -29.0, 4.0, 34.0, 21.0, 21.0),
}
# Thumb: wrist->CMC length, its angle from y towards x, palmar offset; metacarpal, proximal
# and distal phalanx.
THUMB = (32.0, 38.0, 8.0, 44.0, 32.0, 28.0)
# Resting direction of each finger in the palm plane (deg from y towards x) at full spread;
# fingers fan less than their metacarpals.
FINGER_SPREAD = {"index": 12.0, "middle": 2.0, "ring": -9.0, "little": -22.0}

# Joint limits (deg): flexion at MCP, PIP, DIP (negative = hyperextension); thumb radial
# abduction (angle of the metacarpal from y towards x in the palm plane), palmar abduction
# (out of the palm plane), MCP and IP flexion.
FINGER_LIMITS = {"mcp": (-20.0, 90.0), "pip": (0.0, 110.0), "dip": (-5.0, 85.0)}
THUMB_LIMITS = {"radial": (20.0, 75.0), "palmar": (0.0, 75.0), "mcp": (-10.0, 60.0),
                "ip": (-20.0, 85.0)}

# Distribution of s* (m): most hands are adults, a tail of smaller hands.
SCALE_ADULT_MEAN = 0.0380
SCALE_ADULT_STD = 0.0019
SCALE_ADULT_RANGE = (0.0335, 0.0430)
SCALE_SMALL_PROB = 0.07
SCALE_SMALL_RANGE = (0.0270, 0.0340)
BONE_JITTER_STD = 0.035  # relative, per bone
BONE_JITTER_MAX = 0.08

POSE_CLASSES = ["open", "relaxed", "fist", "point", "pinch", "random"]
POSE_PROBS = [0.18, 0.22, 0.14, 0.10, 0.16, 0.20]


def imr_scale(xyz):
    """s* of SPEC section 6: mean length of the 12 IMR bones of a 21x3 joint array."""
    xyz = np.asarray(xyz, dtype=np.float64)
    a = xyz[[i for i, _ in IMR_BONES]]
    b = xyz[[j for _, j in IMR_BONES]]
    return float(np.linalg.norm(a - b, axis=1).mean())


def sample_scale(rng):
    """One hand's s* in metres."""
    if rng.random() < SCALE_SMALL_PROB:
        return float(rng.uniform(*SCALE_SMALL_RANGE))
    lo, hi = SCALE_ADULT_RANGE
    while True:
        s = rng.normal(SCALE_ADULT_MEAN, SCALE_ADULT_STD)
        if lo <= s <= hi:
            return float(s)


def _unit(v):
    return v / np.linalg.norm(v)


def _planar(angle_deg, z=0.0):
    a = np.radians(angle_deg)
    return np.array([np.sin(a), np.cos(a), z])


class Shape:
    """Per-hand bone lengths (mm, before scaling) and knuckle layout, with jitter."""

    def __init__(self, rng):
        jit = lambda n: 1.0 + np.clip(rng.normal(0.0, BONE_JITTER_STD, n), -BONE_JITTER_MAX,
                                      BONE_JITTER_MAX)
        finger_ratio = 1.0 + np.clip(rng.normal(0.0, 0.03), -0.07, 0.07)  # finger vs palm length
        self.fingers = {}
        for name, (j, lm, ang, kz, p, m, d) in FINGERS.items():
            lens = np.array([lm, p * finger_ratio, m * finger_ratio, d * finger_ratio]) * jit(4)
            self.fingers[name] = (j, lens, ang + rng.normal(0.0, 1.5), kz + rng.normal(0.0, 1.0))
        lc, ang, kz, m, p, d = THUMB
        self.thumb = (np.array([lc, m, p * finger_ratio, d * finger_ratio]) * jit(4),
                      ang + rng.normal(0.0, 2.0), kz + rng.normal(0.0, 1.0))


def _finger_chain(mcp, base_dir, normal, lens, flex_deg):
    """Planar flexion chain: each phalanx turns from base_dir towards the palmar normal."""
    out = []
    p = mcp
    phi = 0.0
    for length, f in zip(lens, flex_deg):
        phi += np.radians(f)
        p = p + length * (np.cos(phi) * base_dir + np.sin(phi) * normal)
        out.append(p)
    return out


def thumb_directions(radial_deg, palmar_deg):
    """Metacarpal direction and flexion direction of the thumb (both unit, orthogonal).

    Flexing an adducted thumb moves its tip towards the palm (+z); flexing an opposed thumb
    moves it towards the ulnar side (-x), so the bending direction turns with palmar abduction.
    Vectorized over any array shape of angles (results have a trailing axis of 3).
    """
    ra = np.radians(np.asarray(radial_deg, dtype=np.float64))
    pa = np.radians(np.asarray(palmar_deg, dtype=np.float64))
    t0 = np.stack([np.cos(pa) * np.sin(ra), np.cos(pa) * np.cos(ra), np.sin(pa)], axis=-1)
    beta = np.radians(60.0) - 1.1 * pa
    braw = np.stack([-np.cos(beta), np.zeros_like(beta), np.sin(beta)], axis=-1)
    b = braw - (braw * t0).sum(-1, keepdims=True) * t0
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    return t0, b


def _thumb_tips(cmc, lens, radial, palmar, mcp, ip):
    """Thumb joints 2,3,4 for arrays of thumb parameters (vectorized, N x 3 each)."""
    t0, b = thumb_directions(radial, palmar)
    j2 = cmc + lens[1] * t0
    p1 = np.radians(np.asarray(mcp))[..., None]
    j3 = j2 + lens[2] * (np.cos(p1) * t0 + np.sin(p1) * b)
    p2 = p1 + np.radians(np.asarray(ip))[..., None]
    j4 = j3 + lens[3] * (np.cos(p2) * t0 + np.sin(p2) * b)
    return j2, j3, j4


def _u(rng, lim):
    return float(rng.uniform(*lim))


def sample_pose(rng, kind=None):
    """Joint angles (deg) for one hand: dict finger -> (abduction, mcp, pip, dip) and thumb."""
    if kind is None:
        kind = POSE_CLASSES[rng.choice(len(POSE_CLASSES), p=POSE_PROBS)]
    spread = float(rng.uniform(-0.3, 1.0))
    cup = float(rng.uniform(0.0, 1.0))
    fingers = {}
    for name in FINGERS:
        k = kind
        if kind == "point":
            k = "open" if name == "index" else "fist"
        if kind == "pinch":
            k = "pinch_target" if name == "index" else ("relaxed" if rng.random() < 0.5 else "open")
        if k == "open":
            mcp, pip = rng.uniform(-15, 15), rng.uniform(0, 15)
        elif k == "relaxed":
            mcp, pip = rng.uniform(5, 45), rng.uniform(10, 50)
        elif k == "fist":
            mcp, pip = rng.uniform(65, 90), rng.uniform(85, 110)
        elif k == "pinch_target":
            mcp, pip = rng.uniform(20, 60), rng.uniform(20, 70)
        else:
            mcp, pip = _u(rng, FINGER_LIMITS["mcp"]), _u(rng, FINGER_LIMITS["pip"])
        dip = np.clip(0.67 * pip + rng.normal(0.0, 10.0), *FINGER_LIMITS["dip"])
        fingers[name] = (float(mcp), float(pip), float(dip))
    if kind == "open":
        thumb = (rng.uniform(45, 75), rng.uniform(0, 30), rng.uniform(-10, 20), rng.uniform(-20, 20))
    elif kind == "fist" or kind == "point":
        thumb = (rng.uniform(20, 45), rng.uniform(20, 55), rng.uniform(25, 60), rng.uniform(20, 80))
    elif kind == "relaxed":
        thumb = (rng.uniform(30, 60), rng.uniform(10, 45), rng.uniform(0, 35), rng.uniform(0, 40))
    else:  # pinch (refined in build_hand) and random
        thumb = tuple(_u(rng, THUMB_LIMITS[k]) for k in ("radial", "palmar", "mcp", "ip"))
    return {"kind": kind, "spread": spread, "cup": cup, "fingers": fingers,
            "thumb": tuple(float(t) for t in thumb)}


def skeleton_mm(shape, pose):
    """21x3 joints (mm) of a right hand in the hand frame for the given shape and pose."""
    j = np.zeros((21, 3))
    cup = pose["cup"]
    cup_z = {"index": 0.0, "middle": 0.0, "ring": 4.0, "little": 10.0}
    normal = np.array([0.0, 0.0, 1.0])
    for name, (j0, lens, ang, kz) in shape.fingers.items():
        mcp = lens[0] * _planar(ang)
        mcp[2] = kz + cup * cup_z[name]
        fmcp, fpip, fdip = pose["fingers"][name]
        # Fingers converge as they flex; spread fans them out when extended.
        abd = FINGER_SPREAD[name] * pose["spread"] * (1.0 - 0.7 * np.clip(fmcp, 0, 90) / 90.0)
        base = _planar(abd)
        j[j0] = mcp
        j[j0 + 1:j0 + 4] = _finger_chain(mcp, base, normal, lens[1:], (fmcp, fpip, fdip))
    lens, ang, kz = shape.thumb
    cmc = lens[0] * _unit(_planar(ang, 0.0)) + np.array([0.0, 0.0, kz])
    j[1] = cmc
    ra, pa, mcp, ip = pose["thumb"]
    if pose["kind"] == "pinch":
        ra, pa, mcp, ip = _pinch_thumb(cmc, lens, j[8], shape)
        pose["thumb"] = (ra, pa, mcp, ip)
    j2, j3, j4 = _thumb_tips(cmc, lens, ra, pa, mcp, ip)
    j[2], j[3], j[4] = j2, j3, j4
    return j


def _pinch_thumb(cmc, lens, target, shape, n=256):
    """Thumb angles within the joint limits whose tip meets the index tip (pads touching)."""
    # Deterministic candidate set drawn from a fixed generator: pinch thumbs are a function
    # of the hand's shape and index pose only.
    g = np.random.default_rng(12345)
    c = {k: g.uniform(*THUMB_LIMITS[k], n) for k in ("radial", "palmar", "mcp", "ip")}
    _, _, tip = _thumb_tips(cmc, lens, c["radial"], c["palmar"], c["mcp"], c["ip"])
    want = 0.3 * np.mean(list(shape.fingers["index"][1][1:]))  # about the pads' thickness
    err = np.abs(np.linalg.norm(tip - target, axis=1) - want)
    i = int(np.argmin(err))
    return tuple(float(c[k][i]) for k in ("radial", "palmar", "mcp", "ip"))


def random_rotation(rng):
    """Uniformly distributed rotation matrix (from a uniform unit quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class Hand:
    """One sampled hand: joints in the hand frame (metres), size, side and pose."""

    def __init__(self, rng, side=None, scale=None, pose_kind=None):
        self.side = side if side is not None else ("right" if rng.random() < 0.5 else "left")
        self.shape = Shape(rng)
        self.pose = sample_pose(rng, pose_kind)
        self.scale = float(scale if scale is not None else sample_scale(rng))
        j = skeleton_mm(self.shape, self.pose)
        j *= self.scale / imr_scale(j)  # s* of the result is exactly the sampled scale
        if self.side == "left":
            j[:, 0] = -j[:, 0]
        self.local = j
        self.thickness = float(1.0 + np.clip(rng.normal(0.0, 0.06), -0.15, 0.15))
