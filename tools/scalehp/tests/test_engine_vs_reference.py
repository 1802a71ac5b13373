"""`scalehp infer` (CPU backend) against the PyTorch reference end to end, for every
scale-token variant of SPEC section 5 and for images of other sizes and aspects: tiny
random-weight models written to a temporary directory, the same image, the same K."""
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
sys.path.insert(0, os.path.join(ROOT, "tools", "python"))

from scalehp_ref.config import SCALE_TOKEN_VARIANTS, get_config  # noqa: E402
from scalehp_ref.model import ScaleHP  # noqa: E402
from scalehp_ref.model_io import export_model, load_model  # noqa: E402
from scalehp_ref.preprocess import load_rgb  # noqa: E402

CLI = os.environ.get("SCALEHP_CLI", os.path.join(ROOT, "build", "scalehp"))


def random_model(path, variant, seed):
    torch.manual_seed(seed)
    cfg = get_config("tiny")
    cfg["hand"]["scale_token"] = variant
    cfg["box_threshold"] = 0.0  # random weights: keep hands so that the hand decoder runs
    cfg["max_hands"] = 3
    model = ScaleHP(cfg).eval()
    with torch.no_grad():
        for _, p in model.named_parameters():
            if p.dim() >= 1 and float(p.abs().max()) == 0.0:
                p.copy_(torch.randn_like(p) * 0.05)
    export_model(model, path)
    return load_model(path)


def image(path, w, h, seed):
    rng = np.random.default_rng(seed)
    base = rng.random((h // 8 + 1, w // 8 + 1, 3))
    rgb = (cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)
    cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return load_rgb(path)


def compare(tmp_path, variant, w, h, seed):
    mpath, ipath = str(tmp_path / "m.safetensors"), str(tmp_path / "i.png")
    model = random_model(mpath, variant, seed)
    rgb = image(ipath, w, h, seed)
    fx, fy, cx, cy = 1.1 * w, 1.1 * w, w / 2 - 0.5, h / 2 - 0.5
    ref = model.predict(rgb, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    out = subprocess.run([CLI, "infer", ipath, "--model", mpath, "--K", f"{fx},{fy},{cx},{cy}",
                          "--backend", "cpu", "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)["hands"]
    assert len(got) == len(ref) == 3
    for g, r in zip(got, ref):
        assert g["degenerate"] == r["degenerate"]
        assert g["joints_behind_camera"] == r["joints_behind_camera"]
        assert abs(g["score"] - r["score"]) < 1e-5
        assert abs(g["scale"] - r["scale"]) < 1e-6
        np.testing.assert_allclose(g["box"], r["box"], atol=1e-3)
        np.testing.assert_allclose(g["joints_2d"], r["joints_2d"], atol=1e-3)
        np.testing.assert_allclose(g["joints_rel"], r["joints_rel"], atol=1e-5)
        if not r["degenerate"]:  # 0.01 mm
            np.testing.assert_allclose(g["joints_cam"], r["joints_cam"], atol=1e-5)


@pytest.mark.parametrize("variant", SCALE_TOKEN_VARIANTS)
def test_every_scale_token_variant_matches_the_reference(tmp_path, variant):
    compare(tmp_path, variant, 118, 75, seed=11)


@pytest.mark.parametrize("w,h", [(53, 140), (200, 31)])
def test_other_sizes_and_aspects_match_the_reference(tmp_path, w, h):
    compare(tmp_path, "bidirectional", w, h, seed=12)


@pytest.mark.parametrize("mode", [[], ["--oracle-boxes"], ["--oracle-boxes", "--gt-parts", "2d"],
                                  ["--gt-parts", "3d,scale"]])
def test_eval_of_the_bundled_model_matches_the_reference(tmp_path, mode):
    """`scalehp eval` against `ref.py eval` on twelve synthetic images (generator tools/synth,
    seed 4242, long edge 256) with the bundled model: the same hands found, the same metrics."""
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    from synth.dataset import write_dataset
    data = str(tmp_path / "d")
    write_dataset(data, 12, 4242, long_edge=256, progress=False)
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")
    ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval",
                          "--model", model, "--data", data, "--json", *mode],
                         capture_output=True, text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr
    got = subprocess.run([CLI, "eval", "--model", model, "--data", data, "--backend", "cpu", "--json",
                          *mode], capture_output=True, text=True, timeout=300)
    assert got.returncode == 0, got.stderr
    r, g = json.loads(ref.stdout), json.loads(got.stdout)
    assert g["gt_hands"] > 5 and r["count"] == g["count"] == g["found_hands"] > 0
    for k in ("det_recall", "det_recall_small", "det_recall_medium", "det_recall_large"):
        assert r[k] == g[k], (k, r[k], g[k])  # a size class without hands: null in both
    # fp32 network outputs a few ulps apart, amplified by the solve's depth (a ratio of the 3D
    # to the 2D spread): a micrometre, or 1e-5 of the error, whichever is larger
    for k in ("cs_mpjpe_mm", "r_mpjpe_mm", "pa_mpjpe_mm", "root_l2_mm", "scale_l1_mm"):
        assert abs(r[k] - g[k]) < 1e-3 + 1e-5 * abs(r[k]), (k, r[k], g[k])
    assert abs(r["j2d_px"] - g["j2d_px"]) < 1e-3
    for k in ("degenerate_hands", "implausible_hands"):
        assert r[k] == g[k], (k, r[k], g[k])
