"""ScaleHP's metric 2D-3D hand decoder (SPEC section 5). Names: hand_decoder.*"""
import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import MLP, MSDeformAttn, inverse_sigmoid, mha, sine_embed_boxes

STREAMS_WITH_SCALE = ("s", "2d", "3d")


class FFN(nn.Module):
    def __init__(self, d, ffn):
        super().__init__()
        self.linear1 = nn.Linear(d, ffn)
        self.linear2 = nn.Linear(ffn, d)
        self.norm = nn.LayerNorm(d)

    def forward(self, x):
        return self.norm(x + self.linear2(F.relu(self.linear1(x))))


def zero_last(mlp):
    nn.init.zeros_(mlp.layers[-1].weight)
    nn.init.zeros_(mlp.layers[-1].bias)
    return mlp


class HandLayer(nn.Module):
    def __init__(self, d, heads, ffn, levels, points, streams):
        super().__init__()
        self.streams = streams
        self.self_attn = nn.MultiheadAttention(d, heads)
        self.norm_sa = nn.LayerNorm(d)
        for s in streams:
            self.add_module(f"cross_attn_{s}", MSDeformAttn(d, levels, heads, points))
            self.add_module(f"norm_ca_{s}", nn.LayerNorm(d))
            self.add_module(f"ffn_{s}", FFN(d, ffn))
            self.add_module(f"ref_{s}", zero_last(MLP(d, d, 2, 2)))


def scale_attention_mask(variant, nj):
    """[T, T] bool, True = blocked, tokens ordered [s, 2D x nj, 3D x nj]."""
    t = 1 + 2 * nj
    m = torch.zeros(t, t, dtype=torch.bool)
    if variant == "scale_sees_joints":
        m[1:, 0] = True  # joints do not attend to the scale token
    elif variant == "joints_see_scale":
        m[0, 1:] = True  # the scale token attends only to itself
    return m


class HandDecoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        hc = cfg["hand"]
        d = cfg["hidden_dim"]
        self.d, self.nj = d, hc["num_joints"]
        self.variant = hc["scale_token"]
        self.scale_prior = float(hc["scale_prior_m"])
        self.has_token = self.variant in ("scale_sees_joints", "joints_see_scale", "bidirectional")
        streams = STREAMS_WITH_SCALE if self.has_token else ("2d", "3d")
        self.streams = streams
        self.embed_2d = nn.Parameter(torch.randn(self.nj, d) * 0.5)
        self.embed_3d = nn.Parameter(torch.randn(self.nj, d) * 0.5)
        self.ref_point_head = MLP(2 * d, d, d, 2)
        self.layers = nn.ModuleList(
            HandLayer(d, hc["num_heads"], hc["dim_feedforward"], cfg["num_feature_levels"],
                      hc["n_points"], streams) for _ in range(hc["layers"]))
        self.head_2d = zero_last(MLP(d, d, 2, 3))
        self.head_3d = MLP(d, d, 3, 3)
        if self.variant != "none":
            self.head_s = zero_last(MLP(d, d, 1, 3))
        if self.variant == "independent":
            self.scale_mlp = MLP(d, d, d, 2)
        if self.has_token:
            self.register_buffer("attn_mask", scale_attention_mask(self.variant, self.nj),
                                 persistent=False)

    def forward(self, q_inst, ref_box, memory, shapes, capture=None):
        """q_inst [K, d] instance hidden states; ref_box [K, 4] (cx,cy,w,h normalized);
        memory [K, S, d] (the detector memory of each instance's image).
        Returns a list over layers of dicts: j2d (normalized, [K,21,2]), j3d ([K,21,3], root 0),
        scale ([K]) and the refs."""
        k, nj, d = q_inst.shape[0], self.nj, self.d
        toks, refs = [], []
        if self.has_token:
            toks.append(q_inst[:, None])
        toks += [q_inst[:, None] + self.embed_2d[None], q_inst[:, None] + self.embed_3d[None]]
        x = torch.cat(toks, 1)
        t = x.shape[1]
        ref_xy = ref_box[:, None, :2].expand(k, t, 2)
        wh = ref_box[:, None, 2:].expand(k, t, 2)
        off = 1 if self.has_token else 0
        spans = {"2d": slice(off, off + nj), "3d": slice(off + nj, off + 2 * nj)}
        if self.has_token:
            spans["s"] = slice(0, 1)
        mask = self.attn_mask if self.has_token else None
        nl = len(shapes)
        outs = []
        for li, layer in enumerate(self.layers):
            ref4 = torch.cat([ref_xy, wh], -1)
            pos = self.ref_point_head(sine_embed_boxes(ref4, d // 2))
            q = x + pos
            x = layer.norm_sa(x + mha(layer.self_attn, q, q, x, attn_mask=mask))
            pos_new, parts, new_refs = [], [], []
            for s in self.streams:
                sl = spans[s]
                xs = x[:, sl]
                r4 = ref4[:, sl]
                ca = getattr(layer, f"cross_attn_{s}")
                xs = getattr(layer, f"norm_ca_{s}")(
                    xs + ca(xs + pos[:, sl], r4[:, :, None, :].expand(-1, -1, nl, -1), memory, shapes))
                xs = getattr(layer, f"ffn_{s}")(xs)
                rxy = (inverse_sigmoid(ref_xy[:, sl]) + getattr(layer, f"ref_{s}")(xs)).sigmoid()
                parts.append((s, xs, rxy))
            order = sorted(parts, key=lambda p: spans[p[0]].start)
            x = torch.cat([p[1] for p in order], 1)
            new_ref = torch.cat([p[2] for p in order], 1)
            q2d, q3d = x[:, spans["2d"]], x[:, spans["3d"]]
            j2d = (inverse_sigmoid(new_ref[:, spans["2d"]]) + self.head_2d(q2d)).sigmoid()
            j3d = self.head_3d(q3d)
            j3d = j3d - j3d[:, :1]
            if self.variant == "none":
                scale = torch.full((k,), self.scale_prior, dtype=x.dtype, device=x.device)
            elif self.variant == "independent":
                scale = self.scale_prior * torch.exp(self.head_s(self.scale_mlp(q_inst))[:, 0])
            else:
                scale = self.scale_prior * torch.exp(self.head_s(x[:, 0])[:, 0])
            outs.append({"j2d": j2d, "j3d": j3d, "scale": scale, "ref_xy": new_ref})
            if capture is not None:
                capture[f"hand_layer{li}_tokens"] = x
                capture[f"hand_layer{li}_ref_xy"] = new_ref
                capture[f"hand_layer{li}_j2d"] = j2d
                capture[f"hand_layer{li}_j3d"] = j3d
                capture[f"hand_layer{li}_scale"] = scale
            ref_xy = new_ref.detach()
        return outs
