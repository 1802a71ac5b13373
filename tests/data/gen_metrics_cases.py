#!/usr/bin/python3
"""Writes tests/data/metrics_cases.json: FreiHAND-protocol metrics computed the
way lmb-freiburg/freihand eval.py computes them (scipy's orthogonal_procrustes
on centred, norm-divided joints; PCK per keypoint over linspace(0, 0.05, 100),
AUC = trapz / trapz(ones)), so that engine/metrics.cpp is checked against the
scipy code path rather than against itself (tests/metrics_test.cpp).

    /usr/bin/python3 tests/data/gen_metrics_cases.py      # rewrites the file
"""
import json
import os

import numpy as np
from scipy.linalg import orthogonal_procrustes

NUM_JOINTS = 21


def align_w_scale(gt, pred):
    """eval.py's similarity alignment of pred onto gt (reflections allowed)."""
    mean_gt, mean_pred = gt.mean(0), pred.mean(0)
    a, b = gt - mean_gt, pred - mean_pred
    norm_gt = np.linalg.norm(a) + 1e-8
    norm_pred = np.linalg.norm(b) + 1e-8
    R, s = orthogonal_procrustes(a / norm_gt, b / norm_pred)
    return (b / norm_pred) @ R.T * s * norm_gt + mean_gt


def measures(dists):
    """EvalUtil.get_measures(0.0, 0.05, 100) for per-sample, per-joint distances (N x 21)."""
    thresholds = np.linspace(0.0, 0.05, 100)
    norm = np.trapz(np.ones_like(thresholds), thresholds)
    mean = np.mean(dists.mean(0))
    aucs, curves = [], []
    for j in range(NUM_JOINTS):
        curve = np.array([np.mean(dists[:, j] <= t) for t in thresholds])
        curves.append(curve)
        aucs.append(np.trapz(curve, thresholds) / norm)
    return float(mean), float(np.mean(aucs)), np.mean(curves, axis=0)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def main():
    rng = np.random.default_rng(7)
    gt, pred = [], []
    for i in range(8):
        hand = rng.normal(scale=0.035, size=(NUM_JOINTS, 3))
        hand -= hand[0]
        g = hand + np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.9)])
        if i == 0:  # an exact similarity transform
            p = (g @ random_rotation(rng).T) * 1.3 + [0.02, -0.01, 0.05]
        elif i == 1:  # mirrored: eval.py aligns it exactly (no reflection fix)
            p = g * [-1.0, 1.0, 1.0]
        elif i == 2:  # a pure translation
            p = g + [0.004, -0.003, 0.03]
        else:  # noise of a few mm to a few cm, and a depth offset
            p = g + rng.normal(scale=rng.uniform(0.002, 0.02), size=g.shape) + [0, 0, rng.uniform(-0.04, 0.04)]
        gt.append(g)
        pred.append(p)
    gt, pred = np.array(gt), np.array(pred)
    d_cs = np.linalg.norm(pred - gt, axis=2)
    d_r = np.linalg.norm((pred - pred[:, :1]) - (gt - gt[:, :1]), axis=2)
    d_pa = np.stack([np.linalg.norm(align_w_scale(g, p) - g, axis=1) for g, p in zip(gt, pred)])
    cs, auc_cs, pck_cs = measures(d_cs)
    r, auc_r, _ = measures(d_r)
    pa, auc_pa, pck_pa = measures(d_pa)
    root = np.abs(pred[:, 0] - gt[:, 0])
    doc = {
        "format": "scalehp.metrics_cases.v1",
        "generator": "tests/data/gen_metrics_cases.py (numpy/scipy as FreiHAND eval.py, seed 7)",
        "description": "gt and pred: lists of 21x3 joints (metres). expected: metres, AUC over 0-50 mm.",
        "gt": gt.tolist(),
        "pred": pred.tolist(),
        "expected": {
            "cs_mpjpe": cs, "r_mpjpe": r, "pa_mpjpe": pa,
            "auc_cs": auc_cs, "auc_r": auc_r, "auc_pa": auc_pa,
            "pck_cs": pck_cs.tolist(), "pck_pa": pck_pa.tolist(),
            "pa_per_sample": d_pa.mean(1).tolist(),
            "root_l2": float(np.linalg.norm(pred[:, 0] - gt[:, 0], axis=1).mean()),
            "root_abs": root.mean(0).tolist(),
        },
    }
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "metrics_cases.json")
    with open(path, "w") as f:
        json.dump(doc, f)
        f.write("\n")
    print("wrote %s" % path)


if __name__ == "__main__":
    main()
