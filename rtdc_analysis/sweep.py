"""Parameter sweeps on dask.distributed with a resumable, loss-free result store.

A sweep is a list of *runs*; a run is a named, importable **runner** (a
function) called with one **parameter dict**. The grid comes from a small
TOML file (:func:`load_config`)::

    [sweep]
    name = "seed-grid"
    runner = "simulate"          # a name from RUNNERS (the package's own runners)

    [defaults]                   # parameters of every run
    geometry = "axisymmetric"
    mesh_level = 1

    [[grid]]                     # the product of the list-valued keys
    scene = "inflow"
    radius_um = [3, 5, 7]
    emodulus_pa = [1000, 1500, 3000]
    viscosity_pa_s = [0.03125, 0.0625, 0.125, 0.25, 0.5, 1.0]

    [[grid]]                     # more blocks add more runs (the union)
    scene = "outflow"
    ...

A list that is one parameter value (not a sweep axis) is written as a list of
one list: ``window_x_um = [[50, 300]]``.

Execution (:func:`run_sweep`): a dask ``LocalCluster`` with ``workers``
processes (2 by default) or an existing cluster at ``scheduler`` (the
workers must see the output folder); ``"sync"`` runs in this process (for
debugging). The output folder holds::

    OUT/sweep.json          the runs of the last session (ids, parameters), the config
    OUT/sweep.log           one line per session event (start, skip, finish, failure)
    OUT/runs/<run_id>.h5    one store file per finished run (rtdc_analysis.store)
    OUT/logs/<run_id>.log   the run's own log: an "attempt" header, everything it
                            printed or logged, the outcome
    OUT/store.h5            all runs collected into one reference-curve store

Each run's result is written by the worker, atomically, the moment the run
finishes. A run id is a hash of the runner and the parameters, so a restarted
sweep — the same command after a crash, a kill or a reboot — finds the
finished runs by their files and skips them: nothing is done twice. A run that
raises is recorded as ``failed`` with its reason and traceback (the stability
map of the simulator); it never stops the sweep, and a restart does not retry
it unless ``retry_failed``. A worker that dies (out of memory, segfault) is
recorded the same way by the driver.

Security: a config is data that people share, so it can name only the
package's own runners (:data:`RUNNERS`). A runner given as
``"package.module:function"`` imports and calls that function with the
config's parameters — arbitrary code — and runs only when the person running
the sweep allows exactly that function on the command line
(``--allow-runner package.module:function``, ``allowed_runners=`` in Python);
nothing in a config can allow it. The local cluster's scheduler, workers and
dashboard listen on the loopback interface only (127.0.0.1).

``import rtdc_analysis.sweep`` does not import dask; :func:`run_sweep` does.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib
import io
import itertools
import json
import logging
import os
import pathlib
import socket
import time
import traceback as _traceback
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
import pandas as pd

from rtdc_analysis import store as _store
from rtdc_analysis.errors import InputError

__all__ = [
    "RUNNERS",
    "RunnerNotAllowedError",
    "check_runner_allowed",
    "RunSpec",
    "SweepConfig",
    "SweepReport",
    "load_config",
    "parse_config",
    "expand_grid",
    "run_id_for",
    "resolve_runner",
    "execute_run",
    "sweep_status",
    "run_sweep",
    "run_simulation",
    "run_developed_flow",
]

#: the runners a config may name; "package.module:function" needs allowed_runners
RUNNERS = {
    "simulate": "rtdc_analysis.sweep:run_simulation",
    "developed_flow": "rtdc_analysis.sweep:run_developed_flow",
    "closedloop": "rtdc_analysis.closedloop:run_closed_loop",
    "analytic_passage": "rtdc_analysis.analytic_passage:run_analytic_passage",
}


# ----------------------------------------------------------------------------
# built-in runners
# ----------------------------------------------------------------------------
def run_simulation(scene: str, radius_um: float, emodulus_pa: float, **params):
    """Runner ``"simulate"``: :func:`rtdc_analysis.sim.simulate` with the run's parameters.

    Returns the :class:`~rtdc_analysis.sim.result.SimulationResult`; its
    measures (one row per stored time), contours, surface stresses and
    parameters go into the store.
    """
    from rtdc_analysis.sim import simulate

    return simulate(scene, radius_um, emodulus_pa, **params)


def run_developed_flow(**params):
    """Runner ``"developed_flow"``: :func:`rtdc_analysis.sim.flow.developed_flow`.

    A cheap real computation (about a second): the measures are the velocity
    profile across the channel at mid-height (``y_um``, ``u_m_s``; for a pipe
    along the radius), the summary holds the scalar results (``u_max_m_s``,
    ``dp_dx_pa_m`` …).
    """
    from rtdc_analysis.sim.flow import developed_flow

    flow = developed_flow(**params)
    if flow.shape == "circle":
        y = np.linspace(0.0, flow.radius_um, 41)
        u = flow.radial_profile(y * 1e-6)
    else:
        y = np.linspace(0.0, flow.width_um / 2, 41)
        u = flow.velocity_at_um(y, 0.0)
    return {"measures": pd.DataFrame({"y_um": y, "u_m_s": u}), "summary": flow.summary()}


class RunnerNotAllowedError(InputError):
    """A config names a ``module:function`` runner that the user did not allow."""


def _check_runner_name(name: str, source: str = "config") -> None:
    module, sep, attr = name.partition(":")
    if name not in RUNNERS and not (sep and module and attr):
        raise InputError(f"{source}: runner {name!r} is not one of the package's runners "
                         f"({', '.join(sorted(RUNNERS))})")


def check_runner_allowed(name: str, allowed_runners=()) -> None:
    """Refuse a ``"module:function"`` runner unless it is in ``allowed_runners``.

    Registry names (:data:`RUNNERS`) are always allowed. The allowance comes
    from the person running the sweep (``--allow-runner``), never the config.
    """
    _check_runner_name(name)
    if name in RUNNERS or name in set(allowed_runners or ()):
        return
    raise RunnerNotAllowedError(
        f"runner {name!r} is not one of the package's runners ({', '.join(sorted(RUNNERS))}): "
        "it would import and call code named by the config. If you trust it, allow exactly "
        f"this function on the command line: --allow-runner {name}")


def resolve_runner(name: str, allowed_runners=()) -> Callable:
    """The function behind a runner name (:data:`RUNNERS`), or an allowed ``"module:function"``."""
    check_runner_allowed(name, allowed_runners)
    target = RUNNERS.get(name, name)
    module, sep, attr = target.partition(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise InputError(f"runner {name!r}: cannot import {module!r} ({exc})") from None
    fn = getattr(mod, attr, None)
    if not callable(fn):
        raise InputError(f"runner {name!r}: {module} has no function {attr!r}")
    return fn


# ----------------------------------------------------------------------------
# configuration and grid
# ----------------------------------------------------------------------------
def _canonical(value):
    """Parameters in a form whose JSON does not depend on 5 vs 5.0 or key order."""
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, float, np.integer, np.floating)):
        v = float(value)
        return repr(v) if np.isfinite(v) else str(v)
    return value


def run_id_for(runner: str, parameters: Mapping) -> str:
    """Stable id of a run: 16 hex digits of a hash of the runner and the parameters."""
    text = json.dumps({"runner": runner, "parameters": _canonical(parameters)}, sort_keys=True)
    return hashlib.blake2b(text.encode(), digest_size=8).hexdigest()


@dataclass(frozen=True)
class RunSpec:
    """One run: ``runner`` called with ``parameters``; ``label`` names the swept values."""

    run_id: str
    runner: str
    parameters: dict
    label: str = ""


@dataclass
class SweepConfig:
    """A parsed sweep: its name, runner and runs (see the module docstring)."""

    name: str
    runner: str
    runs: list
    description: str = ""
    source: str = ""
    text: str = ""

    def table(self) -> pd.DataFrame:
        """One row per run: ``run_id``, ``label`` and every parameter."""
        return pd.DataFrame([{"run_id": r.run_id, "label": r.label, **r.parameters}
                             for r in self.runs])


def expand_grid(defaults: Mapping | None, blocks) -> list[dict]:
    """Parameter dicts of the product of each block's list values, blocks joined.

    Scalars are fixed values; a list is an axis (empty lists are an error);
    a list of one list is a list-valued parameter. Duplicates (the same
    parameters from two blocks) appear once, in first-seen order.
    """
    defaults = dict(defaults or {})
    blocks = list(blocks) or [{}]
    out, seen = [], set()
    for i, block in enumerate(blocks):
        if not isinstance(block, Mapping):
            raise InputError(f"grid block {i + 1} is not a table of parameters")
        merged = {**defaults, **block}
        axes, fixed = {}, {}
        for k, v in merged.items():
            if isinstance(v, list):
                if not v:
                    raise InputError(f"grid block {i + 1}: parameter {k!r} has an empty list")
                if len(v) == 1 and isinstance(v[0], list):
                    fixed[k] = v[0]
                else:
                    axes[k] = v
            else:
                fixed[k] = v
        keys = list(axes)
        for combo in itertools.product(*(axes[k] for k in keys)):
            params = {**fixed, **dict(zip(keys, combo))}
            key = json.dumps(_canonical(params), sort_keys=True)
            if key not in seen:
                seen.add(key)
                out.append(params)
    return out


def _label(params: Mapping, swept: list) -> str:
    parts = []
    for k in swept:
        v = params.get(k)
        parts.append(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}")
    return ", ".join(parts)


def parse_config(data: Mapping, *, source: str = "", text: str = "") -> SweepConfig:
    """A :class:`SweepConfig` from the parsed TOML tables (see the module docstring)."""
    unknown = set(data) - {"sweep", "defaults", "grid"}
    if unknown:
        raise InputError(f"{source or 'config'}: unknown table(s) {sorted(unknown)}; expected "
                         "[sweep], [defaults] and [[grid]]")
    head = dict(data.get("sweep", {}))
    runner = head.get("runner", "simulate")
    if not isinstance(runner, str):
        raise InputError(f"{source or 'config'}: [sweep] runner must be a string")
    _check_runner_name(runner, source or "config")
    name = str(head.get("name", pathlib.Path(source).stem if source else "sweep"))
    grid = data.get("grid", [])
    if isinstance(grid, Mapping):
        grid = [grid]
    params_list = expand_grid(data.get("defaults", {}), grid)
    swept = []
    for p in params_list:
        for k in p:
            if k not in swept and len({json.dumps(_canonical(q.get(k))) for q in params_list}) > 1:
                swept.append(k)
    runs = [RunSpec(run_id_for(runner, p), runner, p, _label(p, swept)) for p in params_list]
    return SweepConfig(name=name, runner=runner, runs=runs,
                       description=str(head.get("description", "")), source=source, text=text)


def _toml():
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    return tomllib


def load_config(path) -> SweepConfig:
    """Read a sweep config (TOML); errors name the file and what is wrong."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such sweep config")
    text = path.read_text()
    tomllib = _toml()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    return parse_config(data, source=str(path), text=text)


# ----------------------------------------------------------------------------
# one run (executed on a worker)
# ----------------------------------------------------------------------------
def _paths(out_dir, run_id):
    out = pathlib.Path(out_dir)
    return out / "runs" / f"{run_id}.h5", out / "logs" / f"{run_id}.log"


def _scalar_summary(mapping: Mapping) -> dict:
    """JSON-able scalars of a mapping; lists and dicts kept as they are."""
    out = {}
    for k, v in mapping.items():
        if isinstance(v, (np.generic,)):
            v = v.item()
        if isinstance(v, (str, int, float, bool, list, dict)) or v is None:
            out[str(k)] = v
        else:
            out[str(k)] = str(v)
    return out


def _record_parts(result):
    """(measures, contours, tables, summary) from what a runner returned.

    Accepted: an object with ``measures`` (a DataFrame; a SimulationResult:
    its ``contours``, ``surface`` tables and ``parameters`` come along), a
    DataFrame, or a dict with any of ``measures``, ``contours``, ``tables``,
    ``summary`` (a dict of plain scalars is a summary).
    """
    if isinstance(result, pd.DataFrame):
        return result, None, {}, {}
    if isinstance(result, Mapping):
        if not ({"measures", "contours", "tables", "summary"} & set(result)):
            return pd.DataFrame(), None, {}, _scalar_summary(result)
        return (pd.DataFrame(result.get("measures", pd.DataFrame())),
                result.get("contours"), dict(result.get("tables", {})),
                _scalar_summary(result.get("summary", {})))
    measures = getattr(result, "measures", None)
    if isinstance(measures, pd.DataFrame):
        contours = getattr(result, "contours", None)
        if contours is not None and len(contours) != len(measures):
            contours = None
        tables = {}
        surface = getattr(result, "surface", None)
        if surface:
            parts = [pd.DataFrame(s).assign(row=i) for i, s in enumerate(surface)]
            tables["surface"] = pd.concat(parts, ignore_index=True)
        summary = _scalar_summary(getattr(result, "parameters", {}) or {})
        return measures, contours, tables, summary
    raise TypeError(f"a runner must return a DataFrame, a dict or an object with a "
                    f"'measures' DataFrame; got {type(result).__name__}")


def _attempt_number(log_path: pathlib.Path) -> int:
    if not log_path.exists():
        return 1
    return 1 + sum(1 for line in log_path.read_text(errors="replace").splitlines()
                   if line.startswith("=== attempt ") and " started " in line)


class _Tee(io.TextIOBase):
    """Write to the run's log file (what the runner prints goes there, not to the terminal)."""

    def __init__(self, fh):
        self.fh = fh

    def write(self, s):
        self.fh.write(s)
        self.fh.flush()
        return len(s)


def execute_run(spec: RunSpec, out_dir, code_version: str = "", allowed_runners=()) -> dict:
    """Run one :class:`RunSpec` and write its record atomically; never raises.

    A ``module:function`` runner runs only if it is in ``allowed_runners``
    (else the run is recorded as failed with the reason). A failed passage
    keeps what it computed before its stop (the error's ``partial`` result)
    as the failed record's measures.

    The run's printing and logging go to ``OUT/logs/<run_id>.log``, which
    starts each attempt with an ``=== attempt N started`` line. Returns a
    small dict: ``run_id``, ``status``, ``reason``, ``wall_time_s``.
    """
    result_path, log_path = _paths(out_dir, spec.run_id)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    attempt = _attempt_number(log_path)
    started = _store.utc_now()
    host, pid = socket.gethostname(), os.getpid()
    status, reason, tb = "done", "", ""
    measures, contours, tables, summary = pd.DataFrame(), None, {}, {}
    t0 = time.perf_counter()
    with open(log_path, "a", encoding="utf-8") as fh:
        fh.write(f"=== attempt {attempt} started {started} on {host} pid {pid}\n")
        params_json = json.dumps(_store._jsonable(spec.parameters), sort_keys=True)
        fh.write(f"runner: {spec.runner}\nparameters: {params_json}\n")
        fh.flush()
        handler = logging.StreamHandler(_Tee(fh))
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root = logging.getLogger()
        root.addHandler(handler)
        tee = _Tee(fh)
        try:
            with contextlib.redirect_stdout(tee), contextlib.redirect_stderr(tee):
                fn = resolve_runner(spec.runner, allowed_runners)
                result = fn(**spec.parameters)
                measures, contours, tables, summary = _record_parts(result)
        except Exception as exc:  # a failed run is a result, never a crash of the sweep
            status = "failed"
            first_line = (str(exc).strip().splitlines() or [""])[0]
            reason = f"{type(exc).__name__}: {first_line}"
            tb = _traceback.format_exc()
            history = getattr(exc, "history", None) or getattr(exc, "residual_history", None)
            if history is not None:
                summary["residual_history"] = _store._jsonable(history)
            kind = getattr(exc, "reason", None)  # SimulationError: "cell touches wall" …
            if isinstance(kind, str):
                summary["failure_kind"] = kind
            partial = getattr(exc, "partial", None)   # a passage's states before its stop: kept
            if partial is not None:
                try:
                    measures, contours, tables, part_summary = _record_parts(partial)
                    summary = {**part_summary, **summary}
                except TypeError as why:   # not a result the store can hold: say so
                    summary["partial_not_kept"] = str(why)
            fh.write(tb)
        finally:
            root.removeHandler(handler)
        wall = time.perf_counter() - t0
        record = _store.RunRecord(
            run_id=spec.run_id, parameters=dict(spec.parameters), runner=spec.runner,
            status=status, reason=reason, traceback=tb, measures=measures, contours=contours,
            tables=tables, summary=summary, started=started, finished=_store.utc_now(),
            wall_time_s=wall, host=host, code_version=code_version)
        try:
            _store.write_run_file(result_path, record)
        except Exception as exc:  # e.g. a table the store cannot hold: keep the failure
            status = "failed"
            reason = f"result could not be stored: {type(exc).__name__}: {exc}"
            fh.write(_traceback.format_exc())
            record = dataclasses.replace(record, status=status, reason=reason,
                                         traceback=_traceback.format_exc(),
                                         measures=pd.DataFrame(), contours=None, tables={})
            _store.write_run_file(result_path, record)
        fh.write(f"=== attempt {attempt} finished {_store.utc_now()} status {status} "
                 f"wall {wall:.3f} s{(' reason ' + reason) if reason else ''}\n")
    return {"run_id": spec.run_id, "status": status, "reason": reason, "wall_time_s": wall}


# ----------------------------------------------------------------------------
# the sweep
# ----------------------------------------------------------------------------
@dataclass
class SweepReport:
    """What a session did: counts, the per-run status table and the store path."""

    out_dir: pathlib.Path
    n_runs: int
    n_skipped: int
    n_done: int
    n_failed: int
    seconds: float
    status: pd.DataFrame
    store_path: pathlib.Path | None = None
    failures: list = field(default_factory=list)

    def summary(self) -> str:
        done_total = int((self.status["status"] == "done").sum())
        failed_total = int((self.status["status"] == "failed").sum())
        lines = [f"{self.n_runs} runs: {self.n_skipped} already finished (skipped), "
                 f"{self.n_done} done and {self.n_failed} failed in this session "
                 f"({self.seconds:.1f} s)",
                 f"in total {done_total} done, {failed_total} failed, "
                 f"{self.n_runs - done_total - failed_total} pending"]
        failed = self.status[self.status["status"] == "failed"]
        for _, row in failed.head(10).iterrows():
            lines.append(f"  failed {row['run_id']} ({row['label']}): {row['reason']}")
        if len(failed) > 10:
            lines.append(f"  … and {len(failed) - 10} more failures (see sweep.log)")
        if self.store_path is not None:
            lines.append(f"reference-curve store: {self.store_path}")
        return "\n".join(lines)


def _log(out_dir, text: str) -> None:
    with open(pathlib.Path(out_dir) / "sweep.log", "a", encoding="utf-8") as fh:
        fh.write(f"{_store.utc_now()} {text}\n")


def sweep_status(config: SweepConfig, out_dir) -> pd.DataFrame:
    """Status of every run of ``config`` in ``out_dir``: done, failed, pending or damaged.

    Columns ``run_id``, ``label``, ``status``, ``reason``, ``finished``,
    ``wall_time_s``, ``attempts`` (attempt headers in the run log).
    """
    import h5py

    rows = []
    for spec in config.runs:
        path, log_path = _paths(out_dir, spec.run_id)
        row = {"run_id": spec.run_id, "label": spec.label, "status": "pending", "reason": "",
               "finished": "", "wall_time_s": np.nan,
               "attempts": _attempt_number(log_path) - 1}
        if path.exists():
            try:
                with h5py.File(path, "r") as h5:
                    g = h5["runs"][spec.run_id]
                    row.update(status=str(g.attrs["status"]), reason=str(g.attrs["reason"]),
                               finished=str(g.attrs["finished"]),
                               wall_time_s=float(g.attrs["wall_time_s"]))
            except (OSError, KeyError) as exc:
                row.update(status="damaged", reason=f"{type(exc).__name__}: {exc}")
        rows.append(row)
    return pd.DataFrame(rows, columns=["run_id", "label", "status", "reason", "finished",
                                       "wall_time_s", "attempts"])


def _claim(out_dir: pathlib.Path) -> pathlib.Path:
    """One driver per output folder: a lock file naming host and pid (stale locks are taken over)."""
    lock = out_dir / ".sweep.lock"
    if lock.exists():
        try:
            info = json.loads(lock.read_text())
        except (OSError, ValueError):
            info = {}
        if info.get("host") == socket.gethostname() and info.get("pid") != os.getpid():
            try:
                os.kill(int(info["pid"]), 0)
            except (ProcessLookupError, ValueError, KeyError, TypeError):
                pass  # the previous driver is gone (killed): take over
            except PermissionError:
                raise RuntimeError(f"{out_dir} is in use by another sweep (pid {info['pid']})")
            else:
                raise RuntimeError(f"{out_dir} is in use by another sweep (pid {info['pid']}); "
                                   "wait for it or stop it first")
    lock.write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                                "since": _store.utc_now()}))
    return lock


def _prepare(config: SweepConfig, out_dir: pathlib.Path, retry_failed: bool):
    """Pending specs; damaged results are moved aside, leftovers of killed writes removed."""
    (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    (out_dir / "logs").mkdir(parents=True, exist_ok=True)
    from rtdc_analysis.io import atomic

    for tmp in atomic.remove_stale_temporaries(out_dir / "runs"):
        _log(out_dir, f"removed unfinished write {tmp.name}")  # a killed write: redone
    pending, skipped = [], 0
    for spec in config.runs:
        path, _ = _paths(out_dir, spec.run_id)
        if path.exists():
            reason = _store.verify_run_file(path, spec.run_id)
            if reason:
                aside = path.with_name(f"{path.name}.damaged-{int(time.time())}")
                os.replace(path, aside)
                _log(out_dir, f"run {spec.run_id}: damaged result moved to {aside.name} "
                     f"({reason}); redoing it")
            else:
                with _store._open(path) as h5:
                    status = str(h5["runs"][spec.run_id].attrs["status"])
                if status == "done" or (status == "failed" and not retry_failed):
                    skipped += 1
                    continue
        pending.append(spec)
    return pending, skipped


def _write_manifest(config: SweepConfig, out_dir: pathlib.Path, version: str) -> None:
    manifest = {"name": config.name, "runner": config.runner, "description": config.description,
                "source": config.source, "config": config.text, "code_version": version,
                "written": _store.utc_now(),
                "runs": [{"run_id": r.run_id, "label": r.label, "runner": r.runner,
                          "parameters": _store._jsonable(r.parameters)} for r in config.runs]}
    from rtdc_analysis.io import atomic

    atomic.write_text(out_dir / "sweep.json", json.dumps(manifest, indent=1), overwrite=True)


#: the interface the services we start listen on
LOOPBACK = "127.0.0.1"

#: times a run is retried on another worker after its worker died, before it is
#: recorded as failed (dask's default, 3, repeats a crashing simulation four times)
ALLOWED_WORKER_DEATHS = 1


def _start_client(scheduler, workers):
    import dask
    from dask.distributed import Client, LocalCluster

    if scheduler is None:
        with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_WORKER_DEATHS}):
            # scheduler, workers and dashboard on the loopback interface only
            cluster = LocalCluster(n_workers=max(1, int(workers)), threads_per_worker=1,
                                   processes=True, host=LOOPBACK,
                                   dashboard_address=f"{LOOPBACK}:0",
                                   silence_logs=logging.CRITICAL)
        return Client(cluster), cluster
    return Client(scheduler), None


def run_sweep(config: SweepConfig | str | os.PathLike, out_dir, *, scheduler: str | None = None,
              workers: int = 2, retry_failed: bool = False, progress: bool = True,
              collect_store: bool = True, allowed_runners=()) -> SweepReport:
    """Run every unfinished run of ``config`` and collect the store; safe to restart.

    ``scheduler``: None (a LocalCluster of ``workers`` processes, 1 thread
    each), ``"sync"`` (in this process, one after the other) or the address
    of a running dask scheduler (``"tcp://host:8786"``; its workers must see
    ``out_dir``). ``retry_failed`` redoes runs recorded as failed. Returns a
    :class:`SweepReport`; ``OUT/store.h5`` holds every finished run.

    ``allowed_runners``: ``"module:function"`` runners the caller trusts (see
    the module docstring); a config naming any other is refused before
    anything runs.

    In a script, call it under ``if __name__ == "__main__":``: the local
    cluster starts its worker processes by re-importing the main module.
    """
    if not isinstance(config, SweepConfig):
        config = load_config(config)
    allowed_runners = tuple(allowed_runners or ())
    for name in sorted({r.runner for r in config.runs}):
        check_runner_allowed(name, allowed_runners)  # before any file or process is made
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    lock = _claim(out_dir)
    version = _store.code_version()
    try:
        _write_manifest(config, out_dir, version)
        pending, skipped = _prepare(config, out_dir, retry_failed)
        _log(out_dir, f"session pid {os.getpid()}: {len(config.runs)} runs, {skipped} finished "
             f"before (skipped), {len(pending)} to do; scheduler "
             f"{scheduler or f'local cluster of {workers} workers'}")
        for spec in pending:
            # fail early on a misspelt runner, before the cluster starts
            resolve_runner(spec.runner, allowed_runners)
        counts = {"done": 0, "failed": 0}
        bar = None
        if progress and pending:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(pending), desc=f"sweep {config.name}", unit="run")

        def finished(outcome):
            counts[outcome["status"]] += 1
            why = f" {outcome['reason']}" if outcome["reason"] else ""
            _log(out_dir, f"run {outcome['run_id']} {outcome['status']} "
                 f"({outcome['wall_time_s']:.2f} s){why}")
            if bar is not None:
                bar.update(1)
                bar.set_postfix(failed=counts["failed"])

        if pending and scheduler == "sync":
            for spec in pending:
                finished(execute_run(spec, out_dir, version, allowed_runners))
        elif pending:
            _run_distributed(pending, out_dir, version, scheduler, workers, finished,
                             allowed_runners)
        if bar is not None:
            bar.close()
        status = sweep_status(config, out_dir)
        store_path = None
        if collect_store:
            files = [_paths(out_dir, r)[0] for r in status.loc[
                status["status"].isin(["done", "failed"]), "run_id"]]
            store_path = _store.collect(files, out_dir / "store.h5")
        _log(out_dir, f"session pid {os.getpid()} ended: {counts['done']} done, "
             f"{counts['failed']} failed")
        failures = status[status["status"] == "failed"][["run_id", "label", "reason"]]
        return SweepReport(out_dir, len(config.runs), skipped, counts["done"], counts["failed"],
                           time.perf_counter() - t0, status, store_path,
                           failures.to_dict("records"))
    finally:
        with contextlib.suppress(OSError):
            lock.unlink()


def _run_distributed(pending, out_dir, version, scheduler, workers, finished,
                     allowed_runners=()) -> None:
    from dask.distributed import as_completed

    client, cluster = _start_client(scheduler, workers)
    try:
        specs, futures = {}, []
        for spec in pending:
            fut = client.submit(execute_run, spec, str(out_dir), version, allowed_runners,
                                pure=False,
                                key=f"run-{spec.run_id}-{time.time_ns()}")
            specs[fut.key] = spec
            futures.append(fut)
        for fut in as_completed(futures):
            spec = specs[fut.key]
            try:
                outcome = fut.result()
            except Exception as exc:  # the worker died (KilledWorker) or could not unpickle
                outcome = _record_crash(spec, out_dir, version, exc)
            finished(outcome)
            fut.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _record_crash(spec: RunSpec, out_dir, version: str, exc: Exception) -> dict:
    """Record a run whose worker died as failed (the driver writes it)."""
    result_path, log_path = _paths(out_dir, spec.run_id)
    reason = f"worker lost while running ({type(exc).__name__}: {exc})".splitlines()[0]
    now = _store.utc_now()
    rec = _store.RunRecord(run_id=spec.run_id, parameters=dict(spec.parameters),
                           runner=spec.runner, status="failed", reason=reason,
                           traceback="".join(_traceback.format_exception(exc)),
                           started="", finished=now, code_version=version)
    intact_done = False
    if result_path.exists() and not _store.verify_run_file(result_path, spec.run_id):
        with _store._open(result_path) as h5:
            intact_done = str(h5["runs"][spec.run_id].attrs["status"]) == "done"
    if not intact_done:  # the worker may have written its result just before it died
        _store.write_run_file(result_path, rec)
    with open(log_path, "a", encoding="utf-8") as fh:
        fh.write(f"=== driver {now}: {reason}\n")
    return {"run_id": spec.run_id, "status": "failed", "reason": reason,
            "wall_time_s": float("nan")}
