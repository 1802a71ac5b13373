#!/usr/bin/python3
"""Times the PyTorch reference on one image, stage by stage, for `scalehp bench`.

  ref_timing.py --model FILE --image IMG --K fx,fy,cx,cy [--reps N] [--threads T]

Prints one JSON object: the first (cold) run and the median of N warm runs, in milliseconds,
per stage (preprocess, detector, filter, hand_decoder, solver) and end to end. The stages are
those of ScaleHP.predict, run one after another as it runs them."""
import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def timed_predict(model, rgb, K):
    import numpy as np
    import torch
    from scalehp_ref.detector import filter_detections
    from scalehp_ref.preprocess import preprocess
    from scalehp_ref.solver import solve
    t = {}
    t0 = time.perf_counter()
    x, _ = preprocess(rgb, model.cfg["input"]["long_edge"])
    t1 = time.perf_counter()
    det = model.detector(x[None])
    t2 = time.perf_counter()
    kept, _ = filter_detections(det, model.cfg)
    t3 = time.perf_counter()
    t.update(preprocess=t1 - t0, detector=t2 - t1, filter=t3 - t2, hand_decoder=0.0, solver=0.0)
    if kept:
        idx = torch.tensor(kept)
        q = det["hs"][-1][0, idx]
        ref = det["boxes"][-1][0, idx]
        mem = det["memory"].expand(len(kept), -1, -1)
        outs = model.hand_decoder(q, ref, mem, det["shapes"])
        t4 = time.perf_counter()
        h0, w0 = rgb.shape[:2]
        j2d = outs[-1]["j2d"].clone()
        j2d[..., 0] = j2d[..., 0] * w0 - 0.5
        j2d[..., 1] = j2d[..., 1] * h0 - 0.5
        Kt = torch.tensor(np.asarray(K, dtype=np.float64))[None].expand(len(kept), 3, 3)
        solve(Kt, j2d.double(), outs[-1]["j3d"].double(), outs[-1]["scale"].double())
        t5 = time.perf_counter()
        t.update(hand_decoder=t4 - t3, solver=t5 - t4)
    t["total"] = sum(t.values())
    return {k: v * 1e3 for k, v in t.items()}, len(kept)


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--model", required=True)
    p.add_argument("--image", required=True)
    p.add_argument("--K", required=True)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--box-threshold", type=float, default=None)
    a = p.parse_args()
    import torch
    from scalehp_ref.model_io import load_model
    from scalehp_ref.files import read_file_bytes
    from scalehp_ref.preprocess import decode_rgb
    torch.set_num_threads(a.threads)
    model = load_model(a.model)
    if a.box_threshold is not None:
        model.cfg["box_threshold"] = a.box_threshold
    fx, fy, cx, cy = (float(v) for v in a.K.split(","))
    K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    data = read_file_bytes(a.image, "image file")
    rgb = decode_rgb(data, a.image)
    decode = []  # decoding timed apart: the file's bytes to RGB, not in the total
    for _ in range(max(1, a.reps)):
        t0 = time.perf_counter()
        decode_rgb(data, a.image)
        decode.append((time.perf_counter() - t0) * 1e3)
    with torch.no_grad():
        first, hands = timed_predict(model, rgb, K)
        runs = [timed_predict(model, rgb, K)[0] for _ in range(max(1, a.reps))]
    median = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    print(json.dumps({"threads": a.threads, "torch": torch.__version__, "hands": hands, "first_ms": first,
                      "median_ms": median, "reps": len(runs), "decode_ms": statistics.median(decode)}))


if __name__ == "__main__":
    try:
        main()
    except ValueError as e:  # a model file, image or K refused (ModelFileError is one): its line, not a traceback
        sys.exit(f"ref_timing.py: {e if str(e).startswith('error: ') else f'error: {e}'}")
