"""Pieces of the reference model against their definitions."""
import math

import numpy as np
import pytest
import torch

from scalehp_ref.config import SCALE_TOKEN_VARIANTS, get_config
from scalehp_ref.detector import BiAttentionBlock, nms
from scalehp_ref.hand_decoder import HandDecoder, scale_attention_mask
from scalehp_ref.layers import inverse_sigmoid, sine_embed_boxes, sine_position_2d
from scalehp_ref.metrics import pose_errors, procrustes_freihand
from scalehp_ref.model import ScaleHP
from scalehp_ref.preprocess import preprocess, resize_K
from scalehp_ref.swin import PatchMerging, relative_position_index, shift_mask


def test_relative_position_index_formula():
    idx = relative_position_index(7)
    for a in range(49):
        for b in (0, 13, 48):
            dy, dx = a // 7 - b // 7, a % 7 - b % 7
            assert idx[a, b] == (dy + 6) * 13 + (dx + 6)


def test_patch_merging_phase_order():
    pm = PatchMerging(2)
    with torch.no_grad():
        pm.norm.weight.fill_(1)
        pm.norm.bias.zero_()
    x = torch.arange(3 * 4 * 2, dtype=torch.float32).view(1, 12, 2)  # H=3 (odd: padded), W=4
    captured = {}
    pm.norm.register_forward_hook(lambda mod, inp, out: captured.setdefault("in", inp[0]))
    pm(x, 3, 4)
    g = x.view(3, 4, 2)
    first = captured["in"][0, 0]
    expect = torch.cat([g[0, 0], g[1, 0], g[0, 1], g[1, 1]])  # (0,0),(1,0),(0,1),(1,1) as (row, col)
    assert torch.equal(first, expect)
    assert captured["in"].shape == (1, 4, 8)
    assert torch.equal(captured["in"][0, 2], torch.cat([g[2, 0], torch.zeros(2), g[2, 1], torch.zeros(2)]))


def test_shift_mask_separates_regions():
    m = shift_mask(14, 14, 7, 3, "cpu")
    assert m.shape == (4, 49, 49)
    assert (m[0] == 0).all()  # top-left window is one region
    assert set(m[3].unique().tolist()) == {-100.0, 0.0}


def test_sine_position_2d_definition():
    pe = sine_position_2d(3, 5, 8, 20.0)
    assert pe.shape == (16, 3, 5)
    y, x, k = 1, 3, 5  # feature 5 of pos_x: cos, dim_t = 20^(2*2/8)
    xe = (x + 1) / (5 + 1e-6) * 2 * math.pi
    assert abs(float(pe[8 + k, y, x]) - math.cos(xe / 20 ** (4 / 8))) < 1e-6
    ye = (y + 1) / (3 + 1e-6) * 2 * math.pi
    assert abs(float(pe[2, y, x]) - math.sin(ye / 20 ** (2 / 8))) < 1e-6


def test_box_sine_embedding_order_y_x_w_h():
    ref = torch.tensor([[0.1, 0.7, 0.3, 0.9]])
    e = sine_embed_boxes(ref, 4)
    assert e.shape == (1, 16)
    assert abs(float(e[0, 0]) - math.sin(0.7 * 2 * math.pi)) < 1e-6  # y first
    assert abs(float(e[0, 4]) - math.sin(0.1 * 2 * math.pi)) < 1e-6
    assert abs(float(e[0, 13]) - math.cos(0.9 * 2 * math.pi / 10000 ** 0.0)) < 1e-6


def test_fusion_block_adds_its_residual_to_the_normalised_streams():
    """Grounding DINO's BiAttentionBlock is LN(v) + gamma_v * dv and LN(l) + gamma_l * dl: at
    gamma 0 it is the two layer norms. It was v + gamma_v * dv, which a converted public
    checkpoint does not expect."""
    torch.manual_seed(3)
    block = BiAttentionBlock(16, 32, 4, init_values=0.0)
    with torch.no_grad():
        block.layer_norm_v.weight.uniform_(0.5, 2.0), block.layer_norm_v.bias.uniform_(-1, 1)
        block.layer_norm_l.weight.uniform_(0.5, 2.0), block.layer_norm_l.bias.uniform_(-1, 1)
    v, l = 3 * torch.randn(1, 7, 16) + 1, 2 * torch.randn(1, 4, 16) - 1
    out_v, out_l = block(v, l)
    assert torch.equal(out_v, block.layer_norm_v(v)) and torch.equal(out_l, block.layer_norm_l(l))
    with torch.no_grad():
        block.gamma_v.fill_(0.5), block.gamma_l.fill_(2.0)
    dv, dl = block.attn(block.layer_norm_v(v), block.layer_norm_l(l))
    out_v, out_l = block(v, l)
    assert torch.allclose(out_v, block.layer_norm_v(v) + 0.5 * dv, atol=1e-6)
    assert torch.allclose(out_l, block.layer_norm_l(l) + 2.0 * dl, atol=1e-6)


def test_inverse_sigmoid_clamps():
    x = torch.tensor([-0.5, 0.0, 0.5, 1.0, 2.0])
    y = inverse_sigmoid(x)
    assert torch.isfinite(y).all() and abs(float(y[2])) < 1e-7
    assert abs(float(y[0]) - math.log(1e-3 / 1.0)) < 1e-6


def test_resize_K_pixel_centre_convention():
    rgb = np.zeros((60, 80, 3), np.uint8)
    x, (rx, ry) = preprocess(rgb, 40)
    assert x.shape == (3, 30, 40) and rx == ry == 0.5
    K = np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]])
    K2 = resize_K(K, rx, ry)
    u, v = 12.0, 7.0  # a point projecting to (u, v) lands at (u+0.5)r-0.5
    assert abs(K2[0, 2] - ((39.5 + 0.5) * 0.5 - 0.5)) < 1e-12 and K2[0, 0] == 50.0
    xyz = np.array([(u - 39.5) / 100.0, (v - 29.5) / 100.0, 1.0])
    u2 = K2[0, 0] * xyz[0] / xyz[2] + K2[0, 2]
    assert abs(u2 - ((u + 0.5) * 0.5 - 0.5)) < 1e-12


def test_nms_keeps_highest_and_drops_overlaps():
    boxes = torch.tensor([[0, 0, 10, 10], [1, 1, 10, 10], [20, 20, 30, 30], [0, 0, 10, 9.0]])
    scores = torch.tensor([0.5, 0.9, 0.4, 0.3])
    assert nms(boxes, scores, 0.5) == [1, 2]


def test_procrustes_removes_similarity():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(21, 3)) * 0.03
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    pred = 1.3 * gt @ q.T + np.array([0.1, -0.2, 0.5])
    assert np.abs(procrustes_freihand(gt, pred) - gt).max() < 1e-7  # eval.py's +1e-8 on the norms
    e = pose_errors(gt, pred)
    assert e["pa"] < 1e-7 and e["cs"] > 0.1


def test_scale_token_masks():
    m = scale_attention_mask("scale_sees_joints", 21)
    assert m[1:, 0].all() and not m[0].any()
    m = scale_attention_mask("joints_see_scale", 21)
    assert m[0, 1:].all() and not m[1:].any()
    assert not scale_attention_mask("bidirectional", 21).any()


@pytest.mark.parametrize("variant", SCALE_TOKEN_VARIANTS)
def test_every_scale_token_variant_runs(variant):
    torch.manual_seed(0)
    cfg = get_config("tiny")
    cfg["hand"]["scale_token"] = variant
    hd = HandDecoder(cfg)
    shapes = [(6, 8), (3, 4), (2, 2), (1, 1)]
    mem = torch.randn(2, sum(h * w for h, w in shapes), cfg["hidden_dim"])
    outs = hd(torch.randn(2, cfg["hidden_dim"]), torch.tensor([[0.5, 0.5, 0.3, 0.4]] * 2), mem, shapes)
    assert len(outs) == cfg["hand"]["layers"]
    o = outs[-1]
    assert o["j2d"].shape == (2, 21, 2) and o["j3d"].shape == (2, 21, 3)
    assert (o["j3d"][:, 0] == 0).all() and (o["scale"] > 0).all()
    if variant == "none":
        assert torch.allclose(o["scale"], torch.tensor(cfg["hand"]["scale_prior_m"]))


def test_scale_token_one_way_masks_hold():
    """With joints_see_scale, the scale token's output must not depend on the joint tokens."""
    torch.manual_seed(1)
    cfg = get_config("tiny")
    cfg["hand"]["scale_token"] = "joints_see_scale"
    hd = HandDecoder(cfg).eval()
    with torch.no_grad():
        for p in hd.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    shapes = [(4, 4), (2, 2), (1, 1), (1, 1)]
    mem = torch.randn(1, 22, cfg["hidden_dim"])
    q = torch.randn(1, cfg["hidden_dim"])
    ref = torch.tensor([[0.4, 0.6, 0.3, 0.3]])
    s1 = hd(q, ref, mem, shapes)[-1]["scale"]
    with torch.no_grad():
        hd.embed_2d.add_(1.0)
    s2 = hd(q, ref, mem, shapes)[-1]["scale"]
    torch.testing.assert_close(s1, s2)
    hd.variant = "bidirectional"
    hd.attn_mask = scale_attention_mask("bidirectional", 21)
    assert not torch.allclose(hd(q, ref, mem, shapes)[-1]["scale"], s2)


def test_gdino_swint_config_builds_public_sizes():
    cfg = get_config("gdino-swint")
    m = ScaleHP(cfg)
    sd = m.state_dict_for_export()
    assert sd["transformer.tgt_embed.weight"].shape == (900, 256)
    assert sd["backbone.0.norm3.weight"].shape == (768,)
    assert sd["input_proj.3.0.weight"].shape == (256, 768, 3, 3)
    assert sd["transformer.encoder.layers.5.self_attn.sampling_offsets.weight"].shape == (256, 256)
    assert sd["transformer.encoder.fusion_layers.0.attn.v_proj.weight"].shape == (1024, 256)
    assert sd["transformer.encoder.text_layers.0.linear1.weight"].shape == (1024, 256)
    assert sd["transformer.decoder.ref_point_head.layers.0.weight"].shape == (256, 512)
    assert sd["backbone.0.layers.0.blocks.0.attn.relative_position_bias_table"].shape == (169, 3)


def test_decoder_boxes_are_the_box_head_on_the_normalised_output():
    """As Grounding DINO: from each layer's input reference, the box head on the normalised
    output gives the box (scored, matched, reported); on the raw output, the reference the next
    layer and a kept hand start from. The box was the refined reference, which a converted
    public checkpoint does not give."""
    torch.manual_seed(7)
    det = ScaleHP(get_config("tiny")).detector.eval()
    with torch.no_grad():
        det.transformer.decoder.norm.weight.uniform_(0.5, 2.0)
        det.transformer.decoder.norm.bias.uniform_(-1, 1)
        for head in det.bbox_embed:  # its last layer starts at zero
            head.layers[-1].weight.normal_(0, 0.1)
    rgb = torch.randn(3, 75, 118)
    with torch.no_grad():
        out = det(rgb[None])
    ref_in = out["enc_selected_coord_unsig"].sigmoid()
    for i, (h, box, ref) in enumerate(zip(out["hs"], out["boxes"], out["refs"])):
        with torch.no_grad():
            want = (det.bbox_embed[i](h) + inverse_sigmoid(ref_in)).sigmoid()
        torch.testing.assert_close(box, want, rtol=0, atol=1e-6)
        assert (box - ref).abs().max() > 1e-3, f"layer {i}: box and reference coincide"
        ref_in = ref
