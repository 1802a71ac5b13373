"""The skeleton sampler: s* distribution, proportions, joint limits, sides, pinches."""
import numpy as np

from synth import hand


def _hands(n, seed):
    rng = np.random.default_rng(seed)
    return [hand.Hand(rng) for _ in range(n)]


def test_scale_distribution_is_adult_with_a_small_tail():
    hs = _hands(400, 11)
    s = np.array([hand.imr_scale(h.local) for h in hs]) * 1000.0   # mm
    # s* of the joints is the sampled size exactly (the hand is rescaled to it).
    assert np.allclose(s, [h.scale * 1000.0 for h in hs], atol=1e-9)
    assert 37.0 < s.mean() < 38.0, s.mean()
    p10, p95 = np.percentile(s, [10, 95])
    assert 33.5 < p10 < 36.0 and 40.0 < p95 < 42.5, (p10, p95)   # the bulk: about 34-42 mm
    small = (s < 34.0).mean()
    assert 0.03 < small < 0.15, small          # the tail of smaller hands exists
    assert s.min() >= 26.9 and s.max() <= 43.0


def test_proportions_are_anatomical():
    for h in _hands(60, 12):
        j = h.local
        L = lambda a, b: np.linalg.norm(j[a] - j[b])
        for base in (5, 9, 13, 17):              # phalanges shrink towards the tip
            assert L(base, base + 1) > L(base + 1, base + 2) * 1.2
        # the middle finger is the longest (the ring finger may come close), the little
        # finger the shortest
        finger = lambda b: sum(L(b + k, b + k + 1) for k in range(3))
        assert finger(9) > finger(5) and finger(9) > 0.97 * finger(13)
        assert min(finger(5), finger(13)) > finger(17)
        assert 1.6 * h.scale < L(0, 9) < 2.4 * h.scale   # wrist->middle knuckle vs s*
        # knuckles are spread across the palm, index on the thumb side
        assert L(5, 17) > 1.0 * h.scale
        # every finger bone has a positive length
        assert min(L(a, b) for a, b in hand.BONES) > 0.2 * h.scale


def test_joint_angles_stay_within_limits():
    rng = np.random.default_rng(13)
    for _ in range(300):
        p = hand.sample_pose(rng)
        for mcp, pip, dip in p["fingers"].values():
            assert hand.FINGER_LIMITS["mcp"][0] <= mcp <= hand.FINGER_LIMITS["mcp"][1]
            assert hand.FINGER_LIMITS["pip"][0] <= pip <= hand.FINGER_LIMITS["pip"][1]
            assert hand.FINGER_LIMITS["dip"][0] <= dip <= hand.FINGER_LIMITS["dip"][1]
        for k, v in zip(("radial", "palmar", "mcp", "ip"), p["thumb"]):
            assert hand.THUMB_LIMITS[k][0] <= v <= hand.THUMB_LIMITS[k][1]


def test_left_hand_mirrors_right_hand():
    a = hand.Hand(np.random.default_rng(5), side="right")
    b = hand.Hand(np.random.default_rng(5), side="left")
    assert np.allclose(b.local, a.local * np.array([-1.0, 1.0, 1.0]))
    # Handedness: the triple product of (index - little knuckle), (middle knuckle - wrist)
    # and (thumb base - wrist) has opposite signs for mirror images.
    def chirality(j):
        return np.dot(np.cross(j[5] - j[17], j[9] - j[0]), j[1] - j[0])
    assert np.sign(chirality(a.local)) == -np.sign(chirality(b.local))
    # rotations keep the handedness
    R = hand.random_rotation(np.random.default_rng(1))
    assert np.isclose(np.linalg.det(R), 1.0)
    assert np.sign(chirality(a.local @ R.T)) == np.sign(chirality(a.local))


def test_poses_range_from_open_to_fist_and_pinch():
    rng = np.random.default_rng(14)
    tip_dist = {}
    for kind in ("open", "fist", "pinch"):
        d = []
        for _ in range(30):
            h = hand.Hand(rng, pose_kind=kind)
            j = h.local
            d.append((np.linalg.norm(j[12] - j[0]) / h.scale,      # middle tip to wrist
                      np.linalg.norm(j[4] - j[8]) / h.scale))      # thumb tip to index tip
        tip_dist[kind] = np.median(np.array(d), axis=0)
    assert tip_dist["open"][0] > 4.0           # extended: tip far from the wrist
    assert tip_dist["fist"][0] < 3.0           # fist: tip curled back
    assert tip_dist["pinch"][1] < 0.6          # pinch: thumb and index tips meet
    assert tip_dist["open"][1] > 1.5
