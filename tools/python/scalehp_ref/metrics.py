"""Evaluation metrics (SPEC section 7, FreiHAND protocol)."""
import numpy as np


def procrustes_freihand(gt, pred):
    """Similarity Procrustes as FreiHAND's eval.py: centre, Frobenius-normalize, R = U V^T of
    svd(gt^T pred), scale = sum of singular values, no reflection fix."""
    mg, mp = gt.mean(0), pred.mean(0)
    g, p = gt - mg, pred - mp
    ng, npn = np.linalg.norm(g) + 1e-8, np.linalg.norm(p) + 1e-8
    g, p = g / ng, p / npn
    u, s, vt = np.linalg.svd(g.T @ p)
    r = u @ vt
    return (p @ r.T) * s.sum() * ng + mg


def pose_errors(gt, pred):
    """gt, pred [21,3] metres -> dict of per-sample errors (metres), and each joint's
    (dist_cs, dist_r, dist_pa [21]) for the PCK curves."""
    dist_cs = np.linalg.norm(gt - pred, axis=-1)
    dist_r = np.linalg.norm((gt - gt[0]) - (pred - pred[0]), axis=-1)
    dist_pa = np.linalg.norm(gt - procrustes_freihand(gt, pred), axis=-1)
    d = np.abs(gt[0] - pred[0])
    return {"cs": dist_cs.mean(), "r": dist_r.mean(), "pa": dist_pa.mean(), "root": np.linalg.norm(gt[0] - pred[0]),
            "ax": d[0], "ay": d[1], "az": d[2], "dist_cs": dist_cs, "dist_r": dist_r, "dist_pa": dist_pa}


PCK_THRESHOLDS_M = np.linspace(0.0, 0.05, 100)  # engine/metrics.cpp's pck_thresholds()


def pck(errors_m):
    """The share of the joint errors (metres) at or below each of PCK_THRESHOLDS_M."""
    e = np.asarray(errors_m)
    return np.array([(e <= t).mean() for t in PCK_THRESHOLDS_M])


def auc(errors_m):
    """Area under the PCK curve over PCK_THRESHOLDS_M, / 50 mm; NaN without errors to measure."""
    if len(errors_m) == 0:
        return float("nan")
    th = PCK_THRESHOLDS_M
    return float(np.trapz(pck(errors_m), th) / (th[-1] - th[0]))


def iou_xyxy(a, b):
    # As Python floats, which overflow to inf (a ground-truth box of 1e300 px) as the engine's
    # doubles do, without NumPy's RuntimeWarning lines on stderr.
    a, b = [float(v) for v in a], [float(v) for v in b]
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / ua if ua > 0 else 0.0


def match_boxes(gt_boxes, pred_boxes, min_iou=0.5):
    """One-to-one greedy matching: for each ground-truth box in order, the index of the unused
    prediction it overlaps most, or -1 when that overlap is below min_iou (or there is none)."""
    used, match = set(), []
    for g in gt_boxes:
        best, bi = 0.0, -1
        for j, b in enumerate(pred_boxes):
            if j not in used:
                v = iou_xyxy(g, b)
                if v > best:
                    best, bi = v, j
        if bi >= 0 and best >= min_iou:
            used.add(bi)
            match.append(bi)
        else:
            match.append(-1)
    return match


SIZE_CLASSES = ("small", "medium", "large")


def size_class(box):
    """COCO's object sizes by the ground-truth box's area in image pixels: small below 32^2,
    large from 96^2."""
    box = [float(v) for v in box]  # overflow to inf without a RuntimeWarning, as in iou_xyxy
    area = max(0.0, box[2] - box[0]) * max(0.0, box[3] - box[1])
    return "small" if area < 32 ** 2 else "medium" if area < 96 ** 2 else "large"


def summarize(records, by_size, images=None):
    """records: list of (errors dict of pose_errors, scale abs err, 2D error px, degenerate,
    implausible: a joint behind the camera) per found hand. by_size: size class
    -> (ground-truth hands, found hands); det_recall over all of them (NaN without ground-truth
    hands), det_recall_<class> per class (NaN for a class without hands). degenerate_hands and
    implausible_hands count the found hands whose solve is degenerate (SPEC 6) or puts a joint
    at z <= 0. The keys are `scalehp eval --data`'s, the PCK curves (None without a hand) and
    the counts among them; `images` where it is given."""
    n_gt = sum(g for g, _ in by_size.values())
    n_found = sum(f for _, f in by_size.values())
    out = {"count": len(records), "det_recall": n_found / n_gt if n_gt else float("nan"),
           "gt_hands": n_gt, "found_hands": n_found, "scale_count": len(records)}
    if images is not None:
        out["images"] = images
    for c, (g, f) in by_size.items():
        out[f"det_recall_{c}"] = f / g if g else float("nan")
    keys = {"cs_mpjpe_mm": "cs", "r_mpjpe_mm": "r", "pa_mpjpe_mm": "pa", "root_l2_mm": "root",
            "root_abs_x_mm": "ax", "root_abs_y_mm": "ay", "root_abs_z_mm": "az"}
    for k, v in keys.items():
        out[k] = float(np.mean([r[0][v] for r in records]) * 1000) if records else float("nan")
    out["pck_thresholds_mm"] = [float(t) * 1e3 for t in PCK_THRESHOLDS_M]
    for kind, auc_key in (("cs", "auc_0_50mm"), ("r", "r_auc_0_50mm"), ("pa", "pa_auc_0_50mm")):
        dist = np.concatenate([r[0][f"dist_{kind}"] for r in records]) if records else np.zeros(0)
        out[auc_key] = auc(dist)
        out[f"pck_{kind}"] = [float(v) for v in pck(dist)] if records else None
    out["scale_l1_mm"] = float(np.mean([r[1] for r in records]) * 1000) if records else float("nan")
    out["j2d_px"] = float(np.mean([r[2] for r in records])) if records else float("nan")
    out["degenerate_hands"] = sum(1 for r in records if r[3])
    out["implausible_hands"] = sum(1 for r in records if r[4])
    return out
