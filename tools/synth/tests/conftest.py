import os
import subprocess
import sys

import pytest

TOOLS = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
GENERATE = os.path.join(TOOLS, "synth", "generate.py")
sys.path.insert(0, TOOLS)

import cv2  # noqa: E402

cv2.setNumThreads(1)


def run_generate(*args):
    """Run the command line tool; returns the CompletedProcess."""
    return subprocess.run([sys.executable, GENERATE, *map(str, args)], capture_output=True,
                          text=True, timeout=120)


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """A 16-image dataset at random sizes (224-640 px), generated once per test session."""
    out = tmp_path_factory.mktemp("synth") / "ds"
    r = run_generate("--out", out, "--count", 16, "--seed", 7, "--quiet")
    assert r.returncode == 0, r.stderr
    return out
