"""The transient physics (issue #13, "Pin the transient physics first"): tests that fail on broken physics.

Part 1 -- the Kelvin–Voigt cell alone. A cylinder of the library's material
(:class:`~rtdc_analysis.sim.solid.NeoHookeanKelvinVoigt`, axisymmetric, and a
cube in 3D) under a uniform axial dead load, stepped in time exactly the way
:func:`rtdc_analysis.sim.transient.simulate_passage` feeds the Kelvin–Voigt
history: with (a₀, a₁, a₂) = :func:`~rtdc_analysis.sim.transient.bdf2_coefficients`,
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

import json
import pathlib

import numpy as np
import pytest
import scipy.sparse.linalg as spla

pytest.importorskip("skfem")

PINS = pathlib.Path(__file__).parent / "pins" / "transient_pins.json"


# -------------------------------------------------------------------------------------
# Part 1: the Kelvin–Voigt material under a known load
# -------------------------------------------------------------------------------------
class _Bar:
    """A homogeneously stretched specimen: axisymmetric cylinder (L × R₀) or a cube (3D)."""

    def __init__(self, geometry: str, emodulus_pa: float, viscosity_pa_s: float, length_m: float = 2e-6):
        from skfem import (
            Basis, ElementTetP1, ElementTetP2, ElementTriP1, ElementTriP2, ElementVector, FacetBasis, LinearForm,
            MeshTet, MeshTri,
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
            from rtdc_analysis.sim.transient import bdf2_coefficients as bdf2
        mat, basis = self.material, self.basis
        x = np.zeros(basis.N)
        s_rest = self.stress_iso(x)
        (x_p, s_p), (x_n, s_n) = (x, s_rest), (x, s_rest)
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
            (x_p, s_p), (x_n, s_n) = (x_n, s_n), (y, self.stress_iso(y))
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
    return η_c/E to 0.5 % (BDF2 at τ/20: 0.05 %; backward Euler would give +2.5 %, a doubled viscous term
    +100 %); ε∞ = σ/E to 0.1 % and full recovery.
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
    # the curve itself, once the start transient of the load step has decayed (t ≥ τ)
    late = on & (times >= tau)
    analytic = sigma / E * (1 - np.exp(-times[late] / tau))
    assert np.max(np.abs(strain[late] - analytic)) < 1e-2 * sigma / E


def test_bdf2_kelvin_voigt_history_converges_at_second_order_at_finite_strain():
    """Smooth load ramp to 0.3 E (λ → 1.1), alternating steps h, 2h (ω = 2, ½: the variable-step formula
    matters), h halved twice: the error against the finite-strain ODE of the homogeneous bar must fall
    as h² (backward-Euler coefficients give h¹; a wrong τ or a wrong Ṡ_iso gives no convergence).
    """
    from rtdc_analysis.sim.transient import inflow_ramp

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
