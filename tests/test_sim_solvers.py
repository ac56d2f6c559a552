"""Linear-solver layer and Newton driver (rtdc_analysis.sim.solvers).

References are analytic (a cube root, a tridiagonal system with a known
solution) or the other solvers of the layer run on the same matrix.
"""
from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from rtdc_analysis.sim import solvers
from rtdc_analysis.sim.solvers import (
    ConvergenceError,
    SaddlePoint,
    available_methods,
    factorize,
    solve_linear,
)
from rtdc_analysis.sim.newton import solve_residual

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
    monkeypatch.setattr(solvers.core, "AUTO_PARDISO_MIN_DOFS", 10)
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
    out = solve_residual(res, jac, np.full(4, 3.0), solver=method, tol=1e-13, reuse_below=0.0)
    assert np.allclose(out.x, np.cbrt(a), rtol=1e-12)
    h = out.residual_history
    assert h[-1] <= 1e-12 * h[0]
    # quadratic convergence in the last steps: r_{k+1} ~ r_k² (relative)
    assert h[-3] / h[0] < 1e-2 and h[-2] / h[0] < 1e2 * (h[-3] / h[0]) ** 2 + 1e-15
    # with factorisation reuse (the default) the tail is linear, at the chord's contraction
    chord = solve_residual(res, jac, np.full(4, 3.0), solver=method, tol=1e-13)
    assert np.allclose(chord.x, np.cbrt(a), rtol=1e-12)


def test_newton_respects_dirichlet_dofs():
    a = np.array([8.0, 27.0, 64.0])
    res, jac = cube_root_problem(a)
    x0 = np.array([5.0, 3.0, 3.0])  # dof 0 held fixed at 5
    out = solve_residual(res, jac, x0, free_dofs=[1, 2])
    assert out.x[0] == 5.0
    assert np.allclose(out.x[1:], [3.0, 4.0])


def test_newton_not_converged_raises_with_history_and_no_field():
    a = np.array([1e3])
    res, jac = cube_root_problem(a)
    with pytest.raises(ConvergenceError) as info:
        solve_residual(res, jac, np.array([1.0]), max_iter=2)
    err = info.value
    assert len(err.residual_history) >= 3  # the start + at least one per Jacobian
    assert err.residual_history[-1] < err.residual_history[0]  # it was progressing, just not done
    assert "did not converge" in str(err)
    assert not hasattr(err, "x")


def test_newton_nan_residual_raises():
    def residual(x):
        with np.errstate(invalid="ignore"):
            return np.log(x) - 1.0  # NaN for x < 0

    def jacobian(x):
        return sp.diags(1.0 / x, format="csr")

    with pytest.raises(ConvergenceError, match="not finite"):
        solve_residual(residual, jacobian, np.array([-1.0]))


def test_newton_damping_rescues_overshooting_start():
    # arctan: undamped Newton from x0 = 3 diverges (|x| grows every step), damped Newton converges to 0
    def residual(x):
        return np.arctan(x)

    def jacobian(x):
        return sp.diags(1.0 / (1.0 + x**2), format="csr")

    x = 3.0
    for _ in range(3):
        x = x - np.arctan(x) * (1.0 + x**2)
    assert abs(x) > 1e3  # the undamped iteration
    # the root is 0: a relative step needs the floor (the block's typical size, 1)
    with pytest.raises(ConvergenceError, match="did not converge"):
        solve_residual(residual, jacobian, np.array([3.0]), tol=1e-12)
    out = solve_residual(residual, jacobian, np.array([3.0]), tol=1e-12, floors=[1.0])
    assert abs(out.x[0]) < 1e-10


def test_newton_blocks_converge_each_to_the_tolerance():
    """A block of tiny unknowns (1e-12 of the other) is converged on its own, not hidden by the large one."""
    scale = np.array([1.0, 1e-12])
    target = np.array([2.0, 3.0]) * scale

    def residual(x):
        return (x / scale) ** 3 - (target / scale) ** 3

    def jacobian(x):
        return sp.diags(3 * (x / scale) ** 2 / scale, format="csr")

    out = solve_residual(residual, jacobian, 1.5 * scale, blocks=[[0], [1]], tol=1e-12)
    assert out.x == pytest.approx(target, rel=1e-11)


# -- backends and the registry ------------------------------------------------------------


def test_registry_lists_every_backend_and_resolves_auto():
    assert {"superlu", "pardiso", "amg-krylov", "block-krylov"} <= set(solvers.available_backends())
    assert solvers.available_methods() == solvers.available_backends()
    assert solvers.backend("superlu").name == "superlu"
    assert solvers.backend("auto", laplace_1d(50)).name == "superlu"
    assert solvers.backend("auto", n_dofs=10 * solvers.AUTO_PARDISO_MIN_DOFS).name == "pardiso"
    chosen = solvers.BlockKrylov(rtol=1e-6)
    assert solvers.backend(chosen) is chosen  # an instance passes through


def test_unknown_or_unavailable_backend_is_a_clear_error(monkeypatch):
    with pytest.raises(ValueError, match="unknown linear-solver method 'cholmod'.*block-krylov"):
        factorize(laplace_1d(5), "cholmod")
    monkeypatch.setattr(solvers.core, "_BACKENDS", dict(solvers.core._BACKENDS))

    @solvers.register_backend
    class Missing(solvers.Backend):
        name, requires = "missing", ("no_such_solver_module",)

    assert "missing" not in solvers.available_backends()
    with pytest.raises(ImportError, match="no_such_solver_module"):
        factorize(laplace_1d(5), "missing")
    with pytest.raises(ValueError, match="other than 'auto'"):
        solvers.register_backend(type("Auto", (solvers.Backend,), {"name": "auto"}))


def test_a_registered_backend_is_used_by_factorize_and_solve_linear(monkeypatch):
    monkeypatch.setattr(solvers.core, "_BACKENDS", dict(solvers.core._BACKENDS))
    seen = []

    class DenseLU(solvers.Factorization):
        method = "dense"

        def __init__(self, A):
            self.shape = A.shape
            self.refactor(A)

        def refactor(self, A):
            import scipy.linalg

            self._lu = scipy.linalg.lu_factor(A.toarray())
            return self

        def solve(self, b):
            import scipy.linalg

            return scipy.linalg.lu_solve(self._lu, b)

    @solvers.register_backend
    class Dense(solvers.Backend):
        name = "dense"

        def factorize(self, A, *, fields=None):
            seen.append(fields)
            return DenseLU(A)

    A = laplace_1d(30)
    x_true = np.linspace(0, 1, 30) ** 3
    info = {}
    assert np.allclose(solve_linear(A, A @ x_true, "dense", info=info, fields={"all": np.arange(30)}), x_true)
    assert info["method"] == "dense" and list(seen[-1]) == ["all"]
    assert np.allclose(factorize(A, "dense").solve(A @ x_true), x_true)


def equilibrated(A):
    """The row/column scaling the coupled Newton applies before factorising (newton.equilibrated)."""
    from rtdc_analysis.sim.newton import equilibrated as ruiz

    r, c = ruiz(A)
    return (sp.diags(r) @ A @ sp.diags(c)).tocsr(), r


def relative_error(x, ref):
    return float(np.linalg.norm(x - ref) / np.linalg.norm(ref))


def spd_poisson_2d(n=30):
    """5-point Laplacian with a coefficient jump of 100 (SPD, scalar)."""
    T = laplace_1d(n)
    A = (sp.kron(sp.eye(n), T) + sp.kron(T, sp.eye(n))).tocsr()
    k = np.where(np.arange(n * n) % n < n // 2, 1.0, 100.0)
    return (sp.diags(np.sqrt(k)) @ A @ sp.diags(np.sqrt(k))).tocsr()


@pytest.mark.parametrize("method", ["superlu", "pardiso", "amg-krylov", "block-krylov"])
def test_scalar_elliptic_system_against_spsolve(method):
    import scipy.sparse.linalg as spla

    A = spd_poisson_2d()
    b = np.random.default_rng(1).standard_normal(A.shape[0])
    ref = spla.spsolve(A.tocsc(), b)
    # block-krylov: the whole system as one field (AMG, one V-cycle per GMRES iteration)
    fields = {"mesh_displacement": np.arange(A.shape[0])} if method == "block-krylov" else None
    fac = factorize(A, method, fields=fields)
    assert relative_error(fac.solve(b), ref) < 1e-8
    assert fac.method == method


@pytest.mark.parametrize("method", ["superlu", "pardiso", "amg-krylov", "block-krylov"])
def test_stokes_saddle_point_against_spsolve(method):
    import scipy.sparse.linalg as spla

    A, b, saddle = stokes_channel_system(False)
    iu, ip = saddle.velocity_dofs, saddle.pressure_dofs
    if method == "amg-krylov":
        # its own symmetric scaling and the pressure mass matrix: the SI-unit system as assembled
        x = solve_linear(A, b, method, saddle_point=saddle, rtol=1e-12)
        ref = spla.spsolve(A.tocsc(), b)
    else:
        # block-krylov gets what the monolithic Newton factorises: the equilibrated system
        A, r = equilibrated(A)
        b = r * b
        ref = spla.spsolve(A.tocsc(), b)
        # the velocity's components: even / odd DOFs of skfem's interleaved vector P2
        comp = np.zeros(A.shape[0], dtype=int)
        comp[iu] = np.arange(len(iu)) % 2  # only used for AMG's near-nullspace
        fields = {"fluid_velocity": (iu[comp[iu] == 0], iu[comp[iu] == 1]), "fluid_pressure": ip}
        x = factorize(A, method, fields=fields).solve(b)
    assert relative_error(x, ref) < 1e-8


@pytest.fixture(scope="module")
def fsi_axisymmetric_level0():
    """The coupled fluid–cell–mesh Newton system (axisymmetric, level 0, r = 5 µm, E = 1.5 kPa)
    at the start state and after one Newton step, equilibrated as the monolithic Newton does."""
    import scipy.sparse.linalg as spla

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_solvers import build_fsi_system, scaled_newton_system

    system, Y = build_fsi_system("axisymmetric", 0)
    A0, b0, _, c0 = scaled_newton_system(system, Y)
    x0 = spla.spsolve(A0.tocsc(), b0)
    A1, b1, _, _ = scaled_newton_system(system, Y + c0 * x0)
    return {"systems": [(A0, b0, x0), (A1, b1, spla.spsolve(A1.tocsc(), b1))],
            "fields": system.fields(), "system": system}


def test_fsi_fields_name_every_unknown_once(fsi_axisymmetric_level0):
    fields = fsi_axisymmetric_level0["fields"]
    n = fsi_axisymmetric_level0["system"].size
    assert set(fields) == {"fluid_velocity", "fluid_pressure", "cell_displacement", "cell_pressure",
                           "mesh_displacement", "constraints"}
    idx = np.concatenate([np.concatenate(v) if isinstance(v, tuple) else v for v in fields.values()])
    assert np.array_equal(np.sort(idx), np.arange(n))
    assert len(fields["constraints"]) == 2  # U and the translation multiplier
    assert len(fields["fluid_velocity"]) == len(fields["mesh_displacement"]) == 2  # (x, r) components


@pytest.mark.parametrize("method", ["superlu", "pardiso", "block-krylov"])
def test_coupled_fsi_system_against_spsolve(method, fsi_axisymmetric_level0):
    fields = fsi_axisymmetric_level0["fields"]
    for A, b, ref in fsi_axisymmetric_level0["systems"]:
        fac = factorize(A, method, fields=fields)
        assert relative_error(fac.solve(b), ref) < 1e-8
        # a later right-hand side with the same factorisation (the simplified Newton step)
        b2 = np.random.default_rng(2).standard_normal(len(b))
        assert np.linalg.norm(A @ fac.solve(b2) - b2) < 1e-9 * np.linalg.norm(b2)
        fac.free()


def test_block_krylov_refactor_solves_the_new_matrix(fsi_axisymmetric_level0):
    (A0, b0, x0), (A1, b1, x1) = fsi_axisymmetric_level0["systems"]
    fac = factorize(A0, "block-krylov", fields=fsi_axisymmetric_level0["fields"])
    cell = fac._cell_factorization
    assert relative_error(fac.solve(b0), x0) < 1e-8
    assert fac.refactor(A1) is fac
    assert fac._cell_factorization is cell  # the cell block's factorisation object is refactorised
    assert relative_error(fac.solve(b1), x1) < 1e-8
    assert relative_error(x1, x0) > 1e-3  # so a solve with the old matrix would have failed the check


def test_block_krylov_reports_memory_and_misses_with_a_clear_error(fsi_axisymmetric_level0):
    A, b, _ = fsi_axisymmetric_level0["systems"][0]
    fields = fsi_axisymmetric_level0["fields"]
    estimate = solvers.BlockKrylov().memory_estimate_bytes(A, fields=fields)
    fac = factorize(A, "block-krylov", fields=fields)
    # the estimate (before building) and what the preconditioner holds agree within 2x
    assert 0.5 < estimate / fac.memory_bytes < 2.0
    # the AMG hierarchies, the cell factorisation and the Krylov basis are far smaller than PARDISO's LU
    assert fac.memory_bytes < factorize(A, "pardiso").memory_bytes
    short = solvers.BlockKrylov(maxiter=3).factorize(A, fields=fields)
    with pytest.raises(solvers.LinearSolveError, match="did not reach") as info:
        short.solve(b)
    assert isinstance(info.value, np.linalg.LinAlgError) and isinstance(info.value, ConvergenceError)
    assert len(info.value.residual_history) == 4  # initial + 3 iterations


def test_block_krylov_field_errors_and_fallback(fsi_axisymmetric_level0):
    A, b, ref = fsi_axisymmetric_level0["systems"][0]
    fields = dict(fsi_axisymmetric_level0["fields"])
    with pytest.raises(ValueError, match="does not know the fields"):
        factorize(A, "block-krylov", fields={**fields, "temperature": np.arange(3)})
    del fields["mesh_displacement"]
    with pytest.raises(ValueError, match="exactly once"):
        factorize(A, "block-krylov", fields=fields)
    # no fields: the fallback (a direct factorisation)
    fac = factorize(A, "block-krylov")
    assert fac.method == "superlu" and relative_error(fac.solve(b), ref) < 1e-8


def test_memory_check_asks_the_backend(fsi_axisymmetric_level0):
    from rtdc_analysis.sim.errors import SimulationError
    from rtdc_analysis.sim.newton import check_memory

    A, _, _ = fsi_axisymmetric_level0["systems"][0]
    fields = fsi_axisymmetric_level0["fields"]
    need = check_memory(A, "block-krylov", None, 2, [], fields)
    assert need == solvers.BlockKrylov().memory_estimate_bytes(A, fields=fields)
    assert check_memory(A, "pardiso", None, 2) == solvers.Pardiso().memory_estimate_bytes(A)
    with pytest.raises(SimulationError, match="block-krylov") as info:
        check_memory(A, "block-krylov", 1e3, 2, [], fields)
    assert info.value.reason == "not enough memory"


@pytest.mark.slow
def test_stationary_newton_with_block_krylov_reaches_the_direct_shape(monkeypatch):
    """The whole stationary Newton (axisymmetric, level 0) with the iterative backend gives the shape
    of the direct one; the fields reach the backend through the system's fields()."""
    from rtdc_analysis.sim import newton as coupled_newton
    from rtdc_analysis.sim import simulate

    direct = simulate("stationary", 5.0, 1500.0, mesh_level=0, linear_method="superlu")
    used = []
    real_factorize = coupled_newton.factorize

    def recording_factorize(A, method, **kw):
        fac = real_factorize(A, method, **kw)
        if kw.get("fields") is not None:  # the coupled system (the fluid start and mesh motion have none)
            used.append(fac.method)
        return fac

    monkeypatch.setattr(coupled_newton, "factorize", recording_factorize)
    iterative = simulate("stationary", 5.0, 1500.0, mesh_level=0, linear_method="block-krylov")
    assert used and set(used) == {"block-krylov"}
    d_direct, d_iter = direct.measures["deform"].iloc[0], iterative.measures["deform"].iloc[0]
    assert abs(d_iter - d_direct) < 1e-6 * d_direct
