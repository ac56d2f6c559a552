"""A library of simulated passages on a tensor grid (r, E, η_c), and its interpolation.

The library holds, for every grid node (radius r [µm], Young's modulus E [Pa],
cell viscosity η_c [Pa s]; seed (3.5)–(3.7)), the curves a camera sees along
the channel — ``area_um``, ``deform`` (3.18), ``inert_ratio_sq`` (I², (3.19)),
``deform_even``/``deform_odd`` (App. 3A), ``volume_rot`` (§3.6), the time since
the inlet ``time_s`` and ``velocity_m_s`` — resampled on one grid of positions
x [µm] (inlet at 0; cell centroid). Nodes whose simulation failed (or that
end before the last x) hold NaN beyond what was simulated.

:func:`interpolation_weights` gives the cubic-spline weights along one axis
— in ln r, ln E, ln η_c; area and D in log — so a curve at any (r, E, η_c)
inside the grid is a weighted sum of the node curves (exact at the nodes,
C² between them); :meth:`PassageLibrary.curve` evaluates it.

Built from a sweep store (:func:`library_from_store`; the sweep config
``rtdc_analysis/configs/passage_library.toml``) or from any function of
(r, E, η, x) (:func:`library_from_model`, e.g. for tests). Stored as one
compressed ``.npz`` (float32 curves, JSON metadata: the grid, the
simulation parameters and the code version of every run).

Regenerate the bundled library::

    OMP_NUM_THREADS=1 nice -n 10 rtdc-analysis sweep passage_library -o LIB --workers 1
    python -m rtdc_analysis.passage_library LIB/store.h5 -o rtdc_analysis/data/passage_library.npz
"""
from __future__ import annotations

import json
import math
import pathlib
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from rtdc_analysis.errors import InputError

__all__ = [
    "LIBRARY_MEASURES",
    "DEFAULT_X_UM",
    "BUNDLED_LIBRARY_PATH",
    "PassageLibrary",
    "interpolation_weights",
    "LOG_MEASURES",
    "library_from_model",
    "library_from_store",
    "fill_failed_nodes",
    "bundled_library",
]

FORMAT = "rtdc-analysis passage library"
FORMAT_VERSION = 1

#: the curves of a library (names of the simulator's measures; I² = inert_ratio_raw²)
LIBRARY_MEASURES = ("time_s", "velocity_m_s", "area_um", "deform", "inert_ratio_sq",
                    "deform_even", "deform_odd", "volume_rot")

#: positions of the resampled curves [µm after the inlet]
DEFAULT_X_UM = np.arange(-60.0, 300.0 + 0.5, 1.0)

#: the bundled library (absent until a library sweep has been bundled)
BUNDLED_LIBRARY_PATH = pathlib.Path(__file__).parent / "data" / "passage_library.npz"

#: the grid axes; all interpolated in log (power laws in r and E, e.g. D ∝ r²/E, are then
#: linear), as are the positive measures in :data:`LOG_MEASURES`
AXES = ("radius_um", "emodulus_pa", "viscosity_pa_s")
LOG_AXES = (True, True, True)
LOG_MEASURES = ("area_um", "deform", "volume_rot")


def _axis_coordinate(values, log: bool) -> np.ndarray:
    v = np.asarray(values, float)
    return np.log(v) if log else v


def interpolation_weights(nodes, u, *, derivative: bool = False):
    """Cubic-spline weights of the points ``u`` on the increasing ``nodes`` (n,).

    The not-a-knot cubic spline through the nodes is linear in the node
    values, so its weights are the splines of the unit vectors: exact at the
    nodes and for cubics, C². (Against the local Catmull–Rom slopes it
    halves the interpolation error of the library's D(x) at the held-out
    points; benchmarks/README.md, "Passage library".) Returns ``w``
    (len(u), n) with y(u) = w @ y_nodes, and with ``derivative`` also
    ``dw/du``. Points outside [nodes[0], nodes[-1]] are clipped to the end
    (the caller flags them). Two nodes interpolate linearly, three by the
    parabola, one gives weight 1.
    """
    from scipy.interpolate import CubicSpline

    x = np.asarray(nodes, float)
    u = np.atleast_1d(np.asarray(u, float))
    n = x.size
    if n == 1:
        w, dw = np.ones((u.size, 1)), np.zeros((u.size, 1))
        return (w, dw) if derivative else w
    uc = np.clip(u, x[0], x[-1])
    spline = CubicSpline(x, np.eye(n), axis=0, bc_type="not-a-knot")   # 2 nodes: the line
    return (spline(uc), spline(uc, 1)) if derivative else spline(uc)


@dataclass
class PassageLibrary:
    """Curves of simulated passages on a tensor grid (units in the names).

    ``radius_um`` (nr,), ``emodulus_pa`` (nE,), ``viscosity_pa_s`` (nη,):
    the increasing grid axes; ``x_um`` (nx,): the positions after the inlet;
    ``curves``: measure name → array (nr, nE, nη, nx); ``meta``: how it was
    made (``code_versions``, ``parameters`` of the runs, ``source``, …);
    ``filled`` (nr, nE, nη): nodes whose simulation failed and whose curves
    were extrapolated from their neighbours (:func:`fill_failed_nodes`).
    """

    radius_um: np.ndarray
    emodulus_pa: np.ndarray
    viscosity_pa_s: np.ndarray
    x_um: np.ndarray
    curves: dict
    meta: dict = field(default_factory=dict)
    filled: np.ndarray | None = None

    def __post_init__(self):
        for name in AXES + ("x_um",):
            v = np.asarray(getattr(self, name), float)
            if v.ndim != 1 or v.size < 1 or not np.all(np.isfinite(v)) or np.any(np.diff(v) <= 0):
                raise InputError(f"library axis {name} must be finite and strictly increasing, got {v}")
            setattr(self, name, v)
        if self.x_um.size < 2:
            raise InputError("a library needs at least 2 positions x_um")
        shape = self.shape + (self.x_um.size,)
        if not self.curves:
            raise InputError("a library needs at least one curve")
        out = {}
        for key, arr in self.curves.items():
            a = np.asarray(arr, np.float32)
            if a.shape != shape:
                raise InputError(f"curve {key!r} has shape {a.shape}, expected {shape} (r, E, η, x)")
            out[str(key)] = a
        self.curves = out
        self.meta = dict(self.meta)
        self.filled = (np.zeros(self.shape, bool) if self.filled is None
                       else np.asarray(self.filled, bool).reshape(self.shape))

    # -- grid --------------------------------------------------------------------
    @property
    def shape(self) -> tuple:
        """(nr, nE, nη)."""
        return (self.radius_um.size, self.emodulus_pa.size, self.viscosity_pa_s.size)

    @property
    def measures(self) -> tuple:
        return tuple(self.curves)

    def axis_coordinates(self) -> list:
        """The interpolation coordinates of the axes (ln r, ln E, ln η)."""
        return [_axis_coordinate(getattr(self, a), log) for a, log in zip(AXES, LOG_AXES)]

    def valid_nodes(self, measures: Sequence[str] | None = None,
                    x_range_um: tuple | None = None) -> np.ndarray:
        """(nr, nE, nη) bool: the node's curves are finite over ``x_range_um`` (default all x)."""
        sel = slice(None)
        if x_range_um is not None:
            sel = (self.x_um >= x_range_um[0]) & (self.x_um <= x_range_um[1])
        ok = np.ones(self.shape, bool)
        for m in measures or self.measures:
            ok &= np.all(np.isfinite(self.curves[m][..., sel]), axis=-1)
        return ok

    def grid_table(self):
        """One row per node: r, E, η, τ = η/E and whether its curves are complete."""
        import pandas as pd

        r, e, eta = np.meshgrid(self.radius_um, self.emodulus_pa, self.viscosity_pa_s, indexing="ij")
        return pd.DataFrame({"radius_um": r.ravel(), "emodulus_pa": e.ravel(),
                             "viscosity_pa_s": eta.ravel(), "tau_s": (eta / e).ravel(),
                             "complete": self.valid_nodes().ravel()})

    def contains(self, radius_um, emodulus_pa, viscosity_pa_s) -> np.ndarray:
        """Whether the points lie inside the grid's box (element-wise)."""
        out = np.ones(np.broadcast(radius_um, emodulus_pa, viscosity_pa_s).shape, bool)
        for ax, v in zip(AXES, (radius_um, emodulus_pa, viscosity_pa_s)):
            a = getattr(self, ax)
            out &= (np.asarray(v) >= a[0] * (1 - 1e-12)) & (np.asarray(v) <= a[-1] * (1 + 1e-12))
        return out

    # -- interpolation -------------------------------------------------------------
    def weights(self, radius_um, emodulus_pa, viscosity_pa_s, *, derivative: bool = False):
        """Per axis the spline weights (and d/du with ``derivative``) of the points."""
        coords = self.axis_coordinates()
        vals = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, float))
                                     for v in (radius_um, emodulus_pa, viscosity_pa_s)))
        out = []
        for c, v, log in zip(coords, vals, LOG_AXES):
            out.append(interpolation_weights(c, _axis_coordinate(v.ravel(), log), derivative=derivative))
        return out

    def curve(self, radius_um: float, emodulus_pa: float, viscosity_pa_s: float,
              measure: str = "deform", x_um=None) -> np.ndarray:
        """The interpolated curve of ``measure`` at one (r, E, η), on ``x_um`` (default the library's)."""
        if measure not in self.curves:
            raise InputError(f"the library has no curve {measure!r}; it has {self.measures}")
        wr, we, wh = (w[0] for w in self.weights(radius_um, emodulus_pa, viscosity_pa_s))
        nodes = self.curves[measure].astype(float)
        log = measure in LOG_MEASURES
        with np.errstate(invalid="ignore", divide="ignore"):
            y = np.einsum("a,b,c,abcx->x", wr, we, wh, np.log(nodes) if log else nodes)
        y = np.exp(y) if log else y
        if x_um is None:
            return y
        return np.interp(np.asarray(x_um, float), self.x_um, y, left=np.nan, right=np.nan)

    def interpolation_error(self, curves: Mapping | None = None, *, per_axis: bool = False) -> dict:
        """Estimated interpolation error of every node's curves (same shape), per measure.

        In the space the curves are interpolated in (log for :data:`LOG_MEASURES`).
        Along each axis with ≥ 3 nodes every interior node is predicted from
        the grid without it (leave-one-out, the spacing doubled there); cubic-spline
        error grows as h⁴, so a quarter of that miss (a factor 4 of margin on
        1/16: true errors of an analytic model are a median 0.45× and a 90th
        percentile 0.74× the estimate) bounds the error inside a cell of the real grid; the ends
        take their neighbour's. Along an axis of 2 nodes (linear) a quarter of
        the nodes' difference; of 1 node, none. Axes add in quadrature.
        ``curves``: other curves on the same grid (e.g. the camera's view).
        ``per_axis``: instead, per measure the signed estimates along each axis
        (3, *shape), whose shape along x says which parameter the error moves.
        """
        curves = self.curves if curves is None else curves
        coords = self.axis_coordinates()
        out = {}
        for m, arr in curves.items():
            a = np.asarray(arr, float)
            if m in LOG_MEASURES:
                with np.errstate(invalid="ignore", divide="ignore"):
                    a = np.log(a)
            signed = np.stack([_leave_one_out_error(a, c, axis) for axis, c in enumerate(coords)])
            out[m] = (signed if per_axis else np.sqrt(np.sum(signed**2, axis=0))).astype(np.float32)
        return out

    # -- storage ---------------------------------------------------------------------
    def save(self, path, *, overwrite: bool = False) -> pathlib.Path:
        """Write a compressed ``.npz`` atomically (float32 curves, JSON metadata)."""
        from rtdc_analysis.io import atomic

        path = pathlib.Path(path)
        if path.suffix != ".npz":
            raise InputError(f"{path}: a passage library is stored as .npz")
        meta = {"format": FORMAT, "format_version": FORMAT_VERSION, **self.meta}
        arrays = {"radius_um": self.radius_um, "emodulus_pa": self.emodulus_pa,
                  "viscosity_pa_s": self.viscosity_pa_s, "x_um": self.x_um,
                  "meta_json": np.array(json.dumps(_jsonable(meta), sort_keys=True)), "filled": self.filled}
        arrays.update({f"curve__{k}": v for k, v in self.curves.items()})
        with atomic.atomic_path(path, overwrite=overwrite, keep_suffix=True) as tmp:
            np.savez_compressed(tmp, **arrays)
        return path

    @classmethod
    def load(cls, path) -> "PassageLibrary":
        """Read a library written by :meth:`save`."""
        path = pathlib.Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such passage library")
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta_json"]))
            if meta.get("format") != FORMAT:
                raise InputError(f"{path} is not a passage library (format {meta.get('format')!r})")
            if int(meta.get("format_version", 0)) > FORMAT_VERSION:
                raise InputError(f"{path}: library format {meta['format_version']} is newer than this "
                                 f"code reads ({FORMAT_VERSION})")
            curves = {k[len("curve__"):]: z[k] for k in z.files if k.startswith("curve__")}
            filled = z["filled"] if "filled" in z.files else None
            return cls(z["radius_um"], z["emodulus_pa"], z["viscosity_pa_s"], z["x_um"], curves,
                       {**meta, "path": str(path)}, filled)


#: the leave-one-out miss of a node (grid spacing doubled) over the error inside a cell
LEAVE_ONE_OUT_SCALE = 0.25


def _leave_one_out_error(a: np.ndarray, coord: np.ndarray, axis: int) -> np.ndarray:
    """(prediction from the other nodes − a) · scale along ``axis``, ends copied from their neighbour."""
    n = coord.size
    a = np.moveaxis(a, axis, 0)
    err = np.zeros_like(a)
    if n == 2:
        err[:] = 0.25 * (a[1] - a[0])
    elif n >= 3:
        for k in range(1, n - 1):
            others = np.delete(np.arange(n), k)
            w = interpolation_weights(coord[others], coord[k:k + 1])[0]
            err[k] = LEAVE_ONE_OUT_SCALE * (np.tensordot(w, a[others], axes=(0, 0)) - a[k])
        err[0], err[-1] = err[1], err[-2]
    return np.moveaxis(np.where(np.isfinite(err), err, 0.0), 0, axis)


def _jsonable(obj):
    from rtdc_analysis.store import _jsonable as j

    return j(obj)


# ----------------------------------------------------------------------------
# building
# ----------------------------------------------------------------------------
def library_from_model(model: Callable, radius_um: Sequence[float], emodulus_pa: Sequence[float],
                       viscosity_pa_s: Sequence[float], *, x_um=DEFAULT_X_UM,
                       meta: Mapping | None = None) -> PassageLibrary:
    """A library from ``model(r, E, η, x_um) → {measure: curve over x_um}`` at every node."""
    x = np.asarray(x_um, float)
    shape = (len(radius_um), len(emodulus_pa), len(viscosity_pa_s), x.size)
    curves: dict = {}
    for i, r in enumerate(radius_um):
        for j, e in enumerate(emodulus_pa):
            for k, eta in enumerate(viscosity_pa_s):
                for key, y in model(float(r), float(e), float(eta), x).items():
                    curves.setdefault(key, np.full(shape, np.nan, np.float32))[i, j, k] = y
    return PassageLibrary(radius_um, emodulus_pa, viscosity_pa_s, x, curves,
                          {"source": "model", **dict(meta or {})})


def resample_measures(measures, x_um=DEFAULT_X_UM, *, inlet_x_um: float = 0.0) -> dict:
    """The library curves of one simulated passage (a measures table) on ``x_um``.

    Monotone cubic (PCHIP) in x between the stored states; NaN outside the
    simulated stretch. ``time_s`` becomes the time since the centroid crossed
    the inlet.
    """
    from scipy.interpolate import PchipInterpolator

    from rtdc_analysis.passages import crossing_time

    m = measures
    x = m["x_um"].to_numpy(float) - inlet_x_um
    order = np.flatnonzero(np.diff(x, prepend=-np.inf) > 0)  # strictly increasing states only
    x = x[order]
    grid = np.asarray(x_um, float)
    t = m["time_s"].to_numpy(float)[order]
    t_inlet = crossing_time(t, x, 0.0)
    cols = {"time_s": t - t_inlet, "velocity_m_s": m["velocity_m_s"].to_numpy(float)[order]}
    if "inert_ratio_raw" in m:
        cols["inert_ratio_sq"] = m["inert_ratio_raw"].to_numpy(float)[order] ** 2
    for key in ("area_um", "deform", "deform_even", "deform_odd", "volume_rot"):
        if key in m:
            cols[key] = m[key].to_numpy(float)[order]
    out = {}
    for key, y in cols.items():
        v = np.full(grid.shape, np.nan)
        ok = np.isfinite(y)       # a stopped run's last states may lack a measure
        if ok.sum() >= 2:
            inside = (grid >= x[ok][0]) & (grid <= x[ok][-1])
            v[inside] = PchipInterpolator(x[ok], y[ok])(grid[inside])
        out[key] = v
    return out


def library_from_store(stores, *, x_um=DEFAULT_X_UM, scene: str = "inflow",
                       fill_failed: bool = True) -> PassageLibrary:
    """A library from the inflow runs of sweep stores that lie on a tensor grid.

    The grid is the largest product of the radii, moduli and viscosities found
    such that every node has a run (runs off that grid — e.g. held-out points
    — are left out and listed in ``meta["off_grid_runs"]``). A node whose run
    failed (the simulator's stability limit, e.g. soft low-viscosity cells) is
    extrapolated from its neighbours beyond what it computed before its stop
    (:func:`fill_failed_nodes`) with ``fill_failed``, else NaN there;
    ``meta["failed_nodes"]`` lists them with the reason and the last x [µm]
    computed. Runs without a ``scene`` parameter (e.g. the ``analytic_passage``
    runner) count as ``scene``. A node run at several mesh levels takes the
    finest (soft cells need a finer mesh than the rest of the grid), of
    failed runs the finest, then the one that came furthest; nodes
    whose surface the simulator found under-resolved (a kinked rim,
    ``surface_resolved``) are listed in ``meta["unresolved_nodes"]`` as
    (r, E, η, mesh level, largest turn [°]).
    """
    import pandas as pd

    from rtdc_analysis.store import ReferenceStore

    if isinstance(stores, (str, pathlib.Path)):
        stores = [stores]
    records, failed = {}, {}
    for s in stores:
        for rec in ReferenceStore(s).records(status=None):
            p = rec.parameters
            if p.get("scene", scene) != scene:
                continue
            key = (float(p["radius_um"]), float(p["emodulus_pa"]), float(p["viscosity_pa_s"]))
            if rec.status == "done":
                if key not in records or _mesh_level(rec) > _mesh_level(records[key]):
                    records[key] = rec
            elif key not in failed or _failed_rank(rec) > _failed_rank(failed[key]):
                failed[key] = rec
    failed = {k: v for k, v in failed.items() if k not in records}
    if not records:
        raise InputError(f"no finished {scene} runs in {[str(s) for s in stores]}")
    keys = pd.DataFrame(list(records) + list(failed), columns=list(AXES))
    axes = _largest_full_grid(keys)
    grid = set(map(tuple, np.array(np.meshgrid(*axes, indexing="ij")).reshape(3, -1).T.tolist()))
    off = [k for k in records if k not in grid]
    x = np.asarray(x_um, float)
    shape = tuple(len(a) for a in axes) + (x.size,)
    curves = {m: np.full(shape, np.nan, np.float32) for m in LIBRARY_MEASURES}
    params, versions, walls, holes, unresolved = {}, set(), [], [], []
    for (i, r), (j, e), (k, eta) in ((a, b, c) for a in enumerate(axes[0]) for b in enumerate(axes[1])
                                     for c in enumerate(axes[2])):
        rec = records.get((r, e, eta))
        stopped = rec is None
        if stopped:
            rec = failed[(r, e, eta)]
            holes.append(((i, j, k), rec))
        if np.isfinite(_last_x_um(rec)):     # a stopped run: the states before its stop
            for key, y in resample_measures(rec.measures, x).items():
                if key in curves:
                    curves[key][i, j, k] = y
        if stopped:
            continue
        params[rec.run_id] = rec.parameters
        if rec.summary.get("surface_resolved") is False:
            unresolved.append([r, e, eta, int(rec.parameters.get("mesh_level", 0)),
                               float(rec.summary.get("surface_turn_max_deg", np.nan))])
        versions.add(rec.code_version)
        if np.isfinite(rec.wall_time_s):
            walls.append(rec.wall_time_s)
    meta = {"source": "simulation", "scene": scene, "stores": [str(pathlib.Path(s).resolve()) for s in stores],
            "parameters": params, "code_versions": sorted(versions),
            "wall_time_s_median": float(np.median(walls)) if walls else float("nan"),
            "wall_time_s_total": float(np.sum(walls)) if walls else float("nan"),
            "off_grid_runs": [list(k) for k in off],
            "unresolved_nodes": unresolved,
            "failed_nodes": [[float(axes[0][i]), float(axes[1][j]), float(axes[2][k]), rec.reason,
                              _last_x_um(rec) if np.isfinite(_last_x_um(rec)) else None]
                             for (i, j, k), rec in holes]}
    lib = PassageLibrary(axes[0], axes[1], axes[2], x, curves, meta)
    if fill_failed and holes:
        lib = fill_failed_nodes(lib, [h[0] for h in holes])
    return lib


def _mesh_level(record) -> int:
    return int(record.parameters.get("mesh_level", 0))


def _last_x_um(record) -> float:
    """The last position [µm] a run's curves reach (−inf without at least two states)."""
    m = record.measures
    return float(m["x_um"].max()) if "x_um" in m and len(m) >= 2 else -np.inf


def _failed_rank(record) -> tuple:
    """Of two failed runs of a node, the finer mesh, then the one that came further."""
    return _mesh_level(record), _last_x_um(record)


def fill_failed_nodes(library: PassageLibrary, nodes) -> PassageLibrary:
    """The library with the curves of ``nodes`` (index triples) extrapolated from their neighbours.

    Along η (then E, then r), in the log of the positive measures
    (:data:`LOG_MEASURES`): between complete nodes of the same (r, E) the
    spline through them (:func:`interpolation_weights`), beyond them the
    straight line in ln η through the two nearest. Where a node holds the curve of its run up to its
    stop, that part is kept and the extrapolation continues it, shifted to
    meet its last point. The nodes are marked in ``filled``; the fit flags
    estimates that lean on them.
    """
    coords = library.axis_coordinates()
    curves = {k: v.copy() for k, v in library.curves.items()}
    filled = library.filled.copy()
    todo = {tuple(int(v) for v in n) for n in nodes}
    for node in sorted(todo):
        for axis in (2, 1, 0):
            idx = list(node)
            line = []
            for k in range(library.shape[axis]):
                idx[axis] = k
                if k != node[axis] and tuple(idx) not in todo:
                    line.append(k)
            if len(line) < 2:
                continue
            u0 = coords[axis][node[axis]]
            if line[0] < node[axis] < line[-1]:   # inside: the spline through the complete nodes
                use = line
                w = interpolation_weights(coords[axis][line], [u0])[0]
            else:                                 # outside: the line through the two nearest
                use = sorted(line, key=lambda k: abs(k - node[axis]))[:2]
                ua, ub = coords[axis][use[0]], coords[axis][use[1]]
                w = np.array([(u0 - ub) / (ua - ub), (ua - u0) / (ua - ub)])
            along = list(node)
            along[axis] = use              # the curves of the nodes used, (len(use), nx)
            for key, arr in curves.items():
                log = key in LOG_MEASURES
                ys, own = arr[tuple(along)].astype(float), arr[node].astype(float)
                with np.errstate(invalid="ignore", divide="ignore"):
                    ys, own = (np.log(ys), np.log(own)) if log else (ys, own)
                y0 = np.tensordot(w, ys, axes=(0, 0))
                known = np.isfinite(own)
                if known.any():
                    last = np.flatnonzero(known)[-1]
                    y0 = np.where(known, own, y0 + (own[last] - y0[last]))
                arr[node] = np.exp(y0) if log else y0
            filled[node] = True
            break
    return PassageLibrary(library.radius_um, library.emodulus_pa, library.viscosity_pa_s, library.x_um,
                          curves, library.meta, filled)


def _largest_full_grid(keys) -> list:
    """Radii, moduli, viscosities whose product is fully present in ``keys`` (greedy, largest)."""
    present = set(map(tuple, keys[list(AXES)].to_numpy().tolist()))
    axes = [sorted(set(keys[a])) for a in AXES]

    def complete(ax):
        return all((r, e, h) in present for r in ax[0] for e in ax[1] for h in ax[2])

    # drop the value whose removal loses the fewest nodes until the product is complete
    while not complete(axes):
        best = None
        for d in range(3):
            if len(axes[d]) <= 1:
                continue
            for v in axes[d]:
                trial = [a if i != d else [w for w in a if w != v] for i, a in enumerate(axes)]
                have = sum((r, e, h) in present for r in trial[0] for e in trial[1] for h in trial[2])
                total = math.prod(len(a) for a in trial)
                score = (have == total, have)
                if best is None or score > best[0]:
                    best = (score, trial)
        if best is None:
            break
        axes = best[1]
    return [np.asarray(a, float) for a in axes]


def bundled_library() -> PassageLibrary:
    """The library bundled with the package (FileNotFoundError with the regenerate command)."""
    if not BUNDLED_LIBRARY_PATH.exists():
        raise FileNotFoundError(
            f"{BUNDLED_LIBRARY_PATH} is missing; build it with: rtdc-analysis sweep passage_library -o LIB "
            "--workers 1 && python -m rtdc_analysis.passage_library LIB/store.h5 -o "
            f"{BUNDLED_LIBRARY_PATH}")
    return PassageLibrary.load(BUNDLED_LIBRARY_PATH)


def main(argv=None) -> int:
    """``python -m rtdc_analysis.passage_library STORE… -o LIB.npz``: bundle sweep stores."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m rtdc_analysis.passage_library", description=main.__doc__)
    ap.add_argument("stores", nargs="+", help="sweep stores (OUT/store.h5 of the passage_library sweep)")
    ap.add_argument("-o", "--output", default=str(BUNDLED_LIBRARY_PATH), help="library file (.npz)")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    lib = library_from_store(args.stores)
    path = lib.save(args.output, overwrite=args.overwrite)
    n_ok = int(lib.valid_nodes().sum())
    print(f"{path}: {lib.shape} nodes ({n_ok} complete), {path.stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
