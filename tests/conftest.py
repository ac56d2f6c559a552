"""Shared fixtures.

Real recordings live in ``../shared/data`` (read-only); tests never write there.
A missing data folder is a test failure, not a skip: CI must not pass silently.

The same holds for the test-time references (dclab's look-up tables
HE-2D-FEM-22, HE-3D-FEM-22, LE-2D-FEM-19 and its viscosity model, dcnum,
dask.distributed, all in the ``test`` extra that CI installs): the tests reach
them through ``pytest.importorskip``, which skips on a developer's machine
without them, but when the environment variable ``CI`` is set (any value but
"", "0", "false", "no") such a skip is reported as a failure instead
(:func:`pytest_runtest_makereport`, :func:`pytest_make_collect_report`).
"""
from __future__ import annotations

import os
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


# -- in CI, a missing reference package fails instead of skipping -----------------------
def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _is_import_skip(excinfo) -> bool:
    """A skip raised by ``pytest.importorskip`` ("could not import 'dclab…'")."""
    return (excinfo is not None and excinfo.errisinstance(pytest.skip.Exception)
            and "could not import" in str(excinfo.value))


_CI_MESSAGE = "CI is set: a missing test-time reference package is a failure, not a skip "


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and _in_ci() and _is_import_skip(call.excinfo):
        report.outcome = "failed"
        report.longrepr = _CI_MESSAGE + f"({call.excinfo.value})"


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and _in_ci():
        # a module-level importorskip: longrepr is (path, line, "Skipped: could not import …")
        message = str(report.longrepr[2]) if isinstance(report.longrepr, tuple) else str(report.longrepr)
        if "could not import" in message:
            report.outcome = "failed"
            report.longrepr = _CI_MESSAGE + f"({message})"
