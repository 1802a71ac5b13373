"""Grounding-DINO-style detector for the fixed prompt "hand ." (SPEC section 3).
Parameter names follow the public Grounding DINO state dict."""
import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import (MLP, MSDeformAttn, inverse_sigmoid, mha, sine_embed_boxes, sine_embed_ids,
                     sine_position_2d)
from .swin import SwinTransformer

CLAMP = 50000.0


class BiMultiHeadAttention(nn.Module):
    def __init__(self, v_dim, l_dim, embed_dim, num_heads):
        super().__init__()
        self.embed_dim, self.num_heads = embed_dim, num_heads
        self.head_dim = embed_dim // num_heads
        self.scale = self.head_dim ** -0.5
        self.v_proj = nn.Linear(v_dim, embed_dim)
        self.l_proj = nn.Linear(l_dim, embed_dim)
        self.values_v_proj = nn.Linear(v_dim, embed_dim)
        self.values_l_proj = nn.Linear(l_dim, embed_dim)
        self.out_v_proj = nn.Linear(embed_dim, v_dim)
        self.out_l_proj = nn.Linear(embed_dim, l_dim)
        for lin in (self.v_proj, self.l_proj, self.values_v_proj, self.values_l_proj,
                    self.out_v_proj, self.out_l_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def _heads(self, x):
        b, n, _ = x.shape
        return x.view(b, n, self.num_heads, self.head_dim).transpose(1, 2)

    def forward(self, v, l):
        b, nv, _ = v.shape
        nl = l.shape[1]
        q = self._heads(self.v_proj(v) * self.scale)
        k = self._heads(self.l_proj(l))
        vv = self._heads(self.values_v_proj(v))
        vl = self._heads(self.values_l_proj(l))
        w = (q @ k.transpose(-1, -2)).clamp(-CLAMP, CLAMP)  # [B, h, Nv, Nl]
        wt = w.transpose(-1, -2)
        wl = (wt - wt.max(-1, keepdim=True)[0]).clamp(-CLAMP, CLAMP).softmax(-1)  # text over image
        wv = w.softmax(-1)  # image over text
        out_v = (wv @ vl).transpose(1, 2).reshape(b, nv, self.embed_dim)
        out_l = (wl @ vv).transpose(1, 2).reshape(b, nl, self.embed_dim)
        return self.out_v_proj(out_v), self.out_l_proj(out_l)


class BiAttentionBlock(nn.Module):
    def __init__(self, d, embed_dim, heads, init_values):
        super().__init__()
        self.layer_norm_v = nn.LayerNorm(d)
        self.layer_norm_l = nn.LayerNorm(d)
        self.attn = BiMultiHeadAttention(d, d, embed_dim, heads)
        self.gamma_v = nn.Parameter(init_values * torch.ones(d))
        self.gamma_l = nn.Parameter(init_values * torch.ones(d))

    def forward(self, v, l):
        # Pre-norm, with the residual on the normalised streams, as Grounding DINO's own
        # block has it: its output is LN(v) + gamma_v * dv, not v + gamma_v * dv.
        v, l = self.layer_norm_v(v), self.layer_norm_l(l)
        dv, dl = self.attn(v, l)
        return v + self.gamma_v * dv, l + self.gamma_l * dl


class TextEncoderLayer(nn.Module):
    def __init__(self, d, heads, ffn):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads)
        self.linear1 = nn.Linear(d, ffn)
        self.linear2 = nn.Linear(ffn, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)

    def forward(self, src, pos, blocked):
        q = src + pos
        src = self.norm1(src + mha(self.self_attn, q, q, src, attn_mask=blocked))
        return self.norm2(src + self.linear2(F.relu(self.linear1(src))))


class EncoderLayer(nn.Module):
    def __init__(self, d, ffn, levels, heads, points):
        super().__init__()
        self.self_attn = MSDeformAttn(d, levels, heads, points)
        self.norm1 = nn.LayerNorm(d)
        self.linear1 = nn.Linear(d, ffn)
        self.linear2 = nn.Linear(ffn, d)
        self.norm2 = nn.LayerNorm(d)

    def forward(self, src, pos, ref, shapes):
        src = self.norm1(src + self.self_attn(src + pos, ref, src, shapes))
        return self.norm2(src + self.linear2(F.relu(self.linear1(src))))


class Encoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d, t = cfg["hidden_dim"], cfg["text"]
        n = cfg["enc_layers"]
        self.layers = nn.ModuleList(
            EncoderLayer(d, cfg["dim_feedforward"], cfg["num_feature_levels"], cfg["num_heads"],
                         cfg["enc_n_points"]) for _ in range(n))
        self.text_layers = nn.ModuleList(
            TextEncoderLayer(d, t["text_heads"], t["text_ffn"]) for _ in range(n))
        self.fusion_layers = nn.ModuleList(
            BiAttentionBlock(d, t["fusion_embed_dim"], t["fusion_heads"], t.get("fusion_init", 1e-4))
            for _ in range(n))


class DecoderLayer(nn.Module):
    def __init__(self, d, ffn, levels, heads, points):
        super().__init__()
        self.cross_attn = MSDeformAttn(d, levels, heads, points)
        self.norm1 = nn.LayerNorm(d)
        self.ca_text = nn.MultiheadAttention(d, heads)
        self.catext_norm = nn.LayerNorm(d)
        self.self_attn = nn.MultiheadAttention(d, heads)
        self.norm2 = nn.LayerNorm(d)
        self.linear1 = nn.Linear(d, ffn)
        self.linear2 = nn.Linear(ffn, d)
        self.norm3 = nn.LayerNorm(d)

    def forward(self, tgt, pos, ref, memory, shapes, text):
        q = tgt + pos
        tgt = self.norm2(tgt + mha(self.self_attn, q, q, tgt))
        tgt = self.catext_norm(tgt + mha(self.ca_text, tgt + pos, text, text))
        tgt = self.norm1(tgt + self.cross_attn(tgt + pos, ref, memory, shapes))
        return self.norm3(tgt + self.linear2(F.relu(self.linear1(tgt))))


class Decoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d = cfg["hidden_dim"]
        self.layers = nn.ModuleList(
            DecoderLayer(d, cfg["dim_feedforward"], cfg["num_feature_levels"], cfg["num_heads"],
                         cfg["dec_n_points"]) for _ in range(cfg["dec_layers"]))
        self.norm = nn.LayerNorm(d)
        self.ref_point_head = MLP(2 * d, d, d, 2)


class Transformer(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d = cfg["hidden_dim"]
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.level_embed = nn.Parameter(torch.empty(cfg["num_feature_levels"], d).normal_())
        self.tgt_embed = nn.Embedding(cfg["num_queries"], d)
        nn.init.normal_(self.tgt_embed.weight)
        self.enc_output = nn.Linear(d, d)
        self.enc_output_norm = nn.LayerNorm(d)
        self.enc_out_bbox_embed = MLP(d, d, 4, 3)
        nn.init.zeros_(self.enc_out_bbox_embed.layers[-1].weight)
        nn.init.zeros_(self.enc_out_bbox_embed.layers[-1].bias)


def encoder_proposals(memory, shapes):
    """Proposals per image token (logit space) and the memory with invalid tokens zeroed."""
    props = []
    for lvl, (h, w) in enumerate(shapes):
        ys, xs = torch.meshgrid(torch.arange(h, dtype=memory.dtype, device=memory.device),
                                torch.arange(w, dtype=memory.dtype, device=memory.device),
                                indexing="ij")
        grid = torch.stack([(xs + 0.5) / w, (ys + 0.5) / h], -1).view(-1, 2)
        wh = torch.full_like(grid, 0.05 * 2.0 ** lvl)
        props.append(torch.cat([grid, wh], -1))
    p = torch.cat(props, 0)[None].expand(memory.shape[0], -1, -1)
    valid = ((p > 0.01) & (p < 0.99)).all(-1, keepdim=True)
    p = torch.log(p / (1 - p)).masked_fill(~valid, float("inf"))
    return memory.masked_fill(~valid, 0.0), p


class Detector(nn.Module):
    """The detector. forward() returns a dict of every intermediate the engine compares."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        d = cfg["hidden_dim"]
        self.backbone = nn.ModuleList([SwinTransformer(cfg["backbone"])])
        chans = [self.backbone[0].num_features[i] for i in cfg["backbone"]["out_indices"]]
        projs = [nn.Sequential(nn.Conv2d(c, d, 1), nn.GroupNorm(32 if d % 32 == 0 else 8, d))
                 for c in chans]
        projs.append(nn.Sequential(nn.Conv2d(chans[-1], d, 3, 2, 1),
                                   nn.GroupNorm(32 if d % 32 == 0 else 8, d)))
        for p in projs:
            nn.init.xavier_uniform_(p[0].weight, gain=1)
            nn.init.zeros_(p[0].bias)
        self.input_proj = nn.ModuleList(projs)
        self.transformer = Transformer(cfg)
        self.bbox_embed = nn.ModuleList()
        box = MLP(d, d, 4, 3)
        nn.init.zeros_(box.layers[-1].weight)
        nn.init.zeros_(box.layers[-1].bias)
        for _ in range(cfg["dec_layers"]):
            self.bbox_embed.append(box)  # one box head shared across decoder layers
        nt = cfg["text"]["num_tokens"]
        # Baked text side: tokens after BERT + feat_map for "hand ." (learned here), ids, mask.
        self.text_tokens = nn.Parameter(torch.randn(nt, d) * 0.1)
        self.register_buffer("text_position_ids", torch.tensor([0, 0, 1, 0][:nt], dtype=torch.int64))
        blocks = torch.zeros(nt, nt, dtype=torch.bool)
        for grp in ([0], [1, 2], [3]):
            for i in grp:
                for j in grp:
                    if i < nt and j < nt:
                        blocks[i, j] = True
        self.register_buffer("text_self_attention_mask", blocks)

    def group_norm_groups(self):
        return self.input_proj[0][1].num_groups

    def forward(self, img, capture=None):
        """img [B, 3, H, W] normalized. Returns dict with memory, shapes, per-layer outputs."""
        cfg = self.cfg
        b = img.shape[0]
        feats = self.backbone[0](img)
        if capture is not None:
            for i, f in enumerate(feats):
                capture[f"backbone_out{i}"] = f
        srcs = [self.input_proj[i](f) for i, f in enumerate(feats)]
        srcs.append(self.input_proj[len(feats)](feats[-1]))
        shapes = [(s.shape[2], s.shape[3]) for s in srcs]
        d = cfg["hidden_dim"]
        tr = self.transformer
        src_flat, pos_flat = [], []
        for lvl, s in enumerate(srcs):
            h, w = shapes[lvl]
            pos = sine_position_2d(h, w, d // 2, 20.0, img.device, img.dtype)
            src_flat.append(s.flatten(2).transpose(1, 2))
            pos_flat.append((pos.flatten(1).transpose(0, 1) + tr.level_embed[lvl])[None].expand(b, -1, -1))
        src = torch.cat(src_flat, 1)
        pos = torch.cat(pos_flat, 1)
        if capture is not None:
            capture["enc_src"] = src
            capture["enc_pos"] = pos
        refs = []
        for h, w in shapes:
            ys, xs = torch.meshgrid(torch.arange(h, dtype=img.dtype, device=img.device),
                                    torch.arange(w, dtype=img.dtype, device=img.device),
                                    indexing="ij")
            refs.append(torch.stack([(xs + 0.5) / w, (ys + 0.5) / h], -1).view(-1, 2))
        ref = torch.cat(refs, 0)[None, :, None, :].expand(b, -1, len(shapes), -1)
        text = self.text_tokens[None].expand(b, -1, -1)
        text_pos = sine_embed_ids(self.text_position_ids, d, dtype=self.text_tokens.dtype)[None].expand(b, -1, -1)
        blocked = ~self.text_self_attention_mask
        enc = tr.encoder
        for i in range(len(enc.layers)):
            src, text = enc.fusion_layers[i](src, text)
            text = enc.text_layers[i](text, text_pos, blocked)
            src = enc.layers[i](src, pos, ref, shapes)
            if capture is not None:
                capture[f"enc_layer{i}_memory"] = src
                capture[f"enc_layer{i}_text"] = text
        memory = src
        out_mem, props = encoder_proposals(memory, shapes)
        out_mem = tr.enc_output_norm(tr.enc_output(out_mem))
        enc_logits = out_mem @ text.transpose(1, 2)
        nq = min(cfg["num_queries"], memory.shape[1])
        # The nq best tokens, equal scores by token index (the engine's order): topk's order
        # among exact ties is unspecified, and uniform image regions give exact ties. Ranked
        # on float32 scores, as the engine ranks them, also where the model runs in float64
        # (golden --float64).
        topk = enc_logits.max(-1)[0].float().sort(dim=1, descending=True, stable=True)[1][:, :nq]
        gather = lambda t: torch.gather(t, 1, topk[..., None].expand(-1, -1, t.shape[-1]))
        # The box head is row-wise: only the selected tokens need it.
        enc_sel_coord = tr.enc_out_bbox_embed(gather(out_mem)) + gather(props)
        ref_unsig = enc_sel_coord.detach()
        enc_sel_logits = gather(enc_logits)
        enc_sel_boxes = enc_sel_coord.sigmoid()
        if capture is not None:
            capture["enc_proposals"] = props
            capture["enc_output_memory"] = out_mem
            capture["enc_logits"] = enc_logits
            capture["topk_indices"] = topk
        tgt = tr.tgt_embed.weight[None, :nq].expand(b, -1, -1)
        refp = ref_unsig.sigmoid()
        dec = tr.decoder
        hs, boxes, refs, logits = [], [], [], []
        for i, layer in enumerate(dec.layers):
            qpos = dec.ref_point_head(sine_embed_boxes(refp, d // 2))
            tgt = layer(tgt, qpos, refp[:, :, None, :].expand(-1, -1, len(shapes), -1),
                        memory, shapes, text)
            h = dec.norm(tgt)
            # As Grounding DINO: the box head on the layer's raw output refines the
            # reference the next layer (and a kept hand's decoder) starts from; on its
            # normalized output, from the same input reference, it gives the box that is
            # scored, matched, suppressed and reported.
            ref_logit = inverse_sigmoid(refp)
            new_ref = (self.bbox_embed[i](tgt) + ref_logit).sigmoid()
            box = (self.bbox_embed[i](h) + ref_logit).sigmoid()
            hs.append(h)
            boxes.append(box)
            refs.append(new_ref)
            logits.append(h @ text.transpose(1, 2))
            if capture is not None:
                capture[f"dec_layer{i}_hidden"] = h
                capture[f"dec_layer{i}_references"] = new_ref
                capture[f"dec_layer{i}_boxes"] = box
                capture[f"dec_layer{i}_logits"] = logits[-1]
            refp = new_ref.detach()
        return {"memory": memory, "shapes": shapes, "text": text, "hs": hs, "boxes": boxes, "refs": refs,
                "logits": logits, "enc_logits": enc_sel_logits, "enc_boxes": enc_sel_boxes,
                "enc_logits_all": enc_logits, "enc_selected_coord_unsig": enc_sel_coord}


def box_cxcywh_to_xyxy(b):
    cx, cy, w, h = b.unbind(-1)
    return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1)


def box_iou(a, b):
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    lt = torch.max(a[:, None, :2], b[None, :, :2])
    rb = torch.min(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    union = area_a[:, None] + area_b[None] - inter
    return inter / union.clamp(min=1e-12), union


def nms(boxes_xyxy, scores, iou_thr):
    """Greedy NMS, highest score first; ties keep the lower index. Returns kept indices."""
    order = sorted(range(len(scores)), key=lambda i: (-float(scores[i]), i))
    keep = []
    iou = box_iou(boxes_xyxy, boxes_xyxy)[0] if len(order) else None
    for i in order:
        if all(float(iou[i, j]) <= iou_thr for j in keep):
            keep.append(i)
    return keep


def filter_detections(det, cfg, batch_index=0):
    """Score filter + NMS on the last decoder layer. Returns list of query indices and scores.
    In float32, as the engine filters, also where the model runs in float64: a saturated
    sigmoid is 1.0 for every such query in float32 (ties by index) but not in float64."""
    scores = det["logits"][-1][batch_index].float().sigmoid().max(-1)[0]
    boxes = det["boxes"][-1][batch_index].float()
    cand = [i for i in range(scores.shape[0]) if float(scores[i]) >= cfg["box_threshold"]]
    if not cand:
        return [], scores
    idx = torch.tensor(cand, dtype=torch.long)
    kept = nms(box_cxcywh_to_xyxy(boxes[idx]), scores[idx], cfg["nms_iou"])
    kept = [cand[k] for k in kept][: cfg["max_hands"]]
    return kept, scores
