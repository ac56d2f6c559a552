"""Pins of the simulator's results for the redesign (issue #13, "Same physics").

These are **pins, not independent references**: tests/pins/stationary_pins.json and
tests/pins/transient_pins.json hold what the code at the commit stored with each case
(``code_commit``; 362b94d for the first set) computed, on this machine, with the command stored
there (``tests/pins/make_pins.py``). A test here fails when today's code computes something
else. The independent physics checks are in tests/test_sim_transient_physics.py,
tests/test_sim_stationary.py and tests/test_sim_3d.py.

Tolerances
----------
Stationary scenes: 1e-6 relative in D, area, inertia ratio and velocity. The old Newton
is converged to round-off: re-converging with ``coupling_tol=1e-9`` (3D: ``newton_tol=1e-11``)
changes nothing (``newton_error`` in the pin file), so 1e-6 leaves only room for round-off
and a different linear solver. The Newton iterations may not exceed 1.5× the pinned count
(+2): a wrong Jacobian (e.g. a broken fluid shape derivative) leaves the answer but not
the convergence (tests/test_sim_3d.py checks the shape derivative against finite
differences directly).

Passages: the redesign changed the discretisation, not only the Newton: the mesh now
follows the cell by ALE motion between remeshings (the old code remeshed every step), so
the passage curves of the same level and time steps differ by a share of the level-0
*spatial* error, not by the Newton tolerance. Measured on these cases (same accepted steps,
so no time-step difference; the redesigned code against the 362b94d pins): max |ΔD| 0.16–1.27 %
of max D, |ΔI| ≤ 2.1 % of max |I − 1|, area ≤ 0.05 %, the clock t(x) ≤ 0.03 %. For scale, the
old code's own level 0 → 1 change of the same viscous passages is 1.6 % and 2.4 % of max D
(pins ``inflow_viscous_l1``/``inflow_viscous2_l1``), the stationary D at level 0 is 1.1 % from
the mesh limit. The bounds are therefore the level-0 mesh error: |ΔD| ≤ 2 % of max D,
|ΔI| ≤ 3 % of max |I − 1|, area/area₀ 0.2 %, t(x) 0.1 % of the passage time; the exact Newton
bound (2·coupling_tol·time_tol) stays for the Newton-sensitivity record of each pin. Breaks of
the physics are far outside these bounds (tests/test_sim_transient_physics.py and the mutation
checks listed in the issue note: a doubled Kelvin–Voigt term, a halved shape derivative, BDF2
replaced by backward Euler, a dropped ALE frame velocity); the τ of the relaxation is compared
to 1 % there.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("skfem")
pytest.importorskip("gmsh")

STATIONARY_DEFAULT = ["stationary_l0", "stationary_l1", "stationary_square3d_coarse", "stationary_e6000_l0",
                      "stationary_ns_dense_l0"]
STATIONARY_SLOW = ["stationary_l2", "stationary_square3d_l0"]
PASSAGE_DEFAULT = ["inflow_l0_short", "outflow_l0_short", "inflow_viscous_l0", "inflow_viscous2_l0",
                   "outflow_channel_l0", "outflow_channel_ns_dense_l0"]
PASSAGE_SLOW = ["inflow_l0", "outflow_l0", "inflow_l1", "outflow_l1", "inflow_viscous_l1", "inflow_viscous2_l1"]


def _cases(default, slow):
    return list(default) + [pytest.param(c, marks=pytest.mark.slow) for c in slow]


@pytest.mark.parametrize("case", _cases(STATIONARY_DEFAULT, STATIONARY_SLOW))
def test_stationary_scene_equals_its_pin(pinned_run, pinned, case):
    pin = pinned(case)
    row = pinned_run(case).measures.iloc[0]
    assert pin["code_clean"], "pins must come from a committed, unmodified rtdc_analysis/"
    for col in ("deform", "area_um", "inert_ratio_raw", "velocity_m_s"):
        assert float(row[col]) == pytest.approx(pin[col], rel=1e-6), (case, col, pin["code_commit"])
    # a wrong Jacobian changes the convergence, not the answer (halving the fluid shape derivative: 8 → 18
    # iterations at level 0, 7 → 24 at level 1): the redesigned Newton may need fewer iterations, not more
    assert _newton_iterations(pinned_run(case).parameters) <= 1.5 * pin["newton_iterations"] + 2, case


def _newton_iterations(parameters) -> int:
    """Newton iterations of a stationary run (today: ``coupling_iterations``, 3D ``newton_iterations``)."""
    return int(parameters.get("newton_iterations", parameters.get("coupling_iterations")))


def _spline_difference(x_a, y_a, x_b, y_b, n=400):
    from scipy.interpolate import CubicSpline

    lo, hi = max(x_a[0], x_b[0]), min(x_a[-1], x_b[-1])
    grid = np.linspace(lo, hi, n)
    return np.max(np.abs(CubicSpline(x_a, y_a)(grid) - CubicSpline(x_b, y_b)(grid))), (lo, hi)


@pytest.mark.parametrize("case", _cases(PASSAGE_DEFAULT, PASSAGE_SLOW))
def test_passage_curve_equals_its_pin(pinned_run, pinned, case):
    pin = pinned(case)
    res = pinned_run(case)
    m = res.measures
    assert pin["code_clean"], "pins must come from a committed, unmodified rtdc_analysis/"
    kw = pin["keywords"]
    newton_bound = 2.0 * kw.get("coupling_tol", 1e-2) * kw.get("time_tol", 2e-4)
    if "newton_sensitivity" in pin:  # what a 10× tighter Newton changed at pinning time: far below the bounds
        sens = pin["newton_sensitivity"]
        assert sens["max_abs_deform_difference"] < newton_bound and sens["max_rel_area_difference"] < 2 * newton_bound
    assert res.complete == pin["complete"]
    x, x_pin = m["x_um"].to_numpy(), np.asarray(pin["x_um"])
    assert x[0] == pytest.approx(x_pin[0], abs=1e-9) and x[-1] >= kw.get("x_end_um", x_pin[-1])
    d_pin = np.asarray(pin["deform"])
    dd, span = _spline_difference(x, m["deform"].to_numpy(), x_pin, d_pin)
    assert span[1] - span[0] > 0.9 * (x_pin[-1] - x_pin[0])
    assert dd <= 0.02 * np.max(np.abs(d_pin)), (case, dd / np.max(np.abs(d_pin)), pin["code_commit"])
    da, _ = _spline_difference(x, m["area_um"].to_numpy() / pin["area_um"][0], x_pin,
                               np.asarray(pin["area_um"]) / pin["area_um"][0])
    assert da <= 2e-3, (case, da)
    i_pin = np.asarray(pin["inert_ratio_raw"])
    di, _ = _spline_difference(x, m["inert_ratio_raw"].to_numpy(), x_pin, i_pin)
    assert di <= 0.03 * np.max(np.abs(i_pin - 1.0)), (case, di / np.max(np.abs(i_pin - 1.0)))
    # the clock: the time at which the cell passes a position (the cell velocity integrated)
    dt, _ = _spline_difference(x, m["time_s"].to_numpy(), x_pin, np.asarray(pin["time_s"]))
    assert dt <= 1e-3 * pin["time_s"][-1], (case, dt / pin["time_s"][-1])
    assert np.max(np.abs(m["volume_change"])) < 1e-8
    # cost guard: a wrong Jacobian multiplies the Newton iterations (fresh and reused) of all attempted steps
    total = sum(h.get("newton_iterations", 0) for h in res.history if isinstance(h, dict))
    assert total <= 1.5 * pin["newton_iterations_total"] + 5, (case, total, pin["newton_iterations_total"])
