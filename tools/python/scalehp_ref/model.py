"""The whole ScaleHP model: detector + hand decoder + solver, and single-image inference."""
import numpy as np
import torch
import torch.nn as nn

from .config import validate_config
from .detector import Detector, box_cxcywh_to_xyxy, box_iou, filter_detections
from .hand_decoder import HandDecoder
from .preprocess import check_K, preprocess
from .solver import joints_behind_camera, solve


def require_finite(t, name, inf_marks_invalid=False):
    """Refuses a stage output that is not finite, as the engine does, on the same tensors in
    the same order: finite weights can still overflow float32, and a NaN score fails every
    threshold, so an overflowed model would report no hands as if the image held none.
    With inf_marks_invalid, +inf passes (enc_selected_coord_unsig: the proposals outside the image)."""
    v = t.reshape(-1)
    bad = ~torch.isfinite(v)
    if inf_marks_invalid:
        bad &= v != float("inf")
    if bool(bad.any()):
        i = int(bad.nonzero()[0])
        what = "NaN" if bool(torch.isnan(v[i])) else "an infinity"
        raise ValueError(f"the model's {name} holds {what} at flat index {i}: its arithmetic "
                         f"overflows float32 on this input (a corrupt or diverged model file?)")


class ScaleHP(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = validate_config(cfg)
        self.detector = Detector(cfg)
        self.hand_decoder = HandDecoder(cfg)

    def state_dict_for_export(self):
        """Flat name -> tensor with the public names (detector names at top level)."""
        out = {}
        for k, v in self.detector.state_dict().items():
            if k == "text_tokens":
                k = "text.tokens"
            elif k == "text_position_ids":
                k = "text.position_ids"
            elif k == "text_self_attention_mask":
                k = "text.self_attention_mask"
            out[k] = v
        for k, v in self.hand_decoder.state_dict().items():
            out["hand_decoder." + k] = v
        return out

    def load_exported(self, tensors):
        det, hand = {}, {}
        rename = {"text.tokens": "text_tokens", "text.position_ids": "text_position_ids",
                  "text.self_attention_mask": "text_self_attention_mask"}
        for k, v in tensors.items():
            if k.startswith("hand_decoder."):
                hand[k[len("hand_decoder."):]] = v
            else:
                det[rename.get(k, k)] = v
        self.detector.load_state_dict(det, strict=True)
        self.hand_decoder.load_state_dict(hand, strict=True)

    def require_finite_detections(self, det):
        """The detector's outputs (self.detector's dict) refused where not finite, as predict
        refuses them: also where they are read without predict (calibrate's scores)."""
        enc, dec = self.cfg["enc_layers"] - 1, self.cfg["dec_layers"] - 1
        require_finite(det["memory"], f"enc_layer{enc}_memory")
        require_finite(det["text"], f"enc_layer{enc}_text")
        require_finite(det["enc_logits_all"], "enc_logits")
        require_finite(det["enc_selected_coord_unsig"], "enc_selected_coord_unsig", inf_marks_invalid=True)
        for key, name in (("hs", "hidden"), ("boxes", "boxes"), ("refs", "references"), ("logits", "logits")):
            require_finite(det[key][-1], f"dec_layer{dec}_{name}")

    @torch.no_grad()
    def predict(self, rgb, K, capture=None, oracle_boxes=None):
        """rgb uint8 [H,W,3]; K 3x3 of the original image -> list of hand dicts (SPEC 1).
        oracle_boxes (evaluation only): [x0,y0,x1,y1] pixel boxes; instead of filter + NMS,
        each takes the query whose final box overlaps it most (one hand per box, same order)."""
        x, (rx, ry) = preprocess(rgb, self.cfg["input"]["long_edge"])  # checks rgb (check_rgb)
        h0, w0 = rgb.shape[:2]
        check_K(K, w0, h0)
        x = x.to(self.detector.text_tokens.dtype)  # float64 for a model made .double()
        if capture is not None:
            capture["input"] = x[None]
        det = self.detector(x[None], capture)
        self.require_finite_detections(det)
        if oracle_boxes is None:
            kept, scores = filter_detections(det, self.cfg)
        else:
            scores = det["logits"][-1][0].sigmoid().max(-1)[0]
            pb = box_cxcywh_to_xyxy(det["boxes"][-1][0])
            gb = torch.tensor(np.asarray(oracle_boxes, dtype=np.float32).reshape(-1, 4))
            gb = (gb + 0.5) / torch.tensor([w0, h0, w0, h0], dtype=torch.float32)
            kept = [int(box_iou(pb, gb)[0][:, g].argmax()) for g in range(gb.shape[0])]
        if capture is not None:
            capture["kept_indices"] = torch.tensor(kept, dtype=torch.int64)
        if not kept:
            return []
        idx = torch.tensor(kept)
        q = det["hs"][-1][0, idx]
        ref = det["refs"][-1][0, idx]
        mem = det["memory"].expand(len(kept), -1, -1)
        outs = self.hand_decoder(q, ref, mem, det["shapes"], capture)
        last = outs[-1]
        for name in ("j2d", "j3d", "scale"):
            require_finite(last[name], f"hand_{name}")
        j2d = last["j2d"].clone()
        j2d[..., 0] = j2d[..., 0] * w0 - 0.5
        j2d[..., 1] = j2d[..., 1] * h0 - 0.5
        Kt = torch.tensor(np.asarray(K, dtype=np.float64))[None].expand(len(kept), 3, 3)
        sol = solve(Kt, j2d.double(), last["j3d"].double(), last["scale"].double())
        if capture is not None:
            capture["joints_2d_px"] = j2d
            capture["t_norm"] = sol["t_norm"]
            capture["joints_cam"] = sol["joints_cam"]
        boxes = box_cxcywh_to_xyxy(det["boxes"][-1][0, idx])
        behind = joints_behind_camera(sol["joints_cam"], sol["degenerate"])
        hands = []
        for n, qi in enumerate(kept):
            b = boxes[n]
            hands.append({
                "score": float(scores[qi]),
                "box": [float(b[0] * w0 - 0.5), float(b[1] * h0 - 0.5),
                        float(b[2] * w0 - 0.5), float(b[3] * h0 - 0.5)],
                "joints_2d": j2d[n].tolist(),
                "joints_rel": last["j3d"][n].tolist(),
                "scale": float(last["scale"][n]),
                "root_cam": sol["root_cam"][n].tolist(),
                "joints_cam": sol["joints_cam"][n].tolist(),
                "degenerate": bool(sol["degenerate"][n]),
                "joints_behind_camera": int(behind[n]),
            })
        return hands
