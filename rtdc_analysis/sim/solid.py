"""The cell: an incompressible neo-Hookean Kelvin–Voigt solid (seed §3.2.2, (3.5)–(3.9)).

Total-Lagrangian forms on the undeformed cell (reference coordinates X), SI
units (m, Pa). The unknowns are the displacement w (P2, vector) and a solid
pressure p (P1): the mixed u–p (Taylor–Hood) form

    L(w, p) = ∫ [ W_iso(F) + p (J − 1) − p² / (2κ) ] dV,
    W_iso   = ½ μ (Ī₁ − 3),   Ī₁ = J^(−2/3) tr C,   C = FᵀF,   F = I + ∇w   (3.8), (3.9)

is stationary in p at p = κ (J − 1), i.e. it is the seed's energy (3.9) with
W_vol = ½κ(J − 1)² for finite κ (the paper's κ = 2.15 GPa), and it enforces
J = 1 exactly for κ = ∞ (``bulk_modulus_pa=None``). The mixed form does not
lock for κ/μ ~ 10⁶, which the pure-displacement form with κ = 2.15 GPa would
(P2 displacements, axisymmetric hoop constraint). μ = E / (2(1 + ν)) = E/3.

Second Piola–Kirchhoff stress and the Kelvin–Voigt total stress (3.7)::

    S_iso = μ J^(−2/3) (I − ⅓ tr C · C⁻¹),   S_vol = p J C⁻¹,
    S_tot = S_iso + S_vol + τ Ṡ_iso,         τ = η_c / E,
    σ_c   = F S_tot   (first Piola–Kirchhoff, (3.6))

with Ṡ_iso ≈ (S_iso(F) − S_iso(F_prev)) / Δt (backward Euler) in a transient
step; in a stationary state Ṡ_iso = 0 and the cell viscosity drops out (§3.4).

Geometries (all tensors are 3×3, so Ī₁ and J are the 3D invariants):
``"axisymmetric"`` — meridian plane (X, R), displacement (w_x, w_r), hoop
stretch F_θθ = 1 + w_r/R, volume weight 2πR (the same weight as
:mod:`rtdc_analysis.sim.fluid`, so nodal forces of both match);
``"plane"`` — 2D plane strain, F_zz = 1; ``"cartesian"`` — 3D.

The state-dependent tensors are evaluated once per assembly
(:meth:`NeoHookeanKelvinVoigt.coefficients`) and handed to the forms, which
only contract them with the basis functions (cheap per-basis-function calls).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from rtdc_analysis.sim import assembly as fast
from rtdc_analysis.sim.tensors import ddot, det3, eye3, full_gradient, inv3, matmul, trace, transpose

__all__ = [
    "NeoHookeanKelvinVoigt",
    "InvertedElementError",
    "GEOMETRIES",
]

GEOMETRIES = ("axisymmetric", "plane", "cartesian")


def _weight(x, geometry):
    return 2.0 * np.pi * x[1] if geometry == "axisymmetric" else 1.0


@dataclass(frozen=True)
class NeoHookeanKelvinVoigt:
    """Incompressible neo-Hookean Kelvin–Voigt material, (3.5)–(3.9).

    Parameters
    ----------
    emodulus_pa
        Young's modulus E [Pa]; shear modulus μ = E/3 (ν = 0.5).
    bulk_modulus_pa
        κ [Pa] (seed: 2.15e9), or ``None`` for exact incompressibility J = 1.
    viscosity_pa_s
        Cell viscosity η_c [Pa s]; τ = η_c / E enters only through Ṡ_iso in
        transient steps.
    geometry
        ``"axisymmetric"`` (default), ``"plane"`` or ``"cartesian"``.
    """

    emodulus_pa: float
    bulk_modulus_pa: Optional[float] = None
    viscosity_pa_s: float = 0.0
    geometry: str = "axisymmetric"

    def __post_init__(self):
        if not (np.isfinite(self.emodulus_pa) and self.emodulus_pa > 0):
            raise ValueError(f"Young's modulus must be a positive number of Pa, got {self.emodulus_pa!r}")
        if self.bulk_modulus_pa is not None and not (self.bulk_modulus_pa > 0):
            raise ValueError("bulk modulus must be positive (or None for incompressible), "
                             f"got {self.bulk_modulus_pa!r}")
        if not (np.isfinite(self.viscosity_pa_s) and self.viscosity_pa_s >= 0):
            raise ValueError(f"cell viscosity must be ≥ 0 Pa s, got {self.viscosity_pa_s!r}")
        if self.geometry not in GEOMETRIES:
            raise ValueError(f"geometry must be one of {GEOMETRIES}, got {self.geometry!r}")

    @property
    def shear_modulus_pa(self) -> float:
        """μ = E / (2(1 + ν)) with ν = 0.5 [Pa]."""
        return self.emodulus_pa / 3.0

    @property
    def relaxation_time_s(self) -> float:
        """τ = η_c / E [s] of (3.7)."""
        return self.viscosity_pa_s / self.emodulus_pa

    @property
    def inverse_bulk_modulus(self) -> float:
        return 0.0 if self.bulk_modulus_pa is None else 1.0 / self.bulk_modulus_pa

    # -- pointwise constitutive law ---------------------------------------------------
    def isochoric_stress(self, F):
        """S_iso = μ J^(−2/3)(I − ⅓ tr C C⁻¹) [Pa] for F of shape (3, 3, ...)."""
        C = matmul(transpose(F), F)
        Cinv = inv3(C)
        J = det3(F)
        return self.shear_modulus_pa * J ** (-2.0 / 3.0) * (eye3(J.shape) - trace(C) / 3.0 * Cinv)

    def kinematics(self, basis, x_state):
        """(F, p, coordinates) at the quadrature points of the composite basis."""
        A = fast.assembly_data(basis)
        w, p = fast.interpolate(A, np.asarray(x_state, dtype=float))
        X = A["x"]
        F = full_gradient(np.asarray(w), w.grad, X, self.geometry) + eye3(np.asarray(p).shape)
        return F, np.asarray(p), X

    def components(self):
        """Index pairs (i, j) of the 3×3 gradient entries that can be non-zero."""
        if self.geometry == "axisymmetric":
            return [(0, 0), (0, 1), (1, 0), (1, 1), (2, 2)]
        if self.geometry == "plane":
            return [(0, 0), (0, 1), (1, 0), (1, 1)]
        return [(i, j) for i in range(3) for j in range(3)]

    def coefficients(self, basis, x_state, *, stress_iso_previous=None, dt_s=None, tangent: bool = True) -> dict:
        """State arrays for :attr:`jacobian` / :attr:`residual` at the DOF vector ``x_state``.

        The tangent dP/dF (P = F S_tot) is evaluated here once, as a matrix
        over the non-zero gradient components, so each basis-function pair
        costs one contraction (``tangent=False``: the residual's arrays only).
        ``stress_iso_previous`` (3, 3, nelems, nqp) and ``dt_s`` switch on the
        Kelvin–Voigt term τ(S_iso − S_iso,prev)/Δt of (3.7).
        """
        F, p, X = self.kinematics(basis, x_state)
        J = det3(F)
        if np.any(~np.isfinite(J)) or np.any(J <= 0.0):
            raise InvertedElementError(
                f"inverted or degenerate cell element: det F ranges over [{np.nanmin(J):.3g}, {np.nanmax(J):.3g}]"
            )
        C = matmul(transpose(F), F)
        Cinv = inv3(C)
        I1 = trace(C)
        a = J ** (-2.0 / 3.0)
        mu = self.shear_modulus_pa
        eye = eye3(J.shape)
        S_iso = mu * a * (eye - I1 / 3.0 * Cinv)
        kv = 1.0
        S_tot = S_iso + p * J * Cinv
        if (stress_iso_previous is None) != (dt_s is None):
            raise ValueError("the Kelvin–Voigt term needs both stress_iso_previous and dt_s")
        if dt_s is not None:
            if not dt_s > 0:
                raise ValueError(f"dt_s must be positive, got {dt_s!r}")
            rate_factor = self.relaxation_time_s / dt_s
            S_tot = S_tot + rate_factor * (S_iso - np.asarray(stress_iso_previous))
            kv = 1.0 + rate_factor
        comps = self.components()
        P = matmul(F, S_tot)
        n = len(comps)
        A = np.empty((n, n) + J.shape) if tangent else None
        for b, (k, l) in enumerate(comps if tangent else ()):
            dF = np.zeros_like(F)
            dF[k, l] = 1.0
            dC = matmul(transpose(dF), F) + matmul(transpose(F), dF)
            Cinv_dC = ddot(Cinv, dC)
            CdCC = matmul(matmul(Cinv, dC), Cinv)
            dS_iso = mu * a * (-Cinv_dC / 3.0 * (eye - I1 / 3.0 * Cinv) - trace(dC) / 3.0 * Cinv + I1 / 3.0 * CdCC)
            dS_vol = p * J * (0.5 * Cinv_dC * Cinv - CdCC)
            dP = matmul(dF, S_tot) + matmul(F, kv * dS_iso + dS_vol)
            for c, (i, j) in enumerate(comps):
                A[c, b] = dP[i, j]
        JFit = J * transpose(inv3(F)) if tangent else None
        return {
            "P": np.stack([P[i, j] for i, j in comps]),
            "A": A,
            "B": np.stack([JFit[i, j] for i, j in comps]) if tangent else None,
            "J": J,
            "p": p,
            "inv_kappa": self.inverse_bulk_modulus,
        }

    def _gradient_components(self, v, X):
        g = v.grad
        if self.geometry == "cartesian":
            return np.stack([g[i, j] for i, j in self.components()])
        out = [g[0, 0], g[0, 1], g[1, 0], g[1, 1]]
        if self.geometry == "axisymmetric":
            out.append(np.asarray(v)[1] / X[1])
        return np.stack(out)

    # -- forms ------------------------------------------------------------------------
    @property
    def jacobian(self):
        """Bilinear form (dw, dp; v, q) of the Newton tangent."""
        geometry = self.geometry
        gc = self._gradient_components
        from skfem import BilinearForm

        @BilinearForm
        def jacobian(dw, dp, v, q, w):
            X = w.x
            Gdu = gc(dw, X)
            Gv = gc(v, X)
            B = np.asarray(w["B"])
            out = np.einsum("a...,ab...,b...->...", Gv, np.asarray(w["A"]), Gdu)
            out = out + dp * np.einsum("a...,a...->...", B, Gv) + q * np.einsum("a...,a...->...", B, Gdu)
            out = out - w["inv_kappa"] * dp * q
            return out * _weight(X, geometry)

        return jacobian

    @property
    def residual(self):
        """Linear form (v, q) of the internal virtual work and the volume constraint."""
        geometry = self.geometry
        gc = self._gradient_components
        from skfem import LinearForm

        @LinearForm
        def residual(v, q, w):
            X = w.x
            out = np.einsum("a...,a...->...", np.asarray(w["P"]), gc(v, X))
            out = out + q * (np.asarray(w["J"]) - 1.0 - w["inv_kappa"] * np.asarray(w["p"]))
            return out * _weight(X, geometry)

        return residual

    def assemble(self, basis, x_state, *, method: str = "vectorized", **kwargs):
        """(tangent CSR matrix, internal-force/constraint residual) at ``x_state``.

        ``method="vectorized"`` (default) contracts the state tensors of
        :meth:`coefficients` with all pairs of local basis functions at once
        (batched matrix products, chunked over elements; the CSR pattern of
        :mod:`.fluid`'s Taylor–Hood assembly); ``method="forms"`` assembles the
        decorated :attr:`jacobian`/:attr:`residual` with ``skfem.asm`` (the
        reference; both agree to round-off, see the tests). scikit-fem calls a
        form once per pair, 34² times per P2/P1 tetrahedron, which made the 3D
        cell slow.
        """
        import skfem

        w = self.coefficients(basis, x_state, **kwargs)
        if method == "forms":
            return skfem.asm(self.jacobian, basis, **w), skfem.asm(self.residual, basis, **w)
        if method != "vectorized":
            raise ValueError(f"method must be 'vectorized' or 'forms', got {method!r}")
        return fast.neo_hookean(self, fast.assembly_data(basis), w, jacobian=True)

    def assemble_residual(self, basis, x_state, *, method: str = "vectorized", **kwargs):
        import skfem

        w = self.coefficients(basis, x_state, tangent=method == "forms", **kwargs)
        if method == "forms":
            return skfem.asm(self.residual, basis, **w)
        return fast.neo_hookean(self, fast.assembly_data(basis), w, jacobian=False)[1]

    def deformed_volume_m3(self, basis, x_state) -> float:
        """Cell volume ∫ J dV₀ [m³] (2πR weight in the axisymmetric case)."""
        F, _, X = self.kinematics(basis, x_state)
        J = det3(F)
        return float(np.sum(J * _weight(X, self.geometry) * fast.assembly_data(basis)["dx"]))


class InvertedElementError(ArithmeticError):
    """A cell element turned inside out (det F ≤ 0): the load step was too large."""
