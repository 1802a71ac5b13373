"""One synthetic image: hands and clutter placed in a camera, rendered, annotated.

Visibility rule: joint j of hand h is visible when its pixel (the nearest pixel centre to its
projection) lies in the image, the nearest rendered surface at that pixel belongs to hand h
(hand or forearm), and that surface is no nearer than z_j - 1.5 r_j, where r_j is the radius
of the hand's volume at the joint. A finger tip is tested at the centre of its rounded end,
which lies inside the finger. Anything nearer (another finger, another hand, an object) hides
the joint.

Box rule: the tight box of the hand's visible rendered pixels (hand and fingers, not the
forearm), given by pixel edges: [min col - 0.5, min row - 0.5, max col + 0.5, max row + 0.5].
"""
import numpy as np

from . import appearance, camera, hand as handmod
from .raster import Renderer

HAND_COUNT_PROBS = (0.08, 0.50, 0.32, 0.10)   # 0, 1, 2, 3 hands
TRUNCATED_PROB = 0.15     # the hand's centre may lie near or past the border
OVERLAP_PROB = 0.35       # a further hand is placed over an earlier one
ARM_PROB = 0.75
SLEEVE_PROB = 0.5
OCCLUDER_PROB = 0.2       # per hand, an object between the camera and the hand
OTHER_SIDE_PROB = 0.7     # a further hand is the other side of the first (a person's two hands)
CLUTTER_MEAN = 2.0
MIN_HAND_PIXELS = 24      # hands with fewer visible pixels are not annotated
VIS_TOLERANCE = 1.5

# Radii of the hand's volumes in units of s*.
FINGER_RADIUS = 0.27
FINGER_FACTOR = {"index": 1.0, "middle": 1.03, "ring": 0.96, "little": 0.84}
FINGER_BASE = {"index": 5, "middle": 9, "ring": 13, "little": 17}
THUMB_RADII = (0.42, 0.34, 0.30, 0.27)     # wrist->CMC, metacarpal, proximal, distal
KNUCKLE_RADIUS = 0.26
WRIST_RADIUS = 0.42
PALM_HALF_THICKNESS = 0.34
THENAR_HALF_THICKNESS = 0.3
ARM_RADIUS = 0.66


def sample_hand_count(rng, lo=0, hi=3):
    p = np.array(HAND_COUNT_PROBS[lo:hi + 1], dtype=np.float64)
    return lo + int(rng.choice(len(p), p=p / p.sum()))


class PlacedHand:
    """A hand in camera coordinates with the radii used for its volume and visibility."""

    def __init__(self, h, R, T):
        self.hand = h
        self.R = R
        self.xyz = np.round(h.local @ R.T + T, 7)      # metres, rounded as written out
        self.scale = handmod.imr_scale(self.xyz)
        s = self.scale * h.thickness
        self.s = s
        r = np.zeros(21)
        # The wrist joint sits inside the wrist and the start of the forearm, whose rounded
        # end reaches (0.15 + ARM_RADIUS) s in front of it.
        r[0] = max(WRIST_RADIUS, (0.15 + ARM_RADIUS) / VIS_TOLERANCE + 0.05) * s
        r[1:5] = np.array(THUMB_RADII) * s
        for name, j in FINGER_BASE.items():
            rp = FINGER_RADIUS * FINGER_FACTOR[name] * s
            r[j:j + 4] = [max(rp, KNUCKLE_RADIUS * s), rp, 0.9 * rp, 0.8 * rp]
        self.radius = r
        self.palm_normal = R[:, 2]                   # palmar direction, both sides

    def tip_centre(self, tip):
        """Centre of the rounded end of the finger whose tip joint is `tip`."""
        a, b = self.xyz[tip - 1], self.xyz[tip]
        L = np.linalg.norm(b - a)
        r = self.radius[tip]
        return a + (b - a) * (max(L - r, 0.3 * L) / max(L, 1e-12))


def place_hand(rng, h, K, width, height, anchor=None):
    """Rotation and translation for hand h.

    anchor = (u, v, z, size in px) of an earlier hand to overlap: the new hand is centred near
    it, in front of or behind it (not at the same depth, where the two would interpenetrate).
    """
    R = handmod.random_rotation(rng)
    lo, hi = camera.depth_range(K, width, height, h.scale)
    if anchor is not None:
        u0, v0, z0, size = anchor
        u = u0 + rng.normal(0.0, 0.4 * size)
        v = v0 + rng.normal(0.0, 0.4 * size)
        f = rng.uniform(0.6, 0.85) if rng.random() < 0.5 else rng.uniform(1.2, 1.6)
        z = float(np.clip(z0 * f, lo, hi))
    else:
        if rng.random() < TRUNCATED_PROB:
            u, v = rng.uniform(-0.05, 1.05) * width, rng.uniform(-0.05, 1.05) * height
        else:
            u, v = rng.uniform(0.08, 0.92) * width, rng.uniform(0.08, 0.92) * height
        z = camera.sample_depth(rng, lo, hi)
    local = h.local
    centre = local[[0, 5, 9, 13, 17]].mean(axis=0)
    P = camera.backproject(u, v, z, K)
    dz = float((R @ (local[0] - centre))[2])
    # Slide along the ray through (u, v) so that the wrist lies at depth z.
    P = P * ((z - dz) / z)
    T = P - R @ centre
    zmin = float((local @ R.T + T)[:, 2].min())
    if zmin < 0.12:                                   # keep every joint well in front
        T = T * ((T[2] + 0.12 - zmin) / T[2])
    return R, T


def _skin_capsule(r, ph, a, b, rad, skin, part="hand", nail=False):
    return r.capsule(a, b, rad, skin[0], owner=ph.index, part=part, shine=skin[3],
                     palm_normal=ph.palm_normal, palm_albedo=skin[1],
                     nail=skin[2] if nail else None)


def draw_hand(r, ph, rng, skin, arm=True):
    """Primitives of one hand: phalanges, thumb, palm, knuckles, wrist and maybe a forearm."""
    J, s, rad = ph.xyz, ph.s, ph.radius
    seg = []   # (start, end, radius, nail)
    for name, j in FINGER_BASE.items():
        seg += [(J[j], J[j + 1], rad[j + 1], False), (J[j + 1], J[j + 2], rad[j + 2], False),
                (J[j + 2], ph.tip_centre(j + 3), rad[j + 3], True)]
    seg += [(J[0] + 0.25 * (J[1] - J[0]), J[1], rad[1], False), (J[1], J[2], rad[2], False),
            (J[2], J[3], rad[3], False), (J[3], ph.tip_centre(4), rad[4], True)]
    seg += [(J[a], J[b], KNUCKLE_RADIUS * s, False) for a, b in ((5, 9), (9, 13), (13, 17))]
    r.capsules([q[0] for q in seg], [q[1] for q in seg], [q[2] for q in seg], skin[0],
               owner=ph.index, part="hand", shine=skin[3], palm_normal=ph.palm_normal,
               palm_albedo=skin[1], nail=skin[2], nail_mask=[q[3] for q in seg])
    # Palm: an ellipsoid from the wrist to the knuckles, as wide as the knuckle row.
    knuckles = J[[5, 9, 13, 17]].mean(axis=0)
    along = knuckles - J[0]
    across = J[5] - J[17]
    across = across - along * (across @ along) / (along @ along)
    normal = np.cross(along, across)
    normal /= np.linalg.norm(normal)
    half_len = 0.58 * np.linalg.norm(along)
    half_wid = 0.5 * np.linalg.norm(J[5] - J[17]) + 0.3 * s
    axes = np.stack([along / np.linalg.norm(along) * half_len,
                     across / np.linalg.norm(across) * half_wid,
                     normal * PALM_HALF_THICKNESS * s])
    r.ellipsoid(J[0] + 0.52 * along, axes, skin[0], owner=ph.index, part="hand", shine=skin[3],
                palm_normal=ph.palm_normal, palm_albedo=skin[1])
    # Thenar eminence: the muscle between the thumb's metacarpal and the palm.
    palm_c = J[0] + 0.52 * along
    c = 0.2 * J[0] + 0.35 * J[1] + 0.2 * J[2] + 0.25 * palm_c
    a1 = 0.5 * (J[2] - J[0]) * 0.85
    a2 = palm_c - c
    a2 = a2 - a1 * (a2 @ a1) / (a1 @ a1)
    a2 = a2 / max(np.linalg.norm(a2), 1e-12) * 0.45 * s
    a3 = np.cross(a1, a2)
    a3 = a3 / np.linalg.norm(a3) * THENAR_HALF_THICKNESS * s
    r.ellipsoid(c, np.stack([a1, a2, a3]), skin[0], owner=ph.index, part="hand", shine=skin[3],
                palm_normal=ph.palm_normal, palm_albedo=skin[1])
    radial = across / np.linalg.norm(across)
    # Wrist: a flattened ellipsoid across the joint, wider than thick.
    wrist_axes = np.stack([radial * 0.75 * s, along / np.linalg.norm(along) * 0.45 * s,
                           normal * WRIST_RADIUS * s])
    r.ellipsoid(J[0], wrist_axes, skin[0], owner=ph.index, part="hand", shine=skin[3],
                palm_normal=ph.palm_normal, palm_albedo=skin[1])
    if rng.random() < ARM_PROB and arm:
        _draw_arm(r, ph, rng, skin, along / np.linalg.norm(along), radial)


def _axis_rotation(axis, deg):
    axis = axis / np.linalg.norm(axis)
    a = np.radians(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def _draw_arm(r, ph, rng, skin, distal, radial):
    """Forearm from the wrist away from the fingers, bent by wrist flexion and deviation."""
    s = ph.s
    d = -distal
    d = _axis_rotation(radial, rng.uniform(-50, 50)) @ d
    d = _axis_rotation(np.cross(distal, radial), rng.uniform(-20, 25)) @ d
    start = ph.xyz[0] + 0.15 * s * d
    length = rng.uniform(5.0, 9.0) * s
    if d[2] < 0:  # pointing at the camera: stop well in front of it
        length = min(length, max((start[2] - 0.08) / -d[2], 0.5 * s))
    end = start + length * d
    arm_r = ARM_RADIUS * s
    if rng.random() < SLEEVE_PROB:
        k = rng.uniform(0.2, 0.7)
        mid = start + k * length * d
        _skin_capsule(r, ph, start, mid, arm_r, skin, part="arm")
        r.capsule(mid, end, arm_r * rng.uniform(1.1, 1.4), appearance.clutter_colour(rng),
                  owner=ph.index, part="arm", shine=0.05)
    else:
        _skin_capsule(r, ph, start, end, arm_r, skin, part="arm")


def _random_object(r, rng, K, w, h, centre=None, size=None):
    """A non-hand object: ball, ellipsoid, stick or flat card."""
    if centre is None:
        z = float(np.exp(rng.uniform(np.log(0.2), np.log(2.5))))
        centre = camera.backproject(rng.uniform(-0.1, 1.1) * w, rng.uniform(-0.1, 1.1) * h, z, K)
        size = float(np.exp(rng.uniform(np.log(0.03), np.log(0.3)))) * min(w, h) * z / K[0, 0]
    col = appearance.clutter_colour(rng)
    kind = rng.integers(0, 4)
    shine = float(rng.uniform(0.0, 0.6))
    if kind == 0:
        r.capsule(centre, centre, size, col, shine=shine)
    elif kind == 1:
        Q = handmod.random_rotation(rng)
        r.ellipsoid(centre, Q * (size * rng.uniform(0.3, 1.0, 3))[:, None], col, shine=shine)
    elif kind == 2:
        Q = handmod.random_rotation(rng)
        half = Q[0] * size * rng.uniform(0.8, 2.5)
        r.capsule(centre - half, centre + half, size * rng.uniform(0.08, 0.35), col, shine=shine)
    else:
        Q = handmod.random_rotation(rng)
        if Q[2, 2] > 0:
            Q[2] = -Q[2]
        r.card(centre, Q[0] * size * rng.uniform(0.5, 1.5), Q[1] * size * rng.uniform(0.5, 1.5),
               col, texture=appearance.card_texture(rng), shine=shine)


def visibility(r, ph, width, height):
    """21 booleans by the visibility rule (module docstring)."""
    pts = ph.xyz.copy()
    for tip in (4, 8, 12, 16, 20):
        pts[tip] = ph.tip_centre(tip)
    uv = camera.project(pts, r.K)
    col = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    row = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    vis = np.zeros(21, dtype=bool)
    owner = np.asarray(r.owner + [-2])
    for j in np.nonzero(inside)[0]:
        pid = r.pid[row[j], col[j]]
        if pid >= 0 and owner[pid] == ph.index:
            vis[j] = r.zbuf[row[j], col[j]] >= pts[j, 2] - VIS_TOLERANCE * ph.radius[j]
    return vis


def box_of(mask):
    """Tight pixel-edge box of a boolean mask, or None when empty."""
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    if len(rows) == 0:
        return None
    return [float(cols[0]) - 0.5, float(rows[0]) - 0.5, float(cols[-1]) + 0.5, float(rows[-1]) + 0.5]


def render_scene(rng, width, height, K, placed, skins=None, clutter=True, occluders=None,
                 arms=True):
    """Render hands (PlacedHand list), clutter and extra balls (centre, radius); returns the
    renderer."""
    r = Renderer(width, height, K)
    for i, ph in enumerate(placed):
        ph.index = i
        skin = skins[i] if skins is not None else appearance.hand_material(rng)
        draw_hand(r, ph, rng, skin, arms)
    if clutter:
        for _ in range(min(int(rng.poisson(CLUTTER_MEAN)), 6)):
            _random_object(r, rng, K, width, height)
        for ph in placed:
            if rng.random() < OCCLUDER_PROB:
                j = int(rng.integers(0, 21))
                c = ph.xyz[j] * rng.uniform(0.55, 0.9)
                _random_object(r, rng, K, width, height, centre=c,
                               size=ph.scale * rng.uniform(0.4, 1.5) * c[2] / ph.xyz[j, 2])
    for c, size in (occluders or []):
        r.capsule(c, c, size, appearance.random_colour(rng))
    return r


def annotate(r, placed, width, height):
    """Annotations of the hands with at least MIN_HAND_PIXELS visible pixels, largest first."""
    owner = r.owner_map()
    is_hand = r.part_map("hand")
    out = []
    for ph in placed:
        mask = (owner == ph.index) & is_hand
        n = int(mask.sum())
        if n < MIN_HAND_PIXELS:
            continue
        uv = np.round(camera.project(ph.xyz, r.K), 5)
        out.append({
            "xyz": ph.xyz.tolist(),
            "uv": uv.tolist(),
            "box": box_of(mask),
            "scale": round(ph.scale, 7),
            "side": ph.hand.side,
            "visible": [bool(v) for v in visibility(r, ph, width, height)],
            "pixels": n,
            "pose": ph.hand.pose["kind"],
        })
    out.sort(key=lambda a: -a["pixels"])
    return out


def make_sample(rng, width, height, K, n_hands):
    """(float RGB image, hand annotations, background, renderer) for one image."""
    placed = []
    for k in range(n_hands):
        side = None
        if placed and rng.random() < OTHER_SIDE_PROB:
            side = "left" if placed[0].hand.side == "right" else "right"
        h = handmod.Hand(rng, side=side)
        anchor = None
        if placed and rng.random() < OVERLAP_PROB:
            prev = placed[int(rng.integers(len(placed)))]
            c = prev.xyz[[0, 5, 9, 13, 17]].mean(axis=0)
            u, v = camera.project(c[None, :], K)[0]
            size = K[0, 0] * camera.HAND_EXTENT * prev.scale / c[2]
            anchor = (u, v, c[2], size)
        R, T = place_hand(rng, h, K, width, height, anchor)
        placed.append(PlacedHand(h, R, T))
    bg = appearance.background(rng, height, width)
    r = render_scene(rng, width, height, K, placed)
    light = appearance.lighting(rng)
    # The scene's light also tints the background (normalized to keep its brightness).
    tint = light[1] / light[1].mean()
    bg = bg * tint[None, None, :]
    fg = r.shade(*light)
    # Fine skin and surface texture: multiplicative low-amplitude noise.
    cov = r.pid >= 0
    amp = np.float32(rng.uniform(0.0, 0.06))
    fg[cov] *= 1.0 + amp * rng.standard_normal(int(cov.sum()), dtype=np.float32)[:, None]
    bg = appearance.cast_shadow(rng, bg, cov, light[0])
    img = appearance.composite(bg, fg, cov)
    img = appearance.camera_effects(rng, img)
    return img, annotate(r, placed, width, height), bg, r
