"""Architecture configurations. The config dict is stored verbatim in the model file."""
import copy
import math

GDINO_SWINT = {
    "name": "gdino-swint",
    "backbone": {"kind": "swin", "embed_dim": 96, "depths": [2, 2, 6, 2],
                 "num_heads": [3, 6, 12, 24], "window_size": 7, "mlp_ratio": 4.0,
                 "patch_size": 4, "out_indices": [1, 2, 3]},
    "hidden_dim": 256,
    "num_heads": 8,
    "enc_layers": 6,
    "dec_layers": 6,
    "dim_feedforward": 2048,
    "num_feature_levels": 4,
    "enc_n_points": 4,
    "dec_n_points": 4,
    "num_queries": 900,
    "text": {"num_tokens": 4, "max_text_len": 256, "text_heads": 4, "text_ffn": 1024,
             "fusion_embed_dim": 1024, "fusion_heads": 4, "fusion_init": 1e-4},
    "hand": {"layers": 6, "num_heads": 8, "dim_feedforward": 2048, "n_points": 4,
             "num_joints": 21, "scale_token": "bidirectional", "scale_prior_m": 0.03},
    "input": {"long_edge": 1280},
    "box_threshold": 0.3,
    "nms_iou": 0.5,
    "max_hands": 10,
}

SMALL = {
    "name": "small",
    "backbone": {"kind": "swin", "embed_dim": 24, "depths": [1, 1, 1, 1],
                 "num_heads": [1, 2, 4, 8], "window_size": 7, "mlp_ratio": 4.0,
                 "patch_size": 4, "out_indices": [1, 2, 3]},
    "hidden_dim": 64,
    "num_heads": 4,
    "enc_layers": 1,
    "dec_layers": 2,
    "dim_feedforward": 128,
    "num_feature_levels": 4,
    "enc_n_points": 4,
    "dec_n_points": 4,
    "num_queries": 30,
    "text": {"num_tokens": 4, "max_text_len": 256, "text_heads": 4, "text_ffn": 128,
             "fusion_embed_dim": 64, "fusion_heads": 4, "fusion_init": 1e-4},
    "hand": {"layers": 3, "num_heads": 4, "dim_feedforward": 128, "n_points": 4,
             "num_joints": 21, "scale_token": "bidirectional", "scale_prior_m": 0.038},
    "input": {"long_edge": 192},
    "box_threshold": 0.3,
    "nms_iou": 0.5,
    "max_hands": 10,
}

# A very small configuration for unit tests and golden files.
TINY = copy.deepcopy(SMALL)
TINY.update({"name": "tiny", "hidden_dim": 32, "num_heads": 2, "dim_feedforward": 48,
             "num_queries": 12})
TINY["backbone"].update({"embed_dim": 16, "depths": [1, 1, 2, 1], "num_heads": [1, 2, 2, 4]})
TINY["hand"]["scale_prior_m"] = 0.03
TINY["text"].update({"text_heads": 2, "text_ffn": 40, "fusion_embed_dim": 32, "fusion_heads": 2})
TINY["hand"].update({"layers": 3, "num_heads": 2, "dim_feedforward": 40})
TINY["input"] = {"long_edge": 96}

CONFIGS = {"gdino-swint": GDINO_SWINT, "small": SMALL, "tiny": TINY}
DEFAULT_CONFIG = "small"  # ref.py train's without --config (and without a source): the bundled model's
MAX_STAGES = 8  # backbone stages at most (engine/model_config.h kMaxStages)
SCALE_TOKEN_VARIANTS = ("none", "independent", "scale_sees_joints", "joints_see_scale",
                        "bidirectional")


def get_config(name):
    if name not in CONFIGS:
        raise ValueError(f"unknown config '{name}' (known: {', '.join(CONFIGS)})")
    return copy.deepcopy(CONFIGS[name])


def validate_config(cfg):
    """Checks the fields the model needs, with the engine's limits (engine/model_config.cpp), so
    that every file `export` writes is one the engine loads; raises ValueError naming the bad
    field."""
    def need(d, key, typ, where, hi=None, lo=None):
        if key not in d:
            raise ValueError(f"config: missing '{where}{key}'")
        v = d[key]
        if typ is int:
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"config: '{where}{key}' must be a positive integer, got {v!r}")
            if hi is not None and v > hi:
                raise ValueError(f"config: '{where}{key}' must be at most {hi}, got {v!r}")
        if typ is float:
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"config: '{where}{key}' must be a number, got {v!r}")
            if not lo <= v <= hi:
                raise ValueError(f"config: '{where}{key}' must lie in [{lo:g}, {hi:g}], got {v!r}")
        if typ is list and not isinstance(v, list):
            raise ValueError(f"config: '{where}{key}' must be a list, got {v!r}")
        if typ is dict and not isinstance(v, dict):
            raise ValueError(f"config: '{where}{key}' must be an object")
        return v
    for k, hi in (("hidden_dim", 4096), ("num_heads", 256), ("enc_layers", 64), ("dec_layers", 64),
                  ("dim_feedforward", 65536), ("num_feature_levels", 6), ("enc_n_points", 32),
                  ("dec_n_points", 32), ("num_queries", 10000), ("max_hands", 100)):
        need(cfg, k, int, "", hi)
    for k in ("box_threshold", "nms_iou"):
        need(cfg, k, float, "", 1.0, 0.0)
    bb = need(cfg, "backbone", dict, "")
    if bb.get("kind") != "swin":
        raise ValueError(f"config: backbone.kind must be 'swin', got {bb.get('kind')!r}")
    for k, hi in (("embed_dim", 4096), ("window_size", 64), ("patch_size", 64)):
        need(bb, k, int, "backbone.", hi)
    need(bb, "mlp_ratio", float, "backbone.", 16.0, 0.25)
    for k, hi in (("depths", 64), ("num_heads", 256)):
        v = need(bb, k, list, "backbone.")
        if not v or any(not isinstance(x, int) or isinstance(x, bool) or not 0 < x <= hi for x in v):
            raise ValueError(f"config: backbone.{k} must be a non-empty list of integers in "
                             f"[1, {hi}], got {v!r}")
    need(bb, "out_indices", list, "backbone.")
    if len(bb["depths"]) > MAX_STAGES:  # engine/model_config.h's kMaxStages
        raise ValueError(f"config: backbone.depths must have at most {MAX_STAGES} stages, "
                         f"got {len(bb['depths'])}")
    if len(bb["depths"]) != len(bb["num_heads"]):
        raise ValueError("config: backbone.depths and backbone.num_heads differ in length")
    for i, h in enumerate(bb["num_heads"]):
        if (bb["embed_dim"] << i) % h:
            raise ValueError(f"config: backbone.num_heads must divide each stage's width "
                             f"(stage {i}: {bb['embed_dim'] << i})")
    oi = bb["out_indices"]
    if not oi or any(not isinstance(o, int) or isinstance(o, bool) or o < 0
                                     or o >= len(bb["depths"]) for o in oi) \
            or any(b <= a for a, b in zip(oi, oi[1:])):
        raise ValueError(f"config: backbone.out_indices must be increasing stage indices below "
                         f"{len(bb['depths'])}, got {oi!r}")
    if cfg["num_feature_levels"] != len(bb["out_indices"]) + 1:
        raise ValueError("config: num_feature_levels must be len(backbone.out_indices) + 1")
    if cfg["hidden_dim"] % 8:
        raise ValueError("config: hidden_dim must be a multiple of 8 (GroupNorm, sine embeddings)")
    tx = need(cfg, "text", dict, "")
    for k, hi in (("num_tokens", 256), ("max_text_len", 4096), ("text_heads", 256),
                  ("text_ffn", 65536), ("fusion_embed_dim", 65536), ("fusion_heads", 256)):
        need(tx, k, int, "text.", hi)
    if "fusion_init" in tx:  # the fusion gains' initial value (the detector's, 1e-4 when absent)
        need(tx, "fusion_init", float, "text.", math.inf, -math.inf)
    if tx["num_tokens"] > tx["max_text_len"]:
        raise ValueError("config: text.num_tokens must not exceed text.max_text_len")
    if cfg["hidden_dim"] % tx["text_heads"] or tx["fusion_embed_dim"] % tx["fusion_heads"]:
        raise ValueError("config: text.text_heads must divide hidden_dim and text.fusion_heads "
                         "text.fusion_embed_dim")
    hd = need(cfg, "hand", dict, "")
    for k, hi in (("layers", 64), ("num_heads", 256), ("dim_feedforward", 65536), ("n_points", 32),
                  ("num_joints", 64)):
        need(hd, k, int, "hand.", hi)
    if hd["num_joints"] != 21:
        raise ValueError("config: hand.num_joints must be 21 (the FreiHAND joints)")
    need(hd, "scale_prior_m", float, "hand.", 10.0, 1e-4)
    if hd.get("scale_token") not in SCALE_TOKEN_VARIANTS:
        raise ValueError(f"config: hand.scale_token must be one of {SCALE_TOKEN_VARIANTS}, "
                         f"got {hd.get('scale_token')!r}")
    inp = need(cfg, "input", dict, "")
    need(inp, "long_edge", int, "input.", 8192)
    coarsest = bb["patch_size"] << (len(bb["depths"]) - 1)
    if inp["long_edge"] < coarsest:
        raise ValueError(f"config: 'input.long_edge' must be at least patch_size * 2^(stages - 1) = "
                         f"{coarsest} (one cell of the coarsest stage), got {inp['long_edge']!r}")
    if cfg["hidden_dim"] % cfg["num_heads"] or cfg["hidden_dim"] % hd["num_heads"]:
        raise ValueError("config: hidden_dim must be divisible by the head counts")
    return cfg
