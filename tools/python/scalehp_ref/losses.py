"""Training objectives: Hungarian-matched detection losses and the hand losses of SPEC 9."""
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from .detector import box_cxcywh_to_xyxy
from .solver import BONES, imr_scale, project, solve_translation

HAND_TOKEN = 1  # "hand" in [CLS] hand . [SEP]
OKS_KAPPA = 0.05


def generalized_iou(a, b):
    """a [N,4], b [M,4] xyxy -> [N,M]."""
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    lt = torch.max(a[:, None, :2], b[None, :, :2])
    rb = torch.min(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    union = area_a[:, None] + area_b[None] - inter
    iou = inter / union.clamp(min=1e-9)
    lt2 = torch.min(a[:, None, :2], b[None, :, :2])
    rb2 = torch.max(a[:, None, 2:], b[None, :, 2:])
    encl = (rb2 - lt2).clamp(min=0).prod(-1)
    return iou - (encl - union) / encl.clamp(min=1e-9)


@torch.no_grad()
def hungarian_match(logits, boxes, gt_boxes):
    """logits [Q,T], boxes [Q,4] cxcywh, gt_boxes [G,4] -> (query idx, gt idx)."""
    if gt_boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)
    p = logits[:, HAND_TOKEN].sigmoid()
    alpha, gamma = 0.25, 2.0
    neg = (1 - alpha) * p ** gamma * (-(1 - p + 1e-8).log())
    pos = alpha * (1 - p) ** gamma * (-(p + 1e-8).log())
    c_cls = (pos - neg)[:, None]
    c_l1 = torch.cdist(boxes, gt_boxes, p=1)
    c_giou = -generalized_iou(box_cxcywh_to_xyxy(boxes), box_cxcywh_to_xyxy(gt_boxes))
    c = 2.0 * c_cls + 5.0 * c_l1 + 2.0 * c_giou
    qi, gi = linear_sum_assignment(c.cpu().numpy())
    return torch.as_tensor(qi, dtype=torch.long), torch.as_tensor(gi, dtype=torch.long)


def sigmoid_focal(logits, targets, alpha=0.25, gamma=2.0):
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    pt = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - pt) ** gamma
    return (alpha * targets + (1 - alpha) * (1 - targets)) * loss


def detection_loss(det, gt_boxes_list, matches=None):
    """Sum over decoder layers and the encoder output of focal + 5 L1 + 2 GIoU. When `matches`
    is a list, it receives the (query idx, gt idx) pairs of the last decoder layer per image."""
    nb = max(1, sum(len(g) for g in gt_boxes_list))
    terms = {"det_cls": 0.0, "det_l1": 0.0, "det_giou": 0.0}
    outs = list(zip(det["logits"], det["boxes"])) + [(det["enc_logits"], det["enc_boxes"])]
    for layer, (logits, boxes) in enumerate(outs):
        for b, gt in enumerate(gt_boxes_list):
            qi, gi = hungarian_match(logits[b].detach(), boxes[b].detach(), gt)
            if matches is not None and layer == len(det["logits"]) - 1:
                matches.append((qi, gi))
            tgt = torch.zeros_like(logits[b])
            tgt[qi, HAND_TOKEN] = 1.0
            terms["det_cls"] = terms["det_cls"] + sigmoid_focal(logits[b], tgt).sum() / nb
            if len(qi):
                pb, tb = boxes[b][qi], gt[gi]
                terms["det_l1"] = terms["det_l1"] + (pb - tb).abs().sum() / nb
                giou = torch.diag(generalized_iou(box_cxcywh_to_xyxy(pb), box_cxcywh_to_xyxy(tb)))
                terms["det_giou"] = terms["det_giou"] + (1 - giou).sum() / nb
    total = 2.0 * terms["det_cls"] + 5.0 * terms["det_l1"] + 2.0 * terms["det_giou"]
    return total, {k: float(v) for k, v in terms.items()}


def oks_loss(pred, gt, area):
    """1 - OKS; pred, gt [K,21,2] normalized; area [K] normalized box area."""
    d2 = ((pred - gt) ** 2).sum(-1)
    return (1 - torch.exp(-d2 / (2 * area[:, None].clamp(min=1e-6) * OKS_KAPPA ** 2))).mean()


def hand_targets(uv_n, xyz):
    """uv_n [K,21,2], xyz [K,21,3] metric -> j2d target, j3d unit-scale target, s*."""
    s = imr_scale(xyz)
    j3d = (xyz - xyz[:, :1]) / s[:, None, None]
    return uv_n, j3d, s


def procrustes_l2(pred, gt):
    """Mean joint distance [K] of pred [K,J,3] from gt after the similarity transform that best
    maps pred onto gt (PA-MPJPE's alignment). The rotation and scale are found without gradient,
    so the loss pulls pred's shape towards gt's in the aligned frame; a 3x3 SVD's gradient is
    unstable where singular values nearly meet, as they do for a blob of joints."""
    pc = pred - pred.mean(1, keepdim=True)
    gc = gt - gt.mean(1, keepdim=True)
    with torch.no_grad():
        u, sv, vt = torch.linalg.svd(pc.transpose(1, 2) @ gc)
        d = torch.sign(torch.linalg.det(u @ vt))
        e = torch.ones_like(sv)
        e[:, 2] = d
        r = u @ torch.diag_embed(e) @ vt  # row vectors: pc @ r ~ gc
        c = (sv * e).sum(-1) / (pc ** 2).sum((1, 2)).clamp(min=1e-12)
    return (c[:, None, None] * (pc @ r) - gc).norm(dim=-1).mean(-1)


def hand_loss(outs, uv_n, xyz, K, size, box_area, scale_prior, loss_3d_from, cam_weight=0.0,
              pa_weight=0.0):
    """outs: list over layers of dicts (j2d normalized, j3d, scale). K [K,3,3] of the image whose
    pixel size is size [K,2] (w,h). Weights of SPEC section 9. cam_weight > 0 adds, beyond SPEC 9,
    a camera-space term on the layers from loss_3d_from on: the L1 distance of the solved joints
    s (J3D + t) from the true ones, over the true root depth (scale-free; the predicted scale
    detached, so the scale head keeps its own loss; degenerate solves left out). SPEC 9's
    projection loss only asks the solve to reproject well, which a wrong depth can do; this
    term asks for the depth itself. pa_weight > 0 adds, also beyond SPEC 9, the unit-scale 3D
    joints' mean distance from the true ones after Procrustes alignment (procrustes_l2): the
    camera-frame L1 alone, on hands whose rotation the model cannot yet tell, is least for a
    blurred average that is no hand's shape."""
    j2d_t, j3d_t, s_t = hand_targets(uv_n, xyz)
    wh = size[:, None, :]
    total = 0.0
    terms = {}

    def add(name, v, w):
        nonlocal total
        total = total + w * v
        terms[name] = terms.get(name, 0.0) + float(v)
    for li, o in enumerate(outs):
        add("j2d_l1", (o["j2d"] - j2d_t).abs().mean(), 10.0)
        add("j2d_oks", oks_loss(o["j2d"], j2d_t, box_area), 4.0)
        if li < loss_3d_from:
            continue
        add("scale_mse", (((o["scale"] - s_t) / scale_prior) ** 2).mean(), 20.0)
        px = o["j2d"] * wh - 0.5
        t, deg = solve_translation(K, px, o["j3d"])
        t = torch.stack([t[:, 0], t[:, 1], t[:, 2].clamp(min=1.0)], -1)
        if cam_weight > 0:
            cam = o["scale"].detach()[:, None, None] * (o["j3d"] + t[:, None])
            rel = (cam - xyz).abs().sum(-1).mean(-1) / xyz[:, 0, 2].abs().clamp(min=1e-3)
            ok = (~deg).to(rel.dtype)
            add("cam_l1", (rel * ok).sum() / ok.sum().clamp(min=1.0), cam_weight)
        proj = (project(K, o["j3d"] + t[:, None]) + 0.5) / wh
        proj = proj.clamp(-1.0, 2.0)
        add("proj_l1", (proj - j2d_t).abs().mean(), 10.0)
        add("proj_oks", oks_loss(proj, j2d_t, box_area), 4.0)
        add("j3d_l1", (o["j3d"] - j3d_t).abs().mean(), 10.0)
        if pa_weight > 0:
            add("j3d_pa", procrustes_l2(o["j3d"], j3d_t).mean(), pa_weight)
        a = torch.tensor([i for i, _ in BONES])
        b = torch.tensor([j for _, j in BONES])
        lp = (o["j3d"][:, b] - o["j3d"][:, a]).norm(dim=-1)
        lt = (j3d_t[:, b] - j3d_t[:, a]).norm(dim=-1)
        add("edge", ((lp - lt).abs() / lt.clamp(min=1e-6)).mean(), 5.0)
    return total, terms


def joint_heatmap_loss(logits, shape, uv_n_list):
    """Auxiliary training loss (not part of the model file): penalty-reduced focal loss
    (CornerNet/CenterNet) of per-joint heatmap logits [B, h*w, J] read from the stride-8
    memory level against Gaussians at every hand's joints (sigma one cell, peak 1 at the
    nearest cell), normalised by the number of joints."""
    h, w = shape
    b, _, nj = logits.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    grid = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)  # [hw, 2] cell coordinates
    target = torch.zeros(b, h * w, nj)
    npos = 0
    for i, uv in enumerate(uv_n_list):
        if uv.shape[0] == 0:
            continue
        c = uv.float() * torch.tensor([w, h], dtype=torch.float32) - 0.5  # [H, J, 2] in cells
        d2 = ((grid[None, :, None] - c[:, None]) ** 2).sum(-1)  # [H, hw, J]
        g = torch.exp(-d2 / 2.0)
        inside = ((c[..., 0] > -0.5) & (c[..., 0] < w - 0.5) & (c[..., 1] > -0.5) & (c[..., 1] < h - 0.5))
        g = g * inside[:, None].float()
        hi, ji = inside.nonzero(as_tuple=True)
        g[hi, d2.argmin(1)[hi, ji], ji] = 1.0  # the cell nearest each joint inside the map
        npos += len(hi)
        target[i] = g.max(0)[0]
    p = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    pos = target >= 1.0
    lpos = -((1 - p) ** 2 * p.log())[pos].sum()
    lneg = -((1 - target) ** 4 * p ** 2 * (1 - p).log())[~pos].sum()
    return (lpos + lneg) / max(1, npos)
