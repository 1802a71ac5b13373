"""Analytic metric transfer (SPEC section 6), batched and differentiable."""
import torch

IMR_BONES = [(0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11), (11, 12),
             (0, 13), (13, 14), (14, 15), (15, 16)]
BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10),
         (10, 11), (11, 12), (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18),
         (18, 19), (19, 20)]


def imr_scale(joints):
    """Mean of the 12 IMR bone lengths of metric joints [..., 21, 3]."""
    a = torch.tensor([i for i, _ in IMR_BONES], device=joints.device)
    b = torch.tensor([j for _, j in IMR_BONES], device=joints.device)
    return (joints[..., b, :] - joints[..., a, :]).norm(dim=-1).mean(-1)


FLAT_TAU = 1e-6  # weighted RMS 2D distance from the root, in radians, below which the solve is flat


def solve_translation(K, j2d, j3d, weights=None, root=0):
    """K [B,3,3]; j2d [B,J,2] pixels; j3d [B,J,3] unit scale; weights [B,J] or None.
    Returns t_norm [B,3] and a degenerate flag [B]. Degenerate (flat 2D layout, zero weights,
    t_z <= 0, non-finite input): t_norm is exactly 0. Differentiable where not degenerate."""
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    j3d = j3d - j3d[:, root:root + 1]
    u, v = j2d[..., 0], j2d[..., 1]
    x, y, z = j3d[..., 0], j3d[..., 1], j3d[..., 2]
    up, vp = u[:, root:root + 1], v[:, root:root + 1]
    au, av = u - up, v - vp
    bu = fx[:, None] * x - (u - cx[:, None]) * z
    bv = fy[:, None] * y - (v - cy[:, None]) * z
    w = torch.ones_like(u) if weights is None else weights.to(u.dtype).clone()
    w = w.clone()
    w[:, root] = 0
    finite = (torch.isfinite(j2d).all(-1).all(-1) & torch.isfinite(j3d).all(-1).all(-1)
              & torch.isfinite(w).all(-1) & (w >= 0).all(-1))
    w = torch.where(finite[:, None], w, torch.zeros_like(w))
    au = torch.where(finite[:, None], au, torch.zeros_like(au))
    av = torch.where(finite[:, None], av, torch.zeros_like(av))
    bu = torch.where(finite[:, None], bu, torch.zeros_like(bu))
    bv = torch.where(finite[:, None], bv, torch.zeros_like(bv))
    wsum = w.sum(-1)
    ata = (w * (au * au + av * av)).sum(-1)
    atb = (w * (au * bu + av * bv)).sum(-1)
    flat = (wsum <= 0) | (ata <= (FLAT_TAU * torch.minimum(fx, fy)) ** 2 * wsum)
    ok = finite & ~flat
    tz = atb / torch.where(ok, ata, torch.ones_like(ata))
    ok = ok & torch.isfinite(tz) & (tz > 0)
    tz = torch.where(ok, tz, torch.zeros_like(tz))
    tx = (up[:, 0] - cx) / fx * tz
    ty = (vp[:, 0] - cy) / fy * tz
    t = torch.stack([tx, ty, tz], -1)
    t = torch.where(ok[:, None], t, torch.zeros_like(t))
    return t, ~ok


def solve(K, j2d, j3d, scale, weights=None):
    """Full metric transfer -> dict t_norm, root_cam, joints_cam, degenerate (zeros if so)."""
    t, deg = solve_translation(K, j2d, j3d, weights)
    deg = deg | ~torch.isfinite(scale) | (scale <= 0)
    ok = (~deg)[:, None]
    s = torch.where(ok, scale[:, None], torch.zeros_like(scale[:, None]))
    j = j3d - j3d[:, :1]
    t = torch.where(ok, t, torch.zeros_like(t))
    jc = s[..., None] * (j + t[:, None])
    return {"t_norm": t, "root_cam": s * t, "joints_cam": jc, "degenerate": deg}


def joints_behind_camera(joints_cam, degenerate):
    """[B] count of each hand's joints at z <= 0, 0 for a degenerate hand (engine/hand_result.h).
    Section 6 flags only t_z <= 0; a count above 0 means the 2D and 3D layouts disagree and the
    depth is implausible."""
    n = (joints_cam[..., 2] <= 0).sum(-1)
    return torch.where(degenerate, torch.zeros_like(n), n)


def project(K, pts):
    """Pinhole projection of [B,J,3] points -> [B,J,2] pixels (z clamped away from 0)."""
    z = pts[..., 2].clamp(min=1e-4)
    u = K[:, None, 0, 0] * pts[..., 0] / z + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * pts[..., 1] / z + K[:, None, 1, 2]
    return torch.stack([u, v], -1)
