"""Golden tensors for the engine's parity tests: a model file, the input image, K, and every
stage's intermediates and outputs as .npy, plus an index (golden.json)."""
import json
import os

import cv2
import numpy as np
import torch

from .config import get_config
from .files import make_out_dir, write_file_whole
from .model import ScaleHP
from .model_io import export_model, load_model
from .preprocess import check_intrinsics, load_rgb


def write_golden(out, config="tiny", seed=5, image=None, K=None, model_path=None, float64=False):
    """float64: run the forward pass in double precision (the model file's float32 weights,
    widened exactly), so that the files are the float32 roundings of a near-exact result:
    the arbiter between two float32 backends. The files stay float32."""
    make_out_dir(out)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if model_path:
        model = load_model(model_path)
    else:
        cfg = get_config(config)
        cfg["box_threshold"] = 0.0  # random weights: keep hands so the hand decoder runs
        cfg["max_hands"] = 3
        model = ScaleHP(cfg).eval()
        # Random weights everywhere (zero-initialised heads would make stages trivial).
        with torch.no_grad():
            for name, p in model.named_parameters():
                if p.dim() >= 1 and float(p.abs().max()) == 0.0:
                    p.copy_(torch.randn_like(p) * 0.05)
    if image:
        rgb = load_rgb(image)
    else:
        h, w = 75, 118  # awkward sizes: padding in patch embed, windows and merging
        base = rng.random((h // 8 + 1, w // 8 + 1, 3))
        rgb = (cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)
    hh, ww = rgb.shape[:2]
    if K:
        fx, fy, cx, cy = (float(v) for v in K.split(","))
    else:
        # the long edge's: the width's (1.1 px for a 1x500 image) is absurd for a tall image
        f = 1.1 * max(ww, hh)
        fx, fy, cx, cy = f, f, ww / 2 - 0.5, hh / 2 - 0.5
    Kmat = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    # Before the first file: a refused K left DIR with a model file and no golden.json, which
    # the next golden run into DIR then refused as a directory it did not write.
    check_intrinsics(Kmat, ww, hh)
    model_file = os.path.join(out, "model.safetensors")
    export_model(model, model_file)
    model = load_model(model_file)
    if float64:
        model = model.double()
    # The decoded pixels, losslessly: the directory holds everything a pass needs
    # (`scalehp parity --golden DIR`), whatever format the given image had.
    if not image or os.path.abspath(image) != os.path.abspath(os.path.join(out, "image.png")):
        ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        if not ok:  # cv2.imwrite's False went unchecked: "wrote golden files" without the image
            raise OSError(f"cannot encode {os.path.join(out, 'image.png')}")
        write_file_whole(os.path.join(out, "image.png"), lambda f: f.write(png.tobytes()))
    cap = {}
    hands = model.predict(rgb, Kmat, capture=cap)
    index = {"config": model.cfg, "K": Kmat.tolist(), "image_size": [ww, hh],
             "precision": "float64" if float64 else "float32", "tensors": {}}
    # Each file whole or not at all, a failure naming it (np.save on a full disk said only
    # "26550 requested and 12160 written").
    def save(name, arr):
        write_file_whole(os.path.join(out, name), lambda f: np.save(f, arr))

    save("image_rgb.npy", rgb)
    for k, v in cap.items():
        arr = v.detach().cpu().numpy()
        arr = arr.astype(np.float32) if arr.dtype.kind == "f" else arr
        save(f"{k}.npy", arr)
        index["tensors"][k] = list(arr.shape)
    index["hands"] = hands
    text = json.dumps(index, indent=1).encode()
    write_file_whole(os.path.join(out, "golden.json"), lambda f: f.write(text))
    return cap, hands
