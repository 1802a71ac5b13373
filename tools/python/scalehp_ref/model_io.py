"""Model file I/O (SPEC section 8): safetensors layout, strict reader."""
import json
import struct

import numpy as np
import torch
from torch.overrides import TorchFunctionMode

from .files import KeyTwice, map_file_bytes, unique_keys, write_file_whole

FORMAT_VERSION = "1"
# What is read, as engine/model_file.cpp reads it (stored as numpy's dtype of that width); a
# float tensor may be F32, F16 or BF16, an integer one I64 or I32, a mask BOOL. write_model
# writes F32 (or F16), I64 and BOOL.
DTYPES = {"F32": (np.float32, 4), "F16": (np.float16, 2), "BF16": (np.uint16, 2), "I32": (np.int32, 4),
          "I64": (np.int64, 8), "BOOL": (np.uint8, 1)}
ROLE_DTYPES = {"float": ("F32", "F16", "BF16"), "int": ("I64", "I32"), "bool": ("BOOL",)}
MAX_HEADER = 64 << 20  # engine/model_file.cpp's kMaxHeaderBytes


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
        # read_model and the engine refuse such a file; a weight past F16's range is inf in it
        bad = np.flatnonzero(~np.isfinite(arr)) if arr.dtype.kind == "f" else []
        if len(bad):
            beyond_f16 = dt == "F16" and bool(torch.isfinite(t).all())
            raise ModelFileError(f"{path}: not written: tensor {name} holds a non-finite value at flat index "
                                 f"{int(bad[0])}" + (" in F16 (beyond its range)" if beyond_f16 else ""))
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


def _no_constant(name):
    raise ValueError(f"{name} is not JSON")


def _json(text):
    """json.loads as the engine's parser reads (engine/json_parse.h): NaN and Infinity, which
    Python's json takes, are not JSON, and a key given twice, whose last value both parsers
    kept (a tensor listed twice read as its last entry), is refused (KeyTwice)."""
    return json.loads(text, parse_constant=_no_constant, object_pairs_hook=unique_keys)


class _Stored:
    """One tensor's header entry, checked: dtype, shape and its bytes in the data section."""
    __slots__ = ("dtype", "shape", "begin", "end")

    def __init__(self, dtype, shape, begin, end):
        self.dtype, self.shape, self.begin, self.end = dtype, shape, begin, end


def _read_header(path):
    """(the file's bytes, the offset of its data section, name -> _Stored, metadata), every
    field of the header checked as engine/model_file.cpp checks it, in its words."""
    data = map_file_bytes(path, "model file", ModelFileError)

    def fail(what):
        raise ModelFileError(f"{path}: {what}")

    if len(data) < 8:
        fail(f"not a model file: {len(data)} bytes, shorter than the 8-byte header length (truncated or empty?)")
    if data[:4] == b"PK\x03\x04":
        fail("a zip archive (a training checkpoint such as ref.py train's last.pt?), not a model file: "
             "`ref.py export --checkpoint FILE --out MODEL.safetensors` makes one from a checkpoint")
    (hlen,) = struct.unpack("<Q", data[:8])
    if hlen < 2 or hlen > MAX_HEADER or hlen > len(data) - 8:
        fail(f"corrupt or truncated model file: header length {hlen} does not fit a file of {len(data)} bytes")
    text = data[8:8 + hlen]
    if (nul := text.find(b"\0")) >= 0:
        fail(f"corrupt model file: the header holds a NUL byte at offset {8 + nul} (it is JSON, padded with spaces)")
    if text.startswith(b"\xef\xbb\xbf"):  # nlohmann's parser skipped it, Python's refused it
        fail("corrupt model file: the header is not valid JSON (it begins with a UTF-8 byte-order mark)")
    try:
        header = _json(text.decode("utf-8"))
    except KeyTwice as e:
        fail(f"corrupt model file: the header's {e}")
    except (UnicodeDecodeError, ValueError) as e:
        fail(f"corrupt model file: the header is not valid JSON ({e})")
    except RecursionError:  # Python's parser recurses
        fail("corrupt model file: the header is not valid JSON (nested too deeply to read)")
    if not isinstance(header, dict):
        fail("corrupt model file: the header is not a JSON object")
    data_size = len(data) - 8 - hlen
    stored, meta = {}, {}
    for name, info in header.items():
        if name == "__metadata__":
            if not isinstance(info, dict):
                fail("__metadata__ is not a JSON object")
            for k, v in info.items():
                if not isinstance(v, str):
                    fail(f"metadata {k} is not a string")
            meta = info
            continue
        if (not isinstance(info, dict) or not {"dtype", "shape", "data_offsets"} <= set(info)
                or not isinstance(info["dtype"], str) or not isinstance(info["shape"], list)
                or not isinstance(info["data_offsets"], list) or len(info["data_offsets"]) != 2):
            fail(f"tensor {name}: header entry needs dtype, shape and data_offsets [begin, end]")
        dt, shape, offs = info["dtype"], info["shape"], info["data_offsets"]
        if dt not in DTYPES:
            fail(f"tensor {name} has dtype {dt}, expected one of {', '.join(DTYPES)}")
        n = 1
        for d in shape:
            if not isinstance(d, int) or isinstance(d, bool) or d < 0:
                fail(f"tensor {name}: shape holds a non-integer or negative size")
            if d and n > (1 << 40) // d:
                fail(f"tensor {name}: shape is absurdly large")
            n *= d
        if not all(isinstance(o, int) and not isinstance(o, bool) and o >= 0 for o in offs):
            fail(f"tensor {name}: data_offsets are not non-negative integers")
        b, e = offs
        if b > e or e > data_size:
            fail(f"tensor {name}: data_offsets [{b}, {e}] lie outside the {data_size}-byte data section "
                 "(truncated file?)")
        if e - b != n * DTYPES[dt][1]:
            fail(f"tensor {name}: {e - b} bytes for shape {_shape(shape)} of {dt}, expected {n * DTYPES[dt][1]}")
        stored[name] = _Stored(dt, shape, b, e)
    # The data section is the tensors' bytes end to end: none overlap, and no byte is outside
    # every tensor (a file that went on after its tensors was read whole, however large).
    covered, prev = 0, None
    for b, e, name in sorted((t.begin, t.end, n) for n, t in stored.items()):
        if b < covered:
            fail(f"tensors {prev} and {name} overlap")
        if b > covered:
            fail(f"corrupt model file: bytes {covered} to {b} of the data section, before tensor {name}, "
                 "belong to no tensor")
        covered, prev = e, name
    if covered != data_size:
        fail(f"corrupt model file: {data_size - covered} bytes after the last tensor's data ({covered} of the "
             f"{data_size}-byte data section) belong to no tensor")
    return data, 8 + hlen, stored, meta


def _config_of(path, meta):
    def fail(what):
        raise ModelFileError(f"{path}: {what}")

    if "scalehp.format" not in meta:
        fail("metadata scalehp.format is missing")
    if meta["scalehp.format"] != FORMAT_VERSION:
        fail(f"scalehp.format is '{meta['scalehp.format']}', this engine reads format {FORMAT_VERSION}")
    if "scalehp.config" not in meta:
        fail("metadata scalehp.config is missing")
    if meta["scalehp.config"].startswith("\ufeff"):
        fail("scalehp.config is not valid JSON (it begins with a UTF-8 byte-order mark)")
    try:
        config = _json(meta["scalehp.config"])
    except KeyTwice as e:
        fail(f"scalehp.config: {e}")
    except ValueError as e:
        fail(f"scalehp.config is not valid JSON ({e})")
    except RecursionError:
        fail("scalehp.config is not valid JSON (nested too deeply to read)")
    if not isinstance(config, dict):  # a string said "string indices must be integers"
        fail("scalehp.config is not a JSON object")
    return config


def _decode(path, data, start, name, t):
    """Tensor `name` as a torch tensor (floats widened to float32, integers int64), its BOOL
    bytes and finite values checked."""
    dt = t.dtype
    kind, size = DTYPES[dt]
    raw = np.frombuffer(data, dtype=np.dtype(kind).newbyteorder("<"), count=(t.end - t.begin) // size,
                        offset=start + t.begin)
    if dt == "BOOL":
        if (raw > 1).any():
            raise ModelFileError(f"{path}: tensor {name} holds a BOOL byte other than 0 or 1 at flat index "
                                 f"{int(np.argmax(raw > 1))}")
        arr = raw.astype(np.bool_)
    elif dt == "BF16":  # the upper half of a float32
        arr = (raw.astype(np.uint32) << 16).view(np.float32)
    else:
        arr = raw.astype(np.float32 if dt in ("F32", "F16") else np.int64)  # a copy, off the file's pages
    arr = arr.reshape(t.shape)
    if arr.dtype == np.float32:
        check_finite(path, name, arr)
    return torch.from_numpy(arr)


def check_finite(path, name, values):
    """Refuses tensor `name` of file `path` where one of its float values (a NumPy array or a
    torch tensor) is not finite, naming the first, in engine/model_file.cpp's words: a model
    file's tensors as read, and a training checkpoint's as a run starts from them."""
    if isinstance(values, torch.Tensor):
        bad = (~torch.isfinite(values)).reshape(-1).nonzero()[:, 0]
    else:
        bad = np.flatnonzero(~np.isfinite(values))
    if len(bad):
        raise ModelFileError(f"{path}: tensor {name} holds a non-finite value at flat index {int(bad[0])}")


def read_model(path):
    """Returns (tensors name -> float32/int64/bool torch tensor, config dict).
    Every field is checked; errors name the file and the bad tensor, in engine/model_file.cpp's
    and engine/model.cpp's words."""
    data, start, stored, meta = _read_header(path)
    tensors = {name: _decode(path, data, start, name, t) for name, t in stored.items()}
    return tensors, _config_of(path, meta)


def _shape(shape):
    """A shape as the engine writes one: [2,3]."""
    return "[" + ",".join(str(d) for d in shape) + "]"


def check_against_model(tensors, model_tensors, path="model"):
    """Strict check: same names, shapes; names the first bad tensor. `tensors` maps names to
    anything with a shape (torch tensors, or the header's entries)."""
    for name, ref in model_tensors.items():
        if name not in tensors:
            raise ModelFileError(f"{path}: tensor {name} is missing")
        if tuple(tensors[name].shape) != tuple(ref.shape):
            raise ModelFileError(f"{path}: tensor {name} has shape {_shape(tensors[name].shape)}, "
                                 f"expected {_shape(ref.shape)}")
    extra = sorted(set(tensors) - set(model_tensors))
    if extra:
        raise ModelFileError(f"{path}: unexpected tensor '{extra[0]}'")


def _check_roles(stored, model_tensors, path):
    """Each tensor stored in a dtype of its kind: a float one F32, F16 or BF16, an integer one
    I64 or I32, a mask BOOL (engine/model_file.cpp's floats, ints and bools)."""
    for name, ref in model_tensors.items():
        role = "bool" if ref.dtype == torch.bool else "float" if ref.dtype.is_floating_point else "int"
        dt = stored[name].dtype
        if dt not in ROLE_DTYPES[role]:
            expected = {"float": "a float type", "int": "I64 or I32", "bool": "BOOL"}[role]
            raise ModelFileError(f"{path}: tensor {name} has dtype {dt}, expected {expected}")


class _OnMeta(TorchFunctionMode):
    """Tensors made inside it are made on the meta device: shapes and dtypes, no memory. A
    model built so tells the tensors its configuration implies without allocating them (a
    configuration within every limit can still ask for tens of GB)."""
    FACTORIES = {torch.empty, torch.zeros, torch.ones, torch.full, torch.rand, torch.randn, torch.randint,
                 torch.arange, torch.linspace, torch.eye, torch.tensor, torch.empty_strided, torch.empty_like,
                 torch.zeros_like, torch.ones_like, torch.full_like, torch.rand_like, torch.randn_like}

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        if func in self.FACTORIES:
            kwargs["device"] = "meta"
        return func(*args, **kwargs)


def _build(config, path, on_meta=False):
    from .model import ScaleHP
    try:
        if on_meta:
            with _OnMeta():
                return ScaleHP(config)
        return ScaleHP(config)
    except (ValueError, KeyError, TypeError) as e:
        raise ModelFileError(f"{path}: bad scalehp.config: {e}") from None


def export_model(model, path, fp16=False):
    write_model(path, model.state_dict_for_export(), model.cfg, fp16=fp16)


def load_model(path):
    data, start, stored, meta = _read_header(path)
    config = _config_of(path, meta)
    # Names, shapes and dtypes against a model built without memory, before a byte is read
    # or a weight allocated; then the tensors, then the model itself.
    ref = _build(config, path, on_meta=True).state_dict_for_export()
    check_against_model(stored, ref, path)
    _check_roles(stored, ref, path)
    tensors = {name: _decode(path, data, start, name, stored[name]) for name in ref}
    del data
    mask = tensors.get("text.self_attention_mask")
    if mask is not None:
        for i, row in enumerate(mask):
            if not bool(row.any()):
                raise ModelFileError(f"{path}: tensor text.self_attention_mask: row {i} allows no token "
                                     f"(text token {i} would attend to nothing)")
    try:
        model = _build(config, path)
    except (MemoryError, RuntimeError) as e:
        if not isinstance(e, MemoryError) and "alloc" not in str(e):
            raise
        # the allocator's ("DefaultCPUAllocator: can't allocate memory: ..."), past what the
        # machine has: one line, not a traceback
        raise ModelFileError(f"{path}: not enough memory for the model of its scalehp.config "
                             f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    model.load_exported({k: tensors[k].to(ref[k].dtype) for k in ref})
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
        # the score threshold is inference's alone: a given box_threshold replaces the files'
        diff = sorted(k for k in set(m.cfg) | set(first.cfg) if m.cfg.get(k) != first.cfg.get(k)
                      and not (k == "box_threshold" and box_threshold is not None))
        if diff:
            hint = "; --box-threshold T gives the average one" if diff[0] == "box_threshold" else ""
            raise ModelFileError(f"{path}: configuration differs from {paths[0]}'s in "
                                 f"'{diff[0]}' ({m.cfg.get(diff[0])!r} against "
                                 f"{first.cfg.get(diff[0])!r}){hint}")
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
