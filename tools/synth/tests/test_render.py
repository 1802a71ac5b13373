"""The renderer and the scene rules: depths, visibility, boxes, pixels that show the hand."""
import warnings

import numpy as np
import pytest

from synth import camera, hand, scene
from synth.raster import Renderer


def _K(w, h, f, cx=None, cy=None):
    return np.array([[f, 0, (w - 1) / 2 if cx is None else cx],
                     [0, f * 1.01, (h - 1) / 2 if cy is None else cy], [0, 0, 1.0]])


@pytest.mark.parametrize("w,h,f,c,r", [(97, 61, 80.0, (0.03, -0.02, 0.6), 0.05),
                                       (64, 128, 150.0, (-0.05, 0.08, 0.9), 0.03)])
def test_sphere_depth_and_silhouette_match_the_analytic_sphere(w, h, f, c, r):
    K = _K(w, h, f, cx=w * 0.45, cy=h * 0.55)
    ren = Renderer(w, h, K)
    ren.capsule(c, c, r, (1, 0, 0))           # a capsule of zero length is a sphere
    ren2 = Renderer(w, h, K)
    ren2.ellipsoid(c, np.eye(3) * r, (0, 1, 0))
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones_like(cols, float)], -1)
    # analytic ray-sphere intersection per pixel
    a = (d * d).sum(-1)
    b = d @ np.asarray(c)
    disc = b * b - a * (np.dot(c, c) - r * r)
    hit = disc >= 0
    t = (b - np.sqrt(np.maximum(disc, 0))) / a
    for rr in (ren, ren2):
        assert np.array_equal(rr.pid >= 0, hit)
        assert np.allclose(rr.zbuf[hit], t[hit], atol=1e-9)
        # normals point from the centre to the surface point, towards the camera
        p = d[hit] * t[hit][:, None]
        n = (p - c) / r
        assert np.allclose(rr.normal[hit], n, atol=1e-4)
        assert ((rr.normal[hit] * p).sum(-1) <= 1e-6).all()      # seen from the front


def test_capsule_and_card_depth():
    w, h = 80, 60
    K = _K(w, h, 70.0)
    ren = Renderer(w, h, K)
    # a capsule parallel to the image plane at depth 0.5, radius 0.02: its front is at 0.48
    ren.capsule((-0.1, 0.0, 0.5), (0.1, 0.0, 0.5), 0.02, (1, 1, 1))
    row = int(round(K[1, 2]))
    for col in range(int(K[0, 2]) - 10, int(K[0, 2]) + 10):
        dy = (row - K[1, 2]) / K[1, 1]
        # exact depth of the ray's hit on the cylinder y^2 + (z - 0.5)^2 = r^2 (any x)
        qa = dy * dy + 1
        qb = 0.5
        t = (qb - np.sqrt(qb * qb - qa * (0.25 - 0.02 ** 2))) / qa
        assert abs(ren.zbuf[row, col] - t) < 1e-9
    # a card in front of part of the capsule wins the depth test there
    ren.card((0.05, 0.0, 0.3), (0.03, 0, 0), (0, 0.03, 0), (0, 0, 1))
    col = int(round(0.05 / 0.3 * K[0, 0] + K[0, 2]))
    assert ren.part[ren.pid[row, col]] == "object" and abs(ren.zbuf[row, col] - 0.3) < 1e-9
    assert ren.pid[row, col] == 1 and ren.pid[row, int(K[0, 2]) - 5] == 0


def _front_hand(rng, z=0.5, pose="open", side="right"):
    """A hand with its palm towards the camera, fingers up, centred in the image."""
    h = hand.Hand(rng, side=side, pose_kind=pose)
    R = np.diag([1.0, -1.0, -1.0])               # y (distal) -> image up, z (palmar) -> camera
    centre = h.local[[0, 5, 9, 13, 17]].mean(axis=0)
    T = np.array([0.0, 0.0, z]) - R @ centre
    return h, R, T


def test_hand_behind_a_nearer_hand_is_hidden():
    rng = np.random.default_rng(21)
    w, h = 160, 120
    K = _K(w, h, 120.0)
    hn, R, T = _front_hand(rng)
    near = scene.PlacedHand(hn, R, T)
    # The far hand is the near one scaled by 1.6 about the camera centre: every ray that
    # meets the far hand meets the near hand first, so nothing of the far hand shows.
    far = scene.PlacedHand(hn, R, T)
    far.xyz = near.xyz * 1.6
    far.radius = near.radius * 1.6
    far.s = near.s * 1.6
    ren = scene.render_scene(np.random.default_rng(0), w, h, K, [near, far], clutter=False, arms=False)
    owner = ren.owner_map()
    assert (owner == 1).sum() == 0 and (owner == 0).sum() > 250
    assert not scene.visibility(ren, far, w, h).any()
    vis_near = scene.visibility(ren, near, w, h)
    assert vis_near.sum() >= 19, vis_near                    # an open palm shows its joints


def test_joint_behind_an_object_is_hidden():
    rng = np.random.default_rng(22)
    w, h = 160, 120
    K = _K(w, h, 120.0)
    hn, R, T = _front_hand(rng)
    ph = scene.PlacedHand(hn, R, T)
    ren = scene.render_scene(np.random.default_rng(0), w, h, K, [ph], clutter=False, arms=False)
    before = scene.visibility(ren, ph, w, h)
    tip = ph.xyz[8]                                           # index tip
    ball = (tip * 0.8, 0.2 * ph.scale)
    ren = scene.render_scene(np.random.default_rng(0), w, h, K, [ph], clutter=False,
                             occluders=[ball], arms=False)
    after = scene.visibility(ren, ph, w, h)
    assert before[8] and not after[8]
    assert after[0] and after[5] and after[9]                 # far from the ball: still seen


def test_joints_of_a_hand_in_a_fist_hide_each_other():
    rng = np.random.default_rng(23)
    w, h = 160, 120
    K = _K(w, h, 120.0)
    hn, R, T = _front_hand(rng, pose="fist")
    # Seen from the back of the hand, the curled finger tips lie behind the knuckles and palm.
    R = np.diag([-1.0, -1.0, 1.0])
    centre = hn.local[[0, 5, 9, 13, 17]].mean(axis=0)
    T = np.array([0.0, 0.0, 0.5]) - R @ centre
    ph = scene.PlacedHand(hn, R, T)
    ren = scene.render_scene(np.random.default_rng(0), w, h, K, [ph], clutter=False, arms=False)
    vis = scene.visibility(ren, ph, w, h)
    assert not vis[[8, 12, 16, 20]].any(), vis
    assert vis[[5, 9, 13]].all(), vis


def test_rendered_hands_show_in_the_pixels_and_boxes_are_tight():
    shown = 0
    for seed in range(12):
        rng = np.random.default_rng([seed, 99])
        w, h = camera.sample_size(rng, 256)
        K = camera.sample_intrinsics(rng, w, h)
        img, ann, bg, ren = scene.make_sample(rng, w, h, K, 2)
        owner = ren.owner_map()
        hand_part = ren.part_map("hand")
        for a in ann:
            idx = [i for i in range(len(ren.owner)) if ren.part[i] == "hand"]
            own = {ren.owner[i] for i in idx}
            k = [o for o in own if ((owner == o) & hand_part).sum() == a["pixels"]]
            assert k, "annotation does not match a rendered hand"
            mask = (owner == k[0]) & hand_part
            # Tight box: every mask pixel inside, every box edge touches the mask.
            x0, y0, x1, y1 = a["box"]
            rows, cols = np.nonzero(mask)
            assert cols.min() - 0.5 == x0 and cols.max() + 0.5 == x1
            assert rows.min() - 0.5 == y0 and rows.max() + 0.5 == y1
            # Visible joints lie on the hand's own pixels, hence inside the box.
            uv = np.asarray(a["uv"])
            for j in np.nonzero(a["visible"])[0]:
                if j in (4, 8, 12, 16, 20):
                    continue              # tips are tested at the centre of their round end
                c, r = int(np.floor(uv[j, 0] + 0.5)), int(np.floor(uv[j, 1] + 0.5))
                assert owner[r, c] == k[0]
            # The hand's pixels differ from the background they cover.
            diff = np.abs(img[mask] - bg[mask]).mean()
            assert diff > 0.02, diff
            shown += 1
    assert shown >= 12


def test_capsules_drawn_at_once_match_capsules_drawn_one_by_one():
    rng = np.random.default_rng(31)
    w, h = 73, 51
    K = _K(w, h, 60.0, cx=40.3, cy=22.9)
    n = 9
    A = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.15, 0.15, n), rng.uniform(0.3, 0.8, n)])
    B = A + rng.normal(0, 0.08, (n, 3))
    B[3] = A[3]                                   # a sphere among them
    rad = rng.uniform(0.01, 0.05, n)
    col = rng.uniform(0, 1, (n, 3))
    one = Renderer(w, h, K)
    one.card((0.0, 0.0, 0.6), (0.1, 0.02, 0.0), (0.0, 0.1, 0.05), (0.5, 0.5, 0.5))
    for i in range(n):
        one.capsule(A[i], B[i], rad[i], col[i])
    many = Renderer(w, h, K)
    many.card((0.0, 0.0, 0.6), (0.1, 0.02, 0.0), (0.0, 0.1, 0.05), (0.5, 0.5, 0.5))
    many.capsules(A, B, rad, col)
    assert (one.pid >= 1).sum() > 200 and (one.pid == 0).sum() > 50
    assert np.array_equal(one.pid, many.pid)
    assert np.allclose(one.zbuf[one.pid >= 0], many.zbuf[many.pid >= 0], rtol=0, atol=1e-12)
    assert np.allclose(one.normal, many.normal, atol=1e-6)
    assert np.allclose(one.albedo, many.albedo, atol=1e-6)


def test_capsule_bounds_of_segments_through_the_camera_plane_do_not_overflow():
    # far off-axis segments that end behind or on the camera plane once overflowed the
    # integer cast of their screen bounds (numpy "invalid value encountered in cast")
    ren = Renderer(256, 256, _K(256, 256, 300.0))
    A = np.array([[3.0, 2.0, -0.5], [0.01, 0.0, 0.0005], [0.0, 0.0, 0.5]])
    B = np.array([[3.0, 2.0, -0.2], [0.02, 0.0, 0.3], [0.01, 0.0, 0.5]])
    with np.errstate(all="raise"), warnings.catch_warnings():
        warnings.simplefilter("error")
        c0, c1, r0, r1 = ren._capsule_boxes(A, B, np.full(3, 0.01))
    assert c1[0] == c0[0]                                       # behind: empty
    assert (c0[1], c1[1], r0[1], r1[1]) == (0, 256, 0, 256)     # through the plane: whole image
    assert 0 < c0[2] < 128 < c1[2] < 256 and 0 < r0[2] <= 128 < r1[2] < 256
