"""Model file: round trip, F16 storage, and strict errors on bad files."""
import json
import struct

import numpy as np
import pytest
import torch

from scalehp_ref.config import get_config
from scalehp_ref.model import ScaleHP
from scalehp_ref.model_io import (ModelFileError, average_models, export_model, load_model,
                                  read_model, write_model)


def random_model(seed=0):
    torch.manual_seed(seed)
    cfg = get_config("tiny")
    cfg["box_threshold"] = 0.0
    m = ScaleHP(cfg).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    return m


def image(seed):
    rng = np.random.default_rng(seed)
    return (rng.random((61, 83, 3)) * 255).astype(np.uint8)


K = np.array([[90.0, 0, 41.0], [0, 92.0, 30.0], [0, 0, 1]])


def test_round_trip_gives_identical_outputs(tmp_path):
    m = random_model()
    path = tmp_path / "m.safetensors"
    export_model(m, path)
    m2 = load_model(path)
    assert m2.cfg == m.cfg
    sd1, sd2 = m.state_dict_for_export(), m2.state_dict_for_export()
    assert sd1.keys() == sd2.keys()
    for k in sd1:
        assert torch.equal(sd1[k], sd2[k]), k
    h1, h2 = m.predict(image(1), K), m2.predict(image(1), K)
    assert len(h1) == len(h2) > 0
    np.testing.assert_array_equal(h1[0]["joints_2d"], h2[0]["joints_2d"])


def test_public_detector_names_are_used(tmp_path):
    names = set(random_model().state_dict_for_export())
    for n in ("backbone.0.patch_embed.proj.weight", "backbone.0.layers.0.blocks.0.attn.qkv.weight",
              "backbone.0.layers.0.blocks.0.attn.relative_position_bias_table",
              "backbone.0.layers.0.downsample.reduction.weight", "backbone.0.norm1.weight",
              "input_proj.3.0.weight", "input_proj.0.1.weight", "transformer.level_embed",
              "transformer.tgt_embed.weight", "transformer.enc_output.weight",
              "transformer.enc_output_norm.weight", "transformer.enc_out_bbox_embed.layers.2.bias",
              "transformer.encoder.layers.0.self_attn.sampling_offsets.weight",
              "transformer.encoder.fusion_layers.0.attn.v_proj.weight",
              "transformer.encoder.fusion_layers.0.gamma_v",
              "transformer.encoder.text_layers.0.self_attn.in_proj_weight",
              "transformer.decoder.layers.1.ca_text.out_proj.weight",
              "transformer.decoder.layers.0.cross_attn.value_proj.weight",
              "transformer.decoder.ref_point_head.layers.1.weight", "transformer.decoder.norm.weight",
              "bbox_embed.1.layers.0.weight", "text.tokens", "text.position_ids",
              "text.self_attention_mask", "hand_decoder.embed_2d",
              "hand_decoder.layers.0.cross_attn_s.sampling_offsets.weight", "hand_decoder.head_s.layers.2.weight"):
        assert n in names, n


def test_f16_storage_loads_within_half_precision(tmp_path):
    m = random_model(2)
    path = tmp_path / "h.safetensors"
    export_model(m, path, fp16=True)
    tensors, _ = read_model(path)
    sd = m.state_dict_for_export()
    for k, v in sd.items():
        if v.dtype.is_floating_point:
            torch.testing.assert_close(tensors[k], v.half().float())
    assert load_model(path).cfg == m.cfg


def test_truncated_file_is_a_clear_error(tmp_path):
    path = tmp_path / "m.safetensors"
    export_model(random_model(), path)
    data = path.read_bytes()
    (tmp_path / "t.safetensors").write_bytes(data[: len(data) - 100])
    with pytest.raises(ModelFileError, match="truncated"):
        read_model(tmp_path / "t.safetensors")
    (tmp_path / "s.safetensors").write_bytes(data[:5])
    with pytest.raises(ModelFileError, match="shorter than the 8-byte header length"):
        read_model(tmp_path / "s.safetensors")


def test_wrong_shape_names_the_tensor(tmp_path):
    m = random_model()
    sd = m.state_dict_for_export()
    sd["transformer.decoder.layers.0.linear1.weight"] = torch.zeros(3, 5)
    path = tmp_path / "w.safetensors"
    write_model(path, sd, m.cfg)
    with pytest.raises(ModelFileError, match=r"transformer\.decoder\.layers\.0\.linear1\.weight"):
        load_model(path)


def test_missing_tensor_and_bad_offsets_are_named(tmp_path):
    m = random_model()
    sd = m.state_dict_for_export()
    del sd["hand_decoder.embed_3d"]
    write_model(tmp_path / "a.safetensors", sd, m.cfg)
    with pytest.raises(ModelFileError, match="tensor hand_decoder.embed_3d is missing"):
        load_model(tmp_path / "a.safetensors")
    export_model(m, tmp_path / "b.safetensors")
    data = (tmp_path / "b.safetensors").read_bytes()
    (hlen,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + hlen])
    header["text.tokens"]["data_offsets"][1] += 4
    hj = json.dumps(header).encode()
    (tmp_path / "c.safetensors").write_bytes(struct.pack("<Q", len(hj)) + hj + data[8 + hlen:])
    with pytest.raises(ModelFileError, match="text.tokens"):
        read_model(tmp_path / "c.safetensors")


def test_bad_config_is_rejected(tmp_path):
    m = random_model()
    cfg = dict(m.cfg)
    cfg["hand"] = dict(cfg["hand"], scale_token="sideways")
    write_model(tmp_path / "c.safetensors", m.state_dict_for_export(), cfg)
    with pytest.raises(ModelFileError, match="scale_token"):
        load_model(tmp_path / "c.safetensors")


def test_average_is_the_mean_of_every_float_tensor(tmp_path):
    models = [random_model(seed) for seed in (1, 2, 3)]
    paths = []
    for i, m in enumerate(models):
        paths.append(tmp_path / f"m{i}.safetensors")
        export_model(m, paths[-1])
    mean = average_models(paths)
    assert mean.cfg == models[0].cfg
    sds = [m.state_dict_for_export() for m in models]
    out = mean.state_dict_for_export()
    assert out.keys() == sds[0].keys()
    moved = 0
    for k, v in out.items():
        if v.is_floating_point():
            want = ((sds[0][k].double() + sds[1][k].double() + sds[2][k].double()) / 3).float()
            assert torch.equal(v, want), k
            moved += not torch.equal(v, sds[0][k])
        else:
            assert torch.equal(v, sds[0][k]), k
    assert moved > 0.9 * sum(v.is_floating_point() for v in out.values())
    # A model averaged with itself is itself, bit for bit; the threshold can be set.
    same = average_models([paths[0], paths[0]], box_threshold=0.3)
    assert same.cfg["box_threshold"] == 0.3
    for k, v in same.state_dict_for_export().items():
        assert torch.equal(v, sds[0][k]), k
    hands = mean.predict(image(2), K)
    for h in hands:
        assert np.isfinite(h["joints_cam"]).all()


def test_average_rejects_one_file_another_configuration_and_a_bad_file(tmp_path):
    m = random_model()
    export_model(m, tmp_path / "a.safetensors")
    with pytest.raises(ModelFileError, match="at least two"):
        average_models([tmp_path / "a.safetensors"])
    cfg = dict(m.cfg, nms_iou=0.7)
    write_model(tmp_path / "b.safetensors", m.state_dict_for_export(), cfg)
    with pytest.raises(ModelFileError, match="b.safetensors: configuration differs .* 'nms_iou'"):
        average_models([tmp_path / "a.safetensors", tmp_path / "b.safetensors"])
    # The score threshold is inference's alone: files that differ in it alone average under a
    # given --box-threshold (refused whatever it was), and without one the refusal says so.
    write_model(tmp_path / "t2.safetensors", m.state_dict_for_export(), dict(m.cfg, box_threshold=0.31))
    pair = [tmp_path / "a.safetensors", tmp_path / "t2.safetensors"]
    with pytest.raises(ModelFileError, match="'box_threshold' .*; --box-threshold T gives the average one"):
        average_models(pair)
    assert average_models(pair, box_threshold=0.25).cfg["box_threshold"] == 0.25
    with pytest.raises(ModelFileError, match="'nms_iou'"):
        average_models([tmp_path / "a.safetensors", tmp_path / "b.safetensors"], box_threshold=0.25)
    sd = m.state_dict_for_export()
    ints = [k for k, v in sd.items() if not v.is_floating_point()]
    assert ints
    bad = dict(sd)
    bad[ints[0]] = sd[ints[0]].clone()
    bad[ints[0]].view(-1)[0] ^= 1
    write_model(tmp_path / "c.safetensors", bad, m.cfg)
    with pytest.raises(ModelFileError, match=f"'{ints[0]}'.*only floating-point"):
        average_models([tmp_path / "a.safetensors", tmp_path / "c.safetensors"])
    raw = (tmp_path / "a.safetensors").read_bytes()
    (tmp_path / "t.safetensors").write_bytes(raw[:len(raw) // 2])
    with pytest.raises(ModelFileError, match="truncated"):
        average_models([tmp_path / "a.safetensors", tmp_path / "t.safetensors"])


def test_bundled_model_loads_and_runs():
    import os
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    path = os.path.join(root, "models", "scalehp-small.safetensors")
    assert os.path.getsize(path) <= 30 * 1024 * 1024
    m = load_model(path)
    assert m.cfg["name"] == "small" and m.cfg["hand"]["scale_token"] == "bidirectional"
    hands = m.predict(image(3), K)
    for h in hands:
        assert np.isfinite(h["joints_cam"]).all() and 0 <= h["score"] <= 1


@pytest.mark.parametrize("edit,field", [
    (lambda c: c.update(box_threshold=1.5), "box_threshold"),
    (lambda c: c.update(nms_iou=-0.1), "nms_iou"),
    (lambda c: c.update(box_threshold=float("nan")), "box_threshold"),
    (lambda c: c.update(max_hands=101), "max_hands"),
    (lambda c: c.update(num_feature_levels=7), "num_feature_levels"),
    (lambda c: c["backbone"].update(depths=[1, 0, 1, 1]), "depths"),
    (lambda c: c["backbone"].update(num_heads=[1, 2, 5, 8]), "num_heads"),
    (lambda c: c["backbone"].update(mlp_ratio=0.1), "mlp_ratio"),
    (lambda c: c["backbone"].update(depths=[1] * 33, num_heads=[1] * 33), "at most 8 stages"),
    (lambda c: c["text"].update(num_tokens=5000), "num_tokens"),
    (lambda c: c["hand"].update(num_joints=20), "num_joints"),
    (lambda c: c["hand"].update(scale_prior_m=0.0), "scale_prior_m"),
    (lambda c: c["input"].update(long_edge=10000), "long_edge"),
    (lambda c: c["input"].update(long_edge=c["backbone"]["patch_size"] * 8 - 1), "one cell of the coarsest"),
])
def test_config_limits_are_the_engines(edit, field):
    """validate_config holds a configuration to the limits engine/model_config.cpp loads, so no
    file export writes is one the engine refuses."""
    import copy
    from scalehp_ref.config import CONFIGS, validate_config
    for name in CONFIGS:
        validate_config(copy.deepcopy(CONFIGS[name]))
    cfg = copy.deepcopy(CONFIGS["tiny"])
    edit(cfg)
    with pytest.raises(ValueError, match=field):
        validate_config(cfg)


def test_a_model_that_overflows_is_refused_not_reported_as_no_hands(tmp_path):
    # Finite weights whose sums overflow float32 (inf - inf = NaN): predict names the first
    # stage output that shows it, as the engine does, instead of returning no hands.
    m = random_model()
    with torch.no_grad():
        w = m.detector.input_proj[0][0].weight
        w.copy_(torch.where(torch.arange(w.numel()).view_as(w) % 2 == 0, 3e38, -3e38))
    path = tmp_path / "overflow.safetensors"
    export_model(m, path)
    with pytest.raises(ValueError, match=r"the model's enc_layer\d+_memory holds NaN at flat index 0"):
        load_model(path).predict(image(1), K)


def test_require_finite_names_the_element_and_lets_invalid_proposals_through():
    from scalehp_ref.model import require_finite
    t = torch.tensor([[0.5, float("inf")], [1.0, -2.0]])
    with pytest.raises(ValueError, match="the model's x holds an infinity at flat index 1"):
        require_finite(t, "x")
    require_finite(t, "enc_selected_coord_unsig", inf_marks_invalid=True)  # +inf: outside the image
    t[1, 1] = float("-inf")
    with pytest.raises(ValueError, match="holds an infinity at flat index 3"):
        require_finite(t, "enc_selected_coord_unsig", inf_marks_invalid=True)
    t[1, 0] = float("nan")
    with pytest.raises(ValueError, match="holds NaN at flat index 2"):
        require_finite(t, "enc_selected_coord_unsig", inf_marks_invalid=True)


def test_model_files_are_written_whole_through_links_and_into_pipes(tmp_path):
    """write_model wrote straight to the path: a full disk midway left a cut file in place of
    the previous model. It now renames a whole temporary over the file (the one a link names),
    and writes a pipe as it is."""
    import os
    import subprocess
    import sys
    import threading
    tensors, cfg = {"w": torch.arange(6, dtype=torch.float32).reshape(2, 3)}, get_config("tiny")
    write_model(str(tmp_path / "plain.safetensors"), tensors, cfg)
    want = (tmp_path / "plain.safetensors").read_bytes()
    (tmp_path / "target.safetensors").write_bytes(b"the file the link names")
    os.symlink(tmp_path / "target.safetensors", tmp_path / "link.safetensors")
    write_model(str(tmp_path / "link.safetensors"), tensors, cfg)
    assert os.path.islink(tmp_path / "link.safetensors")
    assert (tmp_path / "target.safetensors").read_bytes() == want
    os.mkfifo(tmp_path / "fifo")
    got = []
    reader = threading.Thread(target=lambda: got.append((tmp_path / "fifo").read_bytes()))
    reader.start()
    write_model(str(tmp_path / "fifo"), tensors, cfg)
    reader.join(timeout=60)
    assert got == [want]
    # a file-size limit below the new file's size: the write fails, the old file stays whole
    script = ("import resource, signal, sys, torch\n"
              f"sys.path.insert(0, {os.path.dirname(os.path.dirname(os.path.abspath(__file__)))!r})\n"
              "from scalehp_ref.config import get_config\n"
              "from scalehp_ref.model_io import write_model\n"
              "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
              "resource.setrlimit(resource.RLIMIT_FSIZE, (100000, 100000))\n"
              f"write_model({str(tmp_path / 'plain.safetensors')!r}, {{'w': torch.zeros(100000)}}, get_config('tiny'))\n")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and "File too large" in p.stderr, p.stderr
    assert (tmp_path / "plain.safetensors").read_bytes() == want
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")], os.listdir(tmp_path)


def test_a_write_killed_midway_leaves_nothing_behind(tmp_path):
    """write_file_whole's temporary had a name while it was written: a run killed mid-save (a
    checkpoint, a model file) left NAME.XXXX.tmp beside the file. It has a name only once
    written now, as the engine's write_file_bytes does."""
    import os
    import signal
    import subprocess
    import sys
    (tmp_path / "last.pt").write_bytes(b"the checkpoint before")
    script = ("import sys, time\n"
              f"sys.path.insert(0, {os.path.dirname(os.path.dirname(os.path.abspath(__file__)))!r})\n"
              "from scalehp_ref.files import write_file_whole\n"
              "def dump(f):\n"
              "    f.write(b'x' * (1 << 20))\n"
              "    f.flush()\n"
              "    print('half written', flush=True)\n"
              "    time.sleep(60)\n"
              f"write_file_whole({str(tmp_path / 'last.pt')!r}, dump)\n")
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline() == "half written\n"
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=60)
    assert os.listdir(tmp_path) == ["last.pt"]
    assert (tmp_path / "last.pt").read_bytes() == b"the checkpoint before"


def _parts(path):
    """(header dict, data section bytes) of the model file at `path`."""
    data = path.read_bytes()
    (hlen,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8:8 + hlen]), data[8 + hlen:]


def _file(path, header, body, raw_header=None):
    hj = raw_header if raw_header is not None else json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(hj)) + hj + body)
    return path


def _restored(header, body, name, dtype, raw):
    """header and body with tensor `name` stored as `raw` bytes of `dtype`, every offset after
    it moved to keep the data section end to end."""
    b, e = header[name]["data_offsets"]
    shift = len(raw) - (e - b)
    h = json.loads(json.dumps(header))
    h[name].update(dtype=dtype, data_offsets=[b, b + len(raw)])
    for k, v in h.items():
        if k != "__metadata__" and k != name and v["data_offsets"][0] >= e:
            v["data_offsets"] = [v["data_offsets"][0] + shift, v["data_offsets"][1] + shift]
    return h, body[:b] + raw + body[e:]


def test_the_data_section_is_the_tensors_end_to_end_in_the_engines_words(tmp_path):
    # Bytes after the last tensor were read (a 12 GB tail whole, twice over) and taken; a gap
    # passed. The engine's words, tests/model_file_test.cpp's TheDataSectionIsTheTensorsEndToEnd.
    export_model(random_model(), tmp_path / "m.safetensors")
    header, body = _parts(tmp_path / "m.safetensors")
    with pytest.raises(ModelFileError) as e:
        load_model(_file(tmp_path / "tail.safetensors", header, body + b"\0" * 5))
    assert str(e.value).endswith(f"corrupt model file: 5 bytes after the last tensor's data ({len(body)} of the "
                                 f"{len(body) + 5}-byte data section) belong to no tensor")
    first = min((v["data_offsets"][0], k) for k, v in header.items() if k != "__metadata__")[1]
    h = json.loads(json.dumps(header))
    for k, v in h.items():
        if k != "__metadata__":
            v["data_offsets"] = [v["data_offsets"][0] + 4, v["data_offsets"][1] + 4]
    with pytest.raises(ModelFileError) as e:
        load_model(_file(tmp_path / "gap.safetensors", h, b"\0" * 4 + body))
    assert str(e.value).endswith(f"corrupt model file: bytes 0 to 4 of the data section, before tensor {first}, "
                                 "belong to no tensor")


def test_a_header_with_nul_bytes_or_nan_literals_is_not_json(tmp_path):
    # The engine's parser stopped at a NUL (and took the rest for padding); Python's json took
    # NaN and Infinity, which the engine refuses.
    export_model(random_model(), tmp_path / "m.safetensors")
    header, body = _parts(tmp_path / "m.safetensors")
    hj = json.dumps(header).encode()
    with pytest.raises(ModelFileError) as e:
        load_model(_file(tmp_path / "nul.safetensors", None, body, raw_header=hj + b"\0" * 6))
    assert str(e.value).endswith(f"the header holds a NUL byte at offset {8 + len(hj)} "
                                 "(it is JSON, padded with spaces)")
    nan = hj.replace(b'"__metadata__": {', b'"__metadata__": {"x": NaN, ', 1)
    assert nan != hj
    with pytest.raises(ModelFileError, match=r"the header is not valid JSON \(NaN is not JSON\)"):
        load_model(_file(tmp_path / "nan.safetensors", None, body, raw_header=nan))
    meta = dict(header["__metadata__"])
    meta["scalehp.config"] = meta["scalehp.config"].replace('"box_threshold": 0.0', '"box_threshold": Infinity')
    assert meta["scalehp.config"] != header["__metadata__"]["scalehp.config"]
    with pytest.raises(ModelFileError, match=r"scalehp.config is not valid JSON \(Infinity is not JSON\)"):
        load_model(_file(tmp_path / "inf.safetensors", dict(header, __metadata__=meta), body))


def test_a_configuration_is_a_json_object_and_its_fusion_init_a_finite_number(tmp_path):
    # text.fusion_init null or "abc" ended in Python's words ("unsupported operand type(s) for *:
    # 'NoneType' and 'Tensor'"), 1e400 (inf to Python's json) was taken, and a configuration
    # that is a JSON string said "string indices must be integers".
    export_model(random_model(), tmp_path / "m.safetensors")
    header, body = _parts(tmp_path / "m.safetensors")
    config = header["__metadata__"]["scalehp.config"]
    assert '"fusion_init": 0.0001' in config

    def loaded(text):
        meta = dict(header["__metadata__"], **{"scalehp.config": text})
        return load_model(_file(tmp_path / "x.safetensors", dict(header, __metadata__=meta), body))

    for value, got in (("null", "None"), ('"abc"', "'abc'"), ("1e400", "inf")):
        with pytest.raises(ModelFileError) as e:
            loaded(config.replace('"fusion_init": 0.0001', f'"fusion_init": {value}'))
        assert str(e.value).endswith(f"bad scalehp.config: config: 'text.fusion_init' must be a number, got {got}"), \
            str(e.value)
    assert loaded(config.replace('"fusion_init": 0.0001', '"fusion_init": 0.001')).cfg["text"]["fusion_init"] == 0.001
    with pytest.raises(ModelFileError) as e:
        loaded(json.dumps(config))
    assert str(e.value) == f"{tmp_path / 'x.safetensors'}: scalehp.config is not a JSON object"


def test_dtypes_are_the_engines_per_kind_of_tensor(tmp_path):
    # The engine read BF16 weights and I32 position ids, which the reference refused; the
    # reference read I64 or BOOL weights and float position ids or masks (0.7 truncated to 0),
    # which the engine refused. Both now read exactly: floats F32/F16/BF16, ids I64/I32, the
    # mask BOOL.
    m = random_model()
    export_model(m, tmp_path / "m.safetensors")
    header, body = _parts(tmp_path / "m.safetensors")
    sd = m.state_dict_for_export()
    w = "hand_decoder.embed_2d"
    bf16 = (sd[w].numpy().astype("<f4").view("<u4") >> 16).astype("<u2")
    loaded = load_model(_file(tmp_path / "bf16.safetensors", *_restored(header, body, w, "BF16", bf16.tobytes())))
    expect = torch.from_numpy((bf16.astype(np.uint32) << 16).view(np.float32))
    assert torch.equal(loaded.state_dict_for_export()[w], expect)
    ids = sd["text.position_ids"].numpy().astype("<i4")
    loaded = load_model(_file(tmp_path / "i32.safetensors",
                              *_restored(header, body, "text.position_ids", "I32", ids.tobytes())))
    assert torch.equal(loaded.state_dict_for_export()["text.position_ids"], sd["text.position_ids"])
    for name, dtype, raw, expected in [
            (w, "I64", sd[w].numpy().astype("<i8").tobytes(), "a float type"),
            ("text.position_ids", "F32", ids.astype("<f4").tobytes(), "I64 or I32"),
            ("text.self_attention_mask", "F32", sd["text.self_attention_mask"].numpy().astype("<f4").tobytes(),
             "BOOL"),
            ("text.self_attention_mask", "I64", sd["text.self_attention_mask"].numpy().astype("<i8").tobytes(),
             "BOOL")]:
        with pytest.raises(ModelFileError) as e:
            load_model(_file(tmp_path / "x.safetensors", *_restored(header, body, name, dtype, raw)))
        assert str(e.value).endswith(f"tensor {name} has dtype {dtype}, expected {expected}"), (name, dtype)


def test_a_text_mask_row_that_allows_no_token_is_refused(tmp_path):
    # softmax over blocked scores only: NaN here, and attention over forbidden tokens in the
    # engine. Both refuse it, in the same words (tests/fusion_test.cpp).
    m = random_model()
    export_model(m, tmp_path / "m.safetensors")
    header, body = _parts(tmp_path / "m.safetensors")
    mask = m.state_dict_for_export()["text.self_attention_mask"].numpy().astype(np.uint8)
    mask[1] = 0
    with pytest.raises(ModelFileError) as e:
        load_model(_file(tmp_path / "mask.safetensors",
                         *_restored(header, body, "text.self_attention_mask", "BOOL", mask.tobytes())))
    assert str(e.value).endswith("tensor text.self_attention_mask: row 1 allows no token "
                                 "(text token 1 would attend to nothing)")


def test_a_configuration_is_checked_against_the_tensors_before_it_is_built(tmp_path):
    # A configuration within every limit (backbone width 4096) asked for 6.8 GB, and ended in an
    # allocator's traceback, before its tensors were compared with the file's. Under a 3 GB
    # address-space limit the file's first wrong tensor is named instead.
    import subprocess
    import sys
    m = random_model()
    cfg = json.loads(json.dumps(m.cfg))
    cfg["backbone"]["embed_dim"] = 4096
    cfg["backbone"]["num_heads"] = [1, 2, 4, 8]
    write_model(tmp_path / "wide.safetensors", m.state_dict_for_export(), cfg)
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30)); "
            "from scalehp_ref.model_io import load_model, ModelFileError\n"
            "try:\n load_model(sys.argv[1])\nexcept ModelFileError as e:\n print(e)")
    import os
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "wide.safetensors")], capture_output=True,
                       text=True, cwd=here, env=dict(os.environ, PYTHONPATH=here, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "tensor backbone.0.patch_embed.proj.weight has shape" in r.stdout, r.stdout
