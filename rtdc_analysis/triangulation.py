"""A 2-D Delaunay triangulation kept as arrays: built once by scipy (qhull), cached as
``.npz`` in the cache folder, then located and interpolated without importing scipy.

:meth:`Triangulation.find_simplex` and :meth:`Triangulation.linear` give what
``scipy.spatial.Delaunay.find_simplex`` and ``scipy.interpolate.LinearNDInterpolator``
give on the same triangulation, bit for bit (the same walk in C); without the C kernels
they call scipy.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np

_FIELDS = ("points", "simplices", "neighbors", "equations", "transform", "paraboloid")


class Triangulation:
    """Delaunay triangulation of (n, 2) points; ``simplices`` (m, 3) vertex indices."""

    def __init__(self, points, simplices, neighbors, equations, transform, paraboloid):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self.simplices = np.ascontiguousarray(simplices, dtype=np.int32)
        self.neighbors = np.ascontiguousarray(neighbors, dtype=np.int32)
        self.equations = np.ascontiguousarray(equations, dtype=np.float64)
        self.transform = np.ascontiguousarray(transform, dtype=np.float64)
        self.paraboloid = np.ascontiguousarray(paraboloid, dtype=np.float64)
        self.bounds = np.concatenate([self.points.min(axis=0), self.points.max(axis=0)])
        self._scipy = None

    @classmethod
    def of(cls, points: np.ndarray, cache_key: str | None = None) -> "Triangulation":
        """The triangulation of ``points``, from the cache when ``cache_key`` names one."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        path = None
        if cache_key is not None:
            from rtdc_analysis import _kernels

            from importlib import metadata

            # qhull's triangulation may change between scipy versions
            path = _kernels.cache_dir() / f"tri-{cache_key}-scipy{metadata.version('scipy')}.npz"
            try:
                with np.load(path, allow_pickle=False) as z:
                    if np.array_equal(z["points"], points):
                        return cls(*(z[k] for k in _FIELDS))
            except (OSError, KeyError, ValueError):  # absent, old or damaged: built again
                pass
        tri = cls._from_scipy(points)
        if path is not None:
            tri._save(path)
        return tri

    @classmethod
    def _from_scipy(cls, points):
        from scipy.spatial import Delaunay
        from threadpoolctl import threadpool_limits

        d = Delaunay(points)
        # the barycentric transforms are one tiny LAPACK solve per triangle: with a
        # multi-threaded BLAS on a busy machine each call waits for its threads
        # (13-80 s instead of 0.1 s for a 13k-point table, measured on 2 loaded cores)
        with threadpool_limits(limits=1, user_api="blas"):
            transform = d.transform
        tri = cls(d.points, d.simplices, d.neighbors, d.equations, transform,
                  [d.paraboloid_scale, d.paraboloid_shift])
        tri._scipy = d
        return tri

    def _save(self, path) -> None:
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **{k: getattr(self, k) for k in _FIELDS})
            os.replace(tmp, path)
        except OSError:  # a read-only cache: built again next time
            if tmp is not None and os.path.exists(tmp):
                os.unlink(tmp)

    def _c(self) -> bool:
        from rtdc_analysis import _kernels

        return _kernels.backend() == "c"

    def _delaunay(self):
        if self._scipy is None:
            self._scipy = type(self)._from_scipy(self.points)._scipy
        return self._scipy

    def find_simplex(self, xy) -> np.ndarray:
        """Index of the simplex holding each (x, y) point, −1 outside."""
        xy = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
        if self._c():
            from rtdc_analysis import _kernels

            return _kernels.tri_locate(xy, self.transform, self.neighbors, self.equations,
                                       self.simplices, self.paraboloid, self.bounds)[0]
        return self._delaunay().find_simplex(xy).astype(np.int64)

    def linear(self, x, y, values) -> np.ndarray:
        """Piecewise-linear interpolation of vertex ``values`` at (x, y); NaN outside."""
        xy = np.column_stack([np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)])
        if self._c():
            from rtdc_analysis import _kernels

            return _kernels.tri_locate(xy, self.transform, self.neighbors, self.equations,
                                       self.simplices, self.paraboloid, self.bounds,
                                       values)[1]
        from scipy.interpolate import LinearNDInterpolator

        return LinearNDInterpolator(self._delaunay(), values)(xy)
