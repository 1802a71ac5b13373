"""The reference metrics against the shared FreiHAND-protocol vectors."""
import json
import os

import numpy as np

from scalehp_ref.metrics import auc, match_boxes, pose_errors, size_class, summarize

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))


def test_shared_metric_vectors():
    with open(os.path.join(ROOT, "tests", "data", "metrics_cases.json")) as f:
        d = json.load(f)
    assert d["format"] == "scalehp.metrics_cases.v1"
    gt, pred, exp = np.array(d["gt"]), np.array(d["pred"]), d["expected"]
    errs = [pose_errors(g, p) for g, p in zip(gt, pred)]
    np.testing.assert_allclose(np.mean([e["cs"] for e in errs]), exp["cs_mpjpe"], rtol=1e-9)
    np.testing.assert_allclose(np.mean([e["r"] for e in errs]), exp["r_mpjpe"], rtol=1e-9)
    np.testing.assert_allclose([e["pa"] for e in errs], exp["pa_per_sample"], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(np.mean([e["root"] for e in errs]), exp["root_l2"], rtol=1e-9)
    np.testing.assert_allclose([np.mean([e[k] for e in errs]) for k in ("ax", "ay", "az")],
                               exp["root_abs"], rtol=1e-9)
    cs_joint = np.concatenate([np.linalg.norm(g - p, axis=-1) for g, p in zip(gt, pred)])
    np.testing.assert_allclose(auc(cs_joint), exp["auc_cs"], rtol=1e-9)
    # summarize's curves and AUCs of the three errors, as scalehp eval writes them
    out = summarize([(e, 0.0, 0.0, False, False) for e in errs], {"small": (len(errs), len(errs))})
    np.testing.assert_allclose(out["auc_0_50mm"], exp["auc_cs"], rtol=1e-9)
    np.testing.assert_allclose(out["r_auc_0_50mm"], exp["auc_r"], rtol=1e-9)
    np.testing.assert_allclose(out["pa_auc_0_50mm"], exp["auc_pa"], rtol=1e-6)
    np.testing.assert_allclose(out["pck_cs"], exp["pck_cs"], rtol=1e-12)
    np.testing.assert_allclose(out["pck_pa"], exp["pck_pa"], rtol=1e-12)
    assert out["pck_thresholds_mm"][0] == 0.0 and out["pck_thresholds_mm"][-1] == 50.0
    assert len(out["pck_r"]) == 100 and out["scale_count"] == out["found_hands"] == len(errs)


def test_size_classes_and_recall_by_size():
    # COCO's area classes: small below 32^2 px, large from 96^2
    assert size_class([0, 0, 31.9, 32]) == "small" and size_class([5, 5, 37, 37]) == "medium"
    assert size_class([0, 0, 95.9, 96]) == "medium" and size_class([0, 0, 96, 96]) == "large"
    assert size_class([10, 10, 5, 5]) == "small"  # an inverted box has no area
    out = summarize([], {"small": (3, 0), "medium": (1, 1), "large": (0, 0)})
    assert out["det_recall"] == 0.25 and out["det_recall_small"] == 0.0
    assert out["det_recall_medium"] == 1.0 and np.isnan(out["det_recall_large"])
    assert out["degenerate_hands"] == out["implausible_hands"] == 0
    # nothing to measure: undefined, not 0 (a found hand's errors, no ground-truth hand's recall)
    assert all(np.isnan(out[k]) for k in ("cs_mpjpe_mm", "auc_0_50mm", "r_auc_0_50mm", "pa_auc_0_50mm",
                                          "scale_l1_mm", "j2d_px"))
    assert out["pck_cs"] is out["pck_r"] is out["pck_pa"] is None and len(out["pck_thresholds_mm"]) == 100
    assert np.isnan(summarize([], {"small": (0, 0)})["det_recall"]) and np.isnan(auc([]))


def test_degenerate_and_implausible_hands_are_counted():
    rng = np.random.default_rng(6)
    gt = rng.normal(0, 0.03, (21, 3)) + [0, 0, 0.5]
    e = pose_errors(gt, gt + 0.01)
    flags = [(False, False), (True, False), (False, True), (False, True), (False, False)]
    out = summarize([(e, 0.001, 2.0, d, i) for d, i in flags], {"small": (6, 5)})
    assert out["count"] == 5 and out["degenerate_hands"] == 1 and out["implausible_hands"] == 2


def test_match_boxes_is_one_to_one_greedy_in_ground_truth_order():
    gt = [[0, 0, 10, 10], [1, 0, 11, 10], [50, 50, 60, 60]]
    pred = [[1, 0, 11, 10], [30, 30, 40, 40]]
    # the first box takes the one prediction it overlaps (IoU 0.82); the second, which would
    # match it exactly, is left without one; the third overlaps nothing
    assert match_boxes(gt, pred) == [0, -1, -1]
    assert match_boxes(gt[1:], pred) == [0, -1]
    assert match_boxes(gt, pred, min_iou=0.9) == [-1, 0, -1]
    assert match_boxes(gt, []) == [-1, -1, -1] and match_boxes([], pred) == []
