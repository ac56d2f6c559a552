"""`sweep --dry-run` prints an estimate of the time: measured from finished runs, else typical."""
from __future__ import annotations

import numpy as np
import pandas as pd

from rtdc_analysis import sweep
from rtdc_analysis.cli import main
from rtdc_analysis.sweep_estimate import estimate_sweep_time, typical_run_s


def _config(n):
    data = {"sweep": {"name": "t", "runner": "simulate"},
            "defaults": {"scene": "stationary", "radius_um": 5.0},
            "grid": [{"emodulus_pa": [1000.0 + i for i in range(n)]}]}
    return sweep.parse_config(data)


def test_estimate_from_finished_runs_is_their_median_per_round():
    config = _config(7)
    status = pd.DataFrame({"run_id": [r.run_id for r in config.runs],
                           "status": ["done", "done", "done", "pending", "pending", "failed",
                                      "damaged"],
                           "wall_time_s": [10.0, 30.0, 20.0, np.nan, np.nan, 5.0, np.nan]})
    text = estimate_sweep_time(config, status, workers=2)
    # 3 runs to do (2 pending, 1 damaged) on 2 workers: 2 rounds of the median 20 s
    assert "3 runs on 2 worker(s)" in text and "about 40 s" in text and "median 20 s" in text


def test_estimate_without_finished_runs_uses_typical_times():
    config = _config(4)
    status = sweep.sweep_status(config, "/nonexistent-folder-for-the-estimate")
    text = estimate_sweep_time(config, status, workers=1)
    low, high = typical_run_s("simulate", config.runs[0].parameters)
    assert low < high
    assert "roughly" in text and "typical" in text and "4 runs" in text
    assert typical_run_s("no-such-runner", {}) is None


def test_cli_dry_run_prints_the_estimate(tmp_path, capsys):
    assert main(["sweep", "reference_curves", "-o", str(tmp_path / "out"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "estimate: 5 runs" in out
    assert not (tmp_path / "out").exists()
