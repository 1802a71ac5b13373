"""The reference solver against the shared C++ test vectors and against exact synthetic cases."""
import json
import os

import numpy as np
import pytest
import torch

from scalehp_ref.solver import imr_scale, joints_behind_camera, project, solve, solve_translation

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
CASES = os.path.join(ROOT, "tests", "data", "solver_cases.json")


def load_cases():
    with open(CASES) as f:
        d = json.load(f)
    assert d["format"] == "scalehp.solver_cases.v1"
    return d["cases"]


@pytest.mark.parametrize("case", load_cases(), ids=lambda c: c["name"])
def test_shared_vectors(case):
    K = torch.tensor(case["K"], dtype=torch.float64)[None]
    j2d = torch.tensor(case["joints_2d"], dtype=torch.float64)[None]
    j3d = torch.tensor(case["joints_rel"], dtype=torch.float64)[None]
    s = torch.tensor([case["scale"]], dtype=torch.float64)
    w = None if case["weights"] is None else torch.tensor(case["weights"], dtype=torch.float64)[None]
    out = solve(K, j2d, j3d, s, w)
    exp = case["expected"]
    assert bool(out["degenerate"][0]) == exp["degenerate"]
    np.testing.assert_allclose(out["t_norm"][0].numpy(), exp["t_norm"], atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(out["root_cam"][0].numpy(), exp["root_cam"], atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(out["joints_cam"][0].numpy(), exp["joints_cam"], atol=1e-6, rtol=1e-6)
    assert torch.isfinite(out["joints_cam"]).all()


def random_hands(n, gen):
    j = torch.randn(n, 21, 3, generator=gen, dtype=torch.float64) * 0.03
    j = j - j[:, :1]
    t = torch.stack([torch.rand(n, generator=gen, dtype=torch.float64) * 0.2 - 0.1,
                     torch.rand(n, generator=gen, dtype=torch.float64) * 0.2 - 0.1,
                     torch.rand(n, generator=gen, dtype=torch.float64) * 0.8 + 0.3], -1)
    K = torch.zeros(n, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = 400 + 300 * torch.rand(n, generator=gen, dtype=torch.float64)
    K[:, 1, 1] = K[:, 0, 0] * 1.01
    K[:, 0, 2] = 150 + 20 * torch.rand(n, generator=gen, dtype=torch.float64)
    K[:, 1, 2] = 110 + 20 * torch.rand(n, generator=gen, dtype=torch.float64)
    K[:, 2, 2] = 1
    return K, j, t


def exact_parts(K, j, t):
    """The camera-frame hands j + t, their projection, unit-scale layout and IMR scale: the
    inputs under which the solve is exact."""
    metric = j + t[:, None]
    s = imr_scale(metric)
    return metric, project(K, metric), j / s[:, None, None], s


def test_exact_recovery_batched():
    gen = torch.Generator().manual_seed(3)
    K, j, t = random_hands(7, gen)
    metric, uv, unit, s = exact_parts(K, j, t)
    out = solve(K, uv, unit, s)
    assert not out["degenerate"].any()
    np.testing.assert_allclose(out["joints_cam"].numpy(), metric.numpy(), atol=1e-9)
    np.testing.assert_allclose(out["root_cam"].numpy(), t.numpy(), atol=1e-9)


def test_degenerate_flags_and_zeros():
    gen = torch.Generator().manual_seed(4)
    K, j, t = random_hands(3, gen)
    uv = project(K, j + t[:, None])
    uv[0] = uv[0, :1]  # every joint on the root: flat
    j2 = j.clone()
    j2[1, :, :2] = -j2[1, :, :2]  # 3D layout mirrored against the 2D: t_z comes out negative
    uv[2, 3, 0] = float("nan")
    out = solve(K, uv, j2 / 0.03, torch.full((3,), 0.03, dtype=torch.float64))
    assert out["degenerate"].tolist() == [True, True, True]
    assert (out["joints_cam"] == 0).all() and torch.isfinite(out["t_norm"]).all()


def test_joints_behind_the_camera_are_counted():
    """As the engine's Solver.JointsBehindTheCameraAreCounted: 0 for exact solves, each hand's own
    count when the 2D layout is widened 40x about the root (the solve pulls the hand towards the
    camera until joints pass behind it), 0 for degenerate hands."""
    gen = torch.Generator().manual_seed(19)
    K, j, t = random_hands(200, gen)
    _, uv, unit, s = exact_parts(K, j, t)
    exact = solve(K, uv, unit, s)
    assert not exact["degenerate"].any()
    assert (joints_behind_camera(exact["joints_cam"], exact["degenerate"]) == 0).all()
    wide = solve(K, (uv - uv[:, :1]) * 40 + uv[:, :1], unit, s)
    got = joints_behind_camera(wide["joints_cam"], wide["degenerate"])
    own = (wide["joints_cam"][..., 2] <= 0).sum(-1)
    ok = ~wide["degenerate"]
    assert (got[ok] == own[ok]).all() and (got[~ok] == 0).all()
    assert int((got > 0).sum()) > 20  # the case arises, so the counts were tested
    assert (got < 21).all()  # the root is in front
    assert (joints_behind_camera(wide["joints_cam"], torch.ones(200, dtype=torch.bool)) == 0).all()


def test_gradients_flow_through_solve():
    gen = torch.Generator().manual_seed(5)
    K, j, t = random_hands(2, gen)
    uv = project(K, j + t[:, None]) + torch.randn(2, 21, 2, generator=gen, dtype=torch.float64)
    j3 = (j / 0.03).requires_grad_(True)
    uv.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: solve_translation(K, a, b)[0], (uv, j3))
