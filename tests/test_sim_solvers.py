"""Linear-solver layer and Newton driver (rtdc_analysis.sim.solvers).

References are analytic (a cube root, a tridiagonal system with a known
solution) or the other solvers of the layer run on the same matrix.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from rtdc_analysis.sim import solvers
from rtdc_analysis.sim.solvers import (
    ConvergenceError,
    SaddlePoint,
    available_methods,
    factorize,
    newton,
    solve_linear,
)

DIRECT = [m for m in ("superlu", "pardiso") if m in available_methods()]


def laplace_1d(n):
    """-u'' = f on a uniform grid, Dirichlet: SPD tridiagonal."""
    return sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1], format="csr")


def test_fast_methods_installed_here():
    # the project's test environment installs the 'fast' extra; a silent fallback
    # to SuperLU would hide the speed regressions the benchmarks measure
    assert {"superlu", "pardiso", "amg-krylov"} <= set(available_methods())


@pytest.mark.parametrize("method", ["superlu", "pardiso", "amg-krylov", "auto"])
def test_spd_system_against_known_solution(method):
    n = 400
    A = laplace_1d(n)
    x_true = np.sin(np.linspace(0, 3, n)) + np.linspace(0, 1, n) ** 2
    b = A @ x_true
    x = solve_linear(A, b, method, rtol=1e-12)
    assert np.max(np.abs(x - x_true)) < 1e-7 * np.max(np.abs(x_true))


def stokes_channel_system(inertia):
    """Condensed Newton system of a 2D power-law channel in SI units (Re ~ 0.3)."""
    import skfem

    from rtdc_analysis.sim.fluid import (
        NavierStokesForms,
        PowerLawFluid,
        set_velocity,
        taylor_hood_basis,
        velocity_dofs,
    )

    L, H = 60e-6, 20e-6
    mesh = skfem.MeshTri.init_tensor(np.linspace(0, L, 25), np.linspace(0, H, 9)).with_boundaries(
        {
            "inlet": lambda x: np.isclose(x[0], 0),
            "outlet": lambda x: np.isclose(x[0], L),
            "wall": lambda x: np.isclose(x[1], 0) | np.isclose(x[1], H),
        }
    )
    basis = taylor_hood_basis(mesh)
    ns = NavierStokesForms(PowerLawFluid(), "cartesian", inertia=inertia)
    x = basis.zeros()
    D = np.concatenate(
        [
            set_velocity(basis, x, "inlet", lambda X: np.array([0.6 * X[1] * (H - X[1]) / H**2, 0 * X[1]])),
            velocity_dofs(basis, "wall"),
            velocity_dofs(basis, "outlet", 1),
        ]
    )
    I = np.setdiff1d(np.arange(basis.N), D)
    J, R = ns.assemble(basis, x)
    iu, ip = basis.split_indices()
    comp = np.zeros(basis.N, dtype=int)
    comp[velocity_dofs(basis, None, 1)] = 1
    B = np.stack([comp[iu] == 0, comp[iu] == 1], axis=1).astype(float)
    saddle = SaddlePoint(iu, ip, ns.assemble_schur(basis, x), symmetric=not inertia, near_nullspace=B)
    JI = J[I][:, I].tocsr()
    return JI, -R[I], saddle.restricted(I)


@pytest.mark.parametrize("inertia", [False, True], ids=["stokes-minres", "navier-stokes-gmres"])
def test_saddle_point_same_answer_from_every_method(inertia):
    A, b, saddle = stokes_channel_system(inertia)
    results = {}
    for method in ("superlu", "pardiso", "amg-krylov"):
        info = {}
        results[method] = solve_linear(
            A, b, method, saddle_point=saddle if method == "amg-krylov" else None, rtol=1e-11, info=info
        )
        assert info["method"] == method
        # each solution solves the system it was given
        assert np.linalg.norm(A @ results[method] - b) <= 1e-8 * np.linalg.norm(b)
    ref = results["superlu"]
    for part in (saddle.velocity_dofs, saddle.pressure_dofs):
        scale = np.max(np.abs(ref[part]))
        for method in ("pardiso", "amg-krylov"):
            assert np.max(np.abs(results[method][part] - ref[part])) < 1e-6 * scale, method


def test_krylov_failure_raises_with_history():
    A, b, saddle = stokes_channel_system(False)
    with pytest.raises(ConvergenceError) as info:
        solve_linear(A, b, "amg-krylov", saddle_point=saddle, rtol=1e-12, maxiter=3)
    assert len(info.value.residual_history) >= 1
    assert "did not reach" in str(info.value)


@pytest.mark.parametrize("method", DIRECT)
def test_factorisation_reuse_many_rhs_and_refactor(method):
    n = 300
    A = laplace_1d(n) + sp.diags(np.linspace(0.1, 1.0, n))
    fac = factorize(A, method)
    rng = np.random.default_rng(0)
    for _ in range(3):
        x_true = rng.standard_normal(n)
        assert np.allclose(fac.solve(A @ x_true), x_true, rtol=0, atol=1e-9)
    # same pattern, new values: the numerical phase only (PARDISO)
    A2 = laplace_1d(n) + sp.diags(np.linspace(2.0, 3.0, n))
    fac.refactor(A2)
    x_true = rng.standard_normal(n)
    assert np.allclose(fac.solve(A2 @ x_true), x_true, rtol=0, atol=1e-9)
    if method == "pardiso":
        assert fac.symbolic_reuses == 1
    fac.free()


def test_bad_input_errors():
    A = laplace_1d(5)
    with pytest.raises(ValueError, match="unknown linear-solver method"):
        solve_linear(A, np.ones(5), "cholmod")
    with pytest.raises(ValueError, match="rows"):
        solve_linear(A, np.ones(4))
    with pytest.raises(ValueError, match="NaN"):
        solve_linear(A, np.array([1, 2, np.nan, 0, 0.0]))
    singular = sp.csr_matrix(np.array([[1.0, 1.0], [1.0, 1.0]]))
    with pytest.raises(np.linalg.LinAlgError):
        solve_linear(singular, np.array([1.0, 0.0]), "superlu")


def test_auto_uses_superlu_for_small_and_pardiso_for_large(monkeypatch):
    info = {}
    solve_linear(laplace_1d(50), np.ones(50), "auto", info=info)
    assert info["method"] == "superlu"
    monkeypatch.setattr(solvers, "AUTO_PARDISO_MIN_DOFS", 10)
    solve_linear(laplace_1d(50), np.ones(50), "auto", info=info)
    assert info["method"] == "pardiso"


# -- Newton ------------------------------------------------------------------------------


def cube_root_problem(a):
    """R(x) = x³ − a componentwise, J = diag(3x²): solution a^(1/3)."""

    def residual(x):
        return x**3 - a

    def jacobian(x):
        return sp.diags(3 * x**2, format="csr")

    return residual, jacobian


@pytest.mark.parametrize("method", DIRECT)
def test_newton_converges_quadratically_to_analytic_root(method):
    a = np.array([8.0, 27.0, 2.0, 1000.0])
    res, jac = cube_root_problem(a)
    out = newton(res, jac, np.full(4, 3.0), linear_method=method, rtol=1e-13)
    assert np.allclose(out.x, np.cbrt(a), rtol=1e-12)
    h = out.residual_history
    assert h[-1] <= 1e-13 * h[0]
    # quadratic convergence in the last steps: r_{k+1} ~ r_k² (relative)
    assert h[-2] / h[0] < 1e-3 and h[-1] / h[0] < 1e2 * (h[-2] / h[0]) ** 2 + 1e-15


def test_newton_respects_dirichlet_dofs():
    a = np.array([8.0, 27.0, 64.0])
    res, jac = cube_root_problem(a)
    x0 = np.array([5.0, 3.0, 3.0])  # dof 0 held fixed at 5
    out = newton(res, jac, x0, free_dofs=[1, 2])
    assert out.x[0] == 5.0
    assert np.allclose(out.x[1:], [3.0, 4.0])


def test_newton_not_converged_raises_with_history_and_no_field():
    a = np.array([1e3])
    res, jac = cube_root_problem(a)
    with pytest.raises(ConvergenceError) as info:
        newton(res, jac, np.array([1.0]), max_iter=2)
    err = info.value
    assert len(err.residual_history) == 3  # initial + 2 iterations
    assert err.residual_history[-1] < err.residual_history[0]  # it was progressing, just not done
    assert "not converged after 2 iterations" in str(err)
    assert not hasattr(err, "x")


def test_newton_nan_residual_raises():
    def residual(x):
        with np.errstate(invalid="ignore"):
            return np.log(x) - 1.0  # NaN for x < 0

    def jacobian(x):
        return sp.diags(1.0 / x, format="csr")

    with pytest.raises(ConvergenceError, match="not finite"):
        newton(residual, jacobian, np.array([-1.0]))


def test_newton_line_search_rescues_overshooting_start():
    # arctan: undamped Newton from x0 = 3 diverges, damped Newton converges to 0
    def residual(x):
        return np.arctan(x)

    def jacobian(x):
        return sp.diags(1.0 / (1.0 + x**2), format="csr")

    with pytest.raises(ConvergenceError):
        newton(residual, jacobian, np.array([3.0]), line_search=False, max_iter=8)
    out = newton(residual, jacobian, np.array([3.0]), rtol=0.0, atol=1e-12)
    assert abs(out.x[0]) < 1e-10
