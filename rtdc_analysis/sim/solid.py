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

__all__ = [
    "NeoHookeanKelvinVoigt",
    "full_gradient",
    "GEOMETRIES",
]

GEOMETRIES = ("axisymmetric", "plane", "cartesian")


def _mm(a, b):
    return np.einsum("ik...,kj...->ij...", a, b)


def _tr(a):
    return np.einsum("ii...->...", a)


def _ddot(a, b):
    return np.einsum("ij...,ij...->...", a, b)


def _t(a):
    return np.swapaxes(a, 0, 1)


def _inv3(a):
    moved = np.moveaxis(a, (0, 1), (-2, -1))
    return np.moveaxis(np.linalg.inv(moved), (-2, -1), (0, 1))


def _det3(a):
    return np.linalg.det(np.moveaxis(a, (0, 1), (-2, -1)))


def _eye(shape):
    out = np.zeros((3, 3) + tuple(shape))
    for i in range(3):
        out[i, i] = 1.0
    return out


def full_gradient(value, grad, x, geometry: str):
    """3×3 gradient of a displacement-like field at quadrature points.

    ``value`` (d, ...), ``grad`` (d, d, ...) with ``grad[i, j] = ∂w_i/∂X_j``,
    ``x`` the coordinates (d, ...). Axisymmetric: component 2 is the hoop
    direction, ∂w_θ/∂θ-part = w_r / R (R = x[1] > 0 at quadrature points).
    """
    grad = np.asarray(grad)
    d = grad.shape[0]
    if geometry == "cartesian" and d == 3:
        return grad
    if d != 2:
        raise ValueError(f"{geometry} geometry needs a 2D mesh, got dimension {d}")
    out = np.zeros((3, 3) + grad.shape[2:])
    out[:2, :2] = grad
    if geometry == "axisymmetric":
        out[2, 2] = np.asarray(value)[1] / np.asarray(x)[1]
    elif geometry != "plane":
        raise ValueError(f"geometry must be one of {GEOMETRIES}, got {geometry!r}")
    return out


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
            raise ValueError(f"bulk modulus must be positive (or None for incompressible), got {self.bulk_modulus_pa!r}")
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
        C = _mm(_t(F), F)
        Cinv = _inv3(C)
        J = _det3(F)
        return self.shear_modulus_pa * J ** (-2.0 / 3.0) * (_eye(J.shape) - _tr(C) / 3.0 * Cinv)

    def _split(self, basis):
        # split_bases() builds new bases on every call; cache them per composite basis
        cache = getattr(self, "_split_cache", None)
        if cache is None or cache[0] is not basis:
            iu, ip = basis.split_indices()
            ub, pb = basis.split_bases()
            cache = (basis, iu, ip, ub, pb)
            object.__setattr__(self, "_split_cache", cache)
        return cache[1:]

    def kinematics(self, basis, x_state):
        """(F, p, coordinates) at the quadrature points of the composite basis."""
        from rtdc_analysis.sim.fluid import _assembly_data, _interpolate

        # the shared vectorised interpolation: no vector P2 basis at every quadrature point
        w, p = _interpolate(basis, np.asarray(x_state, dtype=float))
        X = _assembly_data(basis)["x"]
        F = full_gradient(np.asarray(w), w.grad, X, self.geometry) + _eye(np.asarray(p).shape)
        return F, np.asarray(p), X

    def components(self):
        """Index pairs (i, j) of the 3×3 gradient entries that can be non-zero."""
        if self.geometry == "axisymmetric":
            return [(0, 0), (0, 1), (1, 0), (1, 1), (2, 2)]
        if self.geometry == "plane":
            return [(0, 0), (0, 1), (1, 0), (1, 1)]
        return [(i, j) for i in range(3) for j in range(3)]

    def coefficients(self, basis, x_state, *, stress_iso_previous=None, dt_s=None) -> dict:
        """State arrays for :attr:`jacobian` / :attr:`residual` at the DOF vector ``x_state``.

        The tangent dP/dF (P = F S_tot) is evaluated here once, as a matrix
        over the non-zero gradient components, so each basis-function pair
        costs one contraction. ``stress_iso_previous`` (3, 3, nelems, nqp) and
        ``dt_s`` switch on the Kelvin–Voigt term τ(S_iso − S_iso,prev)/Δt of (3.7).
        """
        F, p, X = self.kinematics(basis, x_state)
        J = _det3(F)
        if np.any(~np.isfinite(J)) or np.any(J <= 0.0):
            raise InvertedElementError(
                f"inverted or degenerate cell element: det F ranges over [{np.nanmin(J):.3g}, {np.nanmax(J):.3g}]"
            )
        C = _mm(_t(F), F)
        Cinv = _inv3(C)
        I1 = _tr(C)
        a = J ** (-2.0 / 3.0)
        mu = self.shear_modulus_pa
        eye = _eye(J.shape)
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
        P = _mm(F, S_tot)
        n = len(comps)
        A = np.empty((n, n) + J.shape)
        for b, (k, l) in enumerate(comps):
            dF = np.zeros_like(F)
            dF[k, l] = 1.0
            dC = _mm(_t(dF), F) + _mm(_t(F), dF)
            Cinv_dC = _ddot(Cinv, dC)
            CdCC = _mm(_mm(Cinv, dC), Cinv)
            dS_iso = mu * a * (-Cinv_dC / 3.0 * (eye - I1 / 3.0 * Cinv) - _tr(dC) / 3.0 * Cinv + I1 / 3.0 * CdCC)
            dS_vol = p * J * (0.5 * Cinv_dC * Cinv - CdCC)
            dP = _mm(dF, S_tot) + _mm(F, kv * dS_iso + dS_vol)
            for c, (i, j) in enumerate(comps):
                A[c, b] = dP[i, j]
        JFit = J * _t(_inv3(F))
        return {
            "P": np.stack([P[i, j] for i, j in comps]),
            "A": A,
            "B": np.stack([JFit[i, j] for i, j in comps]),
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
        return _assemble_vectorized(self, basis, w, jacobian=True)

    def assemble_residual(self, basis, x_state, *, method: str = "vectorized", **kwargs):
        import skfem

        w = self.coefficients(basis, x_state, **kwargs)
        if method == "forms":
            return skfem.asm(self.residual, basis, **w)
        return _assemble_vectorized(self, basis, w, jacobian=False)[1]

    def deformed_volume_m3(self, basis, x_state) -> float:
        """Cell volume ∫ J dV₀ [m³] (2πR weight in the axisymmetric case)."""
        F, _, X = self.kinematics(basis, x_state)
        J = _det3(F)
        return float(np.sum(J * _weight(X, self.geometry) * basis.dx))


class InvertedElementError(ArithmeticError):
    """A cell element turned inside out (det F ≤ 0): the load step was too large."""


def _gradient_component_table(material, d):
    """For each non-zero gradient entry c = (i, j): the displacement component and the
    derivative that feed it ((i, j) for i, j < d), or the hoop entry (2, 2) = w_r/R."""
    table = []
    for c, (i, j) in enumerate(material.components()):
        if i < d and j < d:
            table.append((c, i, j))
        elif (i, j) == (2, 2) and material.geometry == "axisymmetric":
            table.append((c, 1, None))
    return table


def _assemble_vectorized(material, basis, w, jacobian=True):
    """Tangent and residual of :class:`NeoHookeanKelvinVoigt` for all local pairs at once."""
    import scipy.sparse as sp

    from rtdc_analysis.sim.fluid import _assembly_data, _jacobian_pattern

    A = _assembly_data(basis)
    d, nsc, npr, N = A["d"], A["ns"], A["npr"], A["N"]
    E, Q = A["dx"].shape
    nlu = nsc * d
    comps = material.components()
    nc = len(comps)
    table = _gradient_component_table(material, d)
    axi = material.geometry == "axisymmetric"
    P, Am, B = np.asarray(w["P"]), np.asarray(w["A"]), np.asarray(w["B"])
    Jdet, p, inv_kappa = np.asarray(w["J"]), np.asarray(w["p"]), float(w["inv_kappa"])
    R = np.zeros(N)
    if jacobian:
        pattern = _jacobian_pattern(A)
        data = np.zeros(pattern["nnz"])
    step = A["step"]
    pp_blocks = []
    for chunk, e0 in enumerate(range(0, E, step)):
        sl = slice(e0, min(E, e0 + step))
        phi, G, psi = A["phi"][:, sl], A["grad"][:, :, sl], A["psi"][:, sl]
        X = A["x"][:, sl]
        Ec = phi.shape[1]
        wq = A["dx"][sl] * (2.0 * np.pi * X[1] if axi else 1.0)  # (Ec, Q)
        # Dc[e, q, (a, k), c]: gradient entry c of the basis function φ_a e_k
        Dc = np.zeros((Ec, Q, nsc, d, nc))
        for c, i, j in table:
            Dc[:, :, :, i, c] = (G[:, j] if j is not None else phi / X[1]).transpose(1, 2, 0)
        Dc = Dc.reshape(Ec, Q, nlu, nc)
        Pt = P[:, sl].transpose(1, 2, 0)  # (Ec, Q, nc)
        ru = np.einsum("eqic,eqc,eq->ei", Dc, Pt, wq)
        cons = (Jdet[sl] - 1.0 - inv_kappa * p[sl]) * wq
        rp = np.einsum("ceq,eq->ec", psi, cons)
        R += np.bincount(A["udofs"][:, sl].T.ravel(), weights=ru.ravel(), minlength=N)
        R += np.bincount(A["pdofs"][:, sl].T.ravel(), weights=rp.ravel(), minlength=N)
        if not jacobian:
            continue
        At = Am[:, :, sl].transpose(2, 3, 0, 1)  # (Ec, Q, nc, nc)
        DA = np.matmul(Dc, At) * wq[:, :, None, None]  # (Ec, Q, nlu, nc)
        left = DA.transpose(0, 2, 1, 3).reshape(Ec, nlu, Q * nc)
        right = Dc.transpose(0, 1, 3, 2).reshape(Ec, Q * nc, nlu)
        Kuu = np.matmul(left, right)  # (Ec, nlu, nlu), row = test function
        BD = np.einsum("eqic,ceq->eqi", Dc, B[:, sl]) * wq[:, :, None]  # (Ec, Q, nlu)
        Kpu = np.matmul(psi.transpose(1, 0, 2), BD)  # (Ec, npr, nlu)
        vals = np.concatenate([Kuu.reshape(-1), Kpu.reshape(-1), np.transpose(Kpu, (0, 2, 1)).reshape(-1)])
        np.add.at(data, pattern["inverse"][chunk], vals)
        if inv_kappa:
            pt = psi.transpose(1, 0, 2)
            Mpp = -inv_kappa * np.matmul(pt * wq[:, None, :], pt.transpose(0, 2, 1))  # (Ec, npr, npr)
            pdofs = A["pdofs"][:, sl].T
            pp_blocks.append((np.repeat(pdofs, npr, axis=1).ravel(), np.tile(pdofs, npr).ravel(), Mpp.ravel()))
    K = None
    if jacobian:
        K = sp.csr_matrix((data, pattern["indices"], pattern["indptr"]), shape=(N, N))
        K.has_sorted_indices = True
        if pp_blocks:
            r, c, v = (np.concatenate(t) for t in zip(*pp_blocks))
            K = (K + sp.csr_matrix((v, (r, c)), shape=(N, N))).tocsr()
    return K, R
