"""The ops of `scalehp op` on both backends against PyTorch versions of their definitions."""
import math
import os
import subprocess
import tempfile

import numpy as np
import pytest
import torch
import torch.nn.functional as F

CLI = os.environ.get("SCALEHP_CLI", "build/scalehp")
# Fresh inputs every run, as the C++ tests draw them; a failure names the seed,
# and SCALEHP_TEST_SEED=N repeats it.
SEED = int(os.environ.get("SCALEHP_TEST_SEED") or int.from_bytes(os.urandom(4), "little"))
RNG = np.random.default_rng(SEED)
ENV = dict(os.environ, XDG_RUNTIME_DIR=os.environ.get("XDG_RUNTIME_DIR", "/tmp"))


def run_op(name, inputs, attrs, backend):
    with tempfile.TemporaryDirectory() as d:
        cmd = [CLI, "op", name, "--backend", backend]
        for key, value in inputs.items():
            path = os.path.join(d, key + ".npy")
            np.save(path, value)
            cmd += ["--in", f"{key}={path}"]
        for key, value in attrs.items():
            cmd += ["--attr", f"{key}={value}"]
        out = os.path.join(d, "out.npy")
        cmd += ["--out", out]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV)
        assert proc.returncode == 0, f"{proc.stderr} (SCALEHP_TEST_SEED={SEED})"
        return np.load(out)


def check(name, inputs, attrs, want, bound):
    """Both backends within `bound` of PyTorch (max-norm relative error)."""
    want = want.detach().numpy() if torch.is_tensor(want) else want
    for backend in ("cpu", "vulkan"):
        got = run_op(name, inputs, attrs, backend)
        assert got.shape == want.shape, (backend, got.shape, want.shape)
        err = np.abs(got - want).max() / max(np.abs(want).max(), 1e-6)
        assert err <= bound, (f"{name} on {backend}: relative error {err:.3g} > {bound} "
                              f"(SCALEHP_TEST_SEED={SEED})")


def rand(*shape, lo=-1.0, hi=1.0):
    return RNG.uniform(lo, hi, size=shape).astype(np.float32)


@pytest.mark.parametrize("C,H,W,O,k,stride,pad,to_stride", [
    (7, 5, 9, 3, 1, 1, 0, 0), (5, 9, 11, 7, 3, 2, 1, 0), (3, 13, 10, 6, 4, 4, 0, 1), (3, 43, 30, 17, 3, 2, 1, 0)])
def test_conv2d(C, H, W, O, k, stride, pad, to_stride):
    x, w, b = rand(C, H, W), rand(O, C, k, k), rand(O)
    t = torch.from_numpy(x)[None]
    if to_stride:  # Swin's patch embedding pads right/bottom to a multiple of the stride
        t = F.pad(t, (0, (stride - W % stride) % stride, 0, (stride - H % stride) % stride))
    want = F.conv2d(t, torch.from_numpy(w), torch.from_numpy(b), stride=stride, padding=pad)[0]
    check("conv2d", {"x": x, "w": w, "b": b}, {"stride": stride, "pad": pad, "pad_to_stride": to_stride}, want, 1e-5)


@pytest.mark.parametrize("C,H,W,G", [(12, 7, 43, 4), (256, 15, 20, 32), (6, 1, 1, 3)])
def test_groupnorm(C, H, W, G):
    x, g, b = rand(C, H, W, lo=-1, hi=3), rand(C), rand(C)
    # In float64: with 2 values a group (6,1,1,3), a close pair loses digits to
    # x - mean, and a float32 reference adds its own rounding to the engine's.
    d = lambda a: torch.from_numpy(a).double()
    want = F.group_norm(d(x)[None], G, d(g), d(b), eps=1e-5)[0].float()
    check("groupnorm", {"x": x, "gamma": g, "beta": b}, {"groups": G, "eps": 1e-5}, want, 1e-5)


@pytest.mark.parametrize("Lq,Lk,H,D,masked,packed", [
    (7, 43, 8, 32, 1, 0), (300, 1000, 8, 32, 0, 0), (43, 7, 2, 64, 1, 0), (42, 42, 4, 16, 1, 1), (9, 9, 8, 32, 0, 1)])
def test_attention(Lq, Lk, H, D, masked, packed):
    q, k, v = rand(Lq, H * D, lo=-2, hi=2), rand(Lk, H * D, lo=-2, hi=2), rand(Lk, H * D)
    mask = np.where(RNG.uniform(size=(Lq, Lk)) < 0.2, -100.0, 0.0).astype(np.float32)
    split = lambda a: torch.from_numpy(a).view(a.shape[0], H, D).transpose(0, 1)  # [H, L, D]
    scores = split(q) @ split(k).transpose(1, 2) / math.sqrt(D)
    if masked:
        scores = scores + torch.from_numpy(mask)
    want = (scores.softmax(-1) @ split(v)).transpose(0, 1).reshape(Lq, H * D)
    inputs = {"q": q, "k": k, "v": v}
    if packed:  # self-attention: each row's q, then its k, in one tensor
        inputs = {"q": np.concatenate([q, k], axis=1), "v": v}
    if masked:
        inputs["mask"] = mask
    check("attention", inputs, {"heads": H}, want, 1e-4)


def msdeform_torch(value, shapes, loc, weights):
    """Deformable DETR's PyTorch core: grid_sample per level, zero padding, align_corners=False."""
    S, M, D = value.shape
    Lq, _, L, P, _ = loc.shape
    per_level = torch.from_numpy(value).split([int(h * w) for h, w in shapes], dim=0)
    grids = 2 * torch.from_numpy(loc) - 1
    samples = []
    for lvl, (h, w) in enumerate(shapes):
        v = per_level[lvl].permute(1, 2, 0).reshape(M, D, int(h), int(w))  # [M, D, H, W]
        g = grids[:, :, lvl].permute(1, 0, 2, 3)  # [M, Lq, P, 2]
        samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))  # [M,D,Lq,P]
    stacked = torch.stack(samples, dim=-2).flatten(-2)  # [M, D, Lq, L*P]
    w = torch.from_numpy(weights).permute(1, 0, 2, 3).reshape(M, 1, Lq, L * P)
    return (stacked * w).sum(-1).permute(2, 0, 1).reshape(Lq, M * D)


@pytest.mark.parametrize("Lq,M,D,P,shapes", [
    (43, 8, 32, 4, [(20, 30), (10, 15), (5, 8), (3, 4)]), (7, 2, 8, 3, [(1, 1), (7, 3)]), (300, 8, 32, 4, [(13, 17), (7, 9), (4, 5), (2, 3)])])
def test_msdeform_attn(Lq, M, D, P, shapes):
    S, L = sum(h * w for h, w in shapes), len(shapes)
    value = rand(S, M, D)
    loc = rand(Lq, M, L, P, 2, lo=-0.1, hi=1.1)
    weights = rand(Lq, M, L, P, lo=0, hi=1)
    shp = np.array(shapes, dtype=np.int64)
    want = msdeform_torch(value, shapes, loc, weights)
    check("msdeform_attn", {"value": value, "shapes": shp, "loc": loc, "weights": weights}, {}, want, 1e-4)


@pytest.mark.parametrize("packed", [False, True])
@pytest.mark.parametrize("Lq,M,D,C,P,shapes", [
    (42, 4, 16, 64, 4, [(32, 24), (16, 12), (8, 6), (4, 3)]), (5, 3, 5, 12, 5, [(1, 2), (9, 7)])])
def test_msdeform_sample_proj(Lq, M, D, C, P, shapes, packed):
    # The module's sampling on its input with value_proj after, against projecting first
    # (x @ W.T + b) and Deformable DETR's core, with 4-d reference boxes and the softmax.
    S, L = sum(h * w for h, w in shapes), len(shapes)
    x, w, b = rand(S, C), rand(M * D, C, lo=-0.3, hi=0.3), rand(M * D)
    off, logits = rand(Lq, M * L * P * 2, lo=-3, hi=3), rand(Lq, M * L * P, lo=-3, hi=3)
    ref = rand(Lq, 1, 4, lo=0.1, hi=0.9)
    value = (torch.from_numpy(x) @ torch.from_numpy(w).T + torch.from_numpy(b)).reshape(S, M, D)
    o = torch.from_numpy(off).reshape(Lq, M, L, P, 2)
    r = torch.from_numpy(ref)[:, None, :, None, :]  # [Lq, 1, 1, 1, 4]
    loc = r[..., :2] + o / P * r[..., 2:] * 0.5
    attn = torch.from_numpy(logits).reshape(Lq, M, L * P).softmax(-1).reshape(Lq, M, L, P)
    want = msdeform_torch(value.numpy(), shapes, loc.numpy(), attn.numpy())
    inputs = {"input": x, "shapes": np.array(shapes, dtype=np.int32), "offsets": off, "logits": logits,
              "reference": ref, "weight": w, "bias": b}
    if packed:  # each row's offsets, then its logits, in one tensor
        inputs["offsets"] = np.concatenate([off, logits], axis=1)
        del inputs["logits"]
    check("msdeform_sample_proj", inputs, {"heads": M, "points": P}, want, 1e-4)


def sine(v, feats, temperature):
    """Sin/cos interleaved embedding of v[..., None] as in DETR / Grounding DINO (fp64 here)."""
    dim_t = torch.arange(feats, dtype=torch.float64)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / feats)
    pos = v[..., None] / dim_t
    return torch.stack((pos[..., 0::2].sin(), pos[..., 1::2].cos()), dim=-1).flatten(-2)


@pytest.mark.parametrize("H,W", [(7, 43), (15, 20), (1, 1)])
def test_pos_sine2d(H, W):
    # PositionEmbeddingSineHW, normalize=True, no padding mask: cumsum of ones, / (last + 1e-6) · 2π.
    not_mask = torch.ones(H, W, dtype=torch.float64)
    y = not_mask.cumsum(0)
    x = not_mask.cumsum(1)
    y = y / (y[-1:, :] + 1e-6) * 2 * math.pi
    x = x / (x[:, -1:] + 1e-6) * 2 * math.pi
    want = torch.cat((sine(y, 128, 20), sine(x, 128, 20)), dim=-1).reshape(H * W, 256).float()
    check("pos_sine2d", {"x": rand(2, H, W)}, {}, want, 2e-6)


@pytest.mark.parametrize("N,dims", [(43, 4), (900, 4), (7, 2)])
def test_pos_sine_boxes(N, dims):
    boxes = rand(N, dims, lo=0, hi=1)
    b = torch.from_numpy(boxes).double() * 2 * math.pi
    parts = [sine(b[:, 1], 128, 10000), sine(b[:, 0], 128, 10000)]  # gen_sineembed_for_position: y, x, w, h
    if dims == 4:
        parts += [sine(b[:, 2], 128, 10000), sine(b[:, 3], 128, 10000)]
    check("pos_sine_boxes", {"boxes": boxes}, {}, torch.cat(parts, dim=-1).float(), 2e-6)


def swin_windows_torch(x, H, W, ws, shift):
    C = x.shape[-1]
    t = torch.from_numpy(x).view(1, H, W, C)
    t = F.pad(t, (0, 0, 0, (ws - W % ws) % ws, 0, (ws - H % ws) % ws))
    Hp, Wp = t.shape[1], t.shape[2]
    if shift:
        t = torch.roll(t, shifts=(-shift, -shift), dims=(1, 2))
    t = t.view(1, Hp // ws, ws, Wp // ws, ws, C).permute(0, 1, 3, 2, 4, 5).reshape(-1, C)
    return t, Hp, Wp


@pytest.mark.parametrize("H,W,C,shift", [(10, 8, 12, 3), (43, 30, 96, 3), (9, 16, 4, 0)])
def test_swin_partition_and_reverse(H, W, C, shift):
    x = rand(H * W, C)
    attrs = {"H": H, "W": W, "window": 7, "shift": shift}
    want, _, _ = swin_windows_torch(x, H, W, 7, shift)
    check("swin_window_partition", {"x": x}, attrs, want, 0.0)
    check("swin_window_reverse", {"windows": want.numpy()}, attrs, x, 0.0)


@pytest.mark.parametrize("H,W,C", [(7, 43, 8), (8, 6, 96)])
def test_swin_patch_merge(H, W, C):
    x = rand(H * W, C)
    t = F.pad(torch.from_numpy(x).view(H, W, C), (0, 0, 0, W % 2, 0, H % 2))
    want = torch.cat([t[0::2, 0::2], t[1::2, 0::2], t[0::2, 1::2], t[1::2, 1::2]], -1).reshape(-1, 4 * C)
    check("swin_patch_merge", {"x": x}, {"H": H, "W": W}, want, 0.0)


@pytest.mark.parametrize("H,W,heads,D,shift", [(10, 8, 3, 4, 3), (15, 15, 3, 32, 3), (9, 16, 2, 8, 0)])
def test_swin_window_attention(H, W, heads, D, shift):
    ws, C = 7, heads * D
    Hp, Wp = -(-H // ws) * ws, -(-W // ws) * ws
    nW, N = (Hp // ws) * (Wp // ws), ws * ws
    qkv, table = rand(nW * N, 3 * C, lo=-2, hi=2), rand(169, heads)
    # The official relative position index and shift mask.
    coords = torch.stack(torch.meshgrid(torch.arange(ws), torch.arange(ws), indexing="ij")).flatten(1)
    rel = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0)
    index = (rel[..., 0] + ws - 1) * (2 * ws - 1) + (rel[..., 1] + ws - 1)
    bias = torch.from_numpy(table)[index.view(-1)].view(N, N, heads).permute(2, 0, 1)
    img = torch.zeros(1, Hp, Wp, 1)
    cnt = 0
    for hs in (slice(0, -ws), slice(-ws, -shift if shift else None), slice(-shift, None) if shift else slice(0, 0)):
        for wsl in (slice(0, -ws), slice(-ws, -shift if shift else None), slice(-shift, None) if shift else slice(0, 0)):
            img[:, hs, wsl, :] = cnt
            cnt += 1
    mw = img.view(1, Hp // ws, ws, Wp // ws, ws, 1).permute(0, 1, 3, 2, 4, 5).reshape(-1, N)
    mask = (mw[:, None, :] - mw[:, :, None]).ne(0).float() * -100.0 if shift else torch.zeros(nW, N, N)
    t = torch.from_numpy(qkv).view(nW, N, 3, heads, D).permute(2, 0, 3, 1, 4)
    attn = (t[0] / math.sqrt(D)) @ t[1].transpose(-2, -1) + bias[None] + mask[:, None]
    want = (attn.softmax(-1) @ t[2]).transpose(1, 2).reshape(nW * N, C)
    check("swin_window_attention", {"qkv": qkv, "table": table},
          {"H": H, "W": W, "window": ws, "shift": shift, "heads": heads}, want, 1e-4)


@pytest.mark.parametrize("rows,K,N,act", [((2, 42, 42), 64, 64, "none"), ((3, 5), 43, 19, "relu"),
                                          ((1, 8, 9, 17), 36, 130, "gelu")])
def test_linear_groups(rows, K, N, act):
    # Row group g is F.linear with rows g*N.. of the stacked weight and bias, plus the residual.
    M, G = sum(rows), len(rows)
    x, w, b, r = rand(M, K), rand(G * N, K, lo=-0.3, hi=0.3), rand(G * N), rand(M, N)
    parts, r0 = [], 0
    for g, n in enumerate(rows):
        y = F.linear(torch.from_numpy(x[r0:r0 + n]), torch.from_numpy(w[g * N:(g + 1) * N]),
                     torch.from_numpy(b[g * N:(g + 1) * N]))
        y = {"none": y, "relu": F.relu(y), "gelu": F.gelu(y)}[act]
        parts.append(y + torch.from_numpy(r[r0:r0 + n]))
        r0 += n
    check("linear_groups", {"x": x, "w": w, "b": b, "residual": r},
          {"rows": ",".join(map(str, rows)), "act": act}, torch.cat(parts), 1e-4)


def test_gather_rows():
    x = rand(1000, 256)
    idx = RNG.integers(0, 1000, size=900).astype(np.int32)
    check("gather_rows", {"x": x, "idx": idx}, {}, x[idx], 0.0)


def test_bad_input_exits_2():
    with tempfile.TemporaryDirectory() as d:
        np.save(os.path.join(d, "x.npy"), rand(12, 4, 4))
        np.save(os.path.join(d, "g.npy"), rand(11))
        proc = subprocess.run([CLI, "op", "groupnorm", "--in", f"x={d}/x.npy", "--in", f"gamma={d}/g.npy",
                               "--in", f"beta={d}/g.npy", "--attr", "groups=4", "--out", f"{d}/y.npy"],
                              capture_output=True, text=True, env=ENV)
        assert proc.returncode == 2
        assert "gamma" in proc.stderr


@pytest.mark.parametrize("N,r", [(900, 4), (43, 2)])
def test_box_refine(N, r):
    ref = rand(N, 4, lo=-0.05, hi=1.05)
    ref[::13, 0] = 0.0
    ref[1::13, 1] = 1.0
    delta = rand(N, r, lo=-3, hi=3)
    x = torch.from_numpy(ref).clamp(0, 1)
    inv = torch.log(x.clamp(min=1e-3) / (1 - x).clamp(min=1e-3))  # Grounding DINO's inverse_sigmoid
    want = torch.from_numpy(ref).clone()
    want[:, :r] = (torch.from_numpy(delta) + inv[:, :r]).sigmoid()
    check("box_refine", {"delta": delta, "ref": ref}, {}, want, 1e-5)


@pytest.mark.parametrize("C,H,W,O,k,stride,pad", [(12, 15, 20, 9, 3, 2, 1), (8, 5, 9, 7, 1, 1, 0)])
def test_conv2d_token_major(C, H, W, O, k, stride, pad):
    x, w, b = rand(H * W, C), rand(O, C, k, k), rand(O)
    t = torch.from_numpy(x).t().reshape(1, C, H, W)
    want = F.conv2d(t, torch.from_numpy(w), torch.from_numpy(b), stride=stride, padding=pad)[0]
    want = want.reshape(O, -1).t()
    check("conv2d", {"x": x, "w": w, "b": b}, {"stride": stride, "pad": pad, "H": H, "W": W}, want, 1e-5)


def test_groupnorm_token_major():
    x, g, b = rand(300, 256, lo=-1, hi=3), rand(256), rand(256)
    t = torch.from_numpy(x).t().reshape(1, 256, 300, 1)
    want = F.group_norm(t, 32, torch.from_numpy(g), torch.from_numpy(b), eps=1e-5)[0].reshape(256, 300).t()
    check("groupnorm", {"x": x, "gamma": g, "beta": b}, {"groups": 32}, want, 1e-5)
