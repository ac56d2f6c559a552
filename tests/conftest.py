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
