"""`scalehp infer` (CPU backend) against the PyTorch reference end to end, for every
scale-token variant of SPEC section 5 and for images of other sizes and aspects: tiny
random-weight models written to a temporary directory, the same image, the same K."""
import json
import os
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
sys.path.insert(0, os.path.join(ROOT, "tools", "python"))

from scalehp_ref.config import SCALE_TOKEN_VARIANTS, get_config  # noqa: E402
from scalehp_ref.model import ScaleHP  # noqa: E402
from scalehp_ref.model_io import export_model, load_model  # noqa: E402
from scalehp_ref.preprocess import decode_rgb, load_rgb, video_format  # noqa: E402

CLI = os.environ.get("SCALEHP_CLI", os.path.join(ROOT, "build", "scalehp"))


def random_model(path, variant, seed):
    torch.manual_seed(seed)
    cfg = get_config("tiny")
    cfg["hand"]["scale_token"] = variant
    cfg["box_threshold"] = 0.0  # random weights: keep hands so that the hand decoder runs
    cfg["max_hands"] = 3
    model = ScaleHP(cfg).eval()
    with torch.no_grad():
        for _, p in model.named_parameters():
            if p.dim() >= 1 and float(p.abs().max()) == 0.0:
                p.copy_(torch.randn_like(p) * 0.05)
    export_model(model, path)
    return load_model(path)


def smooth(w, h, seed, scale=255, dtype=np.uint8, channels=3):
    """A smooth random h x w image of `channels` samples in [0, scale], of type `dtype`."""
    rng = np.random.default_rng(seed)
    base = rng.random((h // 8 + 1, w // 8 + 1, channels))
    img = cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * scale
    return img.astype(dtype).reshape(h, w, channels).squeeze()


def image(path, w, h, seed):
    cv2.imwrite(path, cv2.cvtColor(smooth(w, h, seed), cv2.COLOR_RGB2BGR))
    return load_rgb(path)


def compare(tmp_path, variant, w, h, seed, ipath=None):
    """The two on one image: a random one of w x h, or the file at `ipath` as each decodes it."""
    mpath = str(tmp_path / "m.safetensors")
    model = random_model(mpath, variant, seed)
    if ipath is None:
        ipath = str(tmp_path / "i.png")
        rgb = image(ipath, w, h, seed)
    else:
        rgb = load_rgb(ipath)
    h, w = rgb.shape[:2]
    fx, fy, cx, cy = 1.1 * w, 1.1 * w, w / 2 - 0.5, h / 2 - 0.5
    ref = model.predict(rgb, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    out = subprocess.run([CLI, "infer", ipath, "--model", mpath, "--K", f"{fx},{fy},{cx},{cy}",
                          "--backend", "cpu", "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)["hands"]
    assert len(got) == len(ref) == 3
    for g, r in zip(got, ref):
        assert g["degenerate"] == r["degenerate"]
        assert g["joints_behind_camera"] == r["joints_behind_camera"]
        assert abs(g["score"] - r["score"]) < 1e-5
        assert abs(g["scale"] - r["scale"]) < 1e-6
        np.testing.assert_allclose(g["box"], r["box"], atol=1e-3)
        np.testing.assert_allclose(g["joints_2d"], r["joints_2d"], atol=1e-3)
        np.testing.assert_allclose(g["joints_rel"], r["joints_rel"], atol=1e-5)
        if not r["degenerate"]:  # 0.01 mm
            np.testing.assert_allclose(g["joints_cam"], r["joints_cam"], atol=1e-5)


@pytest.mark.parametrize("variant", SCALE_TOKEN_VARIANTS)
def test_every_scale_token_variant_matches_the_reference(tmp_path, variant):
    compare(tmp_path, variant, 118, 75, seed=11)


@pytest.mark.parametrize("w,h", [(53, 140), (200, 31)])
def test_other_sizes_and_aspects_match_the_reference(tmp_path, w, h):
    compare(tmp_path, "bidirectional", w, h, seed=12)


def exif_tiff(orientation, big=False):
    """A TIFF-format EXIF block whose first directory holds one orientation SHORT."""
    e = ">" if big else "<"
    return ((b"MM" if big else b"II") + struct.pack(e + "HIH", 42, 8, 1)
            + struct.pack(e + "HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(e + "I", 0))


def jpeg_with_exif(bgr, tiff):
    jpg = cv2.imencode(".jpg", bgr)[1].tobytes()
    app1 = b"Exif\x00\x00" + tiff
    return jpg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpg[2:]


def png_with_exif(img, tiff):
    png = cv2.imencode(".png", img)[1].tobytes()
    chunk = struct.pack(">I", len(tiff)) + b"eXIf" + tiff + struct.pack(">I", zlib.crc32(b"eXIf" + tiff))
    return png[:33] + chunk + png[33:]  # after the signature and IHDR


@pytest.mark.parametrize("orientation", range(1, 9))
@pytest.mark.parametrize("big", [False, True])
def test_exif_orientation_is_applied_as_opencv_applies_it(orientation, big):
    """decode_rgb (the engine's rule) against OpenCV's 8-bit colour decoding, which turns JPEG
    and PNG images by their EXIF orientation, for all eight and both byte orders."""
    bgr = smooth(37, 23, 5)
    for data in (jpeg_with_exif(bgr, exif_tiff(orientation, big)), png_with_exif(bgr, exif_tiff(orientation, big))):
        want = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        got = decode_rgb(data)
        assert got.shape == want.shape == ((37, 23, 3) if orientation >= 5 else (23, 37, 3))
        np.testing.assert_array_equal(got, want)


def test_malformed_exif_leaves_the_pixels_as_stored():
    bgr = smooth(37, 23, 6)
    stored = decode_rgb(cv2.imencode(".jpg", bgr)[1].tobytes())
    bad = [exif_tiff(0), exif_tiff(9), exif_tiff(65535, big=True), b"II*\x00\xff\xff\xff\x7f", b"II", b"",
           exif_tiff(6)[:-10]]
    for t in bad:
        np.testing.assert_array_equal(decode_rgb(jpeg_with_exif(bgr, t)), stored)
    rng = np.random.default_rng(7)
    for _ in range(200):  # garbled and cut short: decodes, never reads out of bounds
        t = bytearray(exif_tiff(6, big=True))
        for i in rng.integers(0, len(t), 3):
            t[i] = int(rng.integers(0, 256))
        got = decode_rgb(jpeg_with_exif(bgr, bytes(t[:int(rng.integers(0, len(t) + 1))])))
        assert got.shape[0] * got.shape[1] == 37 * 23


def test_deep_samples_are_scaled_by_the_engines_rule():
    """16 bits to 8 round v / 257; floats round 255·v in float32, clamped, NaN to 0 (the values
    of tests/image_test.cpp's DeepSamplesAreScaledByTheStatedRule)."""
    v = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    got = decode_rgb(cv2.imencode(".png", v)[1].tobytes())
    np.testing.assert_array_equal(got[..., 0].ravel(), np.rint(np.arange(65536) / 257).astype(np.uint8))
    f = np.array([[np.nan, np.inf, -np.inf, -1, 0, 0.3 / 255, 0.7 / 255, 0.5, 1, 2, 0.123456]], np.float32)
    got = decode_rgb(cv2.imencode(".tiff", f)[1].tobytes())
    assert got[0, :, 0].tolist() == [0, 255, 0, 0, 0, 0, 1, 128, 255, 255, 31]


def test_formats_opencv_cannot_decode_are_named_as_the_engine_names_them():
    """The messages of tests/image_test.cpp's NamesTheFormatsOpenCvCannotDecode."""
    tail = ", which OpenCV cannot decode (convert it to JPEG or PNG)"
    cases = {b"GIF89a": "a GIF image", b"\0\0\0\x18ftypheic": "a HEIF/HEIC image",
             b"\0\0\0\x18ftypmif1": "a HEIF/HEIC image", b"\0\0\0\x1cftypavif": "an AVIF image",
             b"\0\0\0\x0cJXL \r\n": "a JPEG XL image", b"\xff\x0a": "a JPEG XL image",
             b"8BPS": "a Photoshop document"}
    for head, name in cases.items():
        with pytest.raises(ValueError) as e:
            decode_rgb(head.ljust(64, b"Z"), "img")
        assert str(e.value) == "img: " + name + tail
    with pytest.raises(ValueError, match="^img: not an image OpenCV can decode"):
        decode_rgb(b"\x0a\x0b\x0c\x0d".ljust(64, b"Z"), "img")


def test_videos_are_named_by_their_container_as_the_engine_names_them():
    """The messages of tests/image_test.cpp's VideosAreNamedByTheirContainerNotDecoded: a video
    handed over as an image is refused by its container's name, by decode_rgb and `ref.py
    infer` as by the engine (it was "not an image OpenCV can decode")."""
    ts, m2ts = bytearray(b"G".ljust(400, b"Z")), bytearray(b"\x01\x02\x03\x04G".ljust(400, b"Z"))
    ts[188] = ts[376] = m2ts[196] = m2ts[388] = ord("G")
    cases = [(b"\0\0\0\x18ftypisom", "an MP4/QuickTime video"), (b"\0\0\0\x14ftypqt  ", "an MP4/QuickTime video"),
             (b"\0\0\0\x14ftyp3gp4", "an MP4/QuickTime video"), (b"\0\0\0\x08wide", "an MP4/QuickTime video"),
             (b"RIFF\x10\0\0\0AVI LIST", "an AVI video"), (b"\x1a\x45\xdf\xa3", "a Matroska/WebM video"),
             (bytes(ts), "an MPEG transport stream (a video)"), (bytes(m2ts), "an MPEG transport stream (a video)"),
             (b"\0\0\x01\xba", "an MPEG program stream (a video)"), (b"\0\0\x01\xb3", "an MPEG video stream"),
             (b"FLV\x01", "a Flash video"), (b"\x30\x26\xb2\x75\x8e\x66\xcf\x11", "an ASF/WMV video"),
             (b"OggS", "an Ogg file (a video or audio)")]
    tail = ", not an image (`scalehp infer` reads a video from its file, named with a video's extension or none)"
    for head, name in cases:
        assert video_format(head.ljust(400, b"Z")) == name, name
        with pytest.raises(ValueError) as e:
            decode_rgb(head.ljust(400, b"Z"), "img")
        assert str(e.value) == "img: " + name + tail
    gif = bytearray(b"GIF89a".ljust(400, b"Z"))
    gif[188] = gif[376] = ord("G")
    for image in (b"\0\0\0\x18ftypheic", b"\0\0\0\x1cftypavif", b"\0\0\0\x18ftypcrx ", bytes(gif),
                  b"RIFF\x10\0\0\0WEBPVP8 ", cv2.imencode(".png", smooth(37, 23, 1))[1].tobytes()):
        assert video_format(bytes(image).ljust(400, b"Z")) is None
    assert video_format(b"") is None


def test_peeked_sizes_are_the_decoded_sizes():
    """peek_size (engine/image.cpp's peek_image_size) reads the size each format's header
    declares: the decoded size, at one pixel, odd sizes and long strips, and for a file cut short
    within its header no size or the right one. tests/image_test.cpp's PeekedSizesAreTheDecodedSizes."""
    from scalehp_ref.preprocess import peek_size
    formats = [(".png", np.uint8, 3, []), (".png", np.uint16, 1, []), (".jpg", np.uint8, 3, []),
               (".jpg", np.uint8, 1, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]), (".bmp", np.uint8, 3, []),
               (".bmp", np.uint8, 4, []), (".webp", np.uint8, 3, [cv2.IMWRITE_WEBP_QUALITY, 90]),
               (".webp", np.uint8, 3, [cv2.IMWRITE_WEBP_QUALITY, 101]),
               (".webp", np.uint8, 4, [cv2.IMWRITE_WEBP_QUALITY, 90]), (".tiff", np.uint8, 3, []),
               (".tiff", np.uint16, 1, []), (".pbm", np.uint8, 1, []), (".pgm", np.uint8, 1, []), (".ppm", np.uint8, 3, []),
               (".pfm", np.float32, 3, []), (".ras", np.uint8, 3, []), (".hdr", np.float32, 3, []),
               (".exr", np.float32, 3, []), (".jp2", np.uint8, 3, [])]
    rng = np.random.default_rng(5)
    for ext, dtype, channels, params in formats:
        for w, h in [(1, 1), (37, 23), (23, 37), (1001, 3), (2, 700), (50, 40), (33, 701)]:
            if ext == ".jp2" and min(w, h) < 32:  # OpenCV's encoder needs 32
                continue
            top = 1.0 if dtype == np.float32 else np.iinfo(dtype).max
            img = (rng.random((h, w, channels)) * top).astype(dtype)
            img = img[:, :, 0] if channels == 1 else img
            data = cv2.imencode(ext, img, params)[1].tobytes()
            decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            assert peek_size(data) == (decoded.shape[1], decoded.shape[0]) == (w, h), (ext, w, h)
            assert decode_rgb(data).shape[:2] == (h, w)  # a whole file is not "truncated"
            for cut in range(min(len(data), 400)):
                assert peek_size(data[:cut]) in (None, (w, h)), (ext, w, h, cut)
    bmp = bytearray(cv2.imencode(".bmp", smooth(37, 23, 9))[1].tobytes())
    bmp[22:26] = struct.pack("<i", -23)  # top-down
    assert peek_size(bytes(bmp)) == (37, 23)
    jp2 = cv2.imencode(".jp2", smooth(50, 40, 9))[1].tobytes()
    j2k = jp2[jp2.index(b"\xff\x4f\xff\x51"):]  # a bare codestream: the JP2 file's, out of its box
    assert cv2.imdecode(np.frombuffer(j2k, np.uint8), cv2.IMREAD_UNCHANGED).shape[:2] == (40, 50)
    assert peek_size(j2k) == (50, 40)
    assert peek_size(b"GIF89a\1\0\1\0\0\0") is None
    assert peek_size(b"not an image") is None


def test_mutated_image_files_decode_or_are_refused_by_name():
    """decode_rgb (with peek_size and cut_short) on 4000 mutations of twenty encodings: each
    decodes or raises ValueError, never IndexError, struct.error or cv2.error from a header
    cut short or garbled. The twin of tests/sanitized's MutatedImageHeaders."""
    rng = np.random.default_rng(11)
    seeds = []
    for ext, img, params in [(".png", smooth(37, 23, 1), []), (".png", smooth(9, 5, 2, 65535, np.uint16), []),
                             (".jpg", smooth(37, 23, 3), []), (".jpg", smooth(3, 61, 4, channels=1), []),
                             (".bmp", smooth(37, 23, 5), []), (".bmp", smooth(37, 23, 6, channels=4), []),
                             (".bmp", smooth(3, 61, 7, channels=1), []),
                             (".webp", smooth(37, 23, 8), [cv2.IMWRITE_WEBP_QUALITY, 90]),
                             (".webp", smooth(37, 23, 9), [cv2.IMWRITE_WEBP_QUALITY, 101]),
                             (".webp", smooth(37, 23, 10, channels=4), [cv2.IMWRITE_WEBP_QUALITY, 90]),
                             (".tiff", smooth(37, 23, 11), []), (".tiff", smooth(9, 5, 12, 65535, np.uint16), []),
                             (".ppm", smooth(37, 23, 13), []), (".pgm", smooth(3, 61, 14, channels=1), []),
                             (".pbm", smooth(37, 23, 16, channels=1), []),
                             (".pfm", smooth(9, 5, 17, 1.0, np.float32), []),
                             (".ras", smooth(37, 23, 15), []), (".hdr", smooth(9, 5, 18, 1.0, np.float32), []),
                             (".exr", smooth(9, 5, 19, 1.0, np.float32), []),
                             (".jp2", smooth(50, 40, 20), [])]:  # JPEG 2000: 32 pixels a side at least
        ok, buf = cv2.imencode(ext, img, params)
        assert ok, ext
        seeds.append(buf.tobytes())
    refused = 0
    for case in range(4000):
        b = bytearray(seeds[rng.integers(len(seeds))])
        for _ in range(rng.integers(1, 7)):
            span = min(len(b), 64) if rng.integers(4) else len(b)
            b[rng.integers(span)] = int(rng.integers(256))
        if rng.integers(3) == 0:
            del b[rng.integers(len(b) + 1):]
        try:
            rgb = decode_rgb(bytes(b), "img")
            assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3, case
        except ValueError as e:
            assert str(e).startswith("img: "), (case, str(e))
            refused += 1
    assert 1000 < refused < 4000


def huge_jp2():
    """A JPEG 2000 that claims 50000 x 40000 pixels (its codestream and its JP2 header)."""
    jp2 = bytearray(cv2.imencode(".jp2", smooth(50, 40, 4))[1].tobytes())
    siz = jp2.index(b"\xff\x51")
    struct.pack_into(">II", jp2, siz + 6, 50000, 40000)  # the image
    struct.pack_into(">II", jp2, siz + 22, 50000, 40000)  # its one tile
    struct.pack_into(">II", jp2, jp2.index(b"ihdr") + 4, 40000, 50000)  # the JP2 header, height first
    return bytes(jp2)


def huge_headers():
    """Files whose header claims 12345 x 8101 pixels, one per way of reading it, a Radiance HDR
    that claims 40000 x 40000, a PNG 2000000 pixels wide, a JPEG 2000 that claims 50000 x 40000
    and an OpenEXR whose data window is 30000 x 30000."""
    exr = bytearray(cv2.imencode(".exr", smooth(50, 40, 5, 1.0, np.float32))[1].tobytes())
    window = exr.index(b"dataWindow\0box2i\0") + len(b"dataWindow\0box2i\0") + 4
    struct.pack_into("<4i", exr, window, -5, 7, 29994, 30006)  # not at the origin
    png = bytearray(cv2.imencode(".png", smooth(37, 23, 1))[1].tobytes())
    png[16:24] = struct.pack(">II", 12345, 8101)
    bmp = bytearray(cv2.imencode(".bmp", smooth(37, 23, 2))[1].tobytes())
    bmp[18:26] = struct.pack("<ii", 12345, -8101)
    webp = bytearray(cv2.imencode(".webp", smooth(37, 23, 3), [cv2.IMWRITE_WEBP_QUALITY, 90])[1].tobytes())
    webp[26:30] = struct.pack("<HH", 12345, 8101)
    widest = bytes(png[:16]) + b"\xff" * 8 + bytes(png[24:])  # 2^32 - 1 both ways
    return {"h.png": bytes(png), "h.bmp": bytes(bmp), "h.webp": bytes(webp), "w.png": widest,
            "h.ppm": b"P6\n# a comment\n12345 8101\n255\n",
            "h.hdr": b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 40000 +X 40000\n",
            "s.png": bytes(png[:16]) + struct.pack(">II", 2000000, 3) + bytes(png[24:]), "h.jp2": huge_jp2(),
            "h.exr": bytes(exr)}


def refused_alike(path, data, model, want):
    """The image file `data`, written to `path`, is refused with `want` by decode_rgb, and with
    "error: PATH: WANT" (that line alone, beside scalehp's backend line) and exit status 2 by
    `scalehp infer` and `ref.py infer`."""
    with pytest.raises(ValueError) as e:
        decode_rgb(data, "img")
    assert str(e.value) == "img: " + want
    with open(path, "wb") as f:
        f.write(data)
    eng = subprocess.run([CLI, "infer", path, "--model", model, "--K", "100,100,18,11", "--backend", "cpu"],
                         capture_output=True, text=True, timeout=120)
    ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model", model,
                          "--image", path, "--K", "100,100,18,11"], capture_output=True, text=True, timeout=120)
    line = f"error: {path}: {want}"
    said = [ln for ln in eng.stderr.splitlines() if not ln.startswith("backend: ")]
    assert eng.returncode == 2 and said == [line], (path, eng.stderr)
    assert ref.returncode == 2 and ref.stderr.splitlines() == [line], (path, ref.stderr)


def test_huge_images_are_refused_by_their_header_as_the_engine_refuses_them(tmp_path):
    """A header claiming more pixels than the engine accepts is refused before decoding, by
    decode_rgb, `ref.py infer` and `scalehp infer` in the same line. Before, the reference
    decoded what OpenCV would (a 12000 x 12000 BMP header: 432 MB asked for, then "not an image
    OpenCV can decode"), and beyond OpenCV's own limit ended in a cv2.error traceback."""
    too_many = " pixels is more than the 100000000 the engine accepts (downscale it first)"
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 3)
    for name, data in huge_headers().items():
        want = {"h.jp2": "50000x40000" + too_many, "h.exr": "30000x30000" + too_many,
                "w.png": "4294967295x4294967295" + too_many, "h.hdr": "40000x40000" + too_many,
                "s.png": "2000000x3 pixels has a side longer than the 1048576 the engine accepts"}
        refused_alike(str(tmp_path / name), data, model, want.get(name, "12345x8101" + too_many))


def test_headers_declaring_no_pixels_are_refused_alike(tmp_path):
    """A header that declares no pixels is refused by name, by decode_rgb, `ref.py infer` and
    `scalehp infer` alike. Before, both said only that OpenCV cannot decode it, or, for a PFM,
    quoted OpenCV's failed assertion. tests/image_test.cpp's HeadersDeclaringNoPixelsAreRefusedByName."""
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 4)
    png = bytearray(cv2.imencode(".png", smooth(37, 23, 1))[1].tobytes())
    png[16:20] = bytes(4)
    bmp = bytearray(cv2.imencode(".bmp", smooth(37, 23, 2))[1].tobytes())
    bmp[22:26] = bytes(4)
    ras = bytearray(cv2.imencode(".ras", smooth(37, 23, 3))[1].tobytes())
    ras[4:8] = bytes(4)
    cases = {"z.png": (bytes(png), "0x23"), "z.bmp": (bytes(bmp), "37x0"), "z.ras": (bytes(ras), "0x23"),
             "z.ppm": (b"P6\n0 5\n255\n".ljust(300, b"@"), "0x5"), "z.pfm": (b"PF\n5 0\n-1\n".ljust(300, b"@"), "5x0"),
             "z.hdr": (b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 0 +X 5\n".ljust(300, b"@"), "5x0")}
    for name, (data, size) in cases.items():
        refused_alike(str(tmp_path / name), data, model, f"its header declares a {size} image, which has no pixels")


def test_decoding_leaves_no_temporary_files_behind(tmp_path, monkeypatch):
    """OpenCV decodes PFM, Radiance HDR, Sun raster and OpenEXR only from a file: cv2.imdecode and
    cv::imdecode wrote one of their own to /tmp (or $OPENCV_TEMP_PATH) and left it there when the
    header failed their size checks, once per bad image. Both tools now decode those formats from a
    copy in $TMPDIR, with no name where the file system allows and removed however the decoding
    ends otherwise, and say where no copy can be written.
    tests/image_test.cpp's DecodingLeavesNoTemporaryFilesBehind."""
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 5)
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    floats = smooth(50, 40, 6, 1.0, np.float32)
    good = {f"g{ext}": cv2.imencode(ext, floats)[1].tobytes() for ext in (".pfm", ".hdr", ".exr")}
    good["g.ras"] = cv2.imencode(".ras", smooth(50, 40, 7))[1].tobytes()
    # A PFM 0 pixels wide, in 12 digits: more than peek_size reads, so that OpenCV's own size
    # check (outside its error handling) refuses it.
    pfm = b"PF\n000000000000 40\n-1\n" + bytes(50 * 40 * 12)
    env = dict(os.environ, TMPDIR=str(scratch), OPENCV_TEMP_PATH=str(scratch))
    monkeypatch.setenv("TMPDIR", str(scratch))
    monkeypatch.setenv("OPENCV_TEMP_PATH", str(scratch))
    # Where the file system makes files with no name, the copy never has one, so a process killed
    # while OpenCV decodes leaves nothing either: the directory is empty while imread reads.
    try:
        os.close(os.open(scratch, os.O_TMPFILE | os.O_RDWR, 0o600))
        unnamed = True
    except OSError:
        unnamed = False
    seen = []
    imread = cv2.imread

    def watched_imread(*args):
        seen.append(os.listdir(scratch))
        return imread(*args)

    monkeypatch.setattr(cv2, "imread", watched_imread)
    for name, data in good.items():
        assert decode_rgb(data).shape == (40, 50, 3), name
        assert decode_rgb_refused(data[:len(data) // 2]), name
        assert os.listdir(scratch) == [], name
        assert seen and (not unnamed or seen == [[]] * len(seen)), (name, seen)
    monkeypatch.setattr(cv2, "imread", imread)
    with pytest.raises(ValueError) as e:
        decode_rgb(pfm, "img")
    assert str(e.value) == "img: cannot decode the image (OpenCV: size.width > 0)"
    assert os.listdir(scratch) == []
    monkeypatch.setenv("TMPDIR", str(scratch / "missing"))
    with pytest.raises(OSError) as e:
        decode_rgb(good["g.pfm"], "img")
    assert str(e.value) == ("img: cannot write the temporary copy that OpenCV decodes this format from, in "
                            f"{scratch / 'missing'} (set TMPDIR to a writable directory): No such file or directory")
    for ext in (".png", ".jpg", ".bmp", ".tiff", ".webp", ".ppm", ".jp2"):  # decoded from memory
        assert decode_rgb(cv2.imencode(ext, smooth(50, 40, 8))[1].tobytes()).shape == (40, 50, 3), ext
    path = str(tmp_path / "zero.pfm")
    with open(path, "wb") as f:
        f.write(pfm)
    for cmd in ([CLI, "infer", path, "--model", model, "--K", "100,100,25,20", "--backend", "cpu"],
                [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model", model,
                 "--image", path, "--K", "100,100,25,20"]):
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
        assert run.returncode == 2 and "error: " + path + ": cannot decode the image (OpenCV: size.width > 0)" in \
            run.stderr.splitlines(), run.stderr
        assert os.listdir(scratch) == [], cmd[0]


def test_corrupt_jpeg_data_is_refused_with_libjpegs_warning_by_both_tools(tmp_path):
    """A JPEG whose entropy-coded data is damaged decoded, with grey or garbled blocks, after a
    "Corrupt JPEG data" line from libjpeg on stderr. Both tools now refuse it with that warning,
    in one line; where libjpeg finds nothing wrong, both decode it. tests/image_test.cpp's
    CorruptJpegDataIsRefusedWithLibjpegsWarning."""
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 7)
    rng = np.random.default_rng(14)
    paths, mine = [], {}
    for progressive in (0, 1):
        good = cv2.imencode(".jpg", smooth(120, 90, 9), [cv2.IMWRITE_JPEG_PROGRESSIVE, progressive])[1].tobytes()
        scan = good.index(b"\xff\xda")
        scan += 2 + int.from_bytes(good[scan + 2:scan + 4], "big")  # the entropy-coded data
        cut = bytearray(good)
        cut[scan + 40:scan + 42] = b"\xff\xd3"  # a run of the scan replaced by an RST marker
        refused_alike(str(tmp_path / f"cut{progressive}.jpg"), bytes(cut), model,
                      "corrupt JPEG data (libjpeg: Corrupt JPEG data: premature end of data segment)")
        for trial in range(40):
            bad = bytearray(good)
            for at in rng.integers(scan, len(bad) - 2, size=rng.integers(1, 5)):
                bad[at] ^= 1 << int(rng.integers(0, 8))
            path = str(tmp_path / f"flip{progressive}-{trial}.jpg")
            with open(path, "wb") as f:
                f.write(bad)
            paths.append(path)
            try:
                decode_rgb(bytes(bad), path)
                mine[path] = None
            except ValueError as e:
                mine[path] = str(e)[len(path) + 2:]
    eng = subprocess.run([CLI, "infer", *paths, "--model", model, "--K", "100,100,60,45", "--backend", "cpu"],
                         capture_output=True, text=True, timeout=300)
    said = {}
    for line in eng.stderr.splitlines():
        for path in paths:
            if line.startswith(f"error: {path}: "):
                said[path] = line[len(path) + 9:]
    kinds = {"warning": 0, "fatal": 0, "decoded": 0}
    for path in paths:
        if mine[path] is None:
            kinds["decoded"] += 1
            assert path not in said, (path, said.get(path))
        elif mine[path].startswith("corrupt JPEG data (libjpeg: "):
            kinds["warning"] += 1
            assert said.get(path) == mine[path], path
        else:
            kinds["fatal"] += 1
            assert mine[path] == "a JPEG libjpeg cannot decode (OpenCV does not say why)", (path, mine[path])
            assert said.get(path, "").startswith("a JPEG libjpeg cannot decode ("), (path, said.get(path))
    assert min(kinds["warning"], kinds["decoded"]) > 0, kinds
    assert eng.returncode == 2


def test_damaged_png_is_refused_with_libpngs_reason_by_both_tools(tmp_path):
    """A damaged PNG was refused as "not an image OpenCV can decode" after a "libpng error: WHY"
    line, and libpng's benign warnings (a bad CRC in an ancillary chunk) were printed beside a
    decoded image. Both tools now refuse it with libpng's reason in one line, and print no
    warning. tests/image_test.cpp's DamagedPngIsRefusedWithLibpngsReason."""
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 8)
    good = cv2.imencode(".png", smooth(120, 90, 10))[1].tobytes()
    idat = good.index(b"IDAT") + 4  # the first IDAT chunk's data
    bad = bytearray(good)
    bad[idat + int.from_bytes(good[idat - 8:idat - 4], "big") - 1] ^= 0x10  # its last byte, which its CRC covers
    refused_alike(str(tmp_path / "bad.png"), bytes(bad), model, "a PNG libpng cannot decode (IDAT: CRC error)")
    text = good[:-12] + b"\x00\x00\x00\x05tEXta\x00bcd\x01\x02\x03\x04" + good[-12:]  # a tEXt chunk, bad CRC
    path = str(tmp_path / "text.png")
    with open(path, "wb") as f:
        f.write(text)
    assert np.array_equal(decode_rgb(text), decode_rgb(good))
    eng = subprocess.run([CLI, "infer", path, "--model", model, "--K", "100,100,60,45", "--backend", "cpu"],
                         capture_output=True, text=True, timeout=120)
    ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model", model,
                          "--image", path, "--K", "100,100,60,45"], capture_output=True, text=True, timeout=120)
    assert eng.returncode == 0 and [ln for ln in eng.stderr.splitlines() if not ln.startswith("backend: ")] == [], \
        eng.stderr
    assert ref.returncode == 0 and ref.stderr == "", ref.stderr


def test_a_jpeg_with_data_after_its_end_decodes_alike_and_a_cut_one_is_refused(tmp_path):
    """A phone's "motion photo" is a JPEG with its video after the EOI, megabytes of it: both tools
    refused it as truncated (no EOI in its last 4 KiB). Both now find the EOI where libjpeg reads
    it, and decode the file as the JPEG alone, alike; a cut JPEG is still refused alike.
    tests/image_test.cpp's JpegWithDataAfterItsEndDecodesAndACutOneIsRefused."""
    jpeg = cv2.imencode(".jpg", cv2.cvtColor(smooth(118, 75, 11), cv2.COLOR_RGB2BGR))[1].tobytes()
    video = b"\x00\x00\x00\x18ftypmp42\xff\xd8\xff\xd9" + np.random.default_rng(15).integers(
        0, 255, 300000, dtype=np.uint8).tobytes()  # no 0xff after its box: no EOI at its end
    path = str(tmp_path / "motion.jpg")
    with open(path, "wb") as f:
        f.write(jpeg + video)
    assert np.array_equal(decode_rgb(jpeg + video), decode_rgb(jpeg))
    compare(tmp_path, "bidirectional", 0, 0, seed=16, ipath=path)
    big = cv2.imencode(".jpg", cv2.cvtColor(smooth(400, 300, 12), cv2.COLOR_RGB2BGR))[1].tobytes()
    assert len(big) > 3 * 4096
    refused_alike(str(tmp_path / "cut.jpg"), big[:len(big) // 2] + video[16:], str(tmp_path / "m.safetensors"),
                  "truncated JPEG (no end-of-image marker)")


def decode_rgb_refused(data):
    """Whether decode_rgb refuses `data` (ValueError)."""
    try:
        decode_rgb(data, "img")
    except ValueError:
        return True
    return False


def test_truncated_png_bmp_and_pnm_are_refused_by_name_as_the_engine_refuses_them(tmp_path):
    """A PNG, BMP, binary PNM or PFM cut short said "not an image OpenCV can decode" after a line
    from libpng or OpenCV's readers on stderr. Both tools now say it is truncated, in one line,
    and bytes appended after a PNG's IEND chunk are not a cut. tests/image_test.cpp's
    TruncatedPngBmpAndPnmAreRefusedByName."""
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 6)
    png = cv2.imencode(".png", smooth(61, 47, 7))[1].tobytes()
    cases = {f"p{keep}.png": (png[:keep], "truncated PNG (no IEND chunk)") for keep in (40, len(png) // 2, len(png) - 1)}
    for channels in (3, 4, 1):
        bmp = cv2.imencode(".bmp", smooth(61, 47, 8, channels=channels))[1].tobytes()
        assert decode_rgb(bmp).shape == (47, 61, 3)
        cases[f"b{channels}.bmp"] = (bmp[:-3], f"truncated BMP (its rows end at byte {len(bmp)}, the file at "
                                               f"{len(bmp) - 3})")
    rng = np.random.default_rng(9)
    for ext, img, kind in [(".pbm", smooth(61, 47, 9, channels=1), "PNM"), (".pgm", smooth(61, 47, 10, channels=1), "PNM"),
                           (".pgm", smooth(61, 47, 11, 65535, np.uint16, 1), "PNM"), (".ppm", smooth(61, 47, 12), "PNM"),
                           (".pfm", rng.random((47, 61, 3), np.float32), "PFM"),
                           (".pfm", rng.random((47, 61), np.float32), "PFM")]:
        pnm = cv2.imencode(ext, img)[1].tobytes()
        assert decode_rgb(pnm).shape == (47, 61, 3), ext
        cases[f"n{len(cases)}{ext}"] = (pnm[:-3], f"truncated {kind} (its rows end at byte {len(pnm)}, the file at "
                                                  f"{len(pnm) - 3})")
    assert decode_rgb(png + b"Z" * 10000).shape == (47, 61, 3)
    for name, (data, want) in cases.items():
        refused_alike(str(tmp_path / name), data, model, want)


def test_damaged_files_of_opencvs_own_decoders_are_refused_with_its_reason_in_one_line(tmp_path):
    """An OpenEXR, Radiance HDR or JPEG 2000 that OpenCV's decoders give up on: OpenCV printed
    "imread_('/proc/self/fd/3'): can't read header: unknown exception" (naming the engine's
    temporary copy) or a line of its log, and then both tools said only that it cannot be
    decoded. Both now say why, in one line, the same. tests/image_test.cpp's
    DamagedFilesOfOpenCvsOwnDecodersAreRefusedWithItsReason."""
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 7)
    exr = cv2.imencode(".exr", smooth(50, 40, 5, 1.0, np.float32))[1].tobytes()
    hdr = cv2.imencode(".hdr", smooth(50, 40, 6, 1.0, np.float32))[1].tobytes()
    jp2 = cv2.imencode(".jp2", smooth(50, 40, 7))[1].tobytes()
    opencv = "not an image OpenCV can decode, or a corrupt/truncated one (OpenCV: "
    for name, data, why in (("c.exr", exr[:300], "can't read header"),
                            ("c.hdr", hdr[:len(hdr) // 2], "can't read data: RGBE read error"),
                            ("c.jp2", jp2[:20], "OpenJPEG2000: Invalid box size 20 for box 'ftyp'. Need 12 bytes, "
                                                "0 bytes remaining"),
                            ("h.jp2", jp2[:len(jp2) // 2],
                             "OpenJPEG2000: Tile part length size inconsistent with stream length")):
        refused_alike(str(tmp_path / name), data, model, opencv + why + ")")


@pytest.mark.parametrize("kind", ["jpeg_exif_6", "png_exif_5", "png16_rgb", "png16_gray", "png_rgba",
                                  "tiff_float"])
def test_image_files_decode_alike_in_the_engine_and_the_reference(tmp_path, kind):
    """`scalehp infer` against the reference on files whose decoding needs a rule: EXIF
    orientation, 16-bit and float samples, alpha. With different pixels (a turned image, or
    16-bit samples truncated instead of rounded, as OpenCV's 8-bit decoding does) the two
    would disagree."""
    w, h = 61, 47
    data = {
        "jpeg_exif_6": lambda: jpeg_with_exif(smooth(w, h, 1), exif_tiff(6)),
        "png_exif_5": lambda: png_with_exif(smooth(w, h, 2), exif_tiff(5, big=True)),
        "png16_rgb": lambda: cv2.imencode(".png", smooth(w, h, 3, 65535, np.uint16))[1].tobytes(),
        "png16_gray": lambda: cv2.imencode(".png", smooth(w, h, 4, 65535, np.uint16, 1))[1].tobytes(),
        "png_rgba": lambda: cv2.imencode(".png", smooth(w, h, 5, channels=4))[1].tobytes(),
        "tiff_float": lambda: cv2.imencode(".tiff", smooth(w, h, 6, 1.0, np.float32))[1].tobytes(),
    }[kind]()
    ipath = str(tmp_path / ("i." + kind.split("_")[0].replace("16", "")))
    with open(ipath, "wb") as f:
        f.write(data)
    compare(tmp_path, "bidirectional", w, h, seed=13, ipath=ipath)


def test_a_dataset_in_millimetres_is_refused_by_both_tools_alike(tmp_path):
    """Ground truth in millimetres gave every metric a thousand times too large in both tools,
    without a word. Both now refuse the first hand larger than any hand, in the same words."""
    from scalehp_ref.stickdata import write_dataset
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 4)
    d = tmp_path / "d"
    write_dataset(str(d), 3, seed=5, size=(96, 72))
    hands = json.loads((d / "hands.json").read_text())
    for image_hands in hands:
        for h in image_hands:
            h["xyz"] = (np.asarray(h["xyz"]) * 1000).tolist()
    (d / "hands.json").write_text(json.dumps(hands))
    i = next(i for i, h in enumerate(hands) if h)
    s = np.mean([np.linalg.norm(np.subtract(hands[i][0]["xyz"][b], hands[i][0]["xyz"][a]))
                 for a, b in [(0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11), (11, 12), (0, 13),
                              (13, 14), (14, 15), (15, 16)]])
    want = (f"{d}/hands.json: [{i}][0].xyz: a hand whose IMR bones average {s:.3g} m is no hand: joints are "
            "metres in the camera frame (millimetres?)")
    eng = subprocess.run([CLI, "eval", "--model", model, "--data", str(d), "--backend", "cpu"],
                         capture_output=True, text=True, timeout=120)
    ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval", "--model", model,
                          "--data", str(d)], capture_output=True, text=True, timeout=120)
    assert eng.returncode == 2 and eng.stderr.splitlines()[-1] == "scalehp eval: " + want, eng.stderr
    assert ref.returncode == 2 and ref.stderr.splitlines()[-1] == "error: " + want, ref.stderr


def test_a_dataset_whose_json_begins_with_a_byte_order_mark_is_read_by_both_tools(tmp_path):
    """K.json and hands.json saved by an editor that writes a UTF-8 byte-order mark (Notepad):
    the engine's reader skips it, and ref.py eval refused the file ("malformed JSON (Unexpected
    UTF-8 BOM ...)"). Both now give the metrics of the same files without it."""
    from scalehp_ref.stickdata import write_dataset
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 4)
    plain, marked = tmp_path / "plain", tmp_path / "marked"
    write_dataset(str(plain), 3, seed=5, size=(96, 72))
    write_dataset(str(marked), 3, seed=5, size=(96, 72))
    for name in ("K.json", "hands.json"):
        (marked / name).write_bytes(b"\xef\xbb\xbf" + (plain / name).read_bytes())
    for cmd in ([CLI, "eval", "--model", model, "--backend", "cpu", "--json", "--data"],
                [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval", "--model", model, "--json",
                 "--data"]):
        runs = [subprocess.run(cmd + [str(d)], capture_output=True, text=True, timeout=120) for d in (plain, marked)]
        assert all(r.returncode == 0 for r in runs), (cmd[0], runs[1].stderr)
        assert json.loads(runs[0].stdout) == json.loads(runs[1].stdout), cmd[0]


def test_nan_infinity_and_overflow_in_a_datasets_json_are_refused_alike(tmp_path):
    """json.dump writes NaN and Infinity for floats that are not finite, which JSON has not:
    the engine said "invalid literal" and ref.py, whose json reads them, "holds a non-finite
    value"; 1e999, which Python reads as inf, likewise. Both tools now say the same line, with
    where the value is."""
    from scalehp_ref.stickdata import write_dataset
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 4)
    d = tmp_path / "d"
    write_dataset(str(d), 3, seed=5, size=(96, 72))
    K, hands = (d / "K.json").read_text(), (d / "hands.json").read_text()
    tail = " is not a JSON number (json.dump writes it for a float that is not finite)"
    i = next(i for i, h in enumerate(json.loads(hands)) if h)
    nan_hands = json.loads(hands)
    nan_hands[i][0]["xyz"][3][2] = float("nan")
    text = json.dumps(nan_hands, indent=1)
    at = text.index("NaN")
    where = f"line {text.count(chr(10), 0, at) + 1}, column {at - text.rfind(chr(10), 0, at)}"
    for name, content, want in (
            ("hands.json", text, f"hands.json: malformed JSON: NaN at {where}{tail}"),
            ("K.json", K.replace("1.0", "-Infinity", 1), None),
            ("K.json", K.replace("1.0", "1e999", 1), "K.json: malformed JSON: number overflow parsing '1e999'")):
        (d / "K.json").write_text(K)
        (d / "hands.json").write_text(hands)
        (d / name).write_text(content)
        if want is None:
            at = content.index("-Infinity")
            want = (f"K.json: malformed JSON: -Infinity at line {content.count(chr(10), 0, at) + 1}, column "
                    f"{at - content.rfind(chr(10), 0, at)}{tail}")
        eng = subprocess.run([CLI, "eval", "--model", model, "--data", str(d), "--backend", "cpu"],
                             capture_output=True, text=True, timeout=120)
        ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval", "--model",
                              model, "--data", str(d)], capture_output=True, text=True, timeout=120)
        assert eng.returncode == 2 and eng.stderr.splitlines()[-1] == f"scalehp eval: {d}/{want}", eng.stderr
        assert ref.returncode == 2 and ref.stderr.splitlines()[-1] == f"error: {d}/{want}", ref.stderr


@pytest.mark.parametrize("mode", [[], ["--oracle-boxes"], ["--oracle-boxes", "--gt-parts", "2d"],
                                  ["--gt-parts", "3d,scale"]])
def test_eval_of_the_bundled_model_matches_the_reference(tmp_path, mode):
    """`scalehp eval` against `ref.py eval` on twelve synthetic images (generator tools/synth,
    seed 4242, long edge 256) with the bundled model: the same hands found, the same metrics."""
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    from synth.dataset import write_dataset
    data = str(tmp_path / "d")
    write_dataset(data, 12, 4242, long_edge=256, progress=False)
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")
    ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval",
                          "--model", model, "--data", data, "--json", *mode],
                         capture_output=True, text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr
    got = subprocess.run([CLI, "eval", "--model", model, "--data", data, "--backend", "cpu", "--json",
                          *mode], capture_output=True, text=True, timeout=300)
    assert got.returncode == 0, got.stderr
    r, g = json.loads(ref.stdout), json.loads(got.stdout)
    assert set(r) == set(g), set(r) ^ set(g)  # the same JSON keys (ref.py lacked the PCK curves and counts)
    assert g["gt_hands"] > 5 and r["count"] == g["count"] == g["found_hands"] > 0
    for k in ("images", "gt_hands", "found_hands", "scale_count", "pck_thresholds_mm"):
        assert r[k] == g[k], (k, r[k], g[k])
    for k in ("auc_0_50mm", "r_auc_0_50mm", "pa_auc_0_50mm"):  # a joint may cross a threshold
        assert abs(r[k] - g[k]) < 2 / (21 * g["count"]), (k, r[k], g[k])
    # from the second threshold on: the first, 0 mm, counts the errors of exactly 0, which rounding
    # decides where a part is the ground truth's (--gt-parts 3d,scale: R errors of 0 or 1e-17 m)
    for k in ("pck_cs", "pck_r", "pck_pa"):
        assert len(r[k]) == len(g[k]) == 100, k
        assert max(abs(a - b) for a, b in zip(r[k][1:], g[k][1:])) < 2 / (21 * g["count"]), k
    for k in ("det_recall", "det_recall_small", "det_recall_medium", "det_recall_large"):
        assert r[k] == g[k], (k, r[k], g[k])  # a size class without hands: null in both
    # fp32 network outputs a few ulps apart, amplified by the solve's depth (a ratio of the 3D
    # to the 2D spread): a micrometre, or 1e-5 of the error, whichever is larger
    for k in ("cs_mpjpe_mm", "r_mpjpe_mm", "pa_mpjpe_mm", "root_l2_mm", "scale_l1_mm"):
        assert abs(r[k] - g[k]) < 1e-3 + 1e-5 * abs(r[k]), (k, r[k], g[k])
    assert abs(r["j2d_px"] - g["j2d_px"]) < 1e-3
    for k in ("degenerate_hands", "implausible_hands"):
        assert r[k] == g[k], (k, r[k], g[k])


def test_bad_data_directories_are_refused_alike_by_the_engine_and_the_reference():
    """--data that does not exist, is a file, or cannot be read (nor an image in it, nor one that
    is a FIFO): both tools say the same line, rather than "no K.json" (or a filesystem error) for
    the first three, or waiting for the FIFO's writer.
    The unreadable cases run as nobody where the tests run as root, who reads everything."""
    import shutil
    import stat
    import tempfile
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")
    root = tempfile.mkdtemp(prefix="scalehp_baddata_")  # not under pytest's root-only tmp_path
    data = os.path.join(root, "d")
    as_user = []
    if os.geteuid() == 0:
        as_user = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]
        try:  # nobody must reach the tools and the model (not so in a checkout in root's home)
            for check in ([CLI, "--version"], ["test", "-r", model], [sys.executable, "-c", "import torch"]):
                subprocess.run(as_user + check, capture_output=True, timeout=60, check=True)
        except (OSError, subprocess.CalledProcessError):
            pytest.skip("root, and nobody cannot run the tools")
    try:
        os.chmod(root, 0o755)
        os.makedirs(os.path.join(data, "rgb"))
        cv2.imwrite(os.path.join(data, "rgb", "00000000.jpg"), smooth(64, 48, 3))
        with open(os.path.join(data, "K.json"), "w") as f:
            json.dump([[[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]], f)
        with open(os.path.join(data, "hands.json"), "w") as f:
            json.dump([[]], f)
        env = dict(os.environ, HOME=root)

        def said(d):
            lines = []
            for cmd in ([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval", "--model",
                         model, "--data", d], [CLI, "eval", "--model", model, "--data", d, "--backend", "cpu"]):
                r = subprocess.run(as_user + cmd, capture_output=True, text=True, timeout=120, env=env)
                assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
                lines.append(r.stderr.strip().splitlines()[-1].split(": ", 1)[1])  # after "error: "/"scalehp eval: "
            assert lines[0] == lines[1], lines
            return lines[0]

        assert said(os.path.join(root, "none")) == os.path.join(root, "none") + ": no such directory"
        assert said(os.path.join(data, "K.json")).endswith("K.json: not a directory (a dataset is a folder)")
        os.chmod(data, 0)
        assert said(data) == data + ": cannot read the directory: Permission denied"
        os.chmod(data, 0o755)
        os.chmod(os.path.join(data, "rgb", "00000000.jpg"), 0)
        assert said(data).endswith("00000000.jpg: cannot open the image file: Permission denied")
        # an image that is a FIFO: both tools waited for a writer that never came
        os.remove(os.path.join(data, "rgb", "00000000.jpg"))
        os.mkfifo(os.path.join(data, "rgb", "00000000.jpg"))
        assert said(data).endswith("00000000.jpg: a FIFO, not an image file (a dataset's images are files)")
    finally:
        if os.path.isdir(data):
            os.chmod(data, stat.S_IRWXU)
        shutil.rmtree(root)


def test_a_missing_image_is_found_before_the_first_is_evaluated_by_both_tools(tmp_path):
    """An image missing at the end of a dataset was found when eval reached it: on FreiHAND's
    32560 images, after all those before it, their metrics lost. Both tools open every image
    first, and evaluate none."""
    from scalehp_ref.stickdata import write_dataset
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 4)
    d = tmp_path / "d"
    write_dataset(str(d), 4, seed=5, size=(96, 72))
    os.remove(d / "rgb" / "00000003.jpg")
    want = f"{d}/rgb/00000003.jpg: cannot open the image file: No such file or directory"
    for cmd, prefix in (([CLI, "eval", "--model", model, "--backend", "cpu"], "scalehp eval: "),
                        ([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval", "--model",
                          model], "error: ")):
        for limit in ([], ["--limit", "4"]):
            r = subprocess.run(cmd + ["--data", str(d)] + limit, capture_output=True, text=True, timeout=120)
            assert r.returncode == 2 and r.stderr == prefix + want + "\n", r.stderr  # no progress: none read
        r = subprocess.run(cmd + ["--data", str(d), "--limit", "3"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr  # an image past --limit is not read


def test_a_dataset_generate_py_was_stopped_writing_is_named_so_by_both_tools(tmp_path):
    """A generate.py run stopped midway leaves images and partial.jsonl, and no K.json: both
    tools said only "no K.json". They now say the generator was stopped, and how to finish.
    Here a file-size limit stops it, as a full disk would."""
    import resource
    data = tmp_path / "d"

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))

    r = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "synth", "generate.py"), "--out", str(data),
                        "--count", "50", "--seed", "1", "--size", "96", "--quiet"], capture_output=True, text=True,
                       timeout=120, preexec_fn=small_files)
    assert r.returncode != 0 and sorted(os.listdir(data)) == ["partial.jsonl", "rgb"], (r.returncode, r.stderr)
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")
    line = (f"{data}: no K.json: generate.py was stopped while it wrote this dataset (its partial.jsonl "
            "is there); the same generate.py command finishes it")
    for cmd in ([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval", "--model", model,
                 "--data", str(data)], [CLI, "eval", "--model", model, "--data", str(data), "--backend", "cpu"]):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].endswith(": " + line), r.stderr
    os.remove(data / "partial.jsonl")  # images alone: no K.json, and nothing more to say
    r = subprocess.run([CLI, "eval", "--model", model, "--data", str(data), "--backend", "cpu"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().endswith(f"{data}: no K.json"), r.stderr


def test_json_nested_too_deeply_is_refused_by_both_tools_not_a_traceback(tmp_path):
    """A dataset's K.json or hands.json, or a model file's header, nested a million levels deep:
    Python's JSON parser recurses, and `ref.py eval` and `ref.py infer` ended in a RecursionError
    traceback (exit 1). Both tools now refuse each file by name, exit 2 (the engine's parser does
    not recurse: it finds the wrong shape)."""
    deep = "[" * 1000000 + "]" * 1000000
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")
    ref = [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py")]
    for name in ("K.json", "hands.json"):
        data = tmp_path / name.split(".")[0]
        (data / "rgb").mkdir(parents=True)
        cv2.imwrite(str(data / "rgb" / "00000000.jpg"), smooth(64, 48, 3))
        (data / "K.json").write_text(json.dumps([[[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]]))
        (data / "hands.json").write_text("[[]]")
        (data / name).write_text(deep)
        for cmd in (ref + ["eval", "--model", model, "--data", str(data)],
                    [CLI, "eval", "--model", model, "--data", str(data), "--backend", "cpu"]):
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
            assert r.returncode == 2 and "Traceback" not in r.stderr, (cmd[1], r.stderr[-2000:])
            assert str(data / name) + ": " in r.stderr.strip().splitlines()[-1], (cmd[1], r.stderr[-2000:])
    header = ('{"__metadata__": ' * 200000 + "{}" + "}" * 200000).encode()
    header += b" " * (-len(header) % 8)
    bad_model = tmp_path / "deep.safetensors"
    bad_model.write_bytes(struct.pack("<Q", len(header)) + header)
    img = os.path.join(ROOT, "models", "samples", "one_hand.jpg")
    for cmd in (ref + ["infer", "--model", str(bad_model), "--image", img, "--K", "500,500,191.5,255.5"],
                [CLI, "infer", img, "--model", str(bad_model), "--K", "500,500,191.5,255.5", "--backend", "cpu"]):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (cmd[1], r.stderr[-2000:])
        assert str(bad_model) + ": " in r.stderr.strip().splitlines()[-1], (cmd[1], r.stderr[-2000:])


def test_broken_model_files_are_refused_alike_by_the_engine_and_the_reference(tmp_path):
    """Every way a model file can be broken that engine/model_file.cpp names: both tools exit 2
    with the same line (a JSON parser's own detail aside). Before, ref.py worded each its own
    way ("file too short for a header", "missing tensor 'X'", "data ends at ..."), so that a
    script or a reader comparing the two saw two faults where there was one."""
    src = open(os.path.join(ROOT, "tests", "data", "golden", "tiny", "model.safetensors"), "rb").read()
    (n,) = struct.unpack("<Q", src[:8])
    head, body = json.loads(src[8:8 + n]), src[8 + n:]
    first = sorted(k for k in head if k != "__metadata__")[0]
    floats = [k for k in sorted(head) if head[k].get("dtype") in ("F32", "F16")][0]

    def file(edit=None, data=body, text=None):
        """The header edited as JSON (edit), then as its text (text: old, new), and data."""
        h = json.loads(json.dumps(head))
        if edit:
            edit(h)
        t = json.dumps(h).encode()
        if text:
            t = t.replace(text[0].encode(), text[1].encode(), 1)
        t += b" " * (-len(t) % 8)
        return struct.pack("<Q", len(t)) + t + data

    def restored(name, dtype=None, raw=None):
        """The file with tensor `name` stored as `raw` bytes of `dtype`, or without it (its
        bytes too), every later offset moved to keep the data section end to end."""
        b, e = head[name]["data_offsets"]
        raw = raw if raw is not None else b""
        h = json.loads(json.dumps(head))
        if dtype is None:
            del h[name]
        else:
            h[name].update(dtype=dtype, data_offsets=[b, b + len(raw)])
        for k, v in h.items():
            if k not in ("__metadata__", name) and v["data_offsets"][0] >= e:
                v["data_offsets"] = [o + len(raw) - (e - b) for o in v["data_offsets"]]
        t = json.dumps(h).encode()
        t += b" " * (-len(t) % 8)
        return struct.pack("<Q", len(t)) + t + body[:b] + raw + body[e:]

    def nan_body():
        b = bytearray(body)
        at = head[floats]["data_offsets"][0] + (4 if head[floats]["dtype"] == "F32" else 2)
        b[at:at + 4 if head[floats]["dtype"] == "F32" else at + 2] = (
            struct.pack("<f", float("nan")) if head[floats]["dtype"] == "F32" else b"\x00\x7e")
        return bytes(b)

    def put(key, value):
        return lambda h: h[first].__setitem__(key, value)

    cases = {
        "empty": (b"", "not a model file: 0 bytes, shorter than the 8-byte header length (truncated or empty?)"),
        "long": (struct.pack("<Q", 1 << 40) + b"{}",
                 "corrupt or truncated model file: header length 1099511627776 does not fit a file of 10 bytes"),
        "array": (struct.pack("<Q", 8) + b"[1, 2]  " + body, "corrupt model file: the header is not a JSON object"),
        "meta": (file(lambda h: h.__setitem__("__metadata__", [1])), "__metadata__ is not a JSON object"),
        "metaval": (file(lambda h: h["__metadata__"].__setitem__("x", 3)), "metadata x is not a string"),
        "noformat": (file(lambda h: h["__metadata__"].pop("scalehp.format")), "metadata scalehp.format is missing"),
        "format": (file(lambda h: h["__metadata__"].__setitem__("scalehp.format", "2")),
                   "scalehp.format is '2', this engine reads format 1"),
        "noconfig": (file(lambda h: h["__metadata__"].pop("scalehp.config")), "metadata scalehp.config is missing"),
        "entry": (file(lambda h: h[first].pop("shape")),
                  f"tensor {first}: header entry needs dtype, shape and data_offsets [begin, end]"),
        "dtype": (file(put("dtype", "F8")), f"tensor {first} has dtype F8, expected one of F32, F16, BF16, I32, I64, BOOL"),
        "negative": (file(put("shape", [-1])), f"tensor {first}: shape holds a non-integer or negative size"),
        "absurd": (file(put("shape", [1 << 30, 1 << 30])), f"tensor {first}: shape is absurdly large"),
        "offsets": (file(put("data_offsets", [0, 1.5])), f"tensor {first}: data_offsets are not non-negative integers"),
        "outside": (file(put("data_offsets", [0, len(body) + 8])),
                    f"tensor {first}: data_offsets [0, {len(body) + 8}] lie outside the {len(body)}-byte data section "
                    "(truncated file?)"),
        "missing": (restored(first), f"tensor {first} is missing"),
        "tail": (file(data=body + bytes(5)), f"corrupt model file: 5 bytes after the last tensor's data "
                 f"({len(body)} of the {len(body) + 5}-byte data section) belong to no tensor"),
        "gap": (file(lambda h: [v.__setitem__("data_offsets", [o + 8 for o in v["data_offsets"]])
                                for k, v in h.items() if k != "__metadata__"], data=bytes(8) + body),
                f"corrupt model file: bytes 0 to 8 of the data section, before tensor {first}, belong to no tensor"),
        # Python's json reads NaN and Infinity: refused by name, in the engine's words too
        "nanjson": (file(lambda h: h[first].__setitem__("x", float("nan"))),
                    "corrupt model file: the header is not valid JSON (NaN is not JSON)"),
        "infconfig": (file(lambda h: h["__metadata__"].__setitem__("scalehp.config", json.dumps(
            dict(json.loads(h["__metadata__"]["scalehp.config"]), box_threshold=float("-inf"))))),
                      "scalehp.config is not valid JSON (-Infinity is not JSON)"),
        # a key given twice: both parsers kept the last; a byte-order mark: skipped by one
        "twice": (file(text=(f'"{first}": ', f'"{first}": {{}}, "{first}": ')),
                  f"corrupt model file: the header's '{first}' is given twice in one object"),
        "configtwice": (file(lambda h: h["__metadata__"].__setitem__("scalehp.config", h["__metadata__"][
            "scalehp.config"].replace('"hidden_dim": ', '"hidden_dim": 7, "hidden_dim": ', 1))),
                        "scalehp.config: 'hidden_dim' is given twice in one object"),
        "bom": (file(text=("{", "\ufeff{")),
                "corrupt model file: the header is not valid JSON (it begins with a UTF-8 byte-order mark)"),
        "configbom": (file(lambda h: h["__metadata__"].__setitem__("scalehp.config", "\ufeff" + h["__metadata__"][
            "scalehp.config"])), "scalehp.config is not valid JSON (it begins with a UTF-8 byte-order mark)"),
        "ids": (restored("text.position_ids", "F32", bytes(16)),
                "tensor text.position_ids has dtype F32, expected I64 or I32"),
        "mask": (restored("text.self_attention_mask", "BOOL", bytes(4) + bytes([1] * 12)),
                 "tensor text.self_attention_mask: row 0 allows no token (text token 0 would attend to nothing)"),
        "nan": (file(data=nan_body()), f"tensor {floats} holds a non-finite value at flat index 1"),
    }
    model_dtype = head[first]["dtype"]
    size = head[first]["data_offsets"][1] - head[first]["data_offsets"][0]
    cases["size"] = (file(put("shape", [3, 5, 7])), f"tensor {first}: {size} bytes for shape [3,5,7] of {model_dtype}, "
                     f"expected {3 * 5 * 7 * {'F32': 4, 'F16': 2, 'I64': 8, 'BOOL': 1}[model_dtype]}")
    img = os.path.join(ROOT, "tests", "data", "golden", "tiny", "image.png")
    for name, (data, want) in cases.items():
        path = str(tmp_path / f"{name}.safetensors")
        with open(path, "wb") as f:
            f.write(data)
        said = []
        for cmd in ([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model", path,
                     "--image", img, "--K", "129.8,129.8,58.5,37"],
                    [CLI, "infer", img, "--model", path, "--K", "129.8,129.8,58.5,37", "--backend", "cpu"]):
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
            assert r.returncode == 2, (name, cmd[1], r.stderr)
            said.append(r.stderr.strip().splitlines()[-1].split(": ", 1)[1])  # after "error: " or "scalehp infer: "
        assert said == [f"{path}: {want}"] * 2, (name, said)


def test_files_that_cannot_be_opened_are_named_alike_by_the_engine_and_the_reference(tmp_path):
    """A missing image or model, or a directory or a training checkpoint given as the model:
    `ref.py infer` said "[Errno 2] No such file or directory: 'm.safetensors'" where `scalehp
    infer` says "m.safetensors: cannot open the model file: No such file or directory". Both
    now say the engine's line (a directory as the image is a set of images to scalehp, so it
    is not compared), and both name a checkpoint as one.
    """
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")
    img = os.path.join(ROOT, "models", "samples", "one_hand.jpg")
    none = str(tmp_path / "none")
    ckpt = str(tmp_path / "last.pt")
    torch.save({"model": {}, "cfg": {}}, ckpt)  # what ref.py train checkpoints as, a zip
    for image, mdl, want in ((none + ".jpg", model, none + ".jpg: cannot open the image file: No such file or directory"),
                             (img, none + ".safetensors",
                              none + ".safetensors: cannot open the model file: No such file or directory"),
                             (img, str(tmp_path), str(tmp_path) + ": is a directory, not a model file"),
                             (img, ckpt, ckpt + ": a zip archive (a training checkpoint such as ref.py train's "
                              "last.pt?), not a model file: `ref.py export --checkpoint FILE --out "
                              "MODEL.safetensors` makes one from a checkpoint")):
        ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model",
                              mdl, "--image", image, "--K", "500,500,191.5,255.5"],
                             capture_output=True, text=True, timeout=120)
        eng = subprocess.run([CLI, "infer", image, "--model", mdl, "--K", "500,500,191.5,255.5", "--backend", "cpu"],
                             capture_output=True, text=True, timeout=120)
        assert ref.returncode == 2 and eng.returncode == 2, (ref.stderr, eng.stderr)
        said = [p.stderr.strip().splitlines()[-1].split(": ", 1)[1] for p in (ref, eng)]
        assert said == [want, want], said


def test_a_datasets_json_of_the_wrong_structure_is_refused_alike(tmp_path):
    """Valid JSON of the wrong structure in a dataset's files. ref.py converted what NumPy
    would ("330" and true as numbers), evaluated the poses of an xyz.json longer than its
    K.json, checked only the --limit first hands, ended in a traceback for an integer too
    large for a double (OverflowError) and for a hand whose joints coincide (SVD did not
    converge, where scalehp eval gave metrics), exited 1 for a K.json that is a directory,
    and worded many refusals its own way. Both tools now refuse each alike, in the engine's
    words, exit 2. A ground-truth box of 1e300 px, measured by both (its IoU NaN in the engine:
    a miss), and a 2D joint of 1e30 px (a 2D error of 1e27 px) are refused by both now, as
    is an object that gives a key twice."""
    from scalehp_ref.stickdata import write_dataset
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 4)
    d = tmp_path / "d"
    write_dataset(str(d), 4, seed=5, size=(96, 72))
    files = {n: (d / n).read_text() for n in ("K.json", "hands.json", "xyz.json")}

    def edited(name, edit):
        doc = json.loads(files[name])
        edit(doc)
        return name, json.dumps(doc)

    def same_point(doc):
        doc[1][0]["xyz"] = [[0.0, 0.0, 0.5]] * 21

    big = "1" + "0" * 400
    cases = [  # (files changed, what both say after the dataset's path; None: both evaluate it)
        ([edited("K.json", lambda k: k[0][0].__setitem__(0, str(k[0][0][0])))],
         "K.json: [0][0][0]: expected a number, got string"),
        ([edited("K.json", lambda k: k[2][2].__setitem__(2, True))], "K.json: [2][2][2]: expected a number, got boolean"),
        ([edited("K.json", lambda k: k.__setitem__(1, [k[1]]))], "K.json: [1]: expected 3 rows of 3 numbers, got 1"),
        ([("K.json", "{\"K\": " + files["K.json"] + "}")], "K.json: expected a list, got object"),
        ([("K.json", files["K.json"].replace("1.0]]", big + "]]", 1))],
         f"K.json: malformed JSON: number overflow parsing '{big}'"),
        ([edited("hands.json", lambda h: h.__setitem__(2, None))], "hands.json: [2]: expected a list of hands"),
        ([edited("hands.json", lambda h: h[1][0]["xyz"].pop())],
         "hands.json: [1][0].xyz: expected 21 rows of 3 numbers, got 20"),
        ([edited("hands.json", lambda h: h[0][0]["box"].__setitem__(3, "9"))],
         "hands.json: [0][0].box[3]: expected a number, got string"),
        # a key given twice: both parsers kept the last value without a word
        ([("hands.json", files["hands.json"].replace('"uv": ', '"uv": [], "uv": ', 1))],
         "hands.json: 'uv' is given twice in one object"),
        ([edited("hands.json", same_point)],
         "hands.json: [1][0].xyz: a hand whose IMR bones average 0 m is no hand: its joints all but coincide"),
        ([edited("hands.json", lambda h: h[0][0]["box"].__init__([-1e300, -1e300, 1e300, 1e300]))],
         "hands.json: [0][0].box[0]: -1e+300 px is beyond any image (a pixel coordinate is within 1e+07 of 0)"),
        ([edited("hands.json", lambda h: h[1][0]["uv"][3].__setitem__(1, 1e30))],
         "hands.json: [1][0].uv[3][1]: 1e+30 px is beyond any image (a pixel coordinate is within 1e+07 of 0)"),
        # an inverted, an empty and an off-image box: each made its hand a miss without a word
        ([edited("hands.json", lambda h: h[2][0]["box"].__init__([50, 10, 40, 20]))],
         "hands.json: [2][0].box: must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0 (a hand covers pixels)"),
        ([edited("hands.json", lambda h: h[1][0]["box"].__init__([10, 10, 30, 10]))],
         "hands.json: [1][0].box: must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0 (a hand covers pixels)"),
        ([edited("hands.json", lambda h: h[3][0]["box"].__init__([95.5, 10, 120, 20]))],
         "hands.json: [3][0].box: lies wholly outside its 96x72 image"),
        ([("hands.json", None), edited("xyz.json", lambda x: x.append(x[0]))], "xyz.json: 5 poses but 4 intrinsics"),
        ([("hands.json", None), edited("xyz.json", lambda x: x[3][7].__setitem__(1, "0.1"))],
         "xyz.json: [3][7][1]: expected a number, got string"),
        ([("hands.json", None), edited("xyz.json", lambda x: x.__setitem__(2, None))],
         "xyz.json: [2]: null, an image without a hand: this list holds one hand per sample (a synthetic "
         "dataset's xyz.json has null where its hands.json has no hand, and eval --data DIR reads hands.json)"),
    ]
    ref_py = [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval", "--model", model]
    for changes, want in cases:
        for name, text in files.items():
            (d / name).write_text(text)
        for name, text in changes:
            if text is None:
                (d / name).unlink()
            else:
                (d / name).write_text(text)
        eng = subprocess.run([CLI, "eval", "--model", model, "--backend", "cpu", "--data", str(d)],
                             capture_output=True, text=True, timeout=120)
        ref = subprocess.run(ref_py + ["--data", str(d)], capture_output=True, text=True, timeout=120)
        if want is None:
            assert eng.returncode == 0 and ref.returncode == 0, (eng.stderr, ref.stderr)
            assert "Warning" not in ref.stderr, ref.stderr
            continue
        assert eng.returncode == 2 and eng.stderr.splitlines()[-1] == f"scalehp eval: {d}/{want}", (want, eng.stderr)
        assert ref.returncode == 2 and ref.stderr.splitlines()[-1] == f"error: {d}/{want}", (want, ref.stderr)
    # Every entry is checked, not only the first --limit ones; a K.json that is a folder is bad input.
    for name, text in files.items():
        (d / name).write_text(text)
    (d / "hands.json").write_text(json.dumps(json.loads(files["hands.json"])[:3] + [[{"xyz": 1}]]))
    want = "hands.json: [3][0]: missing 'uv'"
    for cmd, prefix in (([CLI, "eval", "--model", model, "--backend", "cpu"], "scalehp eval: "), (ref_py, "error: ")):
        r = subprocess.run(cmd + ["--data", str(d), "--limit", "2"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and r.stderr.splitlines()[-1] == f"{prefix}{d}/{want}", r.stderr
    (d / "K.json").unlink()
    (d / "K.json").mkdir()
    for cmd, prefix in (([CLI, "eval", "--model", model, "--backend", "cpu"], "scalehp eval: "), (ref_py, "error: ")):
        r = subprocess.run(cmd + ["--data", str(d)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and r.stderr.splitlines()[-1] == f"{prefix}{d}/K.json: is a directory, expected a JSON file", r.stderr


def test_a_bad_K_in_a_dataset_is_refused_alike_on_reading_it(tmp_path):
    """A dataset's K.json with a negative focal length or a skewed matrix at [1]: scalehp eval
    refused it as it read the file, ref.py eval only on reaching that image (after running the
    images before it), in other words, and it took the skewed one."""
    data = tmp_path / "d"
    os.makedirs(data / "rgb")
    good = [[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]
    for i in range(2):
        cv2.imwrite(str(data / "rgb" / f"{i:08d}.jpg"), smooth(64, 48, i))
    (data / "hands.json").write_text("[[], []]")
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")
    for bad, want in (([[-5.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]],
                       "[1]: focal lengths must be positive (fx = -5.000000, fy = 100.000000)"),
                      ([[100.0, 3, 31.5], [0, 100.0, 23.5], [0, 0, 1]],
                       "[1]: expected a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew, last row 0 0 1)")):
        (data / "K.json").write_text(json.dumps([good, bad]))
        ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval", "--model",
                              model, "--data", str(data)], capture_output=True, text=True, timeout=120)
        eng = subprocess.run([CLI, "eval", "--model", model, "--data", str(data), "--backend", "cpu"],
                             capture_output=True, text=True, timeout=120)
        assert ref.returncode == 2 and eng.returncode == 2, (ref.stderr, eng.stderr)
        said = [p.stderr.strip().splitlines()[-1].split(": ", 1)[1] for p in (ref, eng)]
        assert said == [str(data / "K.json") + ": " + want] * 2, said
        assert "eval  [" not in ref.stderr, ref.stderr  # refused before the first image


def test_a_freihand_download_is_evaluated_from_its_split_folder(tmp_path):
    """FreiHAND_pub_v2 keeps evaluation_K.json and evaluation_xyz.json beside evaluation/rgb:
    `--data ROOT/evaluation` finds them in both tools, with the same metrics as the same
    images and annotations in one folder; `--data ROOT` is refused naming the folders."""
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    from synth.dataset import write_dataset
    flat = tmp_path / "flat"
    write_dataset(str(flat), 6, 4343, long_edge=256, progress=False)
    os.remove(flat / "hands.json")  # FreiHAND has K and xyz only
    root = tmp_path / "FreiHAND_pub_v2"
    for split in ("training", "evaluation"):
        os.makedirs(root / split)
        os.symlink(flat / "rgb", root / split / "rgb")
        for what in ("K", "xyz"):
            os.symlink(flat / f"{what}.json", root / f"{split}_{what}.json")
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")

    def both(data, cwd=None):
        ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval",
                              "--model", model, "--data", str(data), "--json"],
                             capture_output=True, text=True, timeout=300, cwd=cwd)
        got = subprocess.run([CLI, "eval", "--model", model, "--data", str(data), "--backend", "cpu", "--json"],
                             capture_output=True, text=True, timeout=300, cwd=cwd)
        return ref, got

    ref, got = both(root / "evaluation")
    assert ref.returncode == 0, ref.stderr
    assert got.returncode == 0, got.stderr
    r, g = json.loads(ref.stdout), json.loads(got.stdout)
    assert r["count"] == g["count"] and g["gt_hands"] == 6
    assert abs(r["cs_mpjpe_mm"] - g["cs_mpjpe_mm"]) < 1e-3
    _, flat_got = both(flat)
    assert json.loads(flat_got.stdout) == g
    # from inside the split folder: "--data ." had no folder name to find its files by
    for data in (".", "./", "../evaluation/."):
        ref, got = both(data, cwd=root / "evaluation")
        assert ref.returncode == 0 and got.returncode == 0, (data, ref.stderr, got.stderr)
        assert json.loads(got.stdout) == g and json.loads(ref.stdout) == r, data
    ref, got = both(root)
    want = (f"{root}: a FreiHAND download, whose images are in evaluation/rgb and training/rgb: pass "
            f"{root / 'evaluation'} or {root / 'training'}")
    assert ref.returncode == 2 and want in ref.stderr, ref.stderr
    assert got.returncode == 2 and want in got.stderr, got.stderr


def test_K_size_scales_K_alike_in_the_engine_and_the_reference(tmp_path):
    """--K-size W,H: K of a 600x400 calibration, a 300x200 image. `ref.py infer` and `scalehp
    infer` scale it by one rule (the hands of K halved by the pixel-centre convention), and
    both refuse an image of another aspect with one message."""
    from scalehp_ref.preprocess import resize_K
    mpath = str(tmp_path / "m.safetensors")
    model = random_model(mpath, "bidirectional", 31)
    ipath = str(tmp_path / "i.png")
    rgb = image(ipath, 300, 200, 31)
    K_full = [[660.0, 0, 299.5], [0, 655.0, 201.0], [0, 0, 1]]
    want = model.predict(rgb, resize_K(K_full, 0.5, 0.5).tolist())
    K_arg = "660,655,299.5,201"

    def ref_infer(size):
        return subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model",
                               mpath, "--image", ipath, "--K", K_arg, "--K-size", size],
                              capture_output=True, text=True, timeout=120)

    def engine_infer(size, *extra):
        return subprocess.run([CLI, "infer", ipath, "--model", mpath, "--K", K_arg, "--K-size", size,
                               "--backend", "cpu", *extra], capture_output=True, text=True, timeout=120)

    ref, eng = ref_infer("600,400"), engine_infer("600x400", "--json")
    assert ref.returncode == 0, ref.stderr
    assert eng.returncode == 0, eng.stderr
    assert "K scaled from 600x400 to 300x200" in ref.stderr and "K scaled from 600x400 to 300x200" in eng.stderr
    for got in (json.loads(ref.stdout)["hands"], json.loads(eng.stdout)["hands"]):
        assert len(got) == len(want) == 3
        for g, w in zip(got, want):
            np.testing.assert_allclose(g["joints_2d"], w["joints_2d"], atol=1e-3)
            if not w["degenerate"]:
                np.testing.assert_allclose(g["root_cam"], w["root_cam"], atol=1e-5)
    for size in ("600,300", "400,600"):
        ref, eng = ref_infer(size), engine_infer(size)
        assert ref.returncode == 2 and eng.returncode == 2, (ref.stderr, eng.stderr)
        msg = "not a scaled copy (cropped, or turned by its EXIF orientation?), so K cannot be scaled to it"
        assert msg in ref.stderr and msg in eng.stderr, (ref.stderr, eng.stderr)
        assert "Traceback" not in ref.stderr
    for bad in ("600", "0,400", "600,-4", "a,b", "600,400,3"):
        ref = ref_infer(bad)
        assert ref.returncode == 2 and "--K-size must be W,H" in ref.stderr, (bad, ref.stderr)


def test_arrays_the_engine_would_refuse_are_refused_by_the_reference(tmp_path):
    """ScaleHP.predict takes an array: one that is not uint8 [H, W, 3] was read as if it were
    (a float image as near black, a 16-bit one wrapped), or failed deep inside with numpy's
    broadcasting error. Each is refused by name first, as the engine refuses an RgbImage that
    is empty or too large, with the engine's messages where both have the case."""
    from scalehp_ref.preprocess import check_rgb
    model = random_model(str(tmp_path / "m.safetensors"), "bidirectional", 5)
    K = [[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]
    cases = [
        (np.zeros((48, 64), np.uint8), "image: an RGB image is [H, W, 3], got shape [48, 64]"),
        (np.zeros((48, 64, 4), np.uint8), "image: an RGB image is [H, W, 3], got shape [48, 64, 4]"),
        (np.full((48, 64, 3), 0.5, np.float32), "image: an RGB image holds uint8 samples, got float32"),
        (np.full((48, 64, 3), 30000, np.uint16), "image: an RGB image holds uint8 samples, got uint16"),
        ([[1, 2, 3]], "image: an RGB image is a numpy array [H, W, 3], got list"),
        (np.zeros((0, 0, 3), np.uint8), "image: an empty image (0x0)"),
        (np.zeros((48, 0, 3), np.uint8), "image: an empty image (0x48)"),
        (np.broadcast_to(np.uint8(7), (10001, 10000, 3)),  # no memory behind it
         "image: 10000x10001 pixels is more than the 100000000 the engine accepts (downscale it first)"),
    ]
    for rgb, want in cases:
        for call in (lambda: check_rgb(rgb), lambda: model.predict(rgb, K)):
            with pytest.raises(ValueError) as e:
                call()
            assert str(e.value).startswith(want), (str(e.value), want)
    assert len(model.predict(np.full((48, 64, 3), 100, np.uint8), K)) == 3  # and a good one runs


def test_K_on_the_command_line_is_read_alike_by_both_tools(tmp_path):
    """--K's numbers (and --K-size's), one grammar in both tools (decimals, spaces around them, inf/nan refused
    as not finite): Python's float took "1_000", full-width digits and trailing spaces, which
    scalehp refused, and scalehp's strtod took hex ("0x258"), which ref.py refused; their
    messages were worded apart too. Each string is now taken by both or refused by both in
    the same words."""
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 8)
    image = os.path.join(ROOT, "models", "samples", "two_hands.jpg")
    taken = ["600,600,256,205", "600, 600, 256, 205", "600 ,600 ,256\t,205 ", "+600,6e2,256.,.205e3"]
    refused = {"1_000,600,256,205": "fx,fy,cx,cy (four numbers)", "0x258,600,256,205": "fx,fy,cx,cy (four numbers)",
               "\uff16\uff10\uff10,600,256,205": "fx,fy,cx,cy (four numbers)", "600,600,256,205,": "fx,fy,cx,cy (four numbers)",
               "600,600,256": "fx,fy,cx,cy (four numbers)", "600,,256,205": "fx,fy,cx,cy (four numbers)",
               "1e999,600,256,205": "finite numbers", "nan,600,256,205": "finite numbers"}
    for K in taken + list(refused):
        eng = subprocess.run([CLI, "infer", image, "--model", model, "--K", K, "--backend", "cpu", "--json"],
                             capture_output=True, text=True, timeout=120)
        ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model",
                              model, "--image", image, "--K", K], capture_output=True, text=True, timeout=120)
        if K in taken:
            assert eng.returncode == 0 and ref.returncode == 0, (K, eng.stderr, ref.stderr)
            continue
        want = ("--K must be fx,fy,cx,cy (four numbers), got '" if "four" in refused[K] else
                "--K must hold finite numbers, got '") + K + "'"
        assert eng.returncode == 2 and eng.stderr.splitlines()[-1] == "scalehp infer: " + want, (K, eng.stderr)
        assert ref.returncode == 2 and ref.stderr.splitlines()[-1] == "error: " + want, (K, ref.stderr)
    # The value after '=' (argparse's form, which scalehp refused as an unknown option): the
    # same answer as the value in the next word, or the same words.
    for K in (taken[0], "1e999,600,256,205"):
        runs = [subprocess.run(cmd, capture_output=True, text=True, timeout=120) for cmd in (
            [CLI, "infer", image, "--model", model, "--K", K, "--backend", "cpu", "--json"],
            [CLI, "infer", image, "--model", model, f"--K={K}", "--backend=cpu", "--json"],
            [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model", model,
             "--image", image, f"--K={K}"])]
        want = [0, 0, 0] if K in taken else [2, 2, 2]  # parenthesised: `== a if c else b` asserted b
        assert [r.returncode for r in runs] == want, (K, [r.stderr for r in runs])
        assert runs[0].stdout == runs[1].stdout and runs[0].stderr == runs[1].stderr, K
        if K not in taken:
            assert runs[1].stderr.splitlines()[-1][len("scalehp infer: "):] == \
                runs[2].stderr.splitlines()[-1][len("error: "):], K
    # --K-size's whole numbers likewise: scalehp's strtol took "+1024", ref.py's isdigit "²"
    # (then int() failed on it) and other scripts' digits
    for size in ["1024,820", " 1024 , 820 ", "1024x820", "+1024,820", "1_024,820", "\u0661\u0660\u0662\u0664,820",
                 "1024,820\u00b2", "1024,", "0,820", "1024.0,820", "1048576,819200"]:
        args = ["--K", "1200,1200,511.5,409.5", "--K-size", size]
        eng = subprocess.run([CLI, "infer", image, "--model", model, *args, "--backend", "cpu", "--json"],
                             capture_output=True, text=True, timeout=120)
        ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model",
                              model, "--image", image, *args], capture_output=True, text=True, timeout=120)
        if size in ("1024,820", " 1024 , 820 ", "1024x820"):
            assert eng.returncode == 0 and ref.returncode == 0, (size, eng.stderr, ref.stderr)
            continue
        want = f"--K-size must be W,H (two whole numbers of pixels, 1 to 1000000), got '{size}'"
        assert eng.returncode == 2 and eng.stderr.splitlines()[-1] == "scalehp infer: " + want, (size, eng.stderr)
        assert ref.returncode == 2 and ref.stderr.splitlines()[-1] == "error: " + want, (size, ref.stderr)


def test_a_degenerate_hand_is_written_alike_by_both_tools():
    """The bundled model on a sample at the widest view K allows (fx = 0.05 long edges) solves one
    hand behind the camera (SPEC 6: degenerate). scalehp infer wrote its root_cam and joints_cam
    null, ref.py infer zeros (some -0.0); both write null now. The table said "no unique
    solve", which the solve had: it says why there is no pose."""
    image = os.path.join(ROOT, "models", "samples", "two_hands.jpg")
    K = "25.6,25.6,256,205"
    eng = subprocess.run([CLI, "infer", image, "--K", K, "--backend", "cpu", "--json"],
                         capture_output=True, text=True, timeout=120)
    ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model",
                          os.path.join(ROOT, "models", "scalehp-small.safetensors"), "--image", image, "--K", K],
                         capture_output=True, text=True, timeout=300)
    assert eng.returncode == 0 and ref.returncode == 0, (eng.stderr, ref.stderr)
    got, want = json.loads(eng.stdout), json.loads(ref.stdout)
    # the image's own keys: ref.py infer wrote "hands" alone
    assert {k: v for k, v in got.items() if k != "hands"} == {k: v for k, v in want.items() if k != "hands"} == \
        {"image": image, "width": 512, "height": 410}, (sorted(got), sorted(want))
    got, want = got["hands"], want["hands"]
    assert [h["degenerate"] for h in got] == [h["degenerate"] for h in want] and any(h["degenerate"] for h in got)
    for g, r in zip(got, want):
        assert set(g) == set(r), (sorted(g), sorted(r))
        if g["degenerate"]:
            assert g["root_cam"] is None and g["joints_cam"] is None and r["root_cam"] is None \
                and r["joints_cam"] is None, (g["root_cam"], r["root_cam"])
        else:
            np.testing.assert_allclose(g["joints_cam"], r["joints_cam"], atol=1e-5)
    table = subprocess.run([CLI, "infer", image, "--K", K, "--backend", "cpu"], capture_output=True, text=True,
                           timeout=120)
    assert "metric pose: degenerate (the solve puts it behind the camera, t_z <= 0)" in table.stdout, table.stdout


def test_a_count_on_the_command_line_is_read_alike_by_both_tools(tmp_path):
    """eval's --limit, one grammar in both tools: [+-] ASCII digits with spaces or tabs
    around them, at most 10^15. scalehp read a count as a number, so it took "5.0" and
    "1e1", which ref.py refused, and the two worded a bad count apart ("expected an
    integer" against "needs a whole number"). A taken count reaches the --data check."""
    data = str(tmp_path / "none")
    taken = ["5", " 5\t", "+5", "007", "1000000000000000"]
    refused = {s: ">= 1" for s in ["5.0", "1e1", "0", "-1", "1_000", "\uff15", "x", "", "5 5",
                                   "-99999999999999999999"]}
    refused.update({s: "<= 1000000000000000" for s in ["1000000000000001", "99999999999999999999"]})
    model = os.path.join(ROOT, "tests", "data", "golden", "tiny", "model.safetensors")
    for count in taken + list(refused):
        eng = subprocess.run([CLI, "eval", "--data", data, "--model", model, "--limit", count],
                             capture_output=True, text=True, timeout=120)
        ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "eval", "--model",
                              model, "--data", data, "--limit", count], capture_output=True, text=True, timeout=120)
        assert eng.returncode == 2 and ref.returncode == 2, (count, eng.stderr, ref.stderr)
        if count in taken:
            assert eng.stderr.splitlines()[-1] == f"scalehp eval: {data}: no such directory", (count, eng.stderr)
            assert ref.stderr.splitlines()[-1].endswith(f"{data}: no such directory"), (count, ref.stderr)
            continue
        want = (f"--limit needs a whole number {refused[count]}, got '{count}'" if count else
                "--limit needs a value, got an empty one")  # every option's, in both tools
        assert eng.stderr.splitlines()[-1] == "scalehp eval: " + want, (count, eng.stderr)
        assert ref.stderr.splitlines()[-1] == "ref.py eval: error: argument " + want.replace(" needs", ": needs"), \
            (count, ref.stderr)

def run_on_a_terminal(args):
    """`args` run with a pseudo-terminal as standard input: what a command typed without a pipe
    reads. A command that waits on it is stopped after 30 s (TimeoutExpired)."""
    import pty
    leader, follower = pty.openpty()
    try:
        return subprocess.run(args, stdin=follower, capture_output=True, text=True, timeout=30)
    finally:
        os.close(leader)
        os.close(follower)

def test_standard_input_that_is_a_terminal_is_refused_by_both_tools(tmp_path):
    """`infer -` typed without a pipe waited for an image to be typed into the terminal, in both
    tools (and scalehp first read its first bytes to tell a video). Both now refuse it in the
    same words at once; a pipe is read as before."""
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 8)
    image = os.path.join(ROOT, "models", "samples", "two_hands.jpg")
    want = "-: standard input is a terminal: pipe the image into it, or name its file"
    commands = {"scalehp infer: ": [CLI, "infer", "-", "--model", model, "--K", "600,600,256,205",
                                    "--backend", "cpu", "--json"],
                "error: ": [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer",
                            "--model", model, "--image", "-", "--K", "600,600,256,205"]}
    for prefix, args in commands.items():
        r = run_on_a_terminal(args)
        assert r.returncode == 2 and r.stderr.splitlines()[-1] == prefix + want, (args[0], r.stderr)
        with open(image, "rb") as f:
            piped = subprocess.run(args, stdin=f, capture_output=True, text=True, timeout=120)
        assert piped.returncode == 0 and "hands" in piped.stdout, (args[0], piped.stderr)

def test_a_model_comes_through_standard_input_in_both_tools(tmp_path):
    """`--model -` was "-: cannot open the model file" in both tools, where the README said a
    model could come through a pipe. It now reads standard input, is refused on a terminal,
    and cannot share it with the image."""
    model = str(tmp_path / "m.safetensors")
    random_model(model, "bidirectional", 8)
    image = os.path.join(ROOT, "models", "samples", "two_hands.jpg")
    K = ["--K", "600,600,256,205"]
    eng = lambda m, img: [CLI, "infer", img, "--model", m, *K, "--backend", "cpu", "--json"]
    ref = lambda m, img: [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model", m,
                          "--image", img, *K]
    for tool, prefix, both in ((eng, "scalehp infer: ", "IMAGE -"), (ref, "error: ", "--image -")):
        named = subprocess.run(tool(model, image), capture_output=True, text=True, timeout=120)
        with open(model, "rb") as f:
            piped = subprocess.run(tool("-", image), stdin=f, capture_output=True, text=True, timeout=120)
        assert named.returncode == 0 and piped.returncode == 0, (named.stderr, piped.stderr)
        assert json.loads(piped.stdout) == json.loads(named.stdout)
        tty = run_on_a_terminal(tool("-", image))
        assert tty.returncode == 2 and tty.stderr.splitlines()[-1] == prefix + (
            "--model -: standard input is a terminal: pipe the model into it, or name its file"), tty.stderr
        with open(image, "rb") as f:
            twice = subprocess.run(tool("-", "-"), stdin=f, capture_output=True, text=True, timeout=120)
        assert twice.returncode == 2 and twice.stderr.splitlines()[-1] == prefix + both + (
            " and --model - would both read standard input: name one's file"), twice.stderr

def test_an_image_comes_through_standard_input_in_every_command_that_takes_one(tmp_path):
    """`--image -` was a file named "-" to scalehp parity and bench and to ref.py golden, where
    infer read standard input. Each now reads it, refuses a terminal in the same words, and
    does not share it with --model -."""
    model = os.path.join(ROOT, "tests", "data", "golden", "tiny", "model.safetensors")
    image = os.path.join(ROOT, "models", "samples", "two_hands.jpg")
    ref = [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py")]
    commands = {"scalehp parity: ": [CLI, "parity", "--model", model, "--image", "-"],
                "scalehp bench: ": [CLI, "bench", "--model", model, "--image", "-", "--backends", "cpu", "--reps", "1"],
                "error: ": ref + ["golden", "--model", model, "--image", "-", "--out", str(tmp_path / "piped")]}
    for prefix, args in commands.items():
        with open(image, "rb") as f:
            piped = subprocess.run(args, stdin=f, capture_output=True, text=True, timeout=300)
        assert piped.returncode == 0, (args[:2], piped.stderr)
        tty = run_on_a_terminal(args)
        assert tty.returncode == 2 and tty.stderr.splitlines()[-1] == prefix + (
            "--image -: standard input is a terminal: pipe the image into it, or name its file"), tty.stderr
        both = [a if a != model else "-" for a in args]
        with open(image, "rb") as f:
            twice = subprocess.run(both, stdin=f, capture_output=True, text=True, timeout=120)
        assert twice.returncode == 2 and twice.stderr.splitlines()[-1] == prefix + (
            "--image - and --model - would both read standard input: name one's file"), twice.stderr
    # the golden files of the piped image are those of the named one
    named = subprocess.run(ref + ["golden", "--model", model, "--image", image, "--out", str(tmp_path / "named")],
                           capture_output=True, text=True, timeout=300)
    assert named.returncode == 0, named.stderr
    for name in sorted(os.listdir(tmp_path / "named")):
        if name.endswith(".npy"):
            assert np.array_equal(np.load(tmp_path / "named" / name), np.load(tmp_path / "piped" / name)), name

def test_intrinsics_are_checked_by_predict_as_the_engine_checks_them(tmp_path):
    """ScaleHP.predict took any K: a NaN or negative focal length, a 2x2 or flat list, None.
    It now checks K as Engine::run does, with the engine's messages, and `scalehp infer` says
    the same of the same K."""
    model = random_model(str(tmp_path / "m.safetensors"), "bidirectional", 6)
    ipath = str(tmp_path / "i.png")
    rgb = image(ipath, 64, 48, 6)
    good = [[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]
    shaped = "intrinsics: K must be a 3x3 matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got "
    for K, want in [([100.0, 100.0, 31.5, 23.5], shaped + "shape [4]"), ([[1, 2], [3, 4]], shaped + "shape [2, 2]"),
                    (None, shaped + "a NoneType"), ("100,100,31.5,23.5", shaped + "a str")]:
        with pytest.raises(ValueError) as e:
            model.predict(rgb, K)
        assert str(e.value) == want
    for fx, fy, cx, cy in [(-100, 100, 31.5, 23.5), (100, 100, 500, 23.5), (100, 900, 31.5, 23.5)]:
        K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        with pytest.raises(ValueError) as e:
            model.predict(rgb, K)
        out = subprocess.run([CLI, "infer", ipath, "--model", str(tmp_path / "m.safetensors"), "--K",
                              f"{fx},{fy},{cx},{cy}", "--backend", "cpu"], capture_output=True, text=True, timeout=120)
        assert out.returncode == 2
        assert str(e.value).startswith("intrinsics: ")
        assert str(e.value)[len("intrinsics: "):] in out.stderr, (str(e.value), out.stderr)
        # and ref.py infer's line is the engine's, image and option named alike
        ref = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model",
                              str(tmp_path / "m.safetensors"), "--image", ipath, "--K", f"{fx},{fy},{cx},{cy}"],
                             capture_output=True, text=True, timeout=120)
        said = [ln for ln in out.stderr.splitlines() if ln.startswith("error: ")]
        assert ref.returncode == 2 and ref.stderr.splitlines() == said, (ref.stderr, out.stderr)
    with pytest.raises(ValueError, match="intrinsics: intrinsics must be finite numbers"):
        model.predict(rgb, [[float("nan"), 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    assert len(model.predict(rgb, good)) == 3
    assert len(model.predict(rgb, np.array(good))) == 3
