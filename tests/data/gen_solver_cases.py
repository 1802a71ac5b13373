#!/usr/bin/python3
"""Writes tests/data/solver_cases.json: shared test vectors of the metric solver.

The C++ engine (tests/solver_test.cpp) and the Python reference both load the
file and must reproduce "expected" (C++ to 1e-9, Python to 1e-6). The expected
values are computed here in float64 with numpy, independently of the C++ code:
the stacked least-squares system of SPEC section 6 is solved with
numpy.linalg.lstsq on sqrt(weight)-scaled rows. Degenerate solves (docs/SOLVER.md)
give zeros and "degenerate": true.

    /usr/bin/python3 tests/data/gen_solver_cases.py      # rewrites the file
"""
import json
import os

import numpy as np

NUM_JOINTS = 21
IMR_BONES = [(0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11), (11, 12),
             (0, 13), (13, 14), (14, 15), (15, 16)]
FLAT_ANGLE_THRESHOLD = 1e-6  # engine/solver.h kFlatAngleThreshold

# A right hand, palm facing the camera, metres, FreiHAND joint order: wrist,
# then per finger (thumb, index, middle, ring, little) base to tip.
_FINGERS = [  # (base x, base y, direction x, direction y, bone lengths)
    (0.025, -0.02, 0.7, -0.7, (0.035, 0.032, 0.028)),
    (0.022, -0.085, 0.1, -1.0, (0.042, 0.025, 0.022)),
    (0.002, -0.09, 0.0, -1.0, (0.046, 0.028, 0.024)),
    (-0.018, -0.085, -0.1, -1.0, (0.043, 0.026, 0.023)),
    (-0.035, -0.075, -0.25, -1.0, (0.034, 0.02, 0.019)),
]


def template_hand():
    j = np.zeros((NUM_JOINTS, 3))
    for f, (bx, by, dx, dy, bones) in enumerate(_FINGERS):
        d = np.array([dx, dy, 0.0]) / np.hypot(dx, dy)
        p = np.array([bx, by, 0.0])
        j[1 + 4 * f] = p
        for k, length in enumerate(bones):
            p = p + length * d
            j[2 + 4 * f + k] = p
    return j


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def random_hand(rng):
    """Metric joints relative to the wrist: template, jittered, rotated, resized."""
    j = template_hand() + rng.normal(scale=0.004, size=(NUM_JOINTS, 3))
    j[0] = 0.0
    return (j @ random_rotation(rng).T) * rng.uniform(0.8, 1.2)


def imr_scale(j):
    return float(np.mean([np.linalg.norm(j[b] - j[a]) for a, b in IMR_BONES]))


def project(K, p):
    return np.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]], axis=1)


def solve(K, joints_2d, joints_rel, scale, weights):
    """The SPEC section 6 solve, written as one stacked numpy least-squares problem."""
    zero = {"t_norm": [0.0] * 3, "root_cam": [0.0] * 3, "joints_cam": [[0.0] * 3] * NUM_JOINTS,
            "degenerate": True}
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    w = np.ones(NUM_JOINTS) if weights is None else np.asarray(weights, dtype=np.float64)
    if scale <= 0:
        return zero
    J = joints_rel - joints_rel[0]
    uv = joints_2d
    j = np.arange(1, NUM_JOINTS)
    A = np.concatenate([uv[j, 0] - uv[0, 0], uv[j, 1] - uv[0, 1]])
    b = np.concatenate([fx * J[j, 0] - (uv[j, 0] - cx) * J[j, 2], fy * J[j, 1] - (uv[j, 1] - cy) * J[j, 2]])
    sw = np.sqrt(np.concatenate([w[j], w[j]]))
    ata = float(np.sum((sw * A) ** 2))
    wsum = float(np.sum(w[j]))
    if wsum <= 0 or ata <= (FLAT_ANGLE_THRESHOLD * min(fx, fy)) ** 2 * wsum:
        return zero
    tz = float(np.linalg.lstsq((sw * A)[:, None], sw * b, rcond=None)[0][0])
    if tz <= 0:
        return zero
    t = np.array([(uv[0, 0] - cx) / fx * tz, (uv[0, 1] - cy) / fy * tz, tz])
    return {"t_norm": t.tolist(), "root_cam": (scale * t).tolist(),
            "joints_cam": (scale * (J + t)).tolist(), "degenerate": False}


def random_K(rng, cx_off=0.0, cy_off=0.0):
    f = rng.uniform(450.0, 1500.0)
    w, h = rng.choice([640, 1280, 224]), rng.choice([480, 720, 224])
    return np.array([[f * rng.uniform(0.97, 1.03), 0.0, (w - 1) / 2 + cx_off],
                     [0.0, f, (h - 1) / 2 + cy_off], [0.0, 0.0, 1.0]])


def make_case(rng, name, z=None, noise_px=0.0, weights=None, root_offset=None, K=None, flat=False,
              behind=False, lateral=0.15):
    K = random_K(rng) if K is None else K
    z = rng.uniform(0.35, 0.9) if z is None else z
    while True:  # a real view: every joint at least 3 cm in front of the camera
        hand = random_hand(rng)
        root = np.array([rng.uniform(-lateral, lateral) * z, rng.uniform(-lateral, lateral) * z, z])
        cam = hand + root
        if cam[:, 2].min() > 0.03:
            break
    s = imr_scale(hand)
    uv = project(K, cam)
    uv = uv + rng.normal(scale=noise_px, size=uv.shape) if noise_px else uv
    if flat:
        uv = np.repeat(uv[:1], NUM_JOINTS, axis=0)
    # behind: the point-mirrored hand -hand - root projects to the same image,
    # so the exact solve puts it behind the camera (t_z < 0).
    joints_rel = -hand / s if behind else hand / s
    if root_offset is not None:
        joints_rel = joints_rel + np.asarray(root_offset)
    case = {"name": name, "K": K.tolist(), "joints_2d": uv.tolist(), "joints_rel": joints_rel.tolist(),
            "scale": s, "weights": None if weights is None else [float(x) for x in weights]}
    case["expected"] = solve(K, uv, joints_rel, s, weights)
    return case


def dumps(value, indent=""):
    """JSON with one matrix row per line (float repr: shortest exact float64 text)."""
    inner = indent + "  "
    if isinstance(value, dict):
        items = ['%s%s: %s' % (inner, json.dumps(k), dumps(v, inner)) for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(value, list) and value and isinstance(value[0], (list, dict)):
        return "[\n" + ",\n".join(inner + dumps(v, inner) for v in value) + "\n" + indent + "]"
    return json.dumps(value)


def main():
    rng = np.random.default_rng(20261213)
    conf = rng.uniform(0.2, 1.0, size=NUM_JOINTS)
    conf[[3, 11]] = 0.0  # two joints the weighted solve must ignore
    cases = [
        make_case(rng, "clean"),
        make_case(rng, "clean_second_hand"),
        make_case(rng, "noisy_1px", noise_px=1.0),
        make_case(rng, "noisy_3px_weighted", noise_px=3.0, weights=conf),
        make_case(rng, "weighted_clean", weights=rng.uniform(0.1, 2.0, size=NUM_JOINTS)),
        make_case(rng, "nonzero_root_in_joints_rel", root_offset=[0.7, -1.3, 2.1]),
        make_case(rng, "off_centre_principal_point", K=random_K(rng, cx_off=-180.5, cy_off=95.25), lateral=0.3),
        make_case(rng, "near_0.12m", z=0.12, noise_px=0.5),
        make_case(rng, "far_4m", z=4.0, noise_px=0.2),
        make_case(rng, "degenerate_flat_2d", flat=True),
        make_case(rng, "degenerate_behind_camera", behind=True),
        make_case(rng, "degenerate_all_weights_zero", weights=np.zeros(NUM_JOINTS)),
    ]
    for c in cases:
        expect_degenerate = c["name"].startswith("degenerate")
        assert c["expected"]["degenerate"] == expect_degenerate, c["name"]
    doc = {
        "format": "scalehp.solver_cases.v1",
        "generator": "tests/data/gen_solver_cases.py (numpy float64, seed 20261213)",
        "description": "Inputs and expected outputs of the SPEC section 6 solver; degenerate cases "
                       "expect zeros. Units: K and joints_2d pixels, joints_rel unit scale, scale metres, "
                       "t_norm unit scale, root_cam and joints_cam metres.",
        "cases": cases,
    }
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "solver_cases.json")
    with open(path, "w") as f:
        # Python's float repr is the shortest string that reads back as the same
        # float64, so nothing is lost in the file.
        f.write(dumps(doc) + "\n")
    print("wrote %s (%d cases)" % (path, len(cases)))


if __name__ == "__main__":
    main()
