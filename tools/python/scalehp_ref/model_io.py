"""Model file I/O (SPEC section 8): safetensors layout, strict reader."""
import json
import struct

import numpy as np
import torch

from .files import read_file_bytes, write_file_whole

FORMAT_VERSION = "1"
DTYPES = {"F32": (np.float32, 4), "F16": (np.float16, 2), "I64": (np.int64, 8),
          "BOOL": (np.bool_, 1)}
MAX_HEADER = 100 * 1024 * 1024


class ModelFileError(ValueError):
    pass


def _dtype_name(t, fp16):
    if t.dtype == torch.bool:
        return "BOOL"
    if t.dtype in (torch.int64, torch.int32):
        return "I64"
    return "F16" if fp16 else "F32"


def write_model(path, tensors, config, fp16=False):
    """tensors: name -> torch tensor. Floats stored F32 (or F16), ints I64, masks BOOL."""
    header, blobs, off = {}, [], 0
    for name in sorted(tensors):
        t = tensors[name].detach().cpu()
        dt = _dtype_name(t, fp16)
        arr = np.ascontiguousarray(t.numpy().astype(np.dtype(DTYPES[dt][0]).newbyteorder("<")))
        raw = arr.tobytes()
        header[name] = {"dtype": dt, "shape": list(t.shape), "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
    header["__metadata__"] = {"scalehp.format": FORMAT_VERSION,
                              "scalehp.config": json.dumps(config, sort_keys=True)}
    hj = json.dumps(header, separators=(",", ":")).encode("utf-8")
    hj += b" " * ((8 - len(hj) % 8) % 8)
    def dump(f):
        f.write(struct.pack("<Q", len(hj)))
        f.write(hj)
        for b in blobs:
            f.write(b)

    write_file_whole(path, dump)


def read_model(path):
    """Returns (tensors name -> float32/int64/bool torch tensor, config dict).
    Every field is checked; errors name the file and the bad tensor."""
    data = read_file_bytes(path, "model file", ModelFileError)
    if len(data) < 8:
        raise ModelFileError(f"{path}: file too short for a header ({len(data)} bytes)")
    if data[:4] == b"PK\x03\x04":  # as engine/model_file.cpp says it
        raise ModelFileError(f"{path}: a zip archive (a training checkpoint such as ref.py train's last.pt?), "
                             "not a model file: `ref.py export --checkpoint FILE --out MODEL.safetensors` "
                             "makes one from a checkpoint")
    (hlen,) = struct.unpack("<Q", data[:8])
    if hlen > MAX_HEADER or 8 + hlen > len(data):
        raise ModelFileError(f"{path}: header length {hlen} exceeds the file size {len(data)}")
    try:
        header = json.loads(data[8:8 + hlen].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelFileError(f"{path}: header is not valid JSON ({e})") from None
    except RecursionError:  # Python's parser recurses
        raise ModelFileError(f"{path}: header is not valid JSON (nested too deeply to read)") from None
    if not isinstance(header, dict):
        raise ModelFileError(f"{path}: header is not a JSON object")
    meta = header.pop("__metadata__", None)
    if not isinstance(meta, dict):
        raise ModelFileError(f"{path}: missing __metadata__")
    if meta.get("scalehp.format") != FORMAT_VERSION:
        raise ModelFileError(f"{path}: scalehp.format is {meta.get('scalehp.format')!r}, "
                             f"expected {FORMAT_VERSION!r}")
    try:
        config = json.loads(meta.get("scalehp.config", ""))
    except json.JSONDecodeError as e:
        raise ModelFileError(f"{path}: scalehp.config is not valid JSON ({e})") from None
    except RecursionError:
        raise ModelFileError(f"{path}: scalehp.config is not valid JSON (nested too deeply to read)") from None
    body = data[8 + hlen:]
    tensors, spans = {}, []
    for name, info in header.items():
        if not isinstance(info, dict) or set(info) != {"dtype", "shape", "data_offsets"}:
            raise ModelFileError(f"{path}: tensor '{name}': malformed entry")
        dt, shape, offs = info["dtype"], info["shape"], info["data_offsets"]
        if dt not in DTYPES:
            raise ModelFileError(f"{path}: tensor '{name}': unsupported dtype {dt!r}")
        if (not isinstance(shape, list) or
                not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
            raise ModelFileError(f"{path}: tensor '{name}': bad shape {shape!r}")
        if (not isinstance(offs, list) or len(offs) != 2 or
                not all(isinstance(o, int) and not isinstance(o, bool) for o in offs)):
            raise ModelFileError(f"{path}: tensor '{name}': bad data_offsets {offs!r}")
        b, e = offs
        n = int(np.prod(shape)) if shape else 1
        if b < 0 or e < b or e - b != n * DTYPES[dt][1]:
            raise ModelFileError(f"{path}: tensor '{name}': data_offsets {offs} do not match "
                                 f"shape {shape} of {dt}")
        if e > len(body):
            raise ModelFileError(f"{path}: tensor '{name}': data ends at {e} but the file holds "
                                 f"only {len(body)} data bytes (truncated?)")
        spans.append((b, e, name))
        arr = np.frombuffer(body[b:e], dtype=np.dtype(DTYPES[dt][0]).newbyteorder("<"))
        arr = arr.reshape(shape)
        if dt in ("F32", "F16"):
            arr = arr.astype(np.float32)
            if not np.isfinite(arr).all():
                raise ModelFileError(f"{path}: tensor '{name}': contains NaN or Inf")
        tensors[name] = torch.from_numpy(arr.copy())
    spans.sort()
    for (b0, e0, n0), (b1, _, n1) in zip(spans, spans[1:]):
        if b1 < e0:
            raise ModelFileError(f"{path}: tensors '{n0}' and '{n1}' overlap")
    return tensors, config


def check_against_model(tensors, model_tensors, path="model"):
    """Strict check: same names, shapes; names the first bad tensor."""
    for name, ref in model_tensors.items():
        if name not in tensors:
            raise ModelFileError(f"{path}: missing tensor '{name}'")
        if tuple(tensors[name].shape) != tuple(ref.shape):
            raise ModelFileError(f"{path}: tensor '{name}' has shape {list(tensors[name].shape)}, "
                                 f"expected {list(ref.shape)}")
    extra = sorted(set(tensors) - set(model_tensors))
    if extra:
        raise ModelFileError(f"{path}: unexpected tensor '{extra[0]}'")


def export_model(model, path, fp16=False):
    write_model(path, model.state_dict_for_export(), model.cfg, fp16=fp16)


def load_model(path):
    from .model import ScaleHP
    tensors, config = read_model(path)
    try:
        model = ScaleHP(config)
    except (ValueError, KeyError, TypeError) as e:
        raise ModelFileError(f"{path}: bad scalehp.config: {e}") from None
    ref = model.state_dict_for_export()
    check_against_model(tensors, ref, path)
    conv = {k: tensors[k].to(ref[k].dtype) for k in ref}
    model.load_exported(conv)
    model.eval()
    return model


def average_models(paths, box_threshold=None):
    """The uniform average of model files of one configuration (a "model soup"): every
    floating-point tensor is the mean of the files' (summed in float64), every integer or
    mask tensor must be the same in all of them. Meant for runs trained further from one
    model file, which stay close enough in weight space for their mean to be a model (a
    detector that stage 2 kept frozen averages to itself). Each file is checked as
    load_model checks it; a file of another configuration is an error that names the
    first differing field. box_threshold, when given, replaces the configuration's."""
    if len(paths) < 2:
        raise ModelFileError(f"averaging needs at least two model files, got {len(paths)}")
    first = load_model(paths[0])
    cfg = dict(first.cfg)
    ref = first.state_dict_for_export()
    acc = {k: v.double() if v.is_floating_point() else v.clone() for k, v in ref.items()}
    for path in paths[1:]:
        m = load_model(path)
        if m.cfg != first.cfg:
            diff = sorted(k for k in set(m.cfg) | set(first.cfg) if m.cfg.get(k) != first.cfg.get(k))
            raise ModelFileError(f"{path}: configuration differs from {paths[0]}'s in "
                                 f"'{diff[0]}' ({m.cfg.get(diff[0])!r} against "
                                 f"{first.cfg.get(diff[0])!r})")
        for k, v in m.state_dict_for_export().items():
            if v.is_floating_point():
                acc[k] += v.double()
            elif not torch.equal(acc[k], v):
                raise ModelFileError(f"{path}: tensor '{k}' ({v.dtype}) differs from "
                                     f"{paths[0]}'s; only floating-point tensors are averaged")
    n = len(paths)
    mean = {k: (v / n).to(ref[k].dtype) if v.is_floating_point() else v for k, v in acc.items()}
    if box_threshold is not None:
        cfg["box_threshold"] = box_threshold
    from .model import ScaleHP
    model = ScaleHP(cfg)
    model.load_exported(mean)
    return model.eval()
