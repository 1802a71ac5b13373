"""Multi-scale deformable attention against a direct transcription of SPEC section 4."""
import math

import pytest
import torch

from scalehp_ref.layers import MSDeformAttn, ms_deform_attn_sample


def bilinear_spec(vmap, x, y):
    """vmap [H, W, D]; x, y normalized -> [D] (zero padding, align_corners=False)."""
    hgt, wid, d = vmap.shape
    h, w = y * hgt - 0.5, x * wid - 0.5
    out = torch.zeros(d, dtype=vmap.dtype)
    if not (h > -1 and w > -1 and h < hgt and w < wid):
        return out
    h0, w0 = math.floor(h), math.floor(w)
    lh, lw = h - h0, w - w0
    for dy, wy in ((0, 1 - lh), (1, lh)):
        for dx, wx in ((0, 1 - lw), (1, lw)):
            yy, xx = h0 + dy, w0 + dx
            if 0 <= yy < hgt and 0 <= xx < wid:
                out = out + wy * wx * vmap[yy, xx]
    return out


def reference(attn, query, ref, value_in, shapes):
    n, q, _ = query.shape
    m, lv, p = attn.n_heads, attn.n_levels, attn.n_points
    d = attn.d_model // m
    value = attn.value_proj(value_in).view(n, -1, m, d)
    off = attn.sampling_offsets(query).view(n, q, m, lv, p, 2)
    aw = attn.attention_weights(query).view(n, q, m, lv * p).softmax(-1).view(n, q, m, lv, p)
    starts = [0]
    for h, w in shapes:
        starts.append(starts[-1] + h * w)
    out = torch.zeros(n, q, m * d, dtype=query.dtype)
    for b in range(n):
        for qi in range(q):
            for hh in range(m):
                acc = torch.zeros(d, dtype=query.dtype)
                for li, (hgt, wid) in enumerate(shapes):
                    vmap = value[b, starts[li]:starts[li + 1], hh].view(hgt, wid, d)
                    r = ref[b, qi, li]
                    for pi in range(p):
                        ox, oy = off[b, qi, hh, li, pi]
                        if r.shape[0] == 2:
                            x, y = r[0] + ox / wid, r[1] + oy / hgt
                        else:
                            x = r[0] + ox / p * r[2] * 0.5
                            y = r[1] + oy / p * r[3] * 0.5
                        acc = acc + aw[b, qi, hh, li, pi] * bilinear_spec(vmap, float(x), float(y))
                out[b, qi, hh * d:(hh + 1) * d] = acc
    return attn.output_proj(out)


def make(seed, d=24, levels=3, heads=3, points=2):
    torch.manual_seed(seed)
    a = MSDeformAttn(d, levels, heads, points).double()
    with torch.no_grad():
        for lin in (a.sampling_offsets, a.attention_weights, a.value_proj, a.output_proj):
            lin.weight.normal_(0, 0.4)
            lin.bias.normal_(0, 0.6)
    return a


SHAPES = [(5, 7), (3, 4), (1, 2)]  # awkward sizes, including a 1-row level


@pytest.mark.parametrize("nq", [3, 12])  # 3: sample-then-project path; 12: value-first path
def test_two_d_reference_points_match_spec(nq):
    a = make(1)
    s = sum(h * w for h, w in SHAPES)
    val = torch.randn(2, s, 24, dtype=torch.float64)
    q = torch.randn(2, nq, 24, dtype=torch.float64)
    ref = torch.rand(2, nq, 3, 2, dtype=torch.float64) * 1.2 - 0.1  # some outside the map
    torch.testing.assert_close(a(q, ref, val, SHAPES), reference(a, q, ref, val, SHAPES))


def test_box_reference_points_match_spec():
    a = make(2)
    s = sum(h * w for h, w in SHAPES)
    val = torch.randn(1, s, 24, dtype=torch.float64)
    q = torch.randn(1, 4, 24, dtype=torch.float64)
    ref = torch.rand(1, 4, 3, 4, dtype=torch.float64)
    ref[..., 2:] *= 2.0  # wide boxes: samples fall outside and hit the zero padding
    torch.testing.assert_close(a(q, ref, val, SHAPES), reference(a, q, ref, val, SHAPES))


def test_sample_then_project_path_equals_project_then_sample():
    a = make(3, d=32, levels=4, heads=4, points=4)
    shapes = [(9, 11), (5, 6), (3, 3), (2, 2)]
    s = sum(h * w for h, w in shapes)
    val = torch.randn(3, s, 32, dtype=torch.float64, requires_grad=True)
    q = torch.randn(3, 5, 32, dtype=torch.float64)  # 5 * 4 * 2 < s: the cheap path
    ref = torch.rand(3, 5, 4, 4, dtype=torch.float64)
    fast = a(q, ref, val, shapes)
    n, m = 3, 4
    off = a.sampling_offsets(q).view(n, 5, m, 4, 4, 2)
    aw = a.attention_weights(q).view(n, 5, m, 16).softmax(-1).view(n, 5, m, 4, 4)
    loc = ref[:, :, None, :, None, :2] + off / 4 * ref[:, :, None, :, None, 2:] * 0.5
    slow = a.output_proj(ms_deform_attn_sample(a.value_proj(val).view(n, s, m, 8), shapes, loc, aw))
    torch.testing.assert_close(fast, slow)
    g1 = torch.autograd.grad(fast.sum(), val)[0]
    g2 = torch.autograd.grad(slow.sum(), val)[0]
    torch.testing.assert_close(g1, g2)
