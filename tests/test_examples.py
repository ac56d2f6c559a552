"""Examples as tested documentation: every script in examples/ in its quick mode, and the
README's code blocks, run as a user would run them (a fresh process, an empty folder)."""
from __future__ import annotations

import pathlib
import re
import subprocess
import sys

import pytest

import rtdc_analysis
from conftest import checkout_env

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
#: the package under test (this checkout, whether installed or not)
PACKAGE_ROOT = pathlib.Path(rtdc_analysis.__file__).resolve().parents[1]

#: script -> (extra arguments, files it must write in its folder)
QUICK = {
    "closedloop_analytic.py": ([], ["closedloop-example/pooled.csv",
                                    "closedloop-example/curves.png"]),
    "closedloop_from_store.py": ([], ["closedloop_from_store.csv"]),
    "flow_chip.py": ([], ["chip_flow.vtu", "chip_flow_roi.npz", "chip_flow.png"]),
    "flow_developed.py": ([], ["flow_developed.png"]),
    "seed_grid_bundle.py": (["-o", "bundle.h5"], ["bundle.h5"]),
    "seed_grid_fig312.py": ([], ["fig312.png"]),
    "square3d_stationary.py": ([], ["square3d-example/square3d_vs_axisymmetric.csv",
                                    "square3d-example/square3d_contours.png"]),
    "stationary_cell.py": ([], ["stationary_cell.h5", "stationary_cell.png"]),
    "stationary_lut.py": ([], ["lut_RA-example.txt"]),
    "transient_inflow.py": ([], ["transient_inflow.h5", "transient_inflow.png"]),
}


def _env():
    return checkout_env(MPLBACKEND="Agg")


def test_every_example_has_a_quick_run():
    assert sorted(QUICK) == sorted(p.name for p in EXAMPLES.glob("*.py"))


@pytest.mark.parametrize("script", sorted(QUICK))
def test_example_quick_mode(script, tmp_path):
    if script in ("square3d_stationary.py", "closedloop_analytic.py"):
        pytest.importorskip("dclab")  # their look-up tables come from dclab
    args, outputs = QUICK[script]
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), "--quick", *args],
                          cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    for name in outputs:
        assert (tmp_path / name).stat().st_size > 0, name


# ----------------------------------------------------------------------------
# README code blocks
# ----------------------------------------------------------------------------
def readme_python_blocks() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_has_python_examples():
    assert len(readme_python_blocks()) >= 2


@pytest.mark.parametrize("k", range(len(readme_python_blocks())))
def test_readme_python_block_runs(k, tmp_path):
    """Each ```python block of the README runs in a folder holding the files it names
    (``cells.rtdc``: the bundled example recording)."""
    import shutil
    from importlib import resources

    code = readme_python_blocks()[k]
    if "cells.rtdc" in code:
        shutil.copy(resources.files("rtdc_analysis") / "data" / "example_events.rtdc",
                    tmp_path / "cells.rtdc")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, code + "\n---\n" + proc.stderr[-4000:]


def test_readme_chunked_example_accumulates_its_chunks(tmp_path):
    """The chunked-reading block measures every event, not only the last chunk."""
    import shutil
    from importlib import resources

    import pandas as pd

    from rtdc_analysis import io

    block = [b for b in readme_python_blocks() if "iter_chunks" in b][0]
    src = resources.files("rtdc_analysis") / "data" / "example_events.rtdc"
    shutil.copy(src, tmp_path / "cells.rtdc")
    with io.read_rtdc(tmp_path / "cells.rtdc") as f:
        n_events = len(f)
    # a chunk smaller than the file, so that there are several chunks
    code = block.replace("10_000", "7") + (
        "\nimport pandas as _pd\n_pd.DataFrame(cells).to_csv('measured.csv', index=False)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert len(pd.read_csv(tmp_path / "measured.csv")) == n_events > 7
