"""A cell's passage through the channel with its truth: the record the closed loop and the analyses share.

:class:`Passage` holds the times, positions, velocities and camera-view
contours (channel coordinates, µm, inlet at x = 0) of one passage, from a
simulation result, a reference-curve store run or an analytic model, and
interpolates its contours at any time (in polar angle between stored states).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd

__all__ = ["Passage", "polar_resample", "crossing_time"]

#: samples of the polar radius used to interpolate stored contours in time
_POLAR_SAMPLES = 256


def polar_resample(contour: np.ndarray, n: int = _POLAR_SAMPLES):
    """(centroid (2,), radius (n,)) of a star-shaped contour at n polar angles."""
    c = np.asarray(contour, float)
    # area centroid of the polygon (the vertex mean is biased by uneven sampling)
    x, y = c[:, 0], c[:, 1]
    xs, ys = np.roll(x, -1), np.roll(y, -1)
    cross = x * ys - xs * y
    a = cross.sum() / 2
    if abs(a) < 1e-12:
        raise ValueError("a contour has zero area")
    cx = ((x + xs) * cross).sum() / (6 * a)
    cy = ((y + ys) * cross).sum() / (6 * a)
    th = np.arctan2(y - cy, x - cx)
    r = np.hypot(x - cx, y - cy)
    order = np.argsort(th)
    th, r = th[order], r[order]
    th = np.concatenate([th[-1:] - 2 * np.pi, th, th[:1] + 2 * np.pi])
    r = np.concatenate([r[-1:], r, r[:1]])
    grid = np.linspace(-np.pi, np.pi, n, endpoint=False)
    return np.array([cx, cy]), np.interp(grid, th, r)


@dataclass
class Passage:
    """A cell's passage through the channel with its truth (channel coordinates, µm).

    ``time_s`` (n,) increasing; ``x_um`` (n,) the cell's position along the
    channel (inlet at 0); ``velocity_m_s`` (n,); ``contours_um`` n arrays
    (m, 2) in channel coordinates (x, y), y = 0 on the channel axis;
    ``truth``: what the loop should find — ``radius_um``, ``emodulus_pa``,
    ``viscosity_pa_s``, ``tau_s`` (NaN when unknown), ``t_inlet_s`` (time at
    which x crosses 0) and any other values of the source. ``evaluate``, when
    given, returns exact ``(contours, x_um, velocity_m_s)`` at any times (the
    analytic passage); otherwise contours are interpolated in polar angle
    between the stored states.
    """

    time_s: np.ndarray
    x_um: np.ndarray
    velocity_m_s: np.ndarray
    contours_um: list
    truth: dict = field(default_factory=dict)
    evaluate: Callable | None = field(default=None, repr=False)

    def __post_init__(self):
        self.time_s = np.asarray(self.time_s, float)
        self.x_um = np.asarray(self.x_um, float)
        self.velocity_m_s = np.broadcast_to(np.asarray(self.velocity_m_s, float),
                                            self.time_s.shape).copy()
        n = self.time_s.size
        if n < 2 or self.x_um.shape != (n,) or len(self.contours_um) != n:
            raise ValueError(f"a passage needs ≥ 2 states with one x and one contour each; got "
                             f"{n} times, {self.x_um.shape} x, {len(self.contours_um)} contours")
        if not np.all(np.diff(self.time_s) > 0):
            raise ValueError("passage times must increase strictly")
        if not np.all(np.isfinite(self.x_um)):
            raise ValueError("passage positions x_um must be finite")
        self.truth = dict(self.truth)
        if "t_inlet_s" not in self.truth:
            self.truth["t_inlet_s"] = crossing_time(self.time_s, self.x_um, 0.0)

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])

    def at(self, t_s) -> tuple[list, np.ndarray, np.ndarray]:
        """Contours [µm], x [µm] and velocity [m/s] at times ``t_s`` inside the passage."""
        t = np.atleast_1d(np.asarray(t_s, float))
        if t.size and (t.min() < self.time_s[0] - 1e-15 or t.max() > self.time_s[-1] + 1e-15):
            raise ValueError(f"times outside the passage [{self.time_s[0]:g}, "
                             f"{self.time_s[-1]:g}] s")
        if self.evaluate is not None:
            return self.evaluate(t)
        if not hasattr(self, "_polar"):
            cen, rad = zip(*(polar_resample(c) for c in self.contours_um))
            self._polar = (np.array(cen), np.array(rad))
        cen, rad = self._polar
        j = np.clip(np.searchsorted(self.time_s, t, side="right") - 1, 0, self.time_s.size - 2)
        w = ((t - self.time_s[j]) / (self.time_s[j + 1] - self.time_s[j]))[:, None]
        c = cen[j] * (1 - w) + cen[j + 1] * w
        r = rad[j] * (1 - w) + rad[j + 1] * w
        grid = np.linspace(-np.pi, np.pi, rad.shape[1], endpoint=False)
        contours = [np.column_stack([ci[0] + ri * np.cos(grid), ci[1] + ri * np.sin(grid)])
                    for ci, ri in zip(c, r)]
        x = np.interp(t, self.time_s, self.x_um)
        v = np.interp(t, self.time_s, self.velocity_m_s)
        return contours, x, v

    def measures(self) -> pd.DataFrame:
        """Contour measures of the stored true contours (pixel size 1: µm), with time and x."""
        from rtdc_analysis.contour import measure

        m = measure(self.contours_um, 1.0).reset_index(drop=True)
        m.insert(0, "time_s", self.time_s)
        m.insert(1, "x_um", self.x_um)
        m.insert(2, "velocity_m_s", self.velocity_m_s)
        return m

    @classmethod
    def from_simulation(cls, result, *, inlet_x_um: float = 0.0) -> "Passage":
        """A passage from a simulation result (``measures`` with ``time_s``, ``x_um``,
        ``velocity_m_s``; one contour [µm] per row; ``parameters``).

        ``inlet_x_um`` is the simulator's x of the channel inlet; positions are
        shifted so that the inlet is at 0. The truth comes from the
        parameters: ``radius_um``, ``emodulus_pa``, ``viscosity_pa_s`` and
        τ = η/E (the Kelvin–Voigt time of the material law (3.7)).
        """
        m = result.measures
        params = dict(getattr(result, "parameters", {}) or {})
        return cls._from_table(m, list(result.contours), params, inlet_x_um)

    @classmethod
    def from_record(cls, record, *, inlet_x_um: float = 0.0) -> "Passage":
        """A passage from a reference-curve store run (:class:`~rtdc_analysis.store.RunRecord`)."""
        if record.status != "done":
            raise ValueError(f"run {record.run_id} failed ({record.reason}); it has no passage")
        if record.contours is None:
            raise ValueError(f"run {record.run_id} stores no contours")
        params = {**record.summary, **record.parameters}
        return cls._from_table(record.measures, record.contours, params, inlet_x_um)

    @classmethod
    def _from_table(cls, m, contours, params, inlet_x_um):
        missing = [c for c in ("time_s", "x_um") if c not in m]
        if missing:
            raise ValueError(f"the measures lack {missing} (time [s] and position [µm] of the "
                             "cell)")
        t = m["time_s"].to_numpy(float)
        x = m["x_um"].to_numpy(float) - inlet_x_um
        if "velocity_m_s" in m:
            v = m["velocity_m_s"].to_numpy(float)
        else:
            v = np.gradient(x, t) * 1e-6
        shifted = [np.asarray(c, float) - [inlet_x_um, 0.0] for c in contours]
        e = float(params.get("emodulus_pa", np.nan) or np.nan)
        eta = float(params.get("viscosity_pa_s", np.nan) or np.nan)
        truth = {"radius_um": float(params.get("radius_um", np.nan)), "emodulus_pa": e,
                 "viscosity_pa_s": eta, "tau_s": eta / e if e > 0 else np.nan,
                 "source": str(params.get("scene", "simulation"))}
        if "volume_um3" in m:
            truth["volume_um3"] = float(m["volume_um3"].iloc[0])
        return cls(t, x, v, shifted, truth)


def crossing_time(t, x, x0) -> float:
    """First time at which x(t) reaches x0 (linear interpolation; NaN if never)."""
    above = np.flatnonzero(x >= x0)
    if above.size == 0:
        return float("nan")
    i = above[0]
    if i == 0:
        return float(t[0] - (x[0] - x0) / max(np.gradient(x, t)[0], 1e-30))
    return float(t[i - 1] + (x0 - x[i - 1]) * (t[i] - t[i - 1]) / (x[i] - x[i - 1]))
