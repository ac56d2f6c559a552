"""How long a sweep will take: from its own finished runs, else from typical run times.

:func:`estimate_sweep_time` is what ``rtdc-analysis sweep --dry-run`` prints.
When the output folder already holds finished runs, their median wall time
is the estimate per run (measured on this machine). Otherwise a range per run
is taken from :data:`TYPICAL_RUN_S` — the times this project's benchmarks and
README give for one run on a 2-core machine — and the estimate says so; an
unknown runner gets none. Runs are spread over the workers.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["TYPICAL_RUN_S", "typical_run_s", "estimate_sweep_time"]

#: (runner, scene or None, geometry or None) -> (low, high) seconds per run at mesh level 1
TYPICAL_RUN_S = {
    ("simulate", "stationary", "axisymmetric"): (2.0, 30.0),
    ("simulate", "stationary", "square3d"): (20.0, 300.0),
    ("simulate", "inflow", None): (60.0, 600.0),
    ("simulate", "outflow", None): (60.0, 600.0),
    ("developed_flow", None, None): (0.1, 2.0),
}


def typical_run_s(runner: str, parameters: dict) -> tuple[float, float] | None:
    """(low, high) seconds for one run, or None when no typical time is known."""
    scene = parameters.get("scene")
    geometry = parameters.get("geometry", "axisymmetric")
    for key in ((runner, scene, geometry), (runner, scene, None), (runner, None, None)):
        if key in TYPICAL_RUN_S:
            low, high = TYPICAL_RUN_S[key]
            # finer meshes cost more: about ×3 per level above 1 (coarser ones are not
            # counted cheaper: a passage's cost is its time steps more than its mesh)
            level = max(1, int(parameters.get("mesh_level", 1)))
            scale = 3.0 ** (level - 1) if runner == "simulate" else 1.0
            return low * scale, high * scale
    return None


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def estimate_sweep_time(config, status, workers: int) -> str:
    """One line: runs to do, and the estimated wall time on ``workers`` workers, with its basis.

    ``status`` is :func:`rtdc_analysis.sweep.sweep_status` of the output folder.
    """
    todo_mask = status["status"].isin(["pending", "damaged"]).to_numpy()
    n_todo = int(todo_mask.sum())
    if n_todo == 0:
        return "estimate: nothing to run (every run is finished; --retry-failed reruns failures)"
    done = status.loc[status["status"] == "done", "wall_time_s"].to_numpy(float)
    done = done[np.isfinite(done)]
    rounds = math.ceil(n_todo / max(1, workers))
    if done.size:
        per_run = float(np.median(done))
        return (f"estimate: {n_todo} runs on {workers} worker(s): about "
                f"{_duration(rounds * per_run)} (median {per_run:.3g} s of the {done.size} "
                "finished runs)")
    ranges = [typical_run_s(spec.runner, spec.parameters)
              for spec, todo in zip(config.runs, todo_mask) if todo]
    if any(r is None for r in ranges):
        return (f"estimate: {n_todo} runs on {workers} worker(s); no typical time is known for "
                "runner " + repr(config.runner) + " (a first run gives one)")
    low = sum(r[0] for r in ranges) / max(1, workers)
    high = sum(r[1] for r in ranges) / max(1, workers)
    return (f"estimate: {n_todo} runs on {workers} worker(s): roughly {_duration(low)} to "
            f"{_duration(high)} (typical times per run on a 2-core machine; the first finished "
            "runs give a measured estimate)")
