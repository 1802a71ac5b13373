"""A few training steps reduce the losses on a tiny set (detector, then the hand decoder)."""
import os
import random

import numpy as np
import pytest
import torch

from scalehp_ref import train as T
from scalehp_ref.config import get_config
from scalehp_ref.losses import detection_loss, hand_loss, hungarian_match
from scalehp_ref.model import ScaleHP
from scalehp_ref.stickdata import write_dataset


def tiny_model_and_data(tmp_path, n, seed):
    """A random `tiny` model and n prepared stick-figure images (112 x 84)."""
    write_dataset(str(tmp_path / "d"), n, seed=seed, size=(112, 84))
    torch.manual_seed(0)
    cfg = get_config("tiny")
    return cfg, ScaleHP(cfg), T.Prepared(str(tmp_path / "d"), cfg["input"]["long_edge"])


def test_hungarian_match_pairs_nearest_boxes():
    boxes = torch.tensor([[0.2, 0.2, 0.1, 0.1], [0.7, 0.7, 0.2, 0.2], [0.5, 0.5, 0.3, 0.3]])
    logits = torch.zeros(3, 4)
    gt = torch.tensor([[0.71, 0.69, 0.2, 0.2], [0.21, 0.2, 0.1, 0.12]])
    qi, gi = hungarian_match(logits, boxes, gt)
    assert dict(zip(gi.tolist(), qi.tolist())) == {0: 1, 1: 0}


def test_hand_loss_is_zero_at_the_ground_truth():
    rng = np.random.default_rng(0)
    from scalehp_ref.stickdata import random_hand
    xyz = torch.tensor(random_hand(rng, 1.0) + np.array([0.01, -0.02, 0.5]))[None]
    K = torch.tensor([[[300.0, 0, 63.5], [0, 300.0, 47.5], [0, 0, 1]]], dtype=torch.float64)
    size = torch.tensor([[128.0, 96.0]], dtype=torch.float64)
    from scalehp_ref.solver import imr_scale, project
    uv_n = (project(K, xyz) + 0.5) / size[:, None]
    s = imr_scale(xyz)
    out = [{"j2d": uv_n, "j3d": (xyz - xyz[:, :1]) / s, "scale": s}] * 3
    total, terms = hand_loss(out, uv_n, xyz, K, size, torch.tensor([0.1]), 0.03, 1)
    assert float(total) < 1e-8, terms
    out2 = [{"j2d": uv_n + 0.01, "j3d": (xyz - xyz[:, :1]) / s * 1.1, "scale": s * 1.2}] * 3
    total2, terms2 = hand_loss(out2, uv_n, xyz, K, size, torch.tensor([0.1]), 0.03, 1)
    assert all(v > 0 for v in terms2.values()), terms2


def test_camera_space_term_measures_the_solved_depth():
    """--cam-loss: 0 at the ground truth; a 3D layout c times too large solves to c times the
    depth with exact 2D joints, so the term is (c - 1) sum_j |xyz_j|_1 / (21 z_root); degenerate
    solves are left out; off (weight 0) it adds nothing."""
    rng = np.random.default_rng(1)
    from scalehp_ref.solver import imr_scale, project
    from scalehp_ref.stickdata import random_hand
    xyz = torch.stack([torch.tensor(random_hand(rng, 1.0) + np.array(o)) for o in
                       ([0.01, -0.02, 0.5], [-0.05, 0.03, 0.8])])
    K = torch.tensor([[300.0, 0, 63.5], [0, 300.0, 47.5], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3)
    size = torch.tensor([[128.0, 96.0]] * 2, dtype=torch.float64)
    uv_n = (project(K, xyz) + 0.5) / size[:, None]
    s = imr_scale(xyz)
    j3d = (xyz - xyz[:, :1]) / s[:, None, None]
    area = torch.tensor([0.1, 0.1])
    exact = [{"j2d": uv_n, "j3d": j3d, "scale": s}]
    _, terms = hand_loss(exact, uv_n, xyz, K, size, area, 0.03, 0, cam_weight=1.0)
    assert terms["cam_l1"] < 1e-9, terms
    c = 1.25
    big = [{"j2d": uv_n, "j3d": (j3d * c).requires_grad_(), "scale": s}]
    total, terms = hand_loss(big, uv_n, xyz, K, size, area, 0.03, 0, cam_weight=1.0)
    want = float(((c - 1) * xyz.abs().sum(-1).mean(-1) / xyz[:, 0, 2]).mean())
    assert abs(terms["cam_l1"] - want) < 1e-9, (terms["cam_l1"], want)
    total.backward()
    assert float(big[0]["j3d"].grad.abs().sum()) > 0
    off_total, off_terms = hand_loss(big, uv_n, xyz, K, size, area, 0.03, 0)
    assert "cam_l1" not in off_terms
    assert abs(float(total) - float(off_total) - want) < 1e-9
    flat = uv_n.clone()
    flat[1] = flat[1, :1]  # every joint on the root: a degenerate solve, left out of the mean
    one = [{"j2d": flat, "j3d": j3d * c, "scale": s}]
    _, terms = hand_loss(one, uv_n, xyz, K, size, area, 0.03, 0, cam_weight=1.0)
    want0 = float((c - 1) * xyz[0].abs().sum(-1).mean() / xyz[0, 0, 2])
    assert abs(terms["cam_l1"] - want0) < 1e-9, (terms["cam_l1"], want0)


def test_hand_cache_reports_progress_and_caches_the_same_hands(tmp_path, capsys):
    _, model, data = tiny_model_and_data(tmp_path, 8, 11)
    quiet_mem, quiet = T.build_hand_cache(model, data)
    assert "[cache]" not in capsys.readouterr().out
    mem, inst = T.build_hand_cache(model, data, bs=2, progress_every=4)
    lines = [l for l in capsys.readouterr().out.splitlines() if l.startswith("[cache]")]
    assert [l.split()[1] for l in lines] == ["4/8"], lines
    assert "(50.0%)" in lines[0] and "ETA" in lines[0]
    assert len(mem) == len(quiet_mem) == 8 and len(inst) == len(quiet)
    for a, b in zip(inst, quiet):
        assert (a["mem"], a["q"].shape) == (b["mem"], b["q"].shape)
        assert torch.allclose(a["q"], b["q"], atol=1e-5)


def test_hand_cache_can_release_the_images_it_has_cached(tmp_path):
    _, model, data = tiny_model_and_data(tmp_path, 8, 11)
    kept_mem, kept = T.build_hand_cache(model, data, bs=3)
    assert all(it["rgb_small"] is not None for it in data.items)
    mem, inst = T.build_hand_cache(model, data, bs=3, limit=7, release=True)
    assert [it["rgb_small"] is None for it in data.items] == [True] * 7 + [False]
    assert len(mem) == 7 and len(inst) == sum(1 for it in kept if it["mem"] < 7) > 0
    for a, b in zip(inst, kept):
        assert (a["mem"], a["uv_n"].tolist()) == (b["mem"], b["uv_n"].tolist())
        assert torch.allclose(a["q"], b["q"], atol=1e-5)
        assert torch.allclose(mem[a["mem"]][0].float(), kept_mem[b["mem"]][0].float(), atol=1e-2)


def test_few_steps_reduce_detection_and_hand_losses(tmp_path):
    cfg, model, data = tiny_model_and_data(tmp_path, 8, 11)
    idx = list(range(8))

    def det_loss():
        with torch.no_grad():
            return float(detection_loss(model.detector(data.images(idx)), data.gt_boxes(idx))[0])
    before = det_loss()
    T.train_detector(model, data, 40, 4, 1e-3, None, log_every=1000, rng=random.Random(0))
    after = det_loss()
    assert after < 0.7 * before, (before, after)

    mem, inst = T.build_hand_cache(model, data)
    assert 0 < len(inst) <= 8
    b = T.hand_batch(mem, inst, list(range(len(inst))))
    l3 = T.loss_3d_from(cfg)

    def h_loss():
        with torch.no_grad():
            outs = model.hand_decoder(b["q"], b["ref"], b["mem"], b["shapes"])
            return float(hand_loss(outs, b["uv_n"], b["xyz"], b["K"], b["size"], b["area"],
                                   cfg["hand"]["scale_prior_m"], l3)[0])
    before = h_loss()
    T.train_hand(model, mem, inst, 40, 8, 1e-3, None, log_every=1000, rng=random.Random(1))
    after = h_loss()
    assert after < 0.9 * before, (before, after)


def test_joint_stage_trains_the_hand_decoder_through_the_detector(tmp_path):
    cfg, model, data = tiny_model_and_data(tmp_path, 8, 12)
    idx = list(range(4))

    # The hand loss of the matched queries reaches the backbone (the joint stage's point).
    out = model.detector(data.images(idx))
    matches = []
    detection_loss(out, data.gt_boxes(idx), matches)
    assert len(matches) == len(idx)
    hl, terms = T.joint_hand_loss(model, out, data.batch(idx)[1], matches)
    assert hl is not None and "j3d_l1" in terms
    hl.backward()
    g = [p.grad for p in model.detector.backbone.parameters() if p.grad is not None]
    assert g and sum(float(x.abs().sum()) for x in g) > 0
    model.zero_grad()

    def losses():
        with torch.no_grad():
            o = model.detector(data.images(idx))
            m = []
            d = float(detection_loss(o, data.gt_boxes(idx), m)[0])
            return d, float(T.joint_hand_loss(model, o, data.batch(idx)[1], m)[0])
    before = losses()
    before_w = model.hand_decoder.head_3d.layers[-1].weight.clone()
    T.train_detector(model, data, 40, 4, 1e-3, None, log_every=1000, rng=random.Random(0),
                     joint=1.0)
    after = losses()
    assert not torch.equal(before_w, model.hand_decoder.head_3d.layers[-1].weight)
    assert after[0] < 0.7 * before[0] and after[1] < before[1], (before, after)


def test_joint_heatmap_loss_is_lowest_at_the_joints():
    from scalehp_ref.losses import joint_heatmap_loss
    h, w = 6, 8
    uv = torch.tensor([[[0.3, 0.4]] * 21])  # one hand, every joint at one point
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    cx, cy = 0.3 * w - 0.5, 0.4 * h - 0.5
    d2 = ((xs - cx) ** 2 + (ys - cy) ** 2).float().reshape(1, -1, 1).expand(1, -1, 21)
    good = torch.where(d2 == d2.min(), 6.0, -6.0)
    bad = torch.where(d2 == d2.max(), 6.0, -6.0)
    assert float(joint_heatmap_loss(good, (h, w), [uv])) < 0.05
    assert float(joint_heatmap_loss(bad, (h, w), [uv])) > 1.0
    assert float(joint_heatmap_loss(bad, (h, w), [torch.zeros(0, 21, 2)])) > 0  # negatives only


def test_heatmap_head_trains_and_stays_out_of_the_model_file(tmp_path):
    _, model, data = tiny_model_and_data(tmp_path, 4, 13)
    T.attach_heatmap_head(model)
    idx = list(range(4))
    with torch.no_grad():
        before = float(T.heatmap_term(model, model.detector(data.images(idx)), data.batch(idx)[1]))
    T.train_detector(model, data, 30, 4, 1e-3, None, log_every=1000, rng=random.Random(0),
                     heatmap=1.0)
    with torch.no_grad():
        after = float(T.heatmap_term(model, model.detector(data.images(idx)), data.batch(idx)[1]))
    assert after < before, (before, after)
    assert "aux_heatmap.layers.0.weight" in model.state_dict()
    assert not any(k.startswith("aux_") for k in model.state_dict_for_export())


def test_out_indices_override_adds_a_stride_4_level():
    import argparse
    args = argparse.Namespace(scale_token=None, scale_prior=None, long_edge=None,
                              out_indices="0,1,2")
    cfg = T.config_from_args(get_config("tiny"), args)
    assert cfg["backbone"]["out_indices"] == [0, 1, 2] and cfg["num_feature_levels"] == 4
    torch.manual_seed(0)
    model = ScaleHP(cfg).eval()
    cap = {}
    with torch.no_grad():
        model.detector(torch.randn(1, 3, 96, 72), capture=cap)
    assert tuple(cap["backbone_out0"].shape[2:]) == (24, 18)   # stride 4
    assert tuple(cap["backbone_out2"].shape[2:]) == (6, 5)     # stride 16 (padded)
    for bad in ("2,1", "0,9", "a,b"):
        args.out_indices = bad
        with pytest.raises(ValueError, match="out_indices|out-indices"):
            T.config_from_args(get_config("tiny"), args)


def test_a_stage_of_zero_steps_is_already_done():
    assert T.Budget(0, None).progress(0) >= 1.0
    assert T.Budget(0, 30.0).progress(0) >= 1.0
    assert T.Budget(10, None).progress(5) == 0.5


def _project_uv_n(item, t):
    from scalehp_ref.data import project_np
    return (project_np(item["K"], t["xyz"]) + 0.5) / np.array(item["size"], dtype=np.float64)


def test_augment_keeps_projection_boxes_and_image_together(tmp_path):
    _, _, data = tiny_model_and_data(tmp_path, 6, 14)
    idx = list(range(6))
    x0, items0 = data.batch(idx)
    for t in (t for it in items0 for t in it["targets"]):
        assert t.get("pose", True)
    rng = random.Random(3)
    for aug in (T.Augment(1.0, (1.6, 1.6)), T.Augment(0.0, (0.7, 0.7)), T.Augment(0.5, (0.6, 2.0))):
        for _ in range(4):
            x, items = data.batch(idx, aug, rng)
            assert x.shape == x0.shape and torch.isfinite(x).all()
            for it, it0 in zip(items, items0):
                z = aug.zoom[0]
                if z > 1 and len(it0["targets"]) == 1 and (it0["targets"][0]["box"][2:] * z < 1).all():
                    assert it["targets"][0]["pose"]  # a hand that fits is kept in view
                for t in it["targets"]:
                    # the new 3D joints through the new K land on the new 2D joints
                    np.testing.assert_allclose(_project_uv_n(it, t), t["uv_n"], atol=1e-9)
                    cx, cy, w, h = t["box"]
                    assert 0 <= cx - w / 2 and cx + w / 2 <= 1 and 0 <= cy - h / 2 and cy + h / 2 <= 1
                    if t["pose"]:  # an uncut hand's joints stay inside its box (margin 3 px)
                        m = 4 / np.array(it["size"])
                        assert (t["uv_n"] >= [cx - w / 2, cy - h / 2] - m).all()
                        assert (t["uv_n"] <= [cx + w / 2, cy + h / 2] + m).all()

    # the pixels move as the targets do: a bright spot follows its point under each map
    img = torch.zeros(1, 3, 40, 50)
    img[0, :, 12, 31] = 10.0  # pixel centre (31, 12) -> normalized ((31.5)/50, (12.5)/40)
    p = np.array([31.5 / 50, 12.5 / 40])
    item = {"K": np.eye(3), "size": (50, 40),
            "targets": [{"box": np.array([p[0], p[1], 0.1, 0.1]), "uv_n": p[None],
                         "xyz": np.array([[0.0, 0.0, 1.0]])}]}

    class Fixed(T.Augment):
        def __init__(self, m):
            super().__init__(0.5, (1.0, 1.0))
            self.m = m

        def sample(self, rng, item=None):
            return self.m
    for m in ((-1.0, 1.0, 1.0, 0.0), (2.0, -0.5, 2.0, -0.2), (-0.8, 0.9, 0.8, 0.1)):
        y, (it,) = Fixed(m).apply(img, [item], rng)
        q = it["targets"][0]["uv_n"][0]
        s = y[0, 0]
        ys, xs = torch.meshgrid(torch.arange(40.0), torch.arange(50.0), indexing="ij")
        c = np.array([float((s * (xs + 0.5)).sum() / s.sum()) / 50,
                      float((s * (ys + 0.5)).sum() / s.sum()) / 40])
        np.testing.assert_allclose(c, q, atol=0.6 / 40)


def test_mirror_twice_is_the_identity(tmp_path):
    _, _, data = tiny_model_and_data(tmp_path, 2, 15)
    it = data.batch([0])[1][0]
    once = T.transform_item(it, -1.0, 1.0, 1.0, 0.0)
    twice = T.transform_item(once, -1.0, 1.0, 1.0, 0.0)
    np.testing.assert_allclose(twice["K"], it["K"], atol=1e-12)
    assert not np.allclose(once["K"], it["K"])
    for a, b in zip(twice["targets"], it["targets"]):
        for k in ("box", "uv_n", "xyz"):
            np.testing.assert_allclose(a[k], b[k], atol=1e-12)


def test_augment_rejects_bad_settings_and_trains():
    import argparse
    for flip, zoom in ((1.5, (1, 1)), (0.5, (2, 1)), (0.5, (0.0, 1))):
        with pytest.raises(ValueError):
            T.Augment(flip, zoom)
    for flip, zoom in ((0.5, (2.0, 1.0)), (1.5, None)):
        with pytest.raises(SystemExit, match="--flip/--zoom"):
            T.augment_from_args(argparse.Namespace(flip=flip, zoom=zoom))
    assert T.augment_from_args(argparse.Namespace(flip=0.0, zoom=None)) is None
    assert T.augment_from_args(argparse.Namespace(flip=0.0, zoom=(0.8, 1.5))).zoom == (0.8, 1.5)


def parse_train(*options):
    """ref.py train's arguments, parsed; a refusal as argparse's message (exit status 2)."""
    import contextlib
    import io
    import ref
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            return ref.parser().parse_args(["train", "--data", "d", "--out", "r", *options])
        except SystemExit as e:
            assert e.code == 2
            return err.getvalue().strip().splitlines()[-1]


def test_flip_and_zoom_are_read_as_the_other_numbers_and_refused_by_name():
    """--flip was float(): "1_0" read 10 (then refused without the option's name) and "１" 1;
    --zoom's numbers too, and its range error named neither option."""
    args = parse_train("--flip", " 0.25", "--zoom", "0.8, 1.5e0")
    assert (args.flip, args.zoom) == (0.25, (0.8, 1.5))
    for flag, value, said in (("--flip", "1_0", "expected a number, got '1_0'"),
                              ("--flip", "\uff11", "expected a number"),
                              ("--flip", "1.5", "must be a probability in [0, 1], got 1.5"),
                              ("--flip", "nan", "expected a finite number"),
                              ("--zoom", "1_0,2", "expected LO,HI (e.g. 1,2), got '1_0,2'"),
                              ("--zoom", "2", "expected LO,HI"),
                              ("--zoom", "1,2,3", "expected LO,HI"),
                              ("--zoom", "2,1", "needs 0.1 <= LO <= HI <= 10, got 2,1"),
                              ("--zoom", "nan,1", "needs 0.1 <= LO <= HI <= 10")):
        msg = parse_train(flag, value)
        assert isinstance(msg, str) and msg.startswith(f"ref.py train: error: argument {flag}: {said}"), \
            (flag, value, msg)


def test_detector_stage_trains_with_augmentation(tmp_path):
    _, model, data = tiny_model_and_data(tmp_path, 8, 16)
    hist = T.train_detector(model, data, 30, 4, 1e-3, None, log_every=1000, rng=random.Random(0),
                            joint=1.0, aug=T.Augment(0.5, (0.7, 1.6)))
    assert all(np.isfinite(hist)) and np.mean(hist[-5:]) < np.mean(hist[:5]), hist


def test_detector_stage_trains_with_the_camera_space_term(tmp_path):
    _, model, data = tiny_model_and_data(tmp_path, 8, 17)
    hist = T.train_detector(model, data, 30, 4, 1e-3, None, log_every=1000, rng=random.Random(0),
                            joint=1.0, cam=1.0)
    assert all(np.isfinite(hist)) and np.mean(hist[-5:]) < np.mean(hist[:5]), hist


def test_procrustes_term_ignores_pose_and_size_and_matches_the_metric():
    """--pa-loss: 0 for the true hand rotated, scaled and moved; on other layouts the PA-MPJPE
    of metrics (where that does not reflect); its gradient reaches the 3D joints; off it adds
    nothing."""
    from scalehp_ref.losses import procrustes_l2
    from scalehp_ref.metrics import procrustes_freihand
    from scalehp_ref.solver import imr_scale, project
    from scalehp_ref.stickdata import random_hand
    rng = np.random.default_rng(2)
    xyz = torch.stack([torch.tensor(random_hand(rng, 1.0) + np.array(o)) for o in
                       ([0.01, -0.02, 0.5], [-0.05, 0.03, 0.8], [0.0, 0.0, 0.4])])
    s = imr_scale(xyz)
    j3d = (xyz - xyz[:, :1]) / s[:, None, None]
    q, _ = torch.linalg.qr(torch.tensor(rng.normal(size=(3, 3, 3))))
    q = q * torch.sign(torch.linalg.det(q))[:, None, None]
    moved = torch.tensor([0.7, 1.0, 2.5], dtype=torch.float64)[:, None, None] * (j3d @ q) + 0.3
    assert float(procrustes_l2(moved, j3d).max()) < 1e-12
    other = j3d + torch.tensor(rng.normal(scale=0.3, size=j3d.shape))
    got = procrustes_l2(other, j3d)
    for i in range(3):
        g, p = j3d[i].numpy(), other[i].numpy()
        assert abs(float(got[i]) - np.linalg.norm(g - procrustes_freihand(g, p), axis=1).mean()) < 1e-9
    K = torch.tensor([[300.0, 0, 63.5], [0, 300.0, 47.5], [0, 0, 1]], dtype=torch.float64).expand(3, 3, 3)
    size = torch.tensor([[128.0, 96.0]] * 3, dtype=torch.float64)
    uv_n = (project(K, xyz) + 0.5) / size[:, None]
    area = torch.tensor([0.1, 0.1, 0.1])
    out = [{"j2d": uv_n, "j3d": other.clone().requires_grad_(), "scale": s}]
    total, terms = hand_loss(out, uv_n, xyz, K, size, area, 0.03, 0, pa_weight=2.0)
    assert abs(terms["j3d_pa"] - float(got.mean())) < 1e-12
    total.backward()
    assert float(out[0]["j3d"].grad.abs().sum()) > 0
    off_total, off_terms = hand_loss(out, uv_n, xyz, K, size, area, 0.03, 0)
    assert "j3d_pa" not in off_terms
    assert abs(float(total) - float(off_total) - 2.0 * float(got.mean())) < 1e-9


def test_hand_stage_trains_with_the_procrustes_term(tmp_path):
    _, model, data = tiny_model_and_data(tmp_path, 8, 18)
    mem, inst = T.build_hand_cache(model, data)
    hist = T.train_hand(model, mem, inst, 30, 8, 1e-3, None, log_every=1000,
                        rng=random.Random(0), pa=1.0)
    assert all(np.isfinite(hist)) and np.mean(hist[-5:]) < np.mean(hist[:5]), hist


def fake_cache(shape_counts):
    """A cache with the given number of hands per memory shape (one image per hand)."""
    mem, inst = [], []
    for shapes, n in shape_counts:
        for _ in range(n):
            mem.append((torch.zeros(1, 4), shapes))
            inst.append({"mem": len(mem) - 1, "q": torch.zeros(4), "ref": torch.zeros(4),
                         "uv_n": np.zeros((21, 2)), "xyz": np.zeros((21, 3)), "K": np.eye(3),
                         "size": np.ones(2), "box": np.ones(4)})
    return mem, inst


def test_bucket_sampler_fills_every_batch_from_one_shape_and_draws_hands_uniformly():
    shapes = [((32, 32), (16, 16)), ((32, 18), (16, 9)), ((18, 32), (9, 16))]
    mem, inst = fake_cache(zip(shapes, (60, 7, 33)))
    sampler = T.HandSampler(mem, inst, "bucket")
    rng, counts = random.Random(3), np.zeros(len(inst))
    for _ in range(3000):
        idx = sampler(16, rng)
        assert len(idx) == 16 and T.hand_batch(mem, inst, idx)["q"].shape[0] == 16
        np.add.at(counts, idx, 1)
    share = np.array([counts[:60].sum(), counts[60:67].sum(), counts[67:].sum()]) / counts.sum()
    assert np.allclose(share, [0.60, 0.07, 0.33], atol=0.03), share
    assert counts.min() > 0.5 * counts.mean(), (counts.min(), counts.mean())


def test_draw_sampler_keeps_the_old_stream_and_underuses_rare_shapes():
    shapes = [((32, 32), (16, 16)), ((32, 18), (16, 9))]
    mem, inst = fake_cache(zip(shapes, (80, 20)))
    sampler = T.HandSampler(mem, inst, "draw")
    a, b = random.Random(5), random.Random(5)
    assert sampler(16, a) == [b.randrange(100) for _ in range(16)]
    # a batch keeps the hands of the shape most of its draws have: the rare one (20% of the
    # hands) almost never
    rng = random.Random(6)
    kept = [T.hand_batch(mem, inst, sampler(16, rng))["shapes"][0] for _ in range(300)]
    assert sum(s == (32, 18) for s in kept) < 0.05 * len(kept)


def test_hand_sampler_rejects_an_unknown_mode():
    mem, inst = fake_cache([(((8, 8),), 3)])
    with pytest.raises(ValueError, match="bucket, draw"):
        T.HandSampler(mem, inst, "shuffle")


def test_update_guard_skips_a_bad_update_and_stops_a_run_of_them(capsys):
    g = T.UpdateGuard("det", limit=3)
    assert g.ok(0, torch.tensor(1.5), torch.tensor(0.2))
    assert not g.ok(1, torch.tensor(float("nan")), torch.tensor(0.2))
    assert not g.ok(2, torch.tensor(1.0), torch.tensor(float("inf")))
    assert g.ok(3, torch.tensor(1.0), torch.tensor(0.3))  # a good step resets the count
    assert "step 1: loss nan, gradient norm 0.2: not finite, update skipped" in capsys.readouterr().out
    for step in (4, 5):
        assert not g.ok(step, torch.tensor(float("nan")), torch.tensor(float("nan")))
    with pytest.raises(T.TrainingDiverged, match="step 6: 3 updates in a row .* No checkpoint was written yet"):
        g.ok(6, torch.tensor(float("nan")), torch.tensor(0.1))


def test_a_diverging_run_stops_and_leaves_the_last_good_checkpoint(tmp_path):
    _, model, data = tiny_model_and_data(tmp_path, 8, 18)
    ckpt = str(tmp_path / "last.pt")
    T.train_detector(model, data, 10, 4, 1e-3, ckpt, log_every=1000, ckpt_every=5, rng=random.Random(0))
    # an absurd learning rate: the weights blow up on the first update and the next forward
    # pass overflows; the run stops there instead of failing inside the matcher
    with pytest.raises(T.TrainingDiverged,
                       match=r"the model.s decoder (logits|boxes) are not finite.*last\.pt \(stage det, step 10\)"):
        T.train_detector(model, data, 20, 4, 1e6, ckpt, start=10, log_every=1000, ckpt_every=1,
                         rng=random.Random(0))
    st = torch.load(ckpt)
    assert st["step"] == 10 and all(torch.isfinite(v).all() for v in st["model"].values()
                                    if v.is_floating_point())
    # and weights that are not finite are never written over it
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    with pytest.raises(T.TrainingDiverged, match="holds values that are not finite, so it is not saved"):
        T.save_ckpt(ckpt, model, None, "det", 11)
    assert torch.load(ckpt)["step"] == 10


def test_a_hand_stage_without_hands_says_whether_the_data_or_the_detector_lacks_them(tmp_path, monkeypatch):
    """Stage 2 trains on the ground-truth hands a detector query overlaps. With none it stopped
    asking whether hands.json lists any, also when it did and the detector had matched none."""
    import ref
    write_dataset(str(tmp_path / "d"), 3, seed=9, size=(96, 72))  # one hand per image
    args = ref.parser().parse_args(["train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r"),
                                    "--config", "tiny", "--det-steps", "0", "--hand-steps", "1"])
    monkeypatch.setattr(T, "best_iou_queries", lambda boxes, gt, min_iou: ([], []))
    with pytest.raises(SystemExit, match="no detector query overlaps any of the 3 ground-truth hands in them "
                                         "by IoU 0.1: the detector is not trained enough"):
        T.run(args)


def test_threads_and_batches_past_their_bounds_are_refused_by_name():
    """--threads 2^31 was torch's RuntimeError and 2^32 + 1 wrapped to one thread; --batch and
    --hand-batch 10^6 ended in the allocator's traceback."""
    for flag, value, most in (("--threads", "2147483648", 1024), ("--threads", "4294967297", 1024),
                              ("--batch", "1000000", 1024), ("--hand-batch", "1000000", 8192)):
        assert parse_train(flag, value) == \
            f"ref.py train: error: argument {flag}: needs a whole number <= {most}, got '{value}'"
    args = parse_train("--threads", "1024", "--batch", "1024", "--hand-batch", "8192")
    assert (args.threads, args.batch, args.hand_batch) == (1024, 1024, 8192)


def test_a_run_out_of_memory_is_one_line_naming_the_option_to_lower(tmp_path, monkeypatch):
    import ref
    write_dataset(str(tmp_path / "d"), 3, seed=9, size=(96, 72))
    reason = ("DefaultCPUAllocator: can't allocate memory: you tried to allocate 99 bytes. Error code 12 "
              "(Cannot allocate memory)")

    def oom(*args, **kwargs):
        raise RuntimeError(reason + "\nException raised from allocate_cpu at ...")
    train = ["train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--config", "tiny",
             "--batch", "2", "--hand-batch", "4"]
    real_hand_loss = T.hand_loss
    monkeypatch.setattr(T, "detection_loss", oom)
    with pytest.raises(SystemExit) as e:
        ref.cmd_train(ref.parser().parse_args([*train, "--det-steps", "2", "--hand-steps", "0"]))
    assert e.value.code == (f"error: stage det with --batch 2: out of memory ({reason}): lower --batch. "
                            "No checkpoint was written yet")
    monkeypatch.setattr(T, "best_iou_queries", lambda boxes, gt, min_iou: (list(range(len(gt))),
                                                                           list(range(len(gt)))))
    monkeypatch.setattr(T, "hand_loss", oom)
    with pytest.raises(SystemExit) as e:
        ref.cmd_train(ref.parser().parse_args([*train, "--det-steps", "0", "--hand-steps", "2"]))
    assert e.value.code.startswith(f"error: stage hand with --hand-batch 4: out of memory ({reason}): lower "
                                   f"--hand-batch. {tmp_path / 'r' / 'last.pt'} (stage hand, step 0)"), e.value.code
    # the final --export, after the checkpoint holds the model, points to it
    import scalehp_ref.model_io as M
    monkeypatch.setattr(T, "hand_loss", real_hand_loss)
    monkeypatch.setattr(M, "export_model", oom)
    with pytest.raises(SystemExit) as e:
        ref.cmd_train(ref.parser().parse_args([*train, "--det-steps", "0", "--hand-steps", "1", "--out",
                                               str(tmp_path / "r3"), "--export", str(tmp_path / "m.safetensors")]))
    ckpt = tmp_path / "r3" / "last.pt"
    assert e.value.code == (f"error: --export: out of memory; the trained model is in {ckpt}: "
                            f"`ref.py export --checkpoint {ckpt} --out FILE` writes it"), e.value.code
    assert ckpt.exists() and not (tmp_path / "m.safetensors").exists()
    # any other RuntimeError is not taken for one
    monkeypatch.setattr(T, "hand_loss", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("shape mismatch")))
    with pytest.raises(RuntimeError, match="shape mismatch"):
        ref.cmd_train(ref.parser().parse_args([*train, "--det-steps", "0", "--hand-steps", "2",
                                               "--out", str(tmp_path / "r2")]))


def test_init_from_a_heatmap_run_drops_or_keeps_its_training_only_head(tmp_path):
    """--init-from a --heatmap run's checkpoint refused it ("Unexpected key(s) ...
    aux_heatmap"), though export drops the head: a run without --heatmap now drops it, one
    with --heatmap keeps it, and one with --heatmap from a source without a head starts a
    fresh one."""
    import ref
    write_dataset(str(tmp_path / "d"), 2, seed=9, size=(96, 72))

    def train(out, *options):  # a run from a source takes its configuration
        config = () if "--init-from" in options else ("--config", "tiny")
        return T.run(ref.parser().parse_args(["train", "--data", str(tmp_path / "d"), "--out",
                                              str(tmp_path / out), *config, "--batch", "2",
                                              "--det-steps", "1", "--hand-steps", "0", *options])).state_dict()
    heat = train("heat", "--heatmap", "0.5")
    plain = train("plain")
    src = str(tmp_path / "heat" / "last.pt")
    for out, options in (("s2", ("--init-stage", "2")), ("s1", ("--det-steps", "0"))):
        got = train(out, "--init-from", src, *options)
        assert not any(k.startswith("aux_") for k in got)
        assert all(torch.equal(got[k], heat[k]) for k in got)
    kept = train("kept", "--init-from", src, "--det-steps", "0", "--heatmap", "0.5")
    assert set(kept) == set(heat) and all(torch.equal(kept[k], heat[k]) for k in heat)
    fresh = train("fresh", "--init-from", str(tmp_path / "plain" / "last.pt"), "--det-steps", "0",
                  "--heatmap", "0.5")
    assert any(k.startswith("aux_") for k in fresh) and all(torch.equal(fresh[k], plain[k]) for k in plain)


def test_a_dataset_without_hands_is_refused_before_stage_1_when_stage_2_will_run(tmp_path, monkeypatch):
    """It was refused only after all of stage 1 ("holds no training hand for stage 2")."""
    import json
    import ref
    write_dataset(str(tmp_path / "d"), 3, seed=9, size=(96, 72))
    (tmp_path / "d" / "hands.json").write_text(json.dumps([[], [], []]))
    train = ["train", "--data", str(tmp_path / "d"), "--config", "tiny", "--batch", "2", "--det-steps", "1"]
    called = []
    real = T.train_detector
    monkeypatch.setattr(T, "train_detector", lambda *a, **k: called.append(1) or real(*a, **k))
    with pytest.raises(SystemExit) as e:
        T.run(ref.parser().parse_args([*train, "--out", str(tmp_path / "r"), "--hand-steps", "1"]))
    assert e.value.code == (f"error: {tmp_path / 'd'}: its 3 images hold no training hand for stage 2: none of "
                            "their images lists a ground-truth hand (does hands.json list any?); --hand-steps 0 "
                            "skips stage 2")
    assert not called and not (tmp_path / "r" / "last.pt").exists()
    T.run(ref.parser().parse_args([*train, "--out", str(tmp_path / "r1"), "--hand-steps", "0"]))  # stage 1 alone
    assert called


def test_a_model_file_never_replaces_a_training_checkpoint(tmp_path, monkeypatch):
    """export --checkpoint RUN/last.pt --out RUN/last.pt and train --export RUN/last.pt wrote
    the model file over the run's checkpoint (exit 0). Both are refused before any work, by
    another spelling of the path or a hard link too, and so is any other training checkpoint
    or the run's lock as the file to write."""
    import ref
    write_dataset(str(tmp_path / "d"), 2, seed=9, size=(96, 72))
    run_dir = tmp_path / "run"
    train = ["train", "--data", str(tmp_path / "d"), "--out", str(run_dir), "--config", "tiny",
             "--batch", "2", "--det-steps", "1", "--hand-steps", "0"]
    T.run(ref.parser().parse_args(train))
    ckpt = run_dir / "last.pt"
    os.link(ckpt, tmp_path / "linked.pt")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "last.pt").write_bytes(ckpt.read_bytes())
    before = ckpt.read_bytes()
    for out in (ckpt, run_dir / "." / "last.pt", tmp_path / "linked.pt"):
        with pytest.raises(SystemExit) as e:
            ref.cmd_export(ref.parser().parse_args(["export", "--checkpoint", str(ckpt), "--out", str(out)]))
        assert e.value.code == (f"error: --out {out}: is the training checkpoint {ckpt}, which the model file "
                                "would replace: give another file")
    with pytest.raises(SystemExit, match=r"other/last.pt: is a training checkpoint, which the model file would"):
        ref.cmd_export(ref.parser().parse_args(["export", "--checkpoint", str(ckpt), "--out",
                                                str(tmp_path / "other" / "last.pt")]))
    # export --out RUN/.lock: replaced by a rename, the running run's lock would be on a file no
    # other run sees
    with pytest.raises(SystemExit, match=r"--out .*/run/.lock: is a training run's lock file"):
        ref.cmd_export(ref.parser().parse_args(["export", "--checkpoint", str(ckpt), "--out",
                                                str(run_dir / ".lock")]))
    # a zip that torch.save did not write (an .npz) is not taken for a checkpoint
    np.savez(tmp_path / "arrays.npz", a=np.zeros(3))
    ref.cmd_export(ref.parser().parse_args(["export", "--checkpoint", str(ckpt), "--out",
                                            str(tmp_path / "arrays.npz")]))
    assert (tmp_path / "arrays.npz").read_bytes()[:4] != b"PK\x03\x04"
    monkeypatch.setattr(T, "Prepared", lambda *a, **k: pytest.fail("the data was loaded"))
    for export, said in ((ckpt, f"is the training checkpoint {run_dir / 'last.pt'}"),
                         (run_dir / "." / "last.pt", "is the training checkpoint"),
                         (run_dir / ".lock", "is the run's lock file"),
                         (tmp_path / "other" / "last.pt", "is a training checkpoint")):
        with pytest.raises(SystemExit) as e:
            T.run(ref.parser().parse_args([*train, "--export", str(export)]))
        assert e.value.code.startswith(f"error: --export {export}: {said}"), e.value.code
    # a fresh run, whose checkpoint is not written yet, is refused the same
    with pytest.raises(SystemExit, match="is the training checkpoint"):
        T.run(ref.parser().parse_args([*train, "--out", str(tmp_path / "new"), "--export",
                                       str(tmp_path / "new" / "last.pt")]))
    assert ckpt.read_bytes() == before and (tmp_path / "other" / "last.pt").read_bytes() == before
    assert not (tmp_path / "new").exists()


def refused(args):
    """T.run's refusal of args (its "error: ..." line), or None where it ran. The exception is
    dropped here, and with it the run's frame and its lock on --out."""
    try:
        T.run(args)
    except SystemExit as e:
        return e.code
    return None


def test_a_resumed_run_refuses_options_other_than_those_it_was_started_with(tmp_path, monkeypatch, capsys):
    """The checkpoint kept no options: a resume dropped --config, --scale-token and --init-from,
    applied another --lr, --batch or --det-steps mid-schedule, and another --joint ended in
    torch's "parameter group that doesn't match" once the data had loaded. The options are kept
    and each that differs is named, with both values, before the data loads; --threads,
    --box-threshold, --export, --fp16 and stage 2's options before stage 2 has begun may differ."""
    import ref
    write_dataset(str(tmp_path / "d"), 3, seed=9, size=(96, 72))
    out = tmp_path / "r"
    ckpt = out / "last.pt"
    base = ["train", "--data", str(tmp_path / "d"), "--out", str(out), "--config", "tiny", "--batch", "2",
            "--det-steps", "2", "--lr", "1e-4"]
    parse = lambda *options: ref.parser().parse_args([*base, *options])
    T.run(parse("--hand-steps", "0"))
    loaded = T.Prepared
    monkeypatch.setattr(T, "Prepared", lambda *a, **k: pytest.fail("the data was loaded"))
    tail = ": resume with the options the run was started with, or use a new --out"
    assert refused(parse("--hand-steps", "0", "--lr", "0.001")) == \
        f"error: {ckpt} was started with --lr 0.0001; this command gives --lr 0.001{tail}"
    assert refused(parse("--hand-steps", "0", "--lr", "0.001", "--batch", "4")) == \
        f"error: {ckpt} was started with --batch 2, --lr 0.0001; this command gives --batch 4, --lr 0.001{tail}"
    src = tmp_path / "src.pt"
    src.write_bytes(ckpt.read_bytes())
    for options, was, now in ((("--config", "small"), "--config tiny", "--config small"),
                              (("--scale-token", "none"), "no --scale-token", "--scale-token none"),
                              (("--init-from", str(src)), "no --init-from", f"--init-from {src}"),
                              (("--det-steps", "3"), "--det-steps 2", "--det-steps 3"),
                              (("--joint", "0.5"), "--joint 0", "--joint 0.5"),
                              (("--zoom", "1,2"), "no --zoom", "--zoom 1,2"),
                              (("--heatmap", "0.5"), "--heatmap 0", "--heatmap 0.5")):
        args = parse("--hand-steps", "0", *options)
        if "--init-from" in options:
            args.config = None  # refused beside a source, whose configuration the run takes
        assert refused(args) == f"error: {ckpt} was started with {was}; this command gives {now}{tail}", options
    # what changes neither the weights nor the schedule, and stage 2's options before it begins
    monkeypatch.setattr(T, "Prepared", loaded)
    monkeypatch.setattr(T, "best_iou_queries", lambda boxes, gt, min_iou: (list(range(len(gt))),
                                                                           list(range(len(gt)))))
    assert refused(parse("--threads", "2", "--box-threshold", "0.2", "--fp16", "--export",
                         str(tmp_path / "m.safetensors"), "--hand-steps", "2", "--hand-lr", "1e-3")) is None
    assert torch.load(str(ckpt))["options"]["hand_lr"] == 1e-3
    assert refused(parse("--hand-steps", "3", "--hand-lr", "3e-4")) == (
        f"error: {ckpt} was started with --hand-steps 2, --hand-lr 0.001; this command gives --hand-steps 3, "
        f"--hand-lr 0.0003{tail}")
    # a checkpoint of an older ref.py keeps no options: resumed with a note, its heatmap head
    # (or none) the one option it tells
    state = torch.load(str(ckpt))
    del state["options"]
    torch.save(state, str(ckpt))
    capsys.readouterr()
    assert refused(parse("--hand-steps", "2", "--heatmap", "0.5")) == (
        f"error: {ckpt} was started with no --heatmap (its checkpoint holds no heatmap head); this command "
        f"gives --heatmap 0.5{tail}")
    assert refused(parse("--hand-steps", "2", "--hand-lr", "1e-3", "--batch", "4")) is None
    assert f"note: {ckpt} keeps no record of its run's options (an older ref.py wrote it)" in capsys.readouterr().err


def test_a_run_records_the_configuration_it_used_and_one_from_a_source_none(tmp_path):
    """--init-from SRC --config tiny trained SRC's configuration and recorded --config tiny (now
    refused, test_cli), and without --config recorded its default, small. A run from a source
    records no --config; one without, the configuration it used, --config left out or not; and
    a checkpoint of a run from a source that recorded --config's default (an older ref.py)
    resumes without it."""
    import ref
    write_dataset(str(tmp_path / "d"), 2, seed=9, size=(96, 72))
    parse = lambda *options: ref.parser().parse_args(["train", "--data", str(tmp_path / "d"), "--batch", "2",
                                                       "--det-steps", "1", "--hand-steps", "0", *options])
    left_out, given = (T.run_options(parse("--out", "r", *c))["config"] for c in ((), ("--config", "small")))
    assert left_out == given == "small"
    T.run(parse("--out", str(tmp_path / "src"), "--config", "tiny"))
    src = str(tmp_path / "src" / "last.pt")
    assert torch.load(src)["options"]["config"] == "tiny"
    from_src = ("--out", str(tmp_path / "r"), "--init-from", src)
    T.run(parse(*from_src))
    ckpt = str(tmp_path / "r" / "last.pt")
    state = torch.load(ckpt)
    assert state["options"]["config"] is None and state["cfg"]["name"] == "tiny"
    state["options"]["config"] = "small"
    torch.save(state, ckpt)
    assert refused(parse(*from_src)) is None


def test_export_of_a_run_before_stage_2_says_so(tmp_path, capsys, monkeypatch):
    """A checkpoint of a run stopped in stage det (its hand decoder never trained) was exported
    without a word. The model file is still written (a detector-only one is legitimate), with
    a note on stderr naming the stage and step; a checkpoint in stage 2's steps has none."""
    import ref
    write_dataset(str(tmp_path / "d"), 2, seed=9, size=(96, 72))
    train = ["train", "--data", str(tmp_path / "d"), "--config", "tiny", "--batch", "2", "--hand-batch", "2",
             "--det-steps", "1"]
    T.run(ref.parser().parse_args([*train, "--out", str(tmp_path / "det"), "--hand-steps", "0"]))
    ckpt = tmp_path / "det" / "last.pt"
    stopped = torch.load(str(ckpt))
    stopped.update(stage="det", step=1, options={**stopped["options"], "det_steps": 2000})
    torch.save(stopped, str(tmp_path / "stopped.pt"))
    monkeypatch.setattr(T, "best_iou_queries", lambda boxes, gt, min_iou: (list(range(len(gt))),
                                                                           list(range(len(gt)))))
    T.run(ref.parser().parse_args([*train, "--out", str(tmp_path / "whole"), "--hand-steps", "1"]))
    out = tmp_path / "m.safetensors"
    capsys.readouterr()
    for source, note in ((tmp_path / "stopped.pt", "stopped in stage det at step 1 of 2000"),
                         (ckpt, "is at the end of stage det (stage hand, step 0)"),
                         (tmp_path / "whole" / "last.pt", None)):
        ref.cmd_export(ref.parser().parse_args(["export", "--checkpoint", str(source), "--out", str(out)]))
        got = capsys.readouterr()
        assert got.out.startswith(f"wrote {out}") and out.stat().st_size > 0
        if note is None:
            assert got.err == "", got.err
        else:
            assert got.err == (f"note: {source} {note}: stage 2 has not run, so {out} is a detector-only model "
                               "file whose hand decoder is untrained (random weights)\n"), got.err
        out.unlink()
