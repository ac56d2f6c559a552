"""The reference-curve store: simulated (or synthetic) curves per parameter set, in HDF5.

Every run of a sweep (:mod:`rtdc_analysis.sweep`) produces, for one parameter
set, a table of measures over time and channel position — one row per stored
state: ``time_s``, ``x_um``, ``velocity_m_s``, the true volume, and the
contour measures of :func:`rtdc_analysis.contour.measure` (``area_um``,
``deform``, ``inert_ratio_raw``, ``deform_even``, ``deform_odd``,
``volume_rot`` …; seed (3.18), (3.19), App. 3A, §3.6) — optionally with the
cell contour [µm] of every row and further tables (surface stresses). A run
that failed keeps its parameters and the reason instead (the stability map).

Layout (one HDF5 file, h5py; the same layout holds one run or many)::

    /                       attrs: format, format_version, created, code_version
    /runs/<run_id>          attrs: parameters (JSON), runner, status ("done" |
                            "failed"), reason, traceback, started, finished
                            (ISO 8601, UTC), wall_time_s, host, code_version,
                            summary (JSON scalars), checksum
    /runs/<run_id>/measures/<column>     1-D datasets; attrs columns (JSON order)
    /runs/<run_id>/contours/points       (M, 2) float64 [µm]; offsets (n + 1,)
    /runs/<run_id>/tables/<name>/<column>

Writes are atomic: a file is written under a temporary name in the same
folder and renamed over the target (:func:`os.replace`) only when complete, so
a reader — or a resumed sweep — never sees half a result. A checksum of the
stored arrays (blake2b) lets :func:`verify_run_file` tell an intact file from a
damaged one.

Read back as pandas: :meth:`ReferenceStore.runs` (one row per run: status,
reason, every parameter and summary value), :meth:`ReferenceStore.curves`
(the long table of all measures with the run's parameters beside each row),
:meth:`ReferenceStore.measures` and :meth:`ReferenceStore.contours` of one run.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import pathlib
import socket
import subprocess
from dataclasses import dataclass, field
from typing import Iterable, Mapping

import numpy as np
import pandas as pd

from rtdc_analysis.errors import InputError

__all__ = [
    "RunRecord",
    "ReferenceStore",
    "StoreFormatError",
    "write_run_file",
    "write_store",
    "read_run_file",
    "verify_run_file",
    "collect",
    "code_version",
    "utc_now",
]

FORMAT = "rtdc-analysis reference curves"
FORMAT_VERSION = 1
STATUSES = ("done", "failed")


class StoreFormatError(InputError):
    """A file is not a reference-curve store, or its contents are damaged."""


def utc_now() -> str:
    """The current time, ISO 8601 in UTC with microseconds (sortable)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds")


def code_version() -> str:
    """``rtdc-analysis <version>`` plus the git commit of the source tree when known.

    ``+dirty`` marks uncommitted changes in the package sources, so a stored
    curve says exactly which code made it.
    """
    from rtdc_analysis import __version__

    text = f"rtdc-analysis {__version__}"
    root = pathlib.Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return text
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
                                capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--",
                                "rtdc_analysis"], capture_output=True, text=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return text
    if commit:
        text += f" (git {commit}{'+dirty' if dirty else ''})"
    return text


def _jsonable(obj):
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        obj = float(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return str(obj)  # JSON has no NaN/inf; "nan", "inf" read back as strings
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    return str(obj)


def _dumps(obj) -> str:
    return json.dumps(_jsonable(obj), sort_keys=True, allow_nan=False)


_NONFINITE = {"nan": float("nan"), "inf": float("inf"), "-inf": float("-inf")}


def _loads(text: str):
    """JSON back to Python, with the strings "nan", "inf", "-inf" as floats again."""
    def fix(v):
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fix(x) for x in v]
        if isinstance(v, str) and v in _NONFINITE:
            return _NONFINITE[v]
        return v

    return fix(json.loads(text or "{}"))


@dataclass
class RunRecord:
    """One run of a sweep: its parameters and either its curves or why it failed.

    ``measures``: one row per stored state (``time_s``, ``x_um``,
    ``velocity_m_s``, measures …); ``contours``: optional list of (n_i, 2)
    contours [µm], one per row of ``measures``; ``tables``: further named
    tables; ``summary``: scalars (e.g. fitted τ, wall time of the solver);
    ``status`` "done" or "failed" with ``reason`` (one line) and
    ``traceback``.
    """

    run_id: str
    parameters: dict
    runner: str = ""
    status: str = "done"
    reason: str = ""
    traceback: str = ""
    measures: pd.DataFrame = field(default_factory=pd.DataFrame)
    contours: list | None = None
    tables: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    started: str = ""
    finished: str = ""
    wall_time_s: float = float("nan")
    host: str = field(default_factory=socket.gethostname)
    code_version: str = ""

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")
        if not self.run_id or "/" in self.run_id:
            raise ValueError(f"run_id must be a non-empty name without '/', got {self.run_id!r}")
        if not isinstance(self.measures, pd.DataFrame):
            self.measures = pd.DataFrame(self.measures)
        if self.contours is not None and len(self.contours) != len(self.measures):
            raise ValueError(f"run {self.run_id}: {len(self.contours)} contours for "
                             f"{len(self.measures)} rows of measures")


# ----------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------
def _write_table(group, df: pd.DataFrame, digest) -> None:
    import h5py

    cols = [str(c) for c in df.columns]
    if len(set(cols)) != len(cols):
        raise ValueError(f"duplicate column names in a table: {cols}")
    group.attrs["columns"] = json.dumps(cols)
    group.attrs["n_rows"] = len(df)
    for name, col in zip(cols, df.columns):
        values = df[col].to_numpy()
        if values.dtype == object or values.dtype.kind in "US":
            data = np.array(["" if v is None else str(v) for v in values], dtype=object)
            group.create_dataset(name, data=data, dtype=h5py.string_dtype())
            digest.update("\x1f".join(data.tolist()).encode())
        else:
            if values.dtype.kind not in "biuf":
                raise ValueError(f"column {name!r} has unsupported dtype {values.dtype}")
            group.create_dataset(name, data=values)
            digest.update(np.ascontiguousarray(values).tobytes())


def _write_run(h5, rec: RunRecord) -> None:
    runs = h5.require_group("runs")
    if rec.run_id in runs:
        raise ValueError(f"run {rec.run_id!r} is already in the store")
    g = runs.create_group(rec.run_id)
    digest = hashlib.blake2b(digest_size=16)
    attrs = {
        "parameters": _dumps(rec.parameters), "runner": rec.runner, "status": rec.status,
        "reason": rec.reason, "traceback": rec.traceback, "summary": _dumps(rec.summary),
        "started": rec.started, "finished": rec.finished, "host": rec.host,
        "code_version": rec.code_version,
    }
    for k, v in attrs.items():
        g.attrs[k] = v
        digest.update(f"{k}={v}".encode())
    g.attrs["wall_time_s"] = float(rec.wall_time_s)
    _write_table(g.create_group("measures"), rec.measures, digest)
    if rec.contours is not None:
        cg = g.create_group("contours")
        arrays = [np.asarray(c, dtype=float).reshape(-1, 2) for c in rec.contours]
        offsets = np.zeros(len(arrays) + 1, np.int64)
        offsets[1:] = np.cumsum([len(a) for a in arrays])
        points = np.concatenate(arrays) if arrays else np.zeros((0, 2))
        cg.create_dataset("points", data=points)
        cg.create_dataset("offsets", data=offsets)
        digest.update(points.tobytes())
        digest.update(offsets.tobytes())
    if rec.tables:
        tg = g.create_group("tables")
        for name in sorted(rec.tables):
            _write_table(tg.create_group(str(name)), pd.DataFrame(rec.tables[name]), digest)
    g.attrs["checksum"] = digest.hexdigest()


def _atomic_h5(path: pathlib.Path, fill) -> pathlib.Path:
    """Write an HDF5 file atomically (:mod:`rtdc_analysis.io.atomic`), replacing ``path``."""
    import h5py

    from rtdc_analysis.io import atomic

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic.atomic_path(path, overwrite=True) as tmp:
        with h5py.File(tmp, "w") as h5:
            h5.attrs["format"] = FORMAT
            h5.attrs["format_version"] = FORMAT_VERSION
            h5.attrs["created"] = utc_now()
            fill(h5)
    return path


def write_run_file(path, record: RunRecord) -> pathlib.Path:
    """Write one run as a store file, atomically (temporary file + rename)."""
    def fill(h5):
        h5.attrs["code_version"] = record.code_version
        _write_run(h5, record)

    return _atomic_h5(pathlib.Path(path), fill)


def write_store(path, records: Iterable[RunRecord]) -> pathlib.Path:
    """Write several runs into one store file, atomically (e.g. a curated subset of a sweep)."""
    records = list(records)
    ids = [r.run_id for r in records]
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate run ids: {sorted({i for i in ids if ids.count(i) > 1})}")
    versions = sorted({r.code_version for r in records if r.code_version})

    def fill(h5):
        h5.attrs["code_version"] = "; ".join(versions)
        h5.attrs["n_runs"] = len(records)
        for rec in records:
            _write_run(h5, rec)

    return _atomic_h5(pathlib.Path(path), fill)


# ----------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------
def _read_table(group, digest=None) -> pd.DataFrame:
    cols = json.loads(group.attrs["columns"])
    data = {}
    for c in cols:
        v = group[c][()]
        if v.dtype.kind in "OS":
            v = np.array([x.decode() if isinstance(x, bytes) else str(x) for x in v],
                         dtype=object)
            if digest is not None:
                digest.update("\x1f".join(v.tolist()).encode())
        elif digest is not None:
            digest.update(np.ascontiguousarray(v).tobytes())
        data[c] = v
    return pd.DataFrame(data, columns=cols)


def _open(path):
    import h5py

    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such reference-curve store")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise StoreFormatError(f"{path} is not a readable HDF5 file ({exc})") from None
    if h5.attrs.get("format") != FORMAT:
        h5.close()
        raise StoreFormatError(f"{path} is not an rtdc-analysis reference-curve store")
    return h5


def _record(g, run_id: str, *, check: bool = False) -> RunRecord:
    digest = hashlib.blake2b(digest_size=16) if check else None
    keys = ("parameters", "runner", "status", "reason", "traceback", "summary", "started",
            "finished", "host", "code_version")
    attrs = {k: str(g.attrs.get(k, "")) for k in keys}
    if digest is not None:
        for k in keys:
            digest.update(f"{k}={attrs[k]}".encode())
    measures = _read_table(g["measures"], digest)
    contours = None
    if "contours" in g:
        points = g["contours/points"][()]
        offsets = g["contours/offsets"][()]
        if digest is not None:
            digest.update(np.ascontiguousarray(points).tobytes())
            digest.update(np.ascontiguousarray(offsets).tobytes())
        contours = [points[offsets[i]:offsets[i + 1]] for i in range(len(offsets) - 1)]
    tables = {}
    if "tables" in g:
        for name in sorted(g["tables"]):
            tables[name] = _read_table(g["tables"][name], digest)
    if digest is not None and digest.hexdigest() != g.attrs.get("checksum"):
        raise StoreFormatError(f"run {run_id}: checksum mismatch (damaged data)")
    return RunRecord(run_id=run_id, parameters=_loads(attrs["parameters"]),
                     runner=attrs["runner"], status=attrs["status"], reason=attrs["reason"],
                     traceback=attrs["traceback"], measures=measures, contours=contours,
                     tables=tables, summary=_loads(attrs["summary"]),
                     started=attrs["started"], finished=attrs["finished"],
                     wall_time_s=float(g.attrs.get("wall_time_s", np.nan)),
                     host=attrs["host"], code_version=attrs["code_version"])


def read_run_file(path, *, check: bool = True) -> RunRecord:
    """The single run stored in ``path`` (checksum verified unless ``check=False``)."""
    with _open(path) as h5:
        runs = list(h5.get("runs", {}))
        if len(runs) != 1:
            raise StoreFormatError(f"{path} holds {len(runs)} runs, expected one")
        return _record(h5["runs"][runs[0]], runs[0], check=check)


def verify_run_file(path, run_id: str | None = None) -> str:
    """'' if ``path`` is a complete, intact run file (of ``run_id``), else the reason."""
    try:
        rec = read_run_file(path, check=True)
    except (OSError, StoreFormatError, KeyError, ValueError) as exc:
        return f"{type(exc).__name__}: {exc}"
    if run_id is not None and rec.run_id != run_id:
        return f"holds run {rec.run_id!r}, expected {run_id!r}"
    return ""


def collect(run_files: Iterable, store_path, *, check: bool = True) -> pathlib.Path:
    """Gather run files into one store file (atomically); later files win on equal ids.

    Damaged run files raise :class:`StoreFormatError` naming the file
    (``check=False`` skips the checksum test).
    """
    import h5py

    files = [pathlib.Path(p) for p in run_files]
    chosen: dict[str, pathlib.Path] = {}
    for f in files:
        if check:
            reason = verify_run_file(f)
            if reason:
                raise StoreFormatError(f"{f}: {reason}")
        with _open(f) as h5:
            for run_id in h5.get("runs", {}):
                chosen[run_id] = f
    versions = set()

    def fill(out):
        runs = out.create_group("runs")
        for run_id in sorted(chosen):
            with h5py.File(chosen[run_id], "r") as src:
                src.copy(src["runs"][run_id], runs, name=run_id)
                versions.add(str(src["runs"][run_id].attrs.get("code_version", "")))
        out.attrs["code_version"] = "; ".join(sorted(v for v in versions if v))
        out.attrs["n_runs"] = len(chosen)

    return _atomic_h5(pathlib.Path(store_path), fill)


class ReferenceStore:
    """Read access to a reference-curve store (a collected sweep or one run file).

    ``store.runs()`` — one row per run; ``store.curves(...)`` — every measure
    of every done run in one long table; ``store.measures(run_id)``,
    ``store.contours(run_id)``, ``store.record(run_id)`` — one run.
    """

    def __init__(self, path):
        self.path = pathlib.Path(path)
        with _open(self.path) as h5:
            self.code_version = str(h5.attrs.get("code_version", ""))
            self.created = str(h5.attrs.get("created", ""))
            self._ids = sorted(h5.get("runs", {}))

    def __len__(self) -> int:
        return len(self._ids)

    def __repr__(self) -> str:
        return f"ReferenceStore({str(self.path)!r}, {len(self)} runs)"

    @property
    def run_ids(self) -> list:
        return list(self._ids)

    def record(self, run_id: str, *, check: bool = False) -> RunRecord:
        with _open(self.path) as h5:
            if run_id not in h5.get("runs", {}):
                raise KeyError(f"no run {run_id!r} in {self.path}")
            return _record(h5["runs"][run_id], run_id, check=check)

    def records(self, status: str | None = "done"):
        """Iterate over the runs (only those with ``status``; None = all)."""
        for run_id in self._ids:
            rec = self.record(run_id)
            if status is None or rec.status == status:
                yield rec

    def measures(self, run_id: str) -> pd.DataFrame:
        return self.record(run_id).measures

    def contours(self, run_id: str) -> list:
        rec = self.record(run_id)
        if rec.contours is None:
            raise KeyError(f"run {run_id!r} has no stored contours")
        return rec.contours

    def runs(self) -> pd.DataFrame:
        """One row per run: ``run_id``, ``status``, ``reason``, ``runner``, the
        parameters (one column each), the summary values (prefixed ``summary_``
        when a parameter has the same name), ``n_rows``, ``wall_time_s``,
        ``started``, ``finished``, ``code_version``."""
        import h5py

        rows = []
        with h5py.File(self.path, "r") as h5:
            for run_id in self._ids:
                g = h5["runs"][run_id]
                params = _loads(g.attrs["parameters"])
                summary = _loads(g.attrs.get("summary", "{}"))
                row = {"run_id": run_id, "status": str(g.attrs["status"]),
                       "reason": str(g.attrs.get("reason", "")),
                       "runner": str(g.attrs.get("runner", ""))}
                for k, v in params.items():
                    row[k] = json.dumps(v) if isinstance(v, (list, dict)) else v
                for k, v in summary.items():
                    if k in params and _jsonable(params[k]) == _jsonable(v):
                        continue  # a result echoing its input parameter
                    key = f"summary_{k}" if k in row else k
                    row[key] = json.dumps(v) if isinstance(v, (list, dict)) else v
                row["n_rows"] = int(g["measures"].attrs.get("n_rows", 0))
                row["wall_time_s"] = float(g.attrs.get("wall_time_s", np.nan))
                for k in ("started", "finished", "code_version"):
                    row[k] = str(g.attrs.get(k, ""))
                rows.append(row)
        return pd.DataFrame(rows)

    def curves(self, columns: Iterable[str] | None = None, *, parameters="swept",
               **where) -> pd.DataFrame:
        """Long table of the measures of all done runs, with their parameters.

        ``columns`` limits the measure columns; ``where`` selects runs by
        parameter value (``store.curves(radius_um=5, scene="inflow")``; a list
        value matches any of its items). Parameter columns beside ``run_id``:
        ``parameters="swept"`` those that differ between the selected runs,
        ``"all"`` every parameter, or a list of names.
        """
        runs = self.runs()
        if len(runs) == 0:
            return pd.DataFrame()
        sel = runs["status"] == "done"
        for k, v in where.items():
            if k not in runs:
                raise KeyError(f"no parameter {k!r} in the store; known: "
                               f"{sorted(c for c in runs.columns)}")
            vals = v if isinstance(v, (list, tuple, set)) else [v]
            sel &= runs[k].isin(vals)
        runs = runs[sel]
        meta_cols = {"run_id", "status", "reason", "runner", "n_rows", "wall_time_s",
                     "started", "finished", "code_version"}
        names = [c for c in runs.columns if c not in meta_cols]
        if parameters == "swept":
            param_cols = [c for c in names if runs[c].astype(str).nunique() > 1]
        elif parameters == "all":
            param_cols = [c for c in names if runs[c].notna().any()]
        else:
            param_cols = [c for c in parameters if c in runs]
        parts = []
        for _, row in runs.iterrows():
            m = self.measures(row["run_id"])
            if columns is not None:
                m = m[[c for c in columns if c in m]]
            m = m.copy()
            m.insert(0, "run_id", row["run_id"])
            for j, c in enumerate(param_cols):
                if c not in m:
                    m.insert(1 + j, c, row[c])
            parts.append(m)
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
