"""files.py: terminal_text, what ref.py prints of a name from the file system or of a file's
own bytes (against the table of tests/terminal_text_test.cpp, and both tools print names so);
read_file_bytes on devices and pipes, as engine/file_bytes.cpp reads them."""
import json
import os
import subprocess
import sys

from scalehp_ref.files import terminal_text

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))

CASES = [  # tests/terminal_text_test.cpp's table: bytes in, text out
    (b"plain/name.jpg", "plain/name.jpg"),
    ("Müller 日本 🖐.png".encode(), "Müller 日本 🖐.png"),
    (b"a\nb\tc\rd", "a\\x0ab\\x09c\\x0dd"),
    (b"\x1b[31mred\x1b]0;title\x07", "\\x1b[31mred\\x1b]0;title\\x07"),
    (b"del\x7f", "del\\x7f"),
    (b"csi\xc2\x9b2J \xc2\x80 \xc2\xa0", "csi\\xc2\\x9b2J \\xc2\\x80 \xa0"),
    (b"bad\xff\xfe", "bad\\xff\\xfe"),
    (b"cut\xc3", "cut\\xc3"),
    (b"\xe6\x97x", "\\xe6\\x97x"),
    (b"over\xc0\xaf\xe0\x80\xaf", "over\\xc0\\xaf\\xe0\\x80\\xaf"),
    (b"sur\xed\xa0\x80", "sur\\xed\\xa0\\x80"),
    (b"big\xf4\x90\x80\x80", "big\\xf4\\x90\\x80\\x80"),
    (b"max\xf4\x8f\xbf\xbf", "max\U0010ffff"),
    (b"back\\slash", "back\\slash"),
    (b"", ""),
]


def test_terminal_text_keeps_utf8_and_escapes_controls_and_invalid_bytes():
    for raw, want in CASES:
        assert terminal_text(raw.decode("utf-8", "surrogateescape")) == want, raw
    assert terminal_text("lone \ud800 surrogate") == "lone \\xed\\xa0\\x80 surrogate"


def test_both_tools_print_a_bad_name_on_one_safe_line(tmp_path):
    """A file whose name holds a newline, an escape sequence, C1 and non-UTF-8 bytes: `scalehp
    infer` and `ref.py infer` print its error on one line, those bytes escaped, the same line.
    Before, the name went to the terminal as it was: the message split in two, and the escape
    sequences were the terminal's to obey."""
    cli = os.environ.get("SCALEHP_CLI", os.path.join(ROOT, "build", "scalehp"))
    name = os.fsdecode(b"a\nb\x1b[2J\xc2\x9b\xff M\xc3\xbcller.jpg")
    path = str(tmp_path / name)
    with open(path, "wb") as f:
        f.write(b"not an image at all")
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")
    want = f"error: {terminal_text(path)}: not an image OpenCV can decode, or a corrupt/truncated one"
    assert "\\x0ab\\x1b[2J\\xc2\\x9b\\xff Müller.jpg" in want
    for cmd in ([cli, "infer", path, "--model", model, "--K", "500,500,191.5,255.5", "--backend", "cpu"],
                [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model", model,
                 "--image", path, "--K", "500,500,191.5,255.5"]):
        r = subprocess.run(cmd, capture_output=True, timeout=120)
        lines = [ln for ln in r.stderr.decode("utf-8", "surrogateescape").splitlines() if not ln.startswith("backend: ")]
        assert r.returncode == 2 and lines == [want], (cmd[0], r.stderr)


def test_an_endless_device_is_refused_not_read_forever():
    """/dev/zero as the image: ref.py read it until memory ran out (f.read() of a device that
    never ends). Both tools now read a seekable file as far as its end says, as the engine did,
    and a pipe to its end up to 2 GiB: /dev/zero reads as empty, refused at once, the same line."""
    if not os.path.exists("/dev/zero"):
        return
    cli = os.environ.get("SCALEHP_CLI", os.path.join(ROOT, "build", "scalehp"))
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")
    for cmd in ([cli, "infer", "/dev/zero", "--model", model, "--K", "100,100,50,50", "--backend", "cpu"],
                [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model", model,
                 "--image", "/dev/zero", "--K", "100,100,50,50"]):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("backend: ")]
        assert r.returncode == 2 and lines == ["error: /dev/zero: the image file is empty"], (cmd[0], r.stderr)
    sample = os.path.join(ROOT, "models", "samples", "one_hand.jpg")
    with open(sample, "rb") as f:
        image = f.read()
    infer = [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model", model,
             "--K", "500,500,191.5,255.5", "--image"]
    as_file = subprocess.run(infer + [sample], capture_output=True, timeout=120)
    assert as_file.returncode == 0, as_file.stderr
    for stdin in ("/dev/stdin", "-"):  # a pipe, read to its end; "-" is standard input too
        ref = subprocess.run(infer + [stdin], input=image, capture_output=True, timeout=120)
        # the same answer as from the file itself, whatever the model finds
        assert ref.returncode == 0 and json.loads(ref.stdout)["hands"] == json.loads(as_file.stdout)["hands"], \
            (stdin, ref.stderr)


def test_a_file_over_2_gib_is_refused_by_its_size_by_both_tools(tmp_path):
    """A 3 GB file named as the image was read whole (22 s and 3.2 GB in the engine, 3.4 GB in
    ref.py) before the decoder said it was none; a larger one ran memory out. Both tools now
    refuse it by its size, the bound a pipe had, before a byte is read. The file is sparse."""
    big = tmp_path / "big.jpg"
    with open(big, "wb") as f:
        f.truncate(3 << 30)
    cli = os.environ.get("SCALEHP_CLI", os.path.join(ROOT, "build", "scalehp"))
    model = os.path.join(ROOT, "models", "scalehp-small.safetensors")
    want = f"error: {big}: {3 << 30} bytes, more than the 2 GiB read for the image file"
    for cmd in ([cli, "infer", str(big), "--model", model, "--K", "100,100,50,50", "--backend", "cpu"],
                [sys.executable, os.path.join(ROOT, "tools", "python", "ref.py"), "infer", "--model", model,
                 "--image", str(big), "--K", "100,100,50,50"]):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("backend: ")]
        assert r.returncode == 2 and lines == [want], (cmd[0], r.stderr)
