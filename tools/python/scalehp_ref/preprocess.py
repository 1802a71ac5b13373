"""Preprocessing of SPEC section 2."""
import math
import os
import re
import struct
import sys
import tempfile

import cv2
import numpy as np
import torch

from .files import read_file_bytes

MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def _tiff_entry(t, tag):
    """(u16, u32, offset) of the entry for `tag` in the first image directory of the TIFF-format
    block `t` (a TIFF file, or a JPEG's or PNG's EXIF block), u16/u32 reading the block's byte
    order; None where the block is malformed or has no such entry. engine/image.cpp's TiffBlock."""
    if len(t) < 8 or t[:2] not in (b"II", b"MM"):
        return None
    e = "<" if t[:2] == b"II" else ">"
    u16 = lambda i: struct.unpack_from(e + "H", t, i)[0]  # noqa: E731
    u32 = lambda i: struct.unpack_from(e + "I", t, i)[0]  # noqa: E731
    if u16(2) != 42:
        return None
    ifd = u32(4)
    if ifd > len(t) - 2:
        return None
    for k in range(u16(ifd)):
        i = ifd + 2 + 12 * k  # tag, type, count, value
        if i + 12 > len(t):
            break
        if u16(i) == tag:
            return u16, u32, i
    return None


def _tiff_orientation(t):
    """The orientation tag (0x0112) of a TIFF-format EXIF block's first directory: 1-8, or 1."""
    found = _tiff_entry(t, 0x0112)
    if found is None:
        return 1
    u16, u32, i = found
    v = u16(i + 8) if u16(i + 2) == 3 and u32(i + 4) == 1 else 1  # one SHORT
    return v if 1 <= v <= 8 else 1


def _jpeg_segments(data):
    """(marker, at, length) of each segment of a JPEG's header, after its SOI and up to its scan,
    while the header is well formed: engine/image.cpp's for_each_jpeg_segment."""
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return
        m = data[i + 1]
        if m == 0xFF:  # fill byte
            i += 1
            continue
        if m in (0xDA, 0xD9):  # the scan or the end
            return
        n = (data[i + 2] << 8) | data[i + 3]
        if n < 2 or i + 2 + n > len(data):
            return
        yield m, i, n
        i += 2 + n


def _jpeg_has_end_marker(data):
    """Whether a JPEG has its EOI marker: in its last 4 KiB, or else where a walk as libjpeg reads
    it finds one (segment by segment, each scan's entropy-coded data skipped to the next marker
    that is not a stuffed 0xff00 or an RSTn, stray bytes skipped to the next 0xff); bytes after
    the EOI (a motion photo's video) are not the image's. engine/image.cpp's jpeg_has_end_marker."""
    if b"\xff\xd9" in data[-4096:]:
        return True
    size = len(data)

    def next_ff(start):
        found = data.find(b"\xff", start)
        return size if found < 0 else found

    i = 2
    while i + 2 <= size:
        if data[i] != 0xFF:
            i = next_ff(i)
            continue
        m = data[i + 1]
        if m == 0xD9:
            return True
        if m in (0xFF, 0x00):  # a fill byte; a stuffed zero out of place
            i += 1
            continue
        if m == 0x01 or 0xD0 <= m <= 0xD8:  # TEM, RSTn, SOI: no length
            i += 2
            continue
        if i + 4 > size:
            return False
        n = (data[i + 2] << 8) | data[i + 3]
        if n < 2 or i + 2 + n > size:
            return False
        i += 2 + n
        if m != 0xDA:
            continue
        while True:  # the scan's data, to the next marker
            i = next_ff(i)
            if i + 1 >= size:
                break
            c = data[i + 1]
            if c not in (0x00, 0xFF) and not 0xD0 <= c <= 0xD7:
                break
            i += 1 if c == 0xFF else 2
    return False


def _pnm_header(data):
    """(kind, width, height, maxval, pixels) of a PNM (P1-P6) or PFM (PF, Pf) file, or None where
    it is none or its header is cut short or malformed: decimal numbers with blanks and # comments
    between them, width, height, then the maximum sample value (none in P1 and P4; PFM has a
    scale there), and one blank ends the header. engine/image.cpp's pnm_header."""
    if len(data) < 2 or data[0:1] != b"P" or data[1:2] not in (b"1", b"2", b"3", b"4", b"5", b"6", b"F", b"f"):
        return None
    kind, blank, i = chr(data[1]), b" \t\n\v\f\r", 2

    def blanks(i):
        while True:
            while i < len(data) and data[i] in blank:
                i += 1
            if i >= len(data) or data[i] != ord("#"):
                return i
            while i < len(data) and data[i] not in b"\n\r":
                i += 1

    def number(i):  # at most 10 digits, then a blank
        i = start = blanks(i)
        while i < len(data) and 48 <= data[i] <= 57 and i - start < 10:
            i += 1
        if i == start or i >= len(data) or data[i] not in blank:
            return None, i
        return int(data[start:i]), i

    width, i = number(i)
    if width is None:
        return None
    height, i = number(i)
    if height is None:
        return None
    maxval = 1
    if kind in "Ff":  # the scale: any token
        i = start = blanks(i)
        while i < len(data) and data[i] not in blank:
            i += 1
        if i == start or i >= len(data):
            return None
    elif kind not in "14":
        maxval, i = number(i)
        if maxval is None:
            return None
    return kind, width, height, maxval, i + 1


JP2_SIGNATURE = b"\0\0\0\x0cjP  \r\n\x87\n"
J2K_SIGNATURE = b"\xff\x4f\xff\x51"  # a JPEG 2000 codestream: its SOC marker, then the SIZ marker


def _is_webp(data):
    return data[:4] == b"RIFF" and data[8:12] == b"WEBP"


def _is_tiff(data):
    return data[:3] == b"II*" or data[:4] == b"MM\x00*"


def _jpeg2000_siz(data):
    """Where a JPEG 2000 file's SIZ marker segment starts, whole: right after the codestream's
    SOC, in a raw codestream or in a JP2 file's contiguous codestream box; 0 where there is none.
    engine/image.cpp's jpeg2000_siz."""
    at = 0
    if data[:12] == JP2_SIGNATURE:
        at, i = len(data), 0
        while i + 8 <= len(data):  # boxes: length (with its header; 1: 64 bits follow, 0: to the end), type
            length, header = int.from_bytes(data[i:i + 4], "big"), 8
            if length == 1:
                if i + 16 > len(data):
                    break
                length, header = int.from_bytes(data[i + 8:i + 16], "big"), 16
            elif length == 0:
                length = len(data) - i
            if length < header or length > len(data) - i:
                break
            if data[i + 4:i + 8] == b"jp2c":
                at = i + header
                break
            i += length
    if data[at:at + 4] != J2K_SIGNATURE or len(data) - at < 2 + 2 + 38:
        return 0
    return at + 2


def peek_size(data):
    """(width, height) that an image file's header declares, read without decoding it, for PNG,
    JPEG, BMP, WebP, TIFF (its first image), PNM, PFM, Sun raster, Radiance HDR, JPEG 2000 and
    OpenEXR; None for other formats and for a header cut short or malformed. engine/image.cpp's
    peek_image_size, rule for rule."""
    data = bytes(data)
    le = lambda i, n: int.from_bytes(data[i:i + n], "little")  # noqa: E731
    be = lambda i, n: int.from_bytes(data[i:i + n], "big")  # noqa: E731
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return (be(16, 4), be(20, 4)) if len(data) >= 24 else None
    if data[:3] == b"\xff\xd8\xff":
        for m, i, n in _jpeg_segments(data):
            if 0xC0 <= m <= 0xCF and m not in (0xC4, 0xC8, 0xCC) and n >= 7:  # a SOF
                return be(i + 7, 2), be(i + 5, 2)
        return None
    if data[:2] == b"BM" and len(data) >= 26:
        if le(14, 4) == 12:  # OS/2 BITMAPCOREHEADER: 16-bit sizes
            return le(18, 2), le(20, 2)
        w, h = struct.unpack_from("<ii", data, 18)  # signed, height < 0 top-down
        return abs(w), abs(h)
    if _is_webp(data) and len(data) >= 30:
        chunk = data[12:16]
        if chunk == b"VP8X":  # extended: canvas size minus one, 24 bits each
            return le(24, 3) + 1, le(27, 3) + 1
        if chunk == b"VP8L" and data[20] == 0x2F:  # lossless: 14 bits each, minus one
            bits = le(21, 4)
            return (bits & 0x3FFF) + 1, (bits >> 14 & 0x3FFF) + 1
        if chunk == b"VP8 " and data[23:26] == b"\x9d\x01\x2a":  # lossy key frame
            return le(26, 2) & 0x3FFF, le(28, 2) & 0x3FFF
        return None
    if _is_tiff(data):
        size = []
        for tag in (256, 257):  # ImageWidth, ImageLength: one SHORT or LONG
            found = _tiff_entry(data, tag)
            if found is None:
                return None
            u16, u32, i = found
            if u32(i + 4) != 1 or u16(i + 2) not in (3, 4):
                return None
            size.append(u16(i + 8) if u16(i + 2) == 3 else u32(i + 8))
        return tuple(size)
    siz = _jpeg2000_siz(data)
    if siz:  # the codestream's image area, less its offset
        return be(siz + 6, 4) - be(siz + 14, 4), be(siz + 10, 4) - be(siz + 18, 4)
    if data[:4] == b"\x76\x2f\x31\x01" and len(data) >= 8:  # OpenEXR: its (first part's) data window
        i = 8
        while i < len(data) and data[i] != 0:  # attributes: name, type, size, value
            name_end = data.find(b"\0", i)
            type_end = data.find(b"\0", name_end + 1) if name_end >= 0 else -1
            if type_end < 0 or len(data) - type_end < 5:
                return None
            value = type_end + 5
            size = le(value - 4, 4)
            if size > len(data) - value:
                return None
            if data[i:name_end] == b"dataWindow":
                if data[name_end + 1:type_end] != b"box2i" or size != 16:
                    return None
                x0, y0, x1, y1 = struct.unpack_from("<4i", data, value)
                return x1 - x0 + 1, y1 - y0 + 1
            i = value + size
        return None
    if len(data) >= 12 and data[:4] == b"\x59\xa6\x6a\x95":  # Sun raster
        return be(4, 4), be(8, 4)
    pnm = _pnm_header(data)
    if pnm is not None:
        return pnm[1], pnm[2]
    if data[:2] == b"#?":  # Radiance HDR: lines, a blank one, then "-Y height +X width"
        blank = data.find(b"\n\n")
        size = re.match(rb"-Y ([0-9]{1,10}) \+X ([0-9]{1,10})\n", data[blank + 2:]) if blank >= 0 else None
        return (int(size[2]), int(size[1])) if size else None
    return None


def decodes_from_memory(data):
    """Whether OpenCV decodes the format from memory: JPEG, PNG, BMP, WebP, TIFF, PNM and PAM,
    JPEG 2000. For any other, cv2.imdecode writes the bytes to a file of its own in /tmp, and leaves
    it there when the header's size fails its checks. engine/image.cpp's rule."""
    return (data[:3] == b"\xff\xd8\xff" or data[:8] == b"\x89PNG\r\n\x1a\n" or data[:2] == b"BM"
            or _is_webp(data) or _is_tiff(data) or (data[:1] == b"P" and data[1:2] in [b"%d" % k for k in range(1, 8)])
            or data[:12] == JP2_SIGNATURE or data[:4] == J2K_SIGNATURE)


def exif_orientation(data):
    """The EXIF orientation of a JPEG (its first APP1 segment that starts "Exif") or a PNG (its
    eXIf chunk before the image data); 1 for other files. The engine's rule (engine/image.cpp)."""
    if data[:3] == b"\xff\xd8\xff":
        for m, i, n in _jpeg_segments(data):
            if m == 0xE1 and n >= 8 and data[i + 4:i + 10] == b"Exif\x00\x00":
                return _tiff_orientation(data[i + 10:i + 2 + n])
        return 1
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        i = 8
        while i + 12 <= len(data):
            n = struct.unpack_from(">I", data, i)[0]
            if n > len(data) - i - 12:
                return 1
            kind = data[i + 4:i + 8]
            if kind in (b"IDAT", b"IEND"):
                return 1
            if kind == b"eXIf":
                return _tiff_orientation(data[i + 8:i + 8 + n])
            i += 12 + n
    return 1


def orient(img, o):
    """Pixels turned the way EXIF orientation `o` says the image is shown."""
    if o >= 5:
        img = cv2.transpose(img)
    flip = {2: 1, 6: 1, 3: -1, 7: -1, 4: 0, 8: 0}.get(o)
    return img if flip is None else cv2.flip(img, flip)


VIDEO_BRANDS = (b"isom", b"iso2", b"iso4", b"iso5", b"iso6", b"mp41", b"mp42", b"avc1", b"qt  ", b"M4V ", b"M4VH",
                b"M4VP", b"3gp4", b"3gp5", b"3gp6", b"3g2a", b"MSNV", b"dash", b"f4v ", b"mmp4", b"XAVC")


def video_format(data):
    """The kind of video container `data` (a file's start) holds, by its signature, or None.
    engine/image.cpp's video_format, rule for rule."""
    if data[4:8] == b"ftyp":  # ISO base media: the video brands (HEIF, AVIF and CR3 are images)
        return "an MP4/QuickTime video" if data[8:12] in VIDEO_BRANDS else None
    if data[4:8] in (b"moov", b"mdat", b"wide"):  # QuickTime without ftyp
        return "an MP4/QuickTime video"
    if data[:4] == b"RIFF" and data[8:12] == b"AVI ":
        return "an AVI video"
    if data[:4] == b"\x1a\x45\xdf\xa3":
        return "a Matroska/WebM video"
    for lead in (0, 4):  # 188-byte packets (Blu-ray's M2TS prefixes each with 4 bytes); not a GIF's "G"
        if (data[:4] != b"GIF8" and len(data) > lead + 2 * (188 + lead)
                and data[lead] == data[lead + 188 + lead] == data[lead + 2 * (188 + lead)] == 0x47):
            return "an MPEG transport stream (a video)"
    if data[:4] == b"\0\0\x01\xba":
        return "an MPEG program stream (a video)"
    if data[:4] == b"\0\0\x01\xb3":
        return "an MPEG video stream"
    if data[:4] == b"FLV\x01":
        return "a Flash video"
    if data[:8] == b"\x30\x26\xb2\x75\x8e\x66\xcf\x11":
        return "an ASF/WMV video"
    if data[:4] == b"OggS":
        return "an Ogg file (a video or audio)"
    return None


def undecodable_format(data):
    """The name of a common format OpenCV's decoders do not read (the engine's list), or None."""
    if data[:6] in (b"GIF87a", b"GIF89a"):
        return "a GIF image"
    if data[4:8] == b"ftyp":  # ISO base media: the brand says which
        if data[8:12] in (b"heic", b"heix", b"hevc", b"heim", b"heis", b"mif1", b"msf1"):
            return "a HEIF/HEIC image"
        if data[8:12] in (b"avif", b"avis"):
            return "an AVIF image"
    if data[:2] == b"\xff\x0a" or data[4:8] == b"JXL ":
        return "a JPEG XL image"
    if data[:4] == b"8BPS":
        return "a Photoshop document"
    return None


def cut_short(data, w, h):
    """What shows a file cut short in the formats whose decoders would only print their
    complaint, or None: a PNG without its IEND chunk (anywhere: bytes appended after it are
    tolerated), an uncompressed BMP or a binary PNM or PFM without all its rows. engine/image.cpp's cut_short."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        # from the end, where the chunk is, and without a copy of the file
        return None if data.rfind(b"IEND\xaeB`\x82", 8) != -1 else "truncated PNG (no IEND chunk)"
    if data[:2] == b"BM" and len(data) >= 34 and struct.unpack_from("<I", data, 14)[0] >= 40:
        if struct.unpack_from("<I", data, 30)[0] not in (0, 3):  # BI_RGB, BI_BITFIELDS: rows as they are
            return None
        need = struct.unpack_from("<I", data, 10)[0] + (w * struct.unpack_from("<H", data, 28)[0] + 31) // 32 * 4 * h
        if len(data) < need:
            return f"truncated BMP (its rows end at byte {need}, the file at {len(data)})"
    pnm = _pnm_header(data)
    if pnm is not None and pnm[0] in "456Ff":  # binary
        kind, _, _, maxval, pixels = pnm
        sample = 4 if kind in "Ff" else 2 if maxval > 255 else 1
        row = (w + 7) // 8 if kind == "4" else w * sample if kind in "5f" else 3 * w * sample
        need = pixels + row * h
        if len(data) < need:
            return f"truncated {'PFM' if sample == 4 else 'PNM'} (its rows end at byte {need}, the file at {len(data)})"
    return None


def decode_rgb(data, label="image"):
    """RGB uint8 [H,W,3] from an image file's bytes, decoded as the engine decodes them
    (engine/image.cpp, docs/DECISIONS.md): OpenCV's IMREAD_UNCHANGED; 16-bit samples to 8 by
    rounding v / 257, floats by rounding 255·v in float32 (clamped, NaN to 0); grayscale
    replicated, alpha dropped; then the EXIF orientation of a JPEG or PNG, so that K is in the
    pixels of the image as viewers show it. Refuses what the engine refuses, in its words: an empty
    file, a JPEG without its end-of-image marker, which OpenCV would fill with grey and only warn,
    a JPEG libjpeg warns about (damaged data, which OpenCV decodes to grey or garbled blocks), and
    a PNG libpng cannot decode, with libpng's reason."""
    if not data:
        raise ValueError(f"{label}: the image file is empty")
    video = video_format(data)
    if video:
        raise ValueError(f"{label}: {video}, not an image (`scalehp infer` reads a video from its file, named with a video's extension or none)")
    if data[:3] == b"\xff\xd8\xff" and not _jpeg_has_end_marker(data):
        raise ValueError(f"{label}: truncated JPEG (no end-of-image marker)")
    size = peek_size(data)  # a huge image, or one with no pixels, is refused before it is decoded
    if size is not None:
        if min(size) <= 0:
            raise ValueError(f"{label}: its header declares a {size[0]}x{size[1]} image, which has no pixels")
        refuse_huge(size[0], size[1], label)
        cut = cut_short(data, *size)
        if cut:
            raise ValueError(f"{label}: {cut}")
    why = ""  # OpenCV's reason for an image it leaves empty, where it prints one
    try:
        if data[:3] == b"\xff\xd8\xff":
            img = _imdecode_jpeg(data, label)
        elif data[:8] == b"\x89PNG\r\n\x1a\n":
            img = _imdecode_png(data, label)
        else:
            img, printed = _decode_printed(
                (lambda: cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED))
                if decodes_from_memory(data) else lambda: _imread_copy(data, label))
            if img is not None and img.size and printed:
                print("\n".join(printed), file=sys.stderr)
            why = opencv_reason(printed[0]) if printed else ""
    except cv2.error as e:
        if "CV_IO_MAX_IMAGE_PIXELS" in e.err:  # OpenCV's own limit, in a format peek_size does not read
            raise ValueError(f"{label}: its header declares more pixels than OpenCV decodes, far more than the "
                             f"{MAX_IMAGE_PIXELS} the engine accepts (downscale it first)") from None
        raise ValueError(f"{label}: cannot decode the image (OpenCV: {e.err})") from None
    if img is None or img.size == 0:
        format = undecodable_format(data)
        if format:
            raise ValueError(f"{label}: {format}, which OpenCV cannot decode (convert it to JPEG or PNG)")
        raise ValueError(f"{label}: not an image OpenCV can decode, or a corrupt/truncated one"
                         + (f" (OpenCV: {why})" if why else ""))
    refuse_huge(img.shape[1], img.shape[0], label)
    if img.dtype == np.uint16:
        img = ((img.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif img.dtype == np.float32:
        with np.errstate(over="ignore", invalid="ignore"):  # 255·v past float's range is inf, then 255
            v = np.clip(img * np.float32(255.0), 0, 255)
        img = np.rint(np.where(np.isnan(v), np.float32(0), v)).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ValueError(f"{label}: unsupported sample type (only 8-bit, 16-bit and float images)")
    channels = 1 if img.ndim == 2 else img.shape[2]
    if channels not in (1, 3, 4):
        raise ValueError(f"{label}: {channels}-channel images are not supported")
    code = {1: cv2.COLOR_GRAY2RGB, 3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}[channels]
    return np.ascontiguousarray(cv2.cvtColor(orient(img, exif_orientation(data)), code))


def _decode_printed(decode):
    """decode()'s image, and the lines OpenCV and its libraries printed to stderr meanwhile (read
    from a memfd put in its place)."""
    sys.stderr.flush()
    printed, saved = os.memfd_create("scalehp-decoder-messages", os.MFD_CLOEXEC), os.dup(2)
    try:
        os.dup2(printed, 2)
        try:
            img = decode()
        finally:
            os.dup2(saved, 2)
        os.lseek(printed, 0, os.SEEK_SET)
        text = os.read(printed, 1 << 16).decode("utf-8", "replace")
    finally:
        os.close(printed)
        os.close(saved)
    return img, [line for line in text.splitlines() if line.strip()]


def opencv_reason(line):
    """One of OpenCV's lines, shorn of what names OpenCV's code rather than the file, as the
    engine's image-codec module words it (engine/codecs/scalehp_imgcodecs.cpp): "imread_('/proc/
    self/fd/3'): can't read data: OpenCV(4.6.0) .../rgbe.cpp:88: error: (-2:Unspecified error)
    RGBE read error in function 'rgbe_error'" is "can't read data: RGBE read error"."""
    line = re.sub(r"^im(read|decode)_\('.*'\): ", "", line)
    line = re.sub(r"^\[[A-Z]+:[^\]]*\] \S+ \S+ \(\d+\) \S+ ", "", line)
    line = re.sub(r"OpenCV\([^)]*\) \S+: error: \([^)]*\) (.*) in function '[^']*'$", r"\1", line)
    return re.sub(r": unknown exception$", "", line).rstrip(" ")


def _imdecode_printed(data):
    """cv2.imdecode(IMREAD_UNCHANGED) of `data`, and the lines OpenCV and its libraries printed to
    stderr meanwhile. Lines of OpenCV's own log are passed on."""
    img, lines = _decode_printed(lambda: cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED))
    log = [line for line in lines if line.startswith("[")]
    if log:
        print("\n".join(log), file=sys.stderr)
    return img, [line for line in lines if not line.startswith("[")]


def _imdecode_jpeg(data, label):
    """cv2.imdecode of a JPEG, refused where the engine refuses it (engine/image.cpp's
    decode_jpeg, which calls libjpeg itself). OpenCV's libjpeg prints its first warning to stderr
    and returns the damaged image; here that warning refuses the file. A fatal error, which OpenCV
    does not print, leaves no image."""
    img, printed = _imdecode_printed(data)
    if printed:
        raise ValueError(f"{label}: corrupt JPEG data (libjpeg: {printed[0]})")
    if img is None:
        raise ValueError(f"{label}: a JPEG libjpeg cannot decode (OpenCV does not say why)")
    return img


def _imdecode_png(data, label):
    """cv2.imdecode of a PNG, refused as the engine refuses it (engine/image.cpp's decode_png,
    which calls libpng itself): OpenCV's libpng prints "libpng error: WHY" before OpenCV returns
    nothing; that reason names the refusal. libpng's warnings, benign by its rule, are dropped."""
    img, printed = _imdecode_printed(data)
    errors = [line[len("libpng error: "):] for line in printed if line.startswith("libpng error: ")]
    others = [line for line in printed if not line.startswith(("libpng error: ", "libpng warning: "))]
    if others:
        print("\n".join(others), file=sys.stderr)
    if img is None:
        why = errors[0] if errors else "OpenCV does not say why"
        raise ValueError(f"{label}: a PNG libpng cannot decode ({why})")
    return img


def _imread_copy(data, label):
    """cv2.imread of a copy of `data` in $TMPDIR (or /tmp), as the engine makes it: a file with no
    name where the file system allows (O_TMPFILE), read through /proc/self/fd, so that nothing is
    left even if the process is killed while OpenCV decodes; elsewhere a named file, unlinked as
    soon as /proc lets it be read by its descriptor, and when decoding ends otherwise. OSError
    where no copy can be written."""
    directory = os.environ.get("TMPDIR") or "/tmp"
    proc = os.access("/proc/self/fd", os.X_OK)
    fd, name = -1, None
    try:
        if proc and hasattr(os, "O_TMPFILE"):
            try:
                fd = os.open(directory, os.O_TMPFILE | os.O_RDWR | os.O_CLOEXEC, 0o600)
            except OSError:
                fd = -1
        if fd < 0:
            fd, name = tempfile.mkstemp(prefix="scalehp-image-", dir=directory)
            if proc:
                os.unlink(name)
                name = None
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    except OSError as e:
        _close_copy(fd, name)
        raise OSError(f"{label}: cannot write the temporary copy that OpenCV decodes this format from, in "
                      f"{directory} (set TMPDIR to a writable directory): {e.strerror}") from None
    try:
        return cv2.imread(name or f"/proc/self/fd/{fd}", cv2.IMREAD_UNCHANGED)
    finally:
        _close_copy(fd, name)


def _close_copy(fd, name):
    """Closes the copy's descriptor and removes its name, where it still has one."""
    if fd >= 0:
        os.close(fd)
    if name:
        os.unlink(name)


def load_rgb(path):
    """decode_rgb of the file at `path`."""
    return decode_rgb(read_file_bytes(path, "image file"), path)


MIN_FOCAL_PER_LONG_EDGE, MAX_FOCAL_PER_LONG_EDGE, MAX_PIXEL_ASPECT = 0.05, 100.0, 4.0


def check_intrinsics(K, width, height):
    """The engine's test of usable intrinsics for a width x height image (ValueError if not)."""
    fx, fy, cx, cy = float(K[0][0]), float(K[1][1]), float(K[0][2]), float(K[1][2])
    if not all(np.isfinite([fx, fy, cx, cy])):
        raise ValueError("intrinsics must be finite numbers")
    if fx <= 0 or fy <= 0:
        raise ValueError("focal lengths fx, fy must be positive")
    long_edge = max(width, height)  # the engine's bounds, engine/image.h

    def view_deg(focal_per_long_edge):
        return math.degrees(2 * math.atan(0.5 / focal_per_long_edge))

    for name, f in (("fx", fx), ("fy", fy)):
        if not MIN_FOCAL_PER_LONG_EDGE * long_edge <= f <= MAX_FOCAL_PER_LONG_EDGE * long_edge:
            raise ValueError(f"focal length {name} = {f:g} px is absurd for a {width}x{height} image: it "
                             f"must lie between {MIN_FOCAL_PER_LONG_EDGE:g} and {MAX_FOCAL_PER_LONG_EDGE:g} "
                             f"times the long edge (a field of view of {view_deg(MIN_FOCAL_PER_LONG_EDGE):.0f} "
                             f"to {view_deg(MAX_FOCAL_PER_LONG_EDGE):.2f} degrees)")
    if fx > MAX_PIXEL_ASPECT * fy or fy > MAX_PIXEL_ASPECT * fx:
        raise ValueError(f"pixel aspect fx/fy = {fx / fy:g} is absurd (it must lie between "
                         f"1/{MAX_PIXEL_ASPECT:g} and {MAX_PIXEL_ASPECT:g})")
    if not (-width <= cx <= 2.0 * width and -height <= cy <= 2.0 * height):
        raise ValueError(f"principal point ({cx:g}, {cy:g}) lies far outside the {width}x{height} image")


def check_K(K, width, height):
    """K as a 3x3 matrix of numbers, checked as Engine::run checks it (ValueError "intrinsics: ...",
    the engine's messages)."""
    try:
        M = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        M = None
    if M is None or M.shape != (3, 3):
        got = "a " + type(K).__name__ if M is None or M.ndim == 0 else f"shape {list(M.shape)}"
        raise ValueError(f"intrinsics: K must be a 3x3 matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {got}")
    try:
        check_intrinsics(M, width, height)
    except ValueError as e:
        raise ValueError(f"intrinsics: {e}") from None
    return M


MAX_IMAGE_PIXELS = 100_000_000  # engine/image.h kMaxImagePixels
MAX_IMAGE_SIDE = 1 << 20  # and kMaxImageSide


def refuse_huge(w, h, label):
    if w * h > MAX_IMAGE_PIXELS:
        raise ValueError(f"{label}: {w}x{h} pixels is more than the {MAX_IMAGE_PIXELS} the engine accepts "
                         "(downscale it first)")
    if max(w, h) > MAX_IMAGE_SIDE:
        raise ValueError(f"{label}: {w}x{h} pixels has a side longer than the {MAX_IMAGE_SIDE} the engine accepts")


def check_rgb(rgb, label="image"):
    """Refuses what engine/image.cpp check_image refuses, with its messages, and what only an
    array can get wrong: anything but a uint8 numpy array [H, W, 3] (a float or 16-bit array
    would be read as if it were 8-bit), an empty one, one over MAX_IMAGE_PIXELS."""
    if not isinstance(rgb, np.ndarray):
        raise ValueError(f"{label}: an RGB image is a numpy array [H, W, 3], got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise ValueError(f"{label}: an RGB image holds uint8 samples, got {rgb.dtype} (decode_rgb scales "
                         "16-bit and float images to 8 bits)")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{label}: an RGB image is [H, W, 3], got shape {list(rgb.shape)}")
    h, w = rgb.shape[:2]
    if h == 0 or w == 0:
        raise ValueError(f"{label}: an empty image ({w}x{h})")
    refuse_huge(w, h, label)


def resize_ratio(h, w, long_edge):
    return long_edge / float(max(h, w))


def preprocess(rgb, long_edge):
    """rgb uint8 [H,W,3] -> (tensor [3,h,w], ratio). The resized size is round(W*r), round(H*r)."""
    check_rgb(rgb)
    h, w = rgb.shape[:2]
    r = resize_ratio(h, w, long_edge)
    nw, nh = max(1, int(round(w * r))), max(1, int(round(h * r)))
    if (nw, nh) != (w, h):
        rgb = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR)
    x = (rgb.astype(np.float32) / 255.0 - MEAN) / STD
    rx, ry = nw / w, nh / h
    return torch.from_numpy(x.transpose(2, 0, 1).copy()), (rx, ry)


def resize_K(K, rx, ry):
    """Intrinsics of the resized image by the pixel-centre convention u' = (u+0.5)*r - 0.5."""
    K2 = np.array(K, dtype=np.float64).copy()
    K2[0, 0] *= rx
    K2[1, 1] *= ry
    K2[0, 2] = (K2[0, 2] + 0.5) * rx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * ry - 0.5
    return K2
