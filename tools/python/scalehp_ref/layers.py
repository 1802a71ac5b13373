"""Building blocks shared by the detector and the hand decoder (plain PyTorch ops only)."""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

BOX_EPS = 1e-3


def inverse_sigmoid(x, eps=BOX_EPS):
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


class MLP(nn.Module):
    """Linear layers with ReLU between them (names: layers.N.weight/bias)."""

    def __init__(self, in_dim, hidden_dim, out_dim, num_layers):
        super().__init__()
        h = [hidden_dim] * (num_layers - 1)
        self.layers = nn.ModuleList(nn.Linear(n, k) for n, k in zip([in_dim] + h, h + [out_dim]))

    def forward(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = F.relu(x)
        return x


def sine_embed_boxes(ref, num_feats=128, temperature=10000.0):
    """Sine embedding of 4-d references (cx, cy, w, h) -> [..., 4*num_feats] ordered y, x, w, h;
    sin on even and cos on odd features, interleaved."""
    scale = 2 * math.pi
    dim_t = torch.arange(num_feats, dtype=ref.dtype, device=ref.device)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / num_feats)

    def emb(v):
        p = v[..., None] * scale / dim_t
        return torch.stack((p[..., 0::2].sin(), p[..., 1::2].cos()), dim=-1).flatten(-2)
    parts = [emb(ref[..., 1]), emb(ref[..., 0])]
    if ref.shape[-1] == 4:
        parts += [emb(ref[..., 2]), emb(ref[..., 3])]
    return torch.cat(parts, dim=-1)


def sine_embed_ids(pos_ids, num_feats, temperature=10000.0, dtype=torch.float32):
    """Sine embedding of (unnormalized) text position ids -> [..., num_feats] of dtype."""
    scale = 2 * math.pi
    dim_t = torch.arange(num_feats, dtype=dtype, device=pos_ids.device)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / num_feats)
    p = pos_ids.to(dtype)[..., None] * scale / dim_t
    return torch.stack((p[..., 0::2].sin(), p[..., 1::2].cos()), dim=-1).flatten(-2)


def sine_position_2d(h, w, num_feats, temperature=20.0, device=None, dtype=torch.float32):
    """Normalized 2-d sine position embedding of an HxW map -> [num_feats*2, H, W] as
    [pos_y, pos_x] (Grounding DINO's PositionEmbeddingSineHW, unpadded image)."""
    scale = 2 * math.pi
    eps = 1e-6
    y = torch.arange(1, h + 1, dtype=dtype, device=device)[:, None].expand(h, w)
    x = torch.arange(1, w + 1, dtype=dtype, device=device)[None, :].expand(h, w)
    y = y / (h + eps) * scale
    x = x / (w + eps) * scale
    dim_t = torch.arange(num_feats, dtype=dtype, device=device)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / num_feats)
    px = x[..., None] / dim_t
    py = y[..., None] / dim_t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=-1).flatten(-2)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=-1).flatten(-2)
    return torch.cat((py, px), dim=-1).permute(2, 0, 1)


def ms_deform_attn_sample(value, shapes, locations, weights):
    """Core of multi-scale deformable attention (SPEC section 4).
    value [N, S, M, D]; shapes list of (H, W); locations [N, Q, M, L, P, 2] normalized (x, y);
    weights [N, Q, M, L, P] -> [N, Q, M*D] (head-major channels)."""
    n, _, m, d = value.shape
    _, q, _, lv, p, _ = locations.shape
    splits = value.split([h * w for h, w in shapes], dim=1)
    grids = 2 * locations - 1
    samples = []
    for lid, (h, w) in enumerate(shapes):
        v = splits[lid].flatten(2).transpose(1, 2).reshape(n * m, d, h, w)
        g = grids[:, :, :, lid].transpose(1, 2).flatten(0, 1)  # [N*M, Q, P, 2]
        samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros",
                                     align_corners=False))  # [N*M, D, Q, P]
    wts = weights.transpose(1, 2).reshape(n * m, 1, q, lv * p)
    out = (torch.stack(samples, dim=-2).flatten(-2) * wts).sum(-1)  # [N*M, D, Q]
    return out.view(n, m * d, q).transpose(1, 2)


class MSDeformAttn(nn.Module):
    def __init__(self, d_model, n_levels, n_heads, n_points):
        super().__init__()
        self.d_model, self.n_levels, self.n_heads, self.n_points = d_model, n_levels, n_heads, n_points
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self.reset_parameters()

    def reset_parameters(self):
        nn.init.constant_(self.sampling_offsets.weight, 0.0)
        thetas = torch.arange(self.n_heads, dtype=torch.float32) * (2.0 * math.pi / self.n_heads)
        grid = torch.stack([thetas.cos(), thetas.sin()], -1)
        grid = (grid / grid.abs().max(-1, keepdim=True)[0]).view(self.n_heads, 1, 1, 2)
        grid = grid.repeat(1, self.n_levels, self.n_points, 1)
        for i in range(self.n_points):
            grid[:, :, i, :] *= i + 1
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.view(-1))
        nn.init.constant_(self.attention_weights.weight, 0.0)
        nn.init.constant_(self.attention_weights.bias, 0.0)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.constant_(self.value_proj.bias, 0.0)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.constant_(self.output_proj.bias, 0.0)

    def forward(self, query, reference_points, value_in, shapes):
        """query [N, Q, d]; reference_points [N, Q, L, 2 or 4]; value_in [N, S, d]."""
        n, q, _ = query.shape
        m, lv, p = self.n_heads, self.n_levels, self.n_points
        off = self.sampling_offsets(query).view(n, q, m, lv, p, 2)
        aw = self.attention_weights(query).view(n, q, m, lv * p).softmax(-1).view(n, q, m, lv, p)
        if reference_points.shape[-1] == 2:
            norm = torch.tensor([[w, h] for h, w in shapes], dtype=query.dtype, device=query.device)
            loc = reference_points[:, :, None, :, None, :] + off / norm[None, None, None, :, None, :]
        else:
            loc = (reference_points[:, :, None, :, None, :2]
                   + off / p * reference_points[:, :, None, :, None, 2:] * 0.5)
        if q * m * 2 < value_in.shape[1]:
            out = self._sample_then_project(value_in, shapes, loc, aw)
        else:
            value = self.value_proj(value_in).view(n, value_in.shape[1], m, self.d_model // m)
            out = ms_deform_attn_sample(value, shapes, loc, aw)
        return self.output_proj(out)

    def _sample_then_project(self, value_in, shapes, loc, aw):
        """Same result as projecting the value first: bilinear sampling is linear, so the
        input (with a ones channel that carries the bias through the zero padding) is sampled
        and each head's slice of value_proj applied afterwards. Cheaper when few queries
        sample a large memory."""
        n, s, d = value_in.shape
        _, q, m, lv, p, _ = loc.shape
        dh = self.d_model // m
        ones = torch.ones(n, s, 1, dtype=value_in.dtype, device=value_in.device)
        v = torch.cat([value_in, ones], -1)[:, :, None, :]  # one "head" of d+1 channels
        loc1 = loc.reshape(n, q * m, 1, lv, p, 2)
        aw1 = aw.reshape(n, q * m, 1, lv, p)
        samp = ms_deform_attn_sample(v, shapes, loc1, aw1).view(n, q, m, d + 1)
        w = self.value_proj.weight.view(m, dh, d)
        b = self.value_proj.bias.view(m, dh)
        out = torch.einsum("nqmc,mkc->nqmk", samp[..., :d], w) + samp[..., d:] * b
        return out.reshape(n, q, m * dh)


def mha(module, q, k, v, attn_mask=None):
    """nn.MultiheadAttention on batch-first tensors; attn_mask True = blocked, [Q, K]."""
    out, _ = module(q.transpose(0, 1), k.transpose(0, 1), v.transpose(0, 1),
                    attn_mask=attn_mask, need_weights=False)
    return out.transpose(0, 1)
