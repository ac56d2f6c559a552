"""The transient physics (issue #13, "Pin the transient physics first"): tests that fail on broken physics.

Part 1 -- the Kelvin–Voigt cell alone. A cylinder of the library's material
(:class:`~rtdc_analysis.sim.solid.NeoHookeanKelvinVoigt`, axisymmetric, and a
cube in 3D) under a uniform axial dead load, stepped in time exactly the way
the passage (:mod:`rtdc_analysis.sim.passage`) feeds the Kelvin–Voigt
history: with (a₀, a₁, a₂) = :func:`~rtdc_analysis.sim.timestepping.bdf2_coefficients`,
S* = −(a₁Sⁿ + a₂Sⁿ⁻¹)/a₀ is passed as ``stress_iso_previous`` with
``dt_s = 1/a₀``, so that τṠ_iso = τ(a₀S_iso + a₁Sⁿ + a₂Sⁿ⁻¹) (seed (3.7)), and
the history before t = 0 is the state at rest. The deformation is homogeneous
(linear displacement, constant pressure: exact in P2/P1), so the finite-element
answer has no spatial error and the references are analytic:

* small strain: creep ε(t) = ε∞(1 − e^(−t/τ)) and recovery e^(−t/τ) with
  τ = η_c/E exactly (σ = E(ε + τε̇) for the incompressible solid);
* finite strain: the scalar ODE of the homogeneous uniaxial stretch λ(t),
  P = μ(λ − λ⁻²) + τλ̇·μ(1 + 2λ⁻³) (nominal stress, μ = E/3), integrated by
  scipy to 1e-12; the BDF2 error against it must fall 4× per step halving.

Part 2 -- short passages at mesh level 0 (the simulator end to end); see the
section header below.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

pytest.importorskip("skfem")


# -------------------------------------------------------------------------------------
# Part 1: the Kelvin–Voigt material under a known load
# -------------------------------------------------------------------------------------
def _time_stepping():
    """The module with the passage's ``bdf2_coefficients`` and ``inflow_ramp``."""
    from rtdc_analysis.sim import timestepping

    return timestepping


class _Bar:
    """A homogeneously stretched specimen: axisymmetric cylinder (L × R₀) or a cube (3D)."""

    def __init__(self, geometry: str, emodulus_pa: float, viscosity_pa_s: float, length_m: float = 2e-6):
        from skfem import (
            Basis,
            ElementTetP1,
            ElementTetP2,
            ElementTriP1,
            ElementTriP2,
            ElementVector,
            FacetBasis,
            LinearForm,
            MeshTet,
            MeshTri,
        )

        from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

        L = length_m
        self.length_m = L
        if geometry == "axisymmetric":
            mesh = MeshTri.init_tensor(np.linspace(0, L, 3), np.linspace(0, 0.5 * L, 3))
            elem = ElementVector(ElementTriP2()) * ElementTriP1()
        elif geometry == "cartesian":
            mesh = MeshTet.init_tensor(*(np.linspace(0, L, 2),) * 3)
            elem = ElementVector(ElementTetP2()) * ElementTetP1()
        else:
            raise ValueError(geometry)
        self.basis = Basis(mesh, elem, intorder=4)
        iu, _ = self.basis.split_indices()
        ub = self.basis.split_bases()[0]
        end = FacetBasis(mesh, elem, facets=mesh.facets_satisfying(lambda x: np.isclose(x[0], L)), intorder=4)
        axi = geometry == "axisymmetric"

        @LinearForm
        def unit_traction(v, q, w):  # nominal (dead) axial traction of 1 Pa on the end X = L
            return v[0] * (2 * np.pi * w.x[1] if axi else 1.0)

        self.unit_load = unit_traction.assemble(end)
        fixed = []
        # symmetry planes: w_x = 0 on X = 0; w_r = 0 on the axis (w_y, w_z = 0 on Y, Z = 0 in 3D)
        for comp, coord in ((1, 0), (2, 1), (3, 2))[: 2 if axi else 3]:
            dofs = ub.get_dofs(lambda x, c=coord: np.isclose(x[c], 0.0))
            fixed.append(iu[dofs.all(f"u^{comp}")])
        self.free = np.setdiff1d(np.arange(self.basis.N), np.concatenate(fixed))
        self.end_dofs = iu[ub.get_dofs(lambda x: np.isclose(x[0], L)).nodal["u^1"]]
        self.material = NeoHookeanKelvinVoigt(emodulus_pa, None, viscosity_pa_s, geometry)

    def stress_iso(self, x):
        return self.material.isochoric_stress(self.material.kinematics(self.basis, x)[0])

    def run(self, times_s, traction_pa, bdf2=None):
        """Axial stretch λ(tₖ) − 1 under the nominal traction ``traction_pa(t)``, BDF2 from rest.

        Exactly the passage's Kelvin–Voigt history: S* = −(a₁Sⁿ + a₂Sⁿ⁻¹)/a₀, Δt_eff = 1/a₀.
        """
        if bdf2 is None:
            bdf2 = _time_stepping().bdf2_coefficients
        mat, basis = self.material, self.basis
        x = np.zeros(basis.N)
        s_rest = self.stress_iso(x)
        x_n, s_n, s_p = x, s_rest, s_rest  # the cell has no inertia: its only memory is S_iso (3.7)
        dt_prev = times_s[1] - times_s[0]  # the state at rest before t = 0
        strain = [0.0]
        for k in range(1, len(times_s)):
            dt = times_s[k] - times_s[k - 1]
            a0, a1, a2 = bdf2(dt, dt_prev)
            kv = {"stress_iso_previous": -(a1 * s_n + a2 * s_p) / a0, "dt_s": 1.0 / a0}
            f = traction_pa(times_s[k]) * self.unit_load
            y = x_n.copy()
            for _ in range(25):
                K, r = mat.assemble(basis, y, **kv)
                d = np.zeros_like(y)
                d[self.free] = spla.spsolve(K[self.free][:, self.free].tocsc(), f[self.free] - r[self.free])
                y += d
                if np.max(np.abs(d[self.end_dofs])) < 1e-14 * self.length_m:
                    break
            else:
                raise AssertionError("Newton did not converge in the creep test")
            x_n, s_n, s_p = y, self.stress_iso(y), s_n
            dt_prev = dt
            strain.append(float(np.mean(y[self.end_dofs])) / self.length_m)
        return np.array(strain)


def _uniaxial_kelvin_voigt_stretch(times_s, nominal_pa, emodulus_pa, tau_s):
    """λ(t) − 1 of the homogeneous incompressible neo-Hookean Kelvin–Voigt bar (independent of the FE code).

    F = diag(λ, λ^(−1/2), λ^(−1/2)); with S_tot = S_iso + pC⁻¹ + τṠ_iso and a traction-free mantle the
    nominal stress is P = μ(λ − λ⁻²) + τλ̇·μ(1 + 2λ⁻³), μ = E/3.
    """
    from scipy.integrate import solve_ivp

    mu = emodulus_pa / 3.0

    def rhs(t, y):
        lam = y[0]
        return [(nominal_pa(t) - mu * (lam - lam**-2)) / (tau_s * mu * (1.0 + 2.0 * lam**-3))]

    sol = solve_ivp(rhs, (0.0, times_s[-1]), [1.0], method="DOP853", rtol=1e-12, atol=1e-15, dense_output=True,
                    max_step=tau_s / 20)
    return sol.sol(times_s)[0] - 1.0


@pytest.mark.parametrize("geometry", ["axisymmetric", "cartesian"])
def test_kelvin_voigt_creep_and_recovery_have_the_time_constant_eta_over_e(geometry):
    """Step load on (0 … 6τ) and off (6τ … 12τ), small strain (ε∞ = 1e-4), Δt = τ/20, BDF2 from rest.

    Reference: σ = E(ε + τε̇) ⇒ ε = ε∞(1 − e^(−t/τ)), recovery ∝ e^(−t/τ), τ = η_c/E (seed (3.7), §3.5).
    The project's Kelvin–Voigt fit (:func:`rtdc_analysis.relax.fit_kelvin_voigt`) of both halves must
    return η_c/E to 0.5 % (BDF2 at τ/20, measured: +0.04 %, −0.05 %; backward Euler gives +2.5 %, a doubled
    viscous term +100 %); ε∞ = σ/E to 0.1 % and full recovery.
    """
    from rtdc_analysis.relax import fit_kelvin_voigt

    E, eta = 1500.0, 0.125
    tau = eta / E
    bar = _Bar(geometry, E, eta)
    dt = tau / 20
    times = np.arange(0, 241) * dt
    sigma = 1e-4 * E
    strain = bar.run(times, lambda t: sigma if t <= 6 * tau + 1e-3 * dt else 0.0)
    on = (times >= 2 * dt) & (times <= 6 * tau + 1e-3 * dt)
    off = times >= 6 * tau + 2.5 * dt  # the load step excites BDF2's parasitic root (×1/3 per step): skip 2 steps
    creep = fit_kelvin_voigt(times[on], strain[on])
    recovery = fit_kelvin_voigt(times[off] - 6 * tau, strain[off])
    assert creep.tau_s == pytest.approx(tau, rel=5e-3)
    assert recovery.tau_s == pytest.approx(tau, rel=5e-3)
    assert creep.eps1 == pytest.approx(sigma / E, rel=1e-3)  # E ε∞ = σ (μ = E/3, incompressible)
    assert abs(recovery.eps1) < 1e-3 * sigma / E
    # the curve itself, once the start transient of the load step has decayed: BDF2 started from rest under a
    # step load is first order in its first step (2.6 %·e^(−t/τ) here; measured 0.33 % at t ≥ 2τ)
    late = on & (times >= 2 * tau)
    analytic = sigma / E * (1 - np.exp(-times[late] / tau))
    assert np.max(np.abs(strain[late] - analytic)) < 1e-2 * sigma / E


def test_bdf2_kelvin_voigt_history_converges_at_second_order_at_finite_strain():
    """Smooth load ramp to 0.3 E (λ → 1.1), alternating steps h, 2h (ω = 2, ½: the variable-step formula
    matters), h halved twice: the error against the finite-strain ODE of the homogeneous bar must fall
    as h² (measured orders 1.88, 1.95, finest error 6e-4; backward-Euler coefficients give 0.92, 0.96; a
    wrong τ or a wrong Ṡ_iso gives no convergence).
    """
    inflow_ramp = _time_stepping().inflow_ramp
    E, eta = 1500.0, 0.125
    tau = eta / E
    bar = _Bar("axisymmetric", E, eta)
    T = 4 * tau
    sigma = 0.3 * E

    def load(t):
        return sigma * float(inflow_ramp(t, 2 * tau))

    errors = []
    for pairs in (8, 16, 32):
        h = T / (3 * pairs)
        times = np.concatenate([[0.0], np.cumsum(np.tile([h, 2 * h], pairs))])
        strain = bar.run(times, load)
        reference = _uniaxial_kelvin_voigt_stretch(times, load, E, tau)
        errors.append(np.max(np.abs(strain - reference)) / np.max(np.abs(reference)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders > 1.8) and np.all(orders < 2.3), (errors, orders)
    assert errors[-1] < 1e-3, errors


# -------------------------------------------------------------------------------------
# Part 2: short passages (mesh level 0, the runs shared with tests/test_sim_pins.py)
# -------------------------------------------------------------------------------------
# Cases (tests/pins/make_pins.py, re-run here with the stored arguments through ``pinned_run``):
#   inflow_l0_short     r = 5 µm, E = 1.5 kPa, η_c = 0.125 Pa s (the seed's reference cell), x = −25 → 30 µm,
#                       time_tol 1e-3, 2 radii per step
#   outflow_l0_short    the same cell, from the stationary shape at x = 288 µm to 324 µm, default steps
#   inflow_viscous_l0   r = 5 µm, E = 6 kPa, η_c = 0.5 Pa s, x = −15 → 120 µm, time_tol 1e-3, 2 radii per step
#                       (stiff: τ_a ≈ 90 µs, stationary by ~100 µm)
#   inflow_viscous2_l0  the same with η_c = 1 Pa s
# (each cell starts at rest, as the inflow scene does, a short way before the inlet to keep the runs cheap).
# τ_a is the project's Kelvin–Voigt fit (rtdc_analysis.relax.fit_relaxation_curve) of I² = inert_ratio_raw²
# over x = 20 … 120 µm with the simulation time as the clock (seed §3.5 fits from 50 µm; the viscous
# cells here relax over ~15–35 µm of travel, so the window starts earlier).
_VISCOUS = ("inflow_viscous_l0", "inflow_viscous2_l0")


def _tau_a(result, window=(20.0, 120.0)):
    from rtdc_analysis.relax import fit_relaxation_curve

    m = result.measures
    fit = fit_relaxation_curve(m["x_um"].to_numpy(), m["inert_ratio_raw"].to_numpy() ** 2,
                               t_s=m["time_s"].to_numpy(), window_x_um=window)
    # the samples are noiseless, so the fit's identifiability rule for tracks (2Δt ≲ τ ≲ T/2; here the stored
    # states are ~57 µs apart) does not apply; the curve must still be an exponential to within a few %
    assert np.isfinite(fit.tau_s) and fit.n_points >= 8 and fit.tau_stderr_s < 0.03 * fit.tau_s, fit
    return fit.tau_s


@pytest.mark.parametrize("case, stationary, peak_factor, drop", [
    ("inflow_l0_short", "stationary_l0", 1.6, 0.6),  # measured: 1.75× (from −25 µm; 2.1× from −100 µm), 0.47
    ("inflow_viscous_l0", "stationary_e6000_l0", 1.3, 0.7),  # measured: 1.49×, 0.55
])
def test_inflow_deformation_peaks_at_the_channel_inlet(pinned_run, case, stationary, peak_factor, drop):
    """Seed §3.4, Fig. 3.6: D peaks at the channel inlet (x = 0), well above the stationary D, then falls."""
    res = pinned_run(case)
    stat = pinned_run(stationary)
    m = res.measures
    assert res.complete
    x, d = m["x_um"].to_numpy(), m["deform"].to_numpy()
    k = int(np.argmax(d))
    assert abs(x[k]) < 5.0, x[k]
    assert d[k] > peak_factor * stat.deform
    assert np.interp(20.0, x, d) < drop * d[k]  # a peak, not a plateau: 4 radii later D has fallen
    assert np.max(np.abs(m["volume_change"])) < 1e-8


def test_the_passage_relaxes_to_the_stationary_scene_after_the_inlet(pinned_run):
    """A stiff cell (E = 6 kPa, η_c = 0.5 Pa s, τ_a ≈ 90 µs ≈ 16 µm of travel) is stationary ~100 µm after the
    inlet: its D, inertia ratio, velocity and area there equal those of the stationary scene (the co-moving
    steady solver, an independent solver) on the same mesh level, within level 0's mesh error (stationary D:
    1.1 % from the mesh limit; measured here: +0.24 % in D, the two solvers use different fluid meshes); and
    the passage has stopped changing (D within 1e-3 over the last 10 µm: the last two states, as the step
    size is capped at two radii of travel)."""
    res = pinned_run("inflow_viscous_l0")
    stat = pinned_run("stationary_e6000_l0").measures.iloc[0]
    m = res.measures
    tail = m.iloc[-2:]
    assert np.ptp(tail["x_um"]) >= 9.5
    assert np.ptp(tail["deform"]) < 1e-3 * stat["deform"]
    assert tail["deform"].iloc[-1] == pytest.approx(stat["deform"], rel=1e-2)
    # I − 1 is −2.7e-4 here, a difference of two second moments: its level-0 mesh error (the passage's
    # ALE-moved mesh against the stationary solver's) is ~1e-5 (measured −2.87e-4 and −2.99e-4 at two commits
    # of issue 13, against −2.65e-4 stationary), so I is compared absolutely
    assert tail["inert_ratio_raw"].iloc[-1] == pytest.approx(stat["inert_ratio_raw"], abs=5e-5)
    assert tail["velocity_m_s"].iloc[-1] == pytest.approx(stat["velocity_m_s"], rel=2e-3)
    assert tail["area_um"].iloc[-1] == pytest.approx(stat["area_um"], rel=1e-3)


def test_relaxation_time_after_the_inlet_matches_the_level_1_pin(pinned_run, pinned):
    """τ_a of I² on mesh level 0 within 1 % of the same passage on level 1.

    The level-1 value is a *pin* (tests/pins/transient_pins.json, cases ``inflow_viscous_l1`` and
    ``inflow_viscous2_l1``: the current code at the commit stored there, mesh level 1), not an independent
    reference; the tolerance is the level 0 → 1 mesh change of τ_a (benchmarks/README.md: ~1 % for the
    reference cell; measured for these cells at pinning time: 0.05 % and 0.04 %); 1 % leaves room for the
    redesign's own Newton and stays far below the error of a broken Kelvin–Voigt term or time scheme.
    """
    for case in _VISCOUS:
        ref = pinned(case.replace("_l0", "_l1"))
        assert ref["keywords"]["mesh_level"] == 1
        assert _tau_a(pinned_run(case)) == pytest.approx(ref["tau_s"], rel=1e-2), case


def test_relaxation_time_scales_with_the_cell_viscosity(pinned_run):
    """Doubling η_c (0.5 → 1 Pa s at E = 6 kPa, where the Kelvin–Voigt branch dominates) nearly doubles τ_a.

    Physics: the cell's stress is S + τṠ_iso with τ = η_c/E, the fluid adds a share of its own that does not
    depend much on η_c, so τ_a ≈ (η_c + η_f*)/E: the increment E·Δτ_a/Δη_c is ≈ 1 and the ratio
    τ_a(2η_c)/τ_a(η_c) = 2 − η_f*/(η_c + η_f*) slightly below 2. Measured (commit 362b94d): ratio 1.96,
    increment 1.05 (the single exponential is a model: at E = 3 kPa over other windows 0.98 … 1.09). A
    doubled Kelvin–Voigt term gives an increment of ≈ 2; a Kelvin–Voigt term that does not reach the
    passage gives a ratio near 1.
    """
    (eta1, eta2), E = (0.5, 1.0), 6000.0
    tau1, tau2 = (_tau_a(pinned_run(case)) for case in _VISCOUS)
    assert pinned_run(_VISCOUS[0]).parameters["viscosity_pa_s"] == eta1
    assert pinned_run(_VISCOUS[1]).parameters["viscosity_pa_s"] == eta2
    assert 1.85 < tau2 / tau1 < 2.02
    assert 0.9 < E * (tau2 - tau1) / (eta2 - eta1) < 1.2


def test_apparent_viscosity_of_a_viscous_cell_is_its_viscosity(pinned_run):
    """η_a = E·τ_a (seed §3.5) of the viscous cells is η_c within 0 … +20 % (seed Fig. 3.12b: η_a ≈ η_c at
    high η_c, ≈ 2η_c at 0.06 Pa s; measured here +9 % at 0.5 Pa s, +7 % at 1 Pa s: the fluid's share). A
    doubled Kelvin–Voigt term gives ≈ +100 %."""
    for case, eta in zip(_VISCOUS, (0.5, 1.0)):
        res = pinned_run(case)
        assert res.parameters["relaxation_time_s"] == pytest.approx(eta / 6000.0)
        assert 1.0 < 6000.0 * _tau_a(res) / eta < 1.2, case


def test_outflow_shows_the_second_deformation_peak_behind_the_outlet(pinned_run):
    """Seed §3.4: leaving the channel (x = 300 µm) the cell first relaxes (a minimum near the outlet), then the
    slowing fluid compresses it and D rises to a second peak behind the outlet (here 1.8× the stationary D at
    x ≈ 317 µm), after which it falls again (outflow_l0_short: 288 → 324 µm)."""
    res = pinned_run("outflow_l0_short")
    m = res.measures
    assert res.complete
    x, d = m["x_um"].to_numpy(), m["deform"].to_numpy()
    d_stat = d[0]  # the outflow starts from the stationary shape
    assert d[0] == pytest.approx(pinned_run("stationary_l0").deform, rel=1e-6)
    behind = x > 300.0
    k = int(np.flatnonzero(behind)[np.argmax(d[behind])])
    assert 305.0 < x[k] < 322.0 and 0 < k < len(d) - 1  # an interior local maximum
    assert d[k] > 1.5 * d_stat and d[-1] < 0.95 * d[k]
    before = (x > 290.0) & (x < 305.0)
    assert d[before].min() < 0.9 * d_stat  # the relaxation before the compression
    assert np.max(np.abs(m["volume_change"])) < 1e-8


def test_navier_stokes_passage_has_the_inertia_effect_of_the_stationary_solver(pinned_run):
    """inertia=True (ALE Navier–Stokes on the moving mesh, ρ(∂u/∂t + (u − w_m)·∇u)) against Stokes, at 10× the
    buffer's density (Re ≈ 3: the effect is ~1 % in D, far above the Newton tolerance).

    The outflow scene started mid-channel (x = 120 → 135 µm) from the stationary shape carries the cell with
    the same inertia effect as the stationary co-moving solver (an independent, steady formulation with
    ρ(u − U)·∇u): the cell slows by dv (stationary −3.9e-5 m/s; passage −4.4 … −5.0e-5) and elongates by dD
    (stationary +7.2e-5; passage +7.1 … +8.5e-5, the passage's own mesh drifting it). Dropping the ALE frame
    velocity w_m leaves a spurious ρ w_m·∇u: dv −3.1e-5 → +0.7e-5, dD up to +9.9e-5.
    """
    stokes = pinned_run("outflow_channel_l0").measures
    ns = pinned_run("outflow_channel_ns_dense_l0").measures
    st_s = pinned_run("stationary_l0").measures.iloc[0]
    st_ns = pinned_run("stationary_ns_dense_l0").measures.iloc[0]
    assert pinned_run("outflow_channel_ns_dense_l0").parameters["inertia"] is True
    dv_stat = st_ns["velocity_m_s"] - st_s["velocity_m_s"]
    dd_stat = st_ns["deform"] - st_s["deform"]
    assert dv_stat < 0 < dd_stat  # inertia: slower and longer (stationary solver, benchmarks: +0.08 % D at ρ_water)
    assert ns["deform"].iloc[0] == pytest.approx(st_ns["deform"], rel=1e-6)  # the NS start is the NS stationary shape
    x = np.linspace(122.0, min(stokes["x_um"].iloc[-1], ns["x_um"].iloc[-1]), 8)
    dv = np.interp(x, ns["x_um"], ns["velocity_m_s"]) - np.interp(x, stokes["x_um"], stokes["velocity_m_s"])
    dd = np.interp(x, ns["x_um"], ns["deform"]) - np.interp(x, stokes["x_um"], stokes["deform"])
    assert np.all((dv / dv_stat > 0.8) & (dv / dv_stat < 1.5)), dv / dv_stat
    assert np.all((dd / dd_stat > 0.9) & (dd / dd_stat < 1.3)), dd / dd_stat


# -------------------------------------------------------------------------------------
# the full reference passages (slow: the pinned full runs, shared with tests/test_sim_pins.py)
# -------------------------------------------------------------------------------------
@pytest.mark.slow
def test_full_reference_inflow_peak_relaxation_and_stationary_end(pinned_run):
    """r = 5 µm, E = 1.5 kPa, η_c = 0.125 Pa s, x = −100 → 300 µm on mesh level 0 (the seed's Fig. 3.6/3.12 cell).

    The inlet peak within a few µm of x = 0 at > 2× the stationary D; D at 250 µm equals the stationary scene
    (independent co-moving solver, same level) within 0.5 % (benchmarks: −0.03 %); η_a = E·τ_a of I² over
    50 … 250 µm (seed §3.5 window) is 1.3 … 1.9 η_c (benchmarks: 1.59; seed Fig. 3.12b: ≈ 2η_c at
    0.06 Pa s, → η_c at high η_c): a doubled Kelvin–Voigt term gives ≈ 2.6.
    """
    res = pinned_run("inflow_l0")
    stat = pinned_run("stationary_l0")
    m = res.measures
    assert res.complete
    x, d = m["x_um"].to_numpy(), m["deform"].to_numpy()
    k = int(np.argmax(d))
    assert abs(x[k]) < 5.0 and d[k] > 2.0 * stat.deform
    assert np.interp(250.0, x, d) == pytest.approx(stat.deform, rel=5e-3)
    eta_a_over_eta = 1500.0 * _tau_a(res, window=(50.0, 250.0)) / 0.125
    assert 1.3 < eta_a_over_eta < 1.9


@pytest.mark.slow
def test_full_reference_outflow_relaxes_after_the_second_peak(pinned_run):
    """The reference cell's outflow (x = 250 → 400 µm, level 0): the minimum near the outlet, the second peak
    behind it (seed §3.4), then relaxation towards the sphere (D at the end below a third of the peak)."""
    res = pinned_run("outflow_l0")
    m = res.measures
    assert res.complete
    x, d = m["x_um"].to_numpy(), m["deform"].to_numpy()
    behind = x > 300.0
    k = int(np.flatnonzero(behind)[np.argmax(d[behind])])
    assert 305.0 < x[k] < 325.0 and d[k] > 1.5 * d[0]
    assert d[(x > 290.0) & (x < 305.0)].min() < 0.9 * d[0]
    assert d[-1] < d[k] / 3
