"""The compiled contour kernels: C (``_kernels.c``) through ctypes, numba as fallback.

The C source is compiled once with the system's C compiler into a shared
library cached under ``$RTDC_ANALYSIS_CACHE_DIR`` (default
``~/.cache/rtdc-analysis``), named by a hash of the source and the flags, so
loading costs milliseconds (numba's cache costs ~1 s per process). Without a C
compiler, or with ``RTDC_ANALYSIS_KERNELS=numba``, the numba kernels of
:mod:`rtdc_analysis._contour_kernels` are used; both give bit-identical
results. Batches are split over threads (ctypes releases the GIL):
:func:`set_num_threads`, default all usable cores.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import threading

import numpy as np

# error codes and output columns: one definition for the C and the numba kernels
from rtdc_analysis._kernel_columns import (  # noqa: F401  (re-exported to the callers of this module)
    C_ARC_CV, C_AREA, C_CX, C_CY, C_D_EVEN, C_D_ODD, C_H_ARC_CV, C_H_AREA, C_H_CX, C_H_CY, C_H_MU02, C_H_MU20,
    C_H_PERIM, C_INTEGER, C_MU02, C_MU11, C_MU20, C_NPTS, C_PERIM, C_TURNING, C_VOL_ROT, C_VOLUME, C_XMAX,
    C_XMIN, C_YMAX, C_YMIN, CROSSING, FEW_POINTS, N_COLS, NON_FINITE, OK, SELF_INTERSECTING, ZERO_AREA)

_SOURCE = pathlib.Path(__file__).with_name("_kernels.c")
#: no fast-math and no FMA contraction: the same rounding as the numba kernels
_FLAGS = ["-O3", "-std=c99", "-fPIC", "-shared", "-fno-fast-math", "-ffp-contract=off"]
#: below this many items a batch runs in the calling thread
_MIN_PER_THREAD = 256

_lock = threading.Lock()
_lib = None
_backend = None
_num_threads = None


def cache_dir() -> pathlib.Path:
    env = os.environ.get("RTDC_ANALYSIS_CACHE_DIR")
    if env:
        return pathlib.Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "rtdc-analysis"


def _compiler() -> str | None:
    for cand in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cand and shutil.which(cand.split()[0]):
            return cand
    return None


def _library_path(cc: str, source: pathlib.Path) -> pathlib.Path:
    h = hashlib.sha256(source.read_bytes())
    h.update(" ".join([cc, *_FLAGS, sys.platform]).encode())
    return cache_dir() / f"{source.stem.lstrip('_')}-{h.hexdigest()[:16]}.so"


def build(verbose: bool = False, source: pathlib.Path = _SOURCE) -> pathlib.Path:
    """Compile ``source`` (the C kernels) into the cache; concurrent builds are safe."""
    cc = _compiler()
    if cc is None:
        raise OSError("no C compiler found (set CC)")
    path = _library_path(cc, source)
    if path.exists():
        return path
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: a private folder in the temporary directory
        folder = pathlib.Path(tempfile.gettempdir()) / f"rtdc-analysis-{getattr(os, 'getuid', lambda: 0)()}"
        folder.mkdir(mode=0o700, exist_ok=True)
        path = folder / path.name
        if path.exists():
            return path
    fd, tmp = tempfile.mkstemp(prefix=path.stem + ".", suffix=".tmp.so", dir=path.parent)
    os.close(fd)
    try:
        cmd = [*cc.split(), *_FLAGS, str(source), "-o", tmp, "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise OSError(f"compiling {source.name} failed: {res.stderr.strip()[:2000]}")
        if verbose:
            print(" ".join(cmd), file=sys.stderr)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


_P = ctypes.c_void_p
_I = ctypes.c_int64
_C = ctypes.c_int
_SIGNATURES = {
    "rtdc_n_cols": ([], _C),
    "rtdc_measure_range": ([_P, _P, _I, _I, _C, _C, _C, _I, _P, _P, _P, _P, _I, _I, _P, _P], _C),
    "rtdc_fourier_single": ([_P, _I, _I, _P, _P, _I, _P, _P, _P, _P], _C),
    "rtdc_areas_range": ([_P, _P, _I, _I, _P], None),
    "rtdc_mask_bboxes_range": ([_P, _I, _I, _I, _I, _P], _C),
    "rtdc_pack_crops_range": ([_P, _I, _I, _P, _P, _P, _I, _I, _I], None),
    "rtdc_gather_range": ([_P, _P, _P, _P, _P, _I, _I, _P], None),
    "rtdc_tri_locate": ([_I, _P, _I, _P, _P, _P, _P, _P, _P, _P, _P, _P], None),
}


def _load_c():
    lib = ctypes.CDLL(str(build()))
    for name, (args, res) in _SIGNATURES.items():
        fn = getattr(lib, name)
        fn.argtypes = args
        fn.restype = res
    if lib.rtdc_n_cols() != N_COLS:
        raise OSError("kernel library does not match this module")
    return lib


def backend() -> str:
    """``"c"`` or ``"numba"``: the kernels in use (loaded on first call)."""
    global _lib, _backend
    if _backend is None:
        with _lock:
            if _backend is None:
                choice = os.environ.get("RTDC_ANALYSIS_KERNELS", "auto").lower()
                if choice not in ("auto", "c", "numba"):
                    raise ValueError(f"RTDC_ANALYSIS_KERNELS must be auto, c or numba, "
                                     f"got {choice!r}")
                if choice != "numba":
                    try:
                        _lib = _load_c()
                    except OSError as exc:
                        if choice == "c":
                            raise
                        print(f"rtdc-analysis: warning: C kernels unavailable ({exc}); "
                              "using numba", file=sys.stderr)
                _backend = "c" if _lib is not None else "numba"
    return _backend


_csv_rows = None


def csv_rows():
    """The C row formatter of :mod:`rtdc_analysis.io.columns_csv`, or None (no compiler,
    or Python's float formatting not reachable from a library)."""
    global _csv_rows
    if _csv_rows is None:
        with _lock:
            if _csv_rows is None:
                fn = False
                if os.environ.get("RTDC_ANALYSIS_KERNELS", "auto").lower() != "numba":
                    try:
                        lib = ctypes.PyDLL(str(build(source=_SOURCE.with_name("_csvfmt.c"))))
                        fn = lib.rtdc_csv_rows
                        fn.argtypes = [_I, _I, _P, _P, _P, _P, _P, _I]
                        fn.restype = _I
                    except (OSError, AttributeError):
                        fn = False
                _csv_rows = fn
    return _csv_rows or None


def _numba():
    from rtdc_analysis import _contour_kernels

    return _contour_kernels


def get_num_threads() -> int:
    if _num_threads is not None:
        return _num_threads
    env = os.environ.get("RTDC_ANALYSIS_NUM_THREADS") or os.environ.get("NUMBA_NUM_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def set_num_threads(n: int | None) -> None:
    """Threads per batch (None: the default again)."""
    global _num_threads
    _num_threads = None if n is None else max(1, int(n))
    if backend() == "numba":
        import numba

        numba.set_num_threads(min(get_num_threads(), numba.config.NUMBA_NUM_THREADS))


def _ranges(n: int, weights: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Contiguous ranges of ~equal weight (points per contour), one per thread."""
    t = min(get_num_threads(), max(1, n // _MIN_PER_THREAD))
    if t <= 1:
        return [(0, n)]
    if weights is None:
        cuts = [n * k // t for k in range(t + 1)]
    else:
        cuts = np.searchsorted(weights, np.linspace(0, weights[-1], t + 1)[1:-1]).tolist()
        cuts = [0, *cuts, n]
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def _run(fn, ranges) -> list:
    if len(ranges) == 1:
        return [fn(*ranges[0])]
    results = [None] * len(ranges)
    errors = []

    def work(k, lo, hi):
        try:
            results[k] = fn(lo, hi)
        except BaseException as exc:  # re-raised in the caller
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k, lo, hi)) for k, (lo, hi) in
               enumerate(ranges[1:], start=1)]
    for th in threads:
        th.start()
    work(0, *ranges[0])
    for th in threads:
        th.join()
    if errors:
        raise errors[0]
    return results


def _ptr(a: np.ndarray) -> int:
    return a.ctypes.data


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def measure_packed(points, offsets, want_seed, want_hull, check_simple, n_res, grid_cos,
                   grid_sin, quad_cos, quad_sin):
    """Per-contour raw results (n, N_COLS) and error codes (n,) int8."""
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    if backend() == "numba":
        import numba

        return _numba().measure_packed(points, offsets, want_seed, want_hull, check_simple,
                                       n_res, grid_cos, grid_sin, quad_cos, quad_sin,
                                       16 * numba.get_num_threads())
    n = len(offsets) - 1
    pts = _f64(points).reshape(-1, 2) if len(points) else np.zeros((1, 2))
    gc, gs, qc, qs = (_f64(t) for t in (grid_cos, grid_sin, quad_cos, quad_sin))
    n_modes = gc.shape[1]
    out = np.full((n, N_COLS), np.nan)
    err = np.zeros(n, dtype=np.int8)

    def part(lo, hi):
        return _lib.rtdc_measure_range(
            _ptr(pts), _ptr(offsets), lo, hi, bool(want_seed), bool(want_hull),
            bool(check_simple), int(n_res), _ptr(gc), _ptr(gs), _ptr(qc), _ptr(qs),
            qc.shape[0], n_modes, _ptr(out), _ptr(err))

    if n and any(_run(part, _ranges(n, offsets[1:]))):
        raise MemoryError("contour kernels: out of memory")
    return out, err


def fourier_single(px, py, n_res, grid_cos, grid_sin):
    """a_k, b_k, r̄(φ̄) and the barycentre of one contour: (err, a, b, rbar, cx, cy)."""
    if backend() == "numba":
        return _numba().fourier_single(px, py, n_res, grid_cos, grid_sin)
    pts = np.column_stack([_f64(px), _f64(py)])
    gc, gs = _f64(grid_cos), _f64(grid_sin)
    n_modes = gc.shape[1]
    a = np.full(n_modes, np.nan)
    b = np.full(n_modes, np.nan)
    rbar = np.full(int(n_res), np.nan)
    centre = np.full(2, np.nan)
    code = _lib.rtdc_fourier_single(_ptr(pts), len(pts), int(n_res), _ptr(gc), _ptr(gs),
                                    n_modes, _ptr(a), _ptr(b), _ptr(rbar), _ptr(centre))
    if code < 0:
        raise MemoryError("contour kernels: out of memory")
    return code, a, b, rbar, centre[0], centre[1]


def areas_packed(points, offsets):
    """|shoelace area| of every packed contour (int64 points)."""
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    if backend() == "numba":
        return _numba().areas_packed(points, offsets)
    pts = np.ascontiguousarray(points, dtype=np.int64)
    n = len(offsets) - 1
    out = np.zeros(n)
    if n:
        _run(lambda lo, hi: _lib.rtdc_areas_range(_ptr(pts), _ptr(offsets), lo, hi, _ptr(out)),
             _ranges(n, offsets[1:]))
    return out


def mask_bboxes(masks):
    """Bounding box (row0, row1, col0, col1; half-open) of the nonzero pixels of each
    (H, W) uint8 mask; all −1 for an empty mask."""
    if backend() == "numba":
        return _numba().mask_bboxes(masks)
    masks = np.ascontiguousarray(masks, dtype=np.uint8)
    n, h, w = masks.shape
    box = np.full((n, 4), -1, dtype=np.int64)
    if n:
        res = _run(lambda lo, hi: _lib.rtdc_mask_bboxes_range(_ptr(masks), h, w, lo, hi,
                                                              _ptr(box)), _ranges(n))
        if any(res):
            raise MemoryError("contour kernels: out of memory")
    return box


def pack_crops(masks, box, row_start, canvas):
    """Copy each mask's bounding box into ``canvas`` at (row_start[i] + 1, 1) as 0/1."""
    if backend() == "numba":
        return _numba().pack_crops(masks, box, row_start, canvas)
    masks = np.ascontiguousarray(masks, dtype=np.uint8)
    box = np.ascontiguousarray(box, dtype=np.int64)
    row_start = np.ascontiguousarray(row_start, dtype=np.int64)
    if not (canvas.flags.c_contiguous and canvas.dtype == np.uint8):
        raise ValueError("canvas must be a C-contiguous uint8 array")
    n, h, w = masks.shape
    if n:
        _run(lambda lo, hi: _lib.rtdc_pack_crops_range(
            _ptr(masks), h, w, _ptr(box), _ptr(row_start), _ptr(canvas), canvas.shape[1],
            lo, hi), _ranges(n))


def gather_contours(allpts, start, offsets, box, row_start):
    """The chosen contour of each mask out of the traced canvas, shifted back to the mask:
    mask i's points ``allpts[start[i]:][:len_i]`` (len_i from ``offsets``) plus
    (box[i, 2] − 1, box[i, 0] − row_start[i] − 1); int64 (M, 2)."""
    allpts = np.ascontiguousarray(allpts, dtype=np.int64)
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    start = np.ascontiguousarray(start, dtype=np.int64)
    n = len(offsets) - 1
    if backend() == "numba":
        lens = np.diff(offsets)
        idx = np.repeat(start - offsets[:-1], lens) + np.arange(offsets[-1])
        points = allpts[idx]
        mask_of_point = np.repeat(np.arange(n), lens)
        points[:, 0] += box[mask_of_point, 2] - 1
        points[:, 1] += box[mask_of_point, 0] - row_start[mask_of_point] - 1
        return points
    box = np.ascontiguousarray(box, dtype=np.int64)
    row_start = np.ascontiguousarray(row_start, dtype=np.int64)
    points = np.empty((int(offsets[-1]), 2), dtype=np.int64)
    if n:
        _run(lambda lo, hi: _lib.rtdc_gather_range(
            _ptr(allpts), _ptr(start), _ptr(offsets), _ptr(box), _ptr(row_start), lo, hi,
            _ptr(points)), _ranges(n, offsets[1:]))
    return points


def tri_locate(xy, transform, neighbors, equations, simplices, paraboloid, bounds, values=None):
    """scipy's ``Delaunay.find_simplex`` on 2-D points (one walk, in order) and, with
    ``values`` at the vertices, ``LinearNDInterpolator``'s values: (simplex, values or None).
    C backend only."""
    if backend() != "c":
        raise RuntimeError("tri_locate needs the C kernels")
    xy = _f64(xy).reshape(-1, 2)
    arrays = (_f64(transform), np.ascontiguousarray(neighbors, dtype=np.int32), _f64(equations),
              np.ascontiguousarray(simplices, dtype=np.int32), _f64(paraboloid), _f64(bounds))
    if arrays[0].shape[1:] != (3, 2) or arrays[4].shape != (2,) or arrays[5].shape != (4,):
        raise ValueError("tri_locate: not a 2-D triangulation")
    n = len(xy)
    simplex = np.empty(n, dtype=np.int64)
    vals = None if values is None else _f64(values)
    out = None if values is None else np.empty(n)
    _lib.rtdc_tri_locate(n, _ptr(xy), len(arrays[0]), *(_ptr(a) for a in arrays),
                         None if vals is None else _ptr(vals), _ptr(simplex),
                         None if out is None else _ptr(out))
    return simplex, out
