"""Shared fixtures.

Real recordings live in ``../shared/data`` (read-only); tests never write there.
A missing data folder is a test failure, not a skip: CI must not pass silently.
"""
from __future__ import annotations

import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"

REAL_FILES = [
    "mask_contour_reference.rtdc",
    "blood_rbc_leukocytes.rtdc",
    "2020-10_image_bg.rtdc",
    "wide_channel_issue_212.rtdc",
    "dcnum_thresh_example.rtdc",
    "cytoshot-test-data.rtdc",
]


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real-data folder {SHARED_DATA} is missing (see ../shared/data/README.md)")
    return SHARED_DATA


def real_file(name: str) -> pathlib.Path:
    path = SHARED_DATA / name
    if not path.exists():
        pytest.fail(f"real recording {path} is missing")
    return path


def checkout_env(**extra) -> dict:
    """Environment for a subprocess that imports the checkout under test (its root first)."""
    import os

    import rtdc_analysis

    root = str(pathlib.Path(rtdc_analysis.__file__).resolve().parents[1])
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               NUMBA_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(
        os.pathsep) if p])
    env.update(extra)
    return env


#: a writer of ``argv[1]`` (an .rtdc file of argv[4] events) that is held inside its
#: write for argv[3] s by an image stack slow to become an array; it creates argv[2]
#: when it is inside, so tests can act then without guessing timings
SLOW_WRITER = """
import pathlib, sys, time
import numpy as np
import pandas as pd
from rtdc_analysis import io

target, ready, wait_s, n = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])

class SlowStack:
    def __init__(self, arr):
        self.arr = arr
    def __array__(self, dtype=None, copy=None):
        pathlib.Path(ready).write_text("writing")
        time.sleep(wait_s)
        return self.arr

images = np.full((n, 8, 10), 100, np.uint8)
meta = io.make_meta(pixel_size_um=0.34, frame_rate_hz=2000, channel_width_um=20,
                    flow_rate_ul_s=0.04, medium="CellCarrier", roi_shape=(8, 10))
io.write_rtdc(target, pd.DataFrame({"deform": np.linspace(0, 0.1, n)}), meta,
              images=SlowStack(images) if wait_s else images, overwrite=True)
"""


def slow_writer(folder, target, wait_s: float, n: int, *, wait: bool = True):
    """Start :data:`SLOW_WRITER` in a process; with ``wait``, return once it is writing."""
    import subprocess
    import sys
    import time

    script = pathlib.Path(folder) / "slow_writer.py"
    script.write_text(SLOW_WRITER)
    ready = pathlib.Path(folder) / f"ready-{n}-{time.monotonic_ns()}"
    proc = subprocess.Popen([sys.executable, str(script), str(target), str(ready), str(wait_s),
                             str(n)], env=checkout_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while wait and not ready.exists():
        if proc.poll() is not None:
            pytest.fail(f"the writer ended before writing: {proc.communicate()}")
        if time.time() > deadline:
            proc.kill()
            pytest.fail("the writer never started writing")
        time.sleep(0.02)
    return proc
