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


# -- pinned simulator cases (tests/pins/*.json, made by tests/pins/make_pins.py) ------------------
PINS_DIR = ROOT / "tests" / "pins"


def load_pin(name: str) -> dict:
    """The stored case ``name`` of tests/pins/stationary_pins.json or transient_pins.json."""
    import json

    for fname in ("stationary_pins.json", "transient_pins.json"):
        path = PINS_DIR / fname
        if path.exists():
            cases = json.loads(path.read_text())["cases"]
            if name in cases:
                return cases[name]
    pytest.fail(f"no pinned case {name!r} in {PINS_DIR} (run tests/pins/make_pins.py --case {name})")


@pytest.fixture(scope="session")
def pinned_run():
    """``pinned_run(name)``: the SimulationResult of a pinned case re-run with exactly its stored arguments.

    Once per test session: the short passages and the coarse 3D point serve the pin comparisons
    (tests/test_sim_pins.py), the physics checks (tests/test_sim_transient_physics.py) and
    tests/test_sim_3d.py alike.
    """
    cache: dict = {}

    def get(name: str):
        if name not in cache:
            from rtdc_analysis.sim import simulate

            case = load_pin(name)
            cache[name] = simulate(case["scene"], case["radius_um"], case["emodulus_pa"], case["viscosity_pa_s"],
                                   geometry=case["geometry"], **case["keywords"])
        return cache[name]

    return get


@pytest.fixture(scope="session")
def pinned():
    """``pinned(name)``: the stored dict of a pinned case (arguments, commit, results)."""
    return load_pin


# ----------------------------------------------------------------------------
# a real browser: headless Chromium opens an HTML report from disk
# ----------------------------------------------------------------------------
BROWSERS = ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome")

#: injected at the start of <head> of a copy of the page: collects errors and console.error
_PROBE_HEAD = """<script>window.__errs=[];
window.addEventListener('error',function(e){__errs.push(String(e.message||
(e.target&&(e.target.src||e.target.href))||'error'))},true);
(function(){var f=console.error;console.error=function(){__errs.push(
Array.prototype.join.call(arguments,' '));f.apply(console,arguments)}})();</script>"""
#: injected at the end of <body>: once loaded, writes what it found into the title
_PROBE_TAIL = """<script>window.addEventListener('load',function(){var im=
Array.prototype.slice.call(document.images);var bad=im.filter(function(i){return !(i.complete
&&i.naturalWidth>0)}).length;var ext=Array.prototype.slice.call(document.querySelectorAll(
'[src],[href]')).filter(function(e){var u=e.getAttribute('src')||e.getAttribute('href');
return /^(https?:)?\\/\\//.test(u)}).length;document.title='PROBE '+JSON.stringify({images:
im.length,broken:bad,external:ext,errors:window.__errs})});</script>"""


def browser_or_skip() -> str:
    """The headless Chromium to use; a skip here, a failure in CI (env CI set)."""
    import os
    import shutil

    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    msg = ("no headless Chromium (apt-get install chromium-headless-shell, or chromium); "
           ".ci/run installs it")
    if os.environ.get("CI"):
        pytest.fail(msg)
    pytest.skip(msg)


def check_in_browser(html_path, tmp_path, *, min_images: int = 1) -> dict:
    """Open ``html_path`` from disk in headless Chromium: the screenshot is not blank, every
    image loads, nothing is fetched from the network, the console shows no error.

    The page itself has no script; a copy with a probe script (collecting errors and
    checking each <img>) is what the browser dumps, the screenshot is of the page itself.
    """
    import json
    import re
    import subprocess

    import numpy as np

    exe = browser_or_skip()
    html_path = pathlib.Path(html_path)
    flags = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
             "--no-first-run", "--disable-extensions", "--enable-logging=stderr", "--v=0",
             f"--user-data-dir={tmp_path / 'chromium-profile'}"]
    shot = tmp_path / "screenshot.png"
    proc = subprocess.run(flags + [f"--screenshot={shot}", "--window-size=1280,1800",
                                   html_path.resolve().as_uri()],
                          capture_output=True, text=True, timeout=120)
    assert shot.exists(), proc.stderr[-3000:]
    console = [ln for ln in proc.stderr.splitlines() if "CONSOLE" in ln]
    assert not [ln for ln in console if "ERROR" in ln or "Uncaught" in ln], console
    from matplotlib.image import imread

    img = imread(shot)[..., :3]
    # not blank: neither one colour nor nearly all white
    assert img.std() > 0.05, "the screenshot is blank"
    assert (img.mean(axis=2) < 0.9).mean() > 0.02, "the screenshot is nearly all white"
    assert len(np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 50

    text = html_path.read_text(encoding="utf-8")
    probe = tmp_path / "probed.html"
    probe.write_text(text.replace("<head>", "<head>" + _PROBE_HEAD, 1).replace(
        "</body>", _PROBE_TAIL + "</body>", 1), encoding="utf-8")
    proc = subprocess.run(flags + ["--virtual-time-budget=10000", "--dump-dom",
                                   probe.resolve().as_uri()],
                          capture_output=True, text=True, timeout=120)
    m = re.search(r"<title>PROBE (.*?)</title>", proc.stdout, flags=re.S)
    assert m, "the probe did not run: " + proc.stderr[-3000:]
    found = json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    assert found["images"] >= min_images and found["broken"] == 0, found
    assert found["external"] == 0 and found["errors"] == [], found
    return found


def start_and_kill_sweep(config, out, *, min_runs: int = 2, timeout_s: float = 240.0):
    """Start ``rtdc-analysis sweep CONFIG -o OUT`` on 2 workers and SIGKILL its whole process group
    (driver, scheduler, workers) once ``min_runs`` runs are saved; returns (the command, its env)
    for the resume."""
    import signal
    import subprocess
    import sys
    import time

    cmd = [sys.executable, "-m", "rtdc_analysis.cli", "sweep", str(config), "-o", str(out),
           "--workers", "2", "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    runs_dir = pathlib.Path(out) / "runs"
    deadline = time.time() + timeout_s
    try:
        while time.time() < deadline:
            done = list(runs_dir.glob("*.h5")) if runs_dir.exists() else []
            if len(done) >= min_runs or proc.poll() is not None:
                break
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    return cmd, env


def stopped_passage_runner(x_stop_um: float = 40.0):
    """A sweep runner (``tests.conftest:stopped_passage_runner``) whose passage stops at ``x_stop_um``
    with the states before the stop, as the simulator's PassageError carries them."""
    from types import SimpleNamespace

    import numpy as np
    import pandas as pd

    from rtdc_analysis.sim.errors import PassageError

    x = np.arange(-20.0, x_stop_um + 0.5, 5.0)
    partial = SimpleNamespace(measures=pd.DataFrame({"x_um": x, "time_s": (x + 20) * 1e-5, "deform": 0.01 + 0 * x}),
                              contours=None, parameters={"complete": False, "steps": len(x)})
    raise PassageError(f"the cell folded at x = {x_stop_um} µm", "inverted fluid element", [], [], partial=partial)

