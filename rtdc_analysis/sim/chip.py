"""Flow in the full RT-DC chip and the ROI boundary condition (seed §3.2.3, §3.3.1, Fig. 3.1/3.3).

The chip of :class:`~rtdc_analysis.sim.geometry.ChipGeometry` is solved without a
cell: steady power-law Navier–Stokes (3.1)–(3.4), Taylor–Hood P2/P1, Newton
(:func:`rtdc_analysis.sim.fluid.solve_steady`), with

- (3.10) no slip on the walls,
- (3.11) the developed duct profile of each sheath inlet channel on Γ_s
  (``sheath_flow_ul_s`` each, default 0.015 µl/s),
- (3.12) the developed duct profile of the sample inlet channel on Γ_i
  (``sample_flow_ul_s``, default 0.01 µl/s),
- (3.13) on Γ_o zero tangential velocity and zero normal traction, which is
  p = 0 for the developed outflow,
- (3.16) u·n = 0 on the symmetry planes y = 0 and z = 0.

Three models of the same scene ("model no more than the scene needs"):

``"3d"``
    the quarter chip y ≥ 0, z ≥ 0 (the reference; tetrahedra from an
    extruded gmsh mesh).
``"depth-averaged"``
    the y ≥ 0 half of the mid-plane with the depth-averaged (2.5D Hele-Shaw)
    forms of :mod:`.fluid`; u(x, y, z) is reconstructed with the power-law slit
    profile in z. Exact in the wide reservoirs, approximate in the 20 × 20 µm
    channel, where the width is no larger than the depth.
``"axisymmetric"``
    a funnel of revolution with the local equal-resistance radius
    (:func:`~rtdc_analysis.sim.geometry.funnel_radius_um`), all inlet flow
    entering at the reservoir start as a developed pipe profile — the
    geometry of the previous axisymmetric RT-DC models.

API
---
:func:`solve_chip_flow` ``(geometry=ChipGeometry(), model="3d", ...)`` -> :class:`ChipFlow`
:class:`ChipFlow`: ``velocity_at_m(points)`` (3, N) in full-chip coordinates
    (symmetry unfolded, any model), ``pressure_at_m``, ``centreline_velocity_m_s(x_um)``,
    ``pressure_drop_pa(x0_um, x1_um)``, ``roi_boundary(...)`` -> :class:`RoiBoundary`
    (points and velocities on the ROI planes Γ_f for the FSI sub-model;
    ``.save(path)`` / :meth:`RoiBoundary.load`, ``.interpolator()``),
    ``save(path)`` VTU or XDMF via meshio, ``cost`` (DOFs, time, memory).
:func:`rtdc_analysis.plots.plot_chip_flow` Fig. 3.3-like picture (speed and streamlines of the
    whole chip; ROI close-up with speed above and pressure/isobars below y = 0).
:func:`compare_models` what each cheaper model gets wrong against the 3D
    reference: ROI inflow profiles, centreline velocity, pressure drops
    (:func:`comparison_samples` + :func:`compare_samples` for runs in separate
    processes, as in benchmarks/bench_flow.py).
"""
from __future__ import annotations

import math
import resource
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from rtdc_analysis.sim.geometry import UM, ChipGeometry

__all__ = ["MODELS", "ChipFlow", "RoiBoundary", "solve_chip_flow", "compare_models",
           "comparison_samples", "compare_samples"]

MODELS = ("3d", "depth-averaged", "axisymmetric")
UL_S = 1e-9


def _peak_rss_mb() -> float:
    """Peak resident memory of this process so far [MB] (Linux: ru_maxrss in kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _slit_shape(z_m, h_m, n):
    """Power-law slit profile in the depth, normalised to a mean of 1 over −h/2 ≤ z ≤ h/2."""
    k = (n + 1.0) / n
    zz = np.clip(np.abs(z_m) / (0.5 * h_m), 0.0, 1.0)
    return (2.0 * n + 1.0) / (n + 1.0) * (1.0 - zz**k)


@dataclass
class RoiBoundary:
    """Velocity [m/s] on the ROI boundary planes Γ_f (x = const), full cross-sections.

    ``points_m`` (3, N) and ``velocity_m_s`` (3, N); ``plane`` (N,) is 0 for the
    inflow plane, 1 for the outflow plane; ``x_um`` the two plane positions.
    """

    x_um: tuple
    points_m: np.ndarray
    velocity_m_s: np.ndarray
    plane: np.ndarray
    model: str

    def flow_rate_m3_s(self, plane: int = 0) -> float:
        """∫ u_x dA over a plane (trapezoidal on the sampling grid)."""
        sel = self.plane == plane
        y, z = self.points_m[1, sel], self.points_m[2, sel]
        ys, zs = np.unique(y), np.unique(z)
        U = np.full((zs.size, ys.size), np.nan)
        iy, iz = np.searchsorted(ys, y), np.searchsorted(zs, z)
        U[iz, iy] = self.velocity_m_s[0, sel]
        return float(np.trapezoid(np.trapezoid(np.nan_to_num(U), ys, axis=1), zs))

    def save(self, path) -> None:
        """Write an .npz file (points_m, velocity_m_s, plane, x_um, model)."""
        np.savez(path, points_m=self.points_m, velocity_m_s=self.velocity_m_s, plane=self.plane,
                 x_um=np.asarray(self.x_um), model=np.asarray(self.model))

    @classmethod
    def load(cls, path) -> "RoiBoundary":
        with np.load(path) as f:
            return cls(tuple(f["x_um"].tolist()), f["points_m"], f["velocity_m_s"], f["plane"], str(f["model"]))

    def interpolator(self, plane: int = 0):
        """A function (y_m, z_m) -> (3, N) velocity on one plane (linear on the sampling grid)."""
        from scipy.interpolate import RegularGridInterpolator

        sel = self.plane == plane
        y, z = self.points_m[1, sel], self.points_m[2, sel]
        ys, zs = np.unique(y), np.unique(z)
        V = np.zeros((3, ys.size, zs.size))
        V[:, np.searchsorted(ys, y), np.searchsorted(zs, z)] = self.velocity_m_s[:, sel]
        interps = [RegularGridInterpolator((ys, zs), V[k], bounds_error=False, fill_value=0.0) for k in range(3)]

        def velocity(y_m, z_m):
            pts = np.stack(np.broadcast_arrays(np.asarray(y_m, float), np.asarray(z_m, float)), axis=-1)
            return np.stack([f(pts) for f in interps])

        return velocity


@dataclass
class ChipFlow:
    """A solved chip flow (one model). SI inside; positions at the API in µm or m as named."""

    model: str
    geometry: ChipGeometry
    fluid: object
    mesh: object = field(repr=False)
    basis: object = field(repr=False)
    x: np.ndarray = field(repr=False)
    n_dofs: int = 0
    newton_iterations: int = 0
    residual_history: list = field(default_factory=list, repr=False)
    stages: list = field(default_factory=list)
    solve_time_s: float = 0.0
    mesh_time_s: float = 0.0
    peak_rss_mb: float = 0.0
    linear_method: str = ""
    inlet_flow_ul_s: float = 0.0
    outlet_flow_ul_s: float = 0.0

    # -- evaluation -----------------------------------------------------------------
    def _component_maps(self):
        cached = getattr(self, "_maps", None)
        if cached is None:
            import skfem

            from rtdc_analysis.sim.assembly import _SCALAR_P2, assembly_data as _assembly_data

            A = _assembly_data(self.basis)
            sb = skfem.CellBasis(self.mesh, getattr(skfem, _SCALAR_P2[type(self.mesh).__name__])())
            d = A["d"]
            maps = np.zeros((d, sb.N), dtype=np.int64)
            for a in range(sb.Nbfun):
                for k in range(d):
                    maps[k, sb.element_dofs[a]] = A["udofs"][a * d + k]
            pb = skfem.CellBasis(self.mesh, skfem.ElementTriP1() if self.mesh.dim() == 2 else skfem.ElementTetP1())
            pmap = np.zeros(pb.N, dtype=np.int64)
            for c in range(pb.Nbfun):
                pmap[pb.element_dofs[c]] = A["pdofs"][c]
            cached = (sb, maps, pb, pmap)
            self._maps = cached
        return cached

    def _local_points(self, points_m):
        """Full-chip points (3, N) -> mesh coordinates and symmetry signs."""
        P = np.asarray(points_m, dtype=float)
        if P.ndim != 2 or P.shape[0] != 3:
            raise ValueError(f"points_m must have shape (3, N) (x, y, z in metres), got {P.shape}")
        x, y, z = P
        sy, sz = np.where(y < 0, -1.0, 1.0), np.where(z < 0, -1.0, 1.0)
        if self.model == "3d":
            local = np.vstack([x, np.abs(y), np.abs(z)])
        elif self.model == "depth-averaged":
            local = np.vstack([x, np.abs(y)])
        else:
            local = np.vstack([x, np.hypot(y, z)])
        return local, sy, sz

    def _probe(self, local):
        sb, maps, pb, pmap = self._component_maps()
        try:
            Pu = sb.probes(local)
            Pp = pb.probes(local)
        except ValueError as exc:
            raise ValueError(
                f"{exc}: some points are outside the {self.model} chip domain (coordinates in metres, "
                f"x = 0 at the channel inlet, y across the width, z across the {self.geometry.height_um:g} µm depth)"
            ) from None
        return Pu, maps, Pp, pmap

    def velocity_at_m(self, points_m):
        """Velocity (3, N) [m/s] at full-chip points (3, N) [m] (symmetry unfolded)."""
        local, sy, sz = self._local_points(points_m)
        if self.model == "depth-averaged":
            h = self.geometry.height_um * UM
            if np.any(np.abs(points_m[2]) > 0.5 * h * (1 + 1e-9)):
                raise ValueError(f"points outside the chip depth |z| ≤ {0.5 * self.geometry.height_um:g} µm")
        Pu, maps, _, _ = self._probe(local)
        comps = [Pu @ self.x[maps[k]] for k in range(maps.shape[0])]
        z = np.asarray(points_m, dtype=float)[2]
        if self.model == "3d":
            return np.vstack([comps[0], sy * comps[1], sz * comps[2]])
        if self.model == "depth-averaged":
            shape = _slit_shape(z, self.geometry.height_um * UM, self.fluid.flow_index)
            return np.vstack([comps[0] * shape, sy * comps[1] * shape, 0.0 * shape])
        y = np.asarray(points_m, dtype=float)[1]
        r = np.hypot(y, z)
        with np.errstate(invalid="ignore", divide="ignore"):
            cy = np.where(r > 0, y / r, 0.0)
            cz = np.where(r > 0, z / r, 0.0)
        return np.vstack([comps[0], comps[1] * cy, comps[1] * cz])

    def pressure_at_m(self, points_m):
        """Pressure [Pa] at full-chip points (3, N) [m] (outlet at p ≈ 0)."""
        local, _, _ = self._local_points(points_m)
        _, _, Pp, pmap = self._probe(local)
        return Pp @ self.x[pmap]

    def _axis_points(self, x_um):
        x = np.atleast_1d(np.asarray(x_um, dtype=float)) * UM
        eps = 1e-4 * self.geometry.channel_width_um * UM  # just off the symmetry planes
        return np.vstack([x, np.full_like(x, eps), np.full_like(x, eps)])

    def centreline_velocity_m_s(self, x_um):
        """u_x on the channel axis (y = z = 0) at x [µm]."""
        return self.velocity_at_m(self._axis_points(x_um))[0]

    def centreline_pressure_pa(self, x_um):
        return self.pressure_at_m(self._axis_points(x_um))

    def pressure_drop_pa(self, x0_um: float, x1_um: float) -> float:
        """p(x0) − p(x1) on the axis [Pa]."""
        p = self.centreline_pressure_pa([x0_um, x1_um])
        return float(p[0] - p[1])

    def roi_boundary(self, ny: int = 41, nz: int = 21, x_um: Optional[tuple] = None) -> RoiBoundary:
        """Velocity on the ROI planes Γ_f (default ``geometry.roi_x_um``), full cross-sections.

        A regular ny × nz grid on each plane x = const over the local width ×
        depth (the axisymmetric funnel: over its own diameter, both ways);
        points on the walls carry u = 0 (3.10).
        """
        xs = self.geometry.roi_x_um if x_um is None else tuple(x_um)
        h = self.geometry.height_um * UM
        pts, planes, inside = [], [], []
        for k, xp in enumerate(xs):
            if self.model == "axisymmetric":
                from rtdc_analysis.sim.geometry import funnel_radius_um

                half_y = half_z = float(funnel_radius_um(self.geometry, xp)) * UM
            else:
                half_y, half_z = 0.5 * float(self.geometry.width_at_um(xp)) * UM, 0.5 * h
            Y, Z = np.meshgrid(np.linspace(-half_y, half_y, ny), np.linspace(-half_z, half_z, nz))
            P = np.vstack([np.full(Y.size, xp * UM), Y.ravel(), Z.ravel()])
            if self.model == "axisymmetric":
                ok = np.hypot(P[1], P[2]) < half_y * (1 - 1e-9)
            else:
                ok = (np.abs(P[1]) < half_y * (1 - 1e-9)) & (np.abs(P[2]) < half_z * (1 - 1e-9))
            pts.append(P)
            planes.append(np.full(Y.size, k))
            inside.append(ok)
        P = np.hstack(pts)
        ok = np.concatenate(inside)
        V = np.zeros_like(P)
        V[:, ok] = self.velocity_at_m(P[:, ok])
        return RoiBoundary(tuple(xs), P, V, np.concatenate(planes), self.model)

    # -- export ---------------------------------------------------------------------
    def save(self, path) -> str:
        """Write the mesh with velocity and pressure at the vertices as .vtu or .xdmf (meshio)."""
        import pathlib

        import meshio

        path = pathlib.Path(path)
        if path.suffix not in (".vtu", ".xdmf"):
            raise ValueError(f"export format from the file name: .vtu or .xdmf, got {path.name!r}")
        sb, maps, pb, pmap = self._component_maps()
        nv = self.mesh.nvertices
        vert_dofs_u = sb.nodal_dofs[0]
        vel = np.zeros((nv, 3))
        for k in range(maps.shape[0]):
            vel[:, k] = self.x[maps[k][vert_dofs_u]]
        pres = self.x[pmap[pb.nodal_dofs[0]]]
        pts = np.zeros((nv, 3))
        pts[:, : self.mesh.dim()] = self.mesh.p.T
        cell_type = "tetra" if self.mesh.dim() == 3 else "triangle"
        point_data = {"velocity_m_s": vel, "speed_m_s": np.linalg.norm(vel, axis=1), "pressure_pa": pres}
        if self.model == "depth-averaged":
            point_data["midplane_velocity_m_s"] = vel * _slit_shape(0.0, self.geometry.height_um * UM,
                                                                    self.fluid.flow_index)
        meshio.write(str(path), meshio.Mesh(pts, [(cell_type, self.mesh.t.T)], point_data=point_data))
        return str(path)

    @property
    def cost(self) -> dict:
        return {"model": self.model, "n_dofs": self.n_dofs, "n_elements": int(self.mesh.nelements),
                "newton_iterations": self.newton_iterations, "mesh_time_s": self.mesh_time_s,
                "solve_time_s": self.solve_time_s, "peak_rss_mb": self.peak_rss_mb,
                "linear_method": self.linear_method}

    def midplane_triangulation(self):
        """(triangulation (µm, y ≥ 0), speed [m/s], pressure [Pa]) at the vertices of z = 0 (plots)."""
        import matplotlib.tri as mtri

        sb, maps, pb, pmap = self._component_maps()
        vd = sb.nodal_dofs[0]
        U = np.vstack([self.x[maps[k][vd]] for k in range(maps.shape[0])])
        P = self.x[pmap[pb.nodal_dofs[0]]]
        if self.model == "3d":
            facets = self.mesh.boundaries["symmetry_z"]
            tri = self.mesh.facets[:, facets]
            nodes = np.unique(tri)
            renum = -np.ones(self.mesh.nvertices, dtype=np.int64)
            renum[nodes] = np.arange(nodes.size)
            xy = self.mesh.p[:2, nodes]
            T = mtri.Triangulation(xy[0] / UM, xy[1] / UM, renum[tri].T)
            return T, U[:2, nodes], P[nodes]
        scale = 1.0
        if self.model == "depth-averaged":
            scale = float(_slit_shape(0.0, self.geometry.height_um * UM, self.fluid.flow_index))
        T = mtri.Triangulation(self.mesh.p[0] / UM, self.mesh.p[1] / UM, self.mesh.t.T)
        return T, U[:2] * scale, P


def _check_flow(name, value):
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive flow rate in µl/s, got {value!r}")
    return v


def solve_chip_flow(
    geometry: ChipGeometry = ChipGeometry(),
    model: str = "3d",
    *,
    sample_flow_ul_s: float = 0.01,
    sheath_flow_ul_s: float = 0.015,
    consistency_pa_sn: float = 0.4057,
    flow_index: float = 0.6039,
    density_kg_m3: float = 1000.0,
    inertia: bool = True,
    channel_cells: Optional[int] = None,
    far_factor: float = 8.0,
    layers: Optional[int] = None,
    linear_method: str = "auto",
    krylov: bool = False,
    rtol: float = 1e-8,
    progress: bool = False,
) -> ChipFlow:
    """Steady flow in the chip of Fig. 3.1 (seed §3.3.1) with one of :data:`MODELS`.

    ``sample_flow_ul_s`` enters at Γ_i, ``sheath_flow_ul_s`` at *each* of the
    two Γ_s (total 0.04 µl/s by default); p = 0 at Γ_o. ``channel_cells`` are
    elements across the channel half-width (defaults: 3d 2, depth-averaged 4,
    axisymmetric 6); ``layers`` the structured layers over the half depth (3d).
    ``krylov=True`` uses the AMG-preconditioned Krylov solver (large 3D meshes).
    Raises ValueError for bad parameters and ConvergenceError (with the
    residual history) if Newton fails.
    """
    from rtdc_analysis.sim.flow import developed_flow, power_law_pipe_profile
    from rtdc_analysis.sim.fluid import (
        NavierStokesForms,
        PowerLawFluid,
        solve_steady,
        taylor_hood_basis,
        velocity_dofs,
    )
    from rtdc_analysis.sim.geometry import chip_mesh_2d, chip_mesh_3d, funnel_mesh, funnel_radius_um

    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if not isinstance(geometry, ChipGeometry):
        raise TypeError("geometry must be a ChipGeometry")
    Qi = _check_flow("sample_flow_ul_s", sample_flow_ul_s) * UL_S
    Qs = _check_flow("sheath_flow_ul_s", sheath_flow_ul_s) * UL_S
    m_pa_sn, n = consistency_pa_sn, flow_index
    fluid = PowerLawFluid(m_pa_sn, n, density_kg_m3)
    h = geometry.height_um * UM
    t0 = time.perf_counter()
    cells = {"3d": 2, "depth-averaged": 4, "axisymmetric": 6}[model] if channel_cells is None else channel_cells
    if model == "3d":
        mesh = chip_mesh_3d(geometry, channel_cells=cells, far_factor=far_factor, layers=layers)
        forms = NavierStokesForms(fluid, "cartesian", inertia)
    elif model == "depth-averaged":
        mesh = chip_mesh_2d(geometry, channel_cells=cells, far_factor=far_factor)
        forms = NavierStokesForms(fluid, "depth-averaged", inertia, gap_height_m=h)
    else:
        mesh = funnel_mesh(geometry, channel_cells=cells, far_factor=far_factor)
        forms = NavierStokesForms(fluid, "axisymmetric", inertia)
    basis = taylor_hood_basis(mesh)
    t_mesh = time.perf_counter() - t0
    if progress:
        print(f"[chip {model}] mesh: {mesh.nelements} elements, {basis.N} DOFs ({t_mesh:.1f} s)", flush=True)

    x = basis.zeros()
    dim = mesh.dim()
    D = []
    if model in ("3d", "depth-averaged"):
        sample = developed_flow(geometry.sample_inlet_width_um, geometry.height_um, Qi / UL_S, m_pa_sn, n, cells=8)
        sheath = developed_flow(geometry.sheath_inlet_width_um, geometry.height_um, Qs / UL_S, m_pa_sn, n, cells=8)
        xs_c = 0.5 * sum(geometry.x_sheath_um) * UM
        ws_half = 0.5 * geometry.sheath_inlet_width_um * UM
        wi_half = 0.5 * geometry.sample_inlet_width_um * UM
        if model == "3d":
            def u_sample(X):
                return np.vstack([sample.velocity_at_m(np.minimum(X[1], wi_half), X[2]), 0 * X[0], 0 * X[0]])

            def u_sheath(X):
                return np.vstack([0 * X[0], -sheath.velocity_at_m(np.clip(X[0] - xs_c, -ws_half, ws_half), X[2]),
                                  0 * X[0]])
        else:
            zq, wq = np.polynomial.legendre.leggauss(12)
            zq = 0.5 * h * zq  # over −h/2..h/2: mean = Σ w/2 f

            def depth_mean(flow, y):
                y = np.asarray(y, dtype=float)
                vals = [flow.velocity_at_m(y, np.full_like(y, zk)) for zk in zq]
                return sum(0.5 * wk * v for wk, v in zip(wq, vals))

            def u_sample(X):
                return np.vstack([depth_mean(sample, np.minimum(X[1], wi_half)), 0 * X[0]])

            def u_sheath(X):
                return np.vstack([0 * X[0], -depth_mean(sheath, np.clip(X[0] - xs_c, -ws_half, ws_half))])

        from rtdc_analysis.sim.fluid import set_velocity

        D.append(set_velocity(basis, x, "sample_inlet", u_sample))
        D.append(set_velocity(basis, x, "sheath_inlet", u_sheath))
        D.append(velocity_dofs(basis, "wall"))
        D.append(velocity_dofs(basis, "outlet", list(range(1, dim))))
        D.append(velocity_dofs(basis, "symmetry_y", 1))
        if model == "3d":
            D.append(velocity_dofs(basis, "symmetry_z", 2))
        inlet_flow = Qi + 2 * Qs
    else:
        from rtdc_analysis.sim.fluid import set_velocity

        R_in = float(funnel_radius_um(geometry, geometry.x_reservoir_start_um)) * UM
        Q = Qi + 2 * Qs
        prof, _, _ = power_law_pipe_profile(Q, R_in, n)
        D.append(set_velocity(basis, x, "inlet", lambda X: np.vstack([prof(X[1]), 0 * X[1]])))
        D.append(velocity_dofs(basis, "wall"))
        D.append(velocity_dofs(basis, "outlet", 1))
        D.append(velocity_dofs(basis, "axis", 1))
        inlet_flow = Q
    # wall DOFs win over inlet DOFs on the shared edges (no slip at the corners)
    wall = velocity_dofs(basis, "wall")
    x[wall] = 0.0
    D = np.unique(np.concatenate(D))
    free = np.setdiff1d(np.arange(basis.N), D)
    w_c = geometry.channel_width_um * UM
    u_mean = (Qi + 2 * Qs) / (w_c * h)
    t1 = time.perf_counter()
    result = solve_steady(forms, basis, x, free, shear_rate_s=6.0 * u_mean / w_c, linear_method=linear_method,
                          rtol=rtol, krylov=krylov, name=f"chip flow ({model})", progress=progress)
    t_solve = time.perf_counter() - t1
    if progress:
        print(f"[chip {model}] Newton: {result.stages} ({t_solve:.1f} s)", flush=True)
    flow = ChipFlow(
        model=model, geometry=geometry, fluid=fluid, mesh=mesh, basis=basis, x=result.x, n_dofs=int(basis.N),
        newton_iterations=int(sum(it for _, it in result.stages)), residual_history=result.residual_history,
        stages=list(result.stages), solve_time_s=t_solve, mesh_time_s=t_mesh, peak_rss_mb=_peak_rss_mb(),
        linear_method=result.linear_method, inlet_flow_ul_s=inlet_flow / UL_S,
    )
    flow.outlet_flow_ul_s = _outlet_flow(flow) / UL_S
    return flow


def _outlet_flow(flow: ChipFlow) -> float:
    """Flow rate through Γ_o [m³/s] of the full chip (symmetry multiplicity and depth included)."""
    import skfem

    from rtdc_analysis.sim.assembly import _SCALAR_P2

    mesh = flow.mesh
    name = "outlet"
    fb = skfem.FacetBasis(mesh, getattr(skfem, _SCALAR_P2[type(mesh).__name__])(), facets=mesh.boundaries[name])
    _, maps, _, _ = flow._component_maps()
    ux = fb.interpolate(flow.x[maps[0]])
    X = fb.global_coordinates()
    if flow.model == "3d":
        weight = 4.0
    elif flow.model == "depth-averaged":
        weight = 2.0 * flow.geometry.height_um * UM
    else:
        weight = 2.0 * np.pi * np.asarray(X[1])
    return float(np.sum(np.asarray(ux) * weight * fb.dx))


def comparison_samples(flow: ChipFlow, n_axis: int = 241, n_profile: int = 41) -> dict:
    """The quantities :func:`compare_models` compares, sampled from one solved flow (JSON-able).

    Centreline u_x(x) from the reservoir start to the outlet, the ROI inflow-plane
    profiles of u_x across y (z = 0) and across z (y = 0) — for the axisymmetric
    funnel across its own diameter, mapped onto the width and depth — the
    pressure drops between the ROI planes and over the channel, and the cost.
    """
    g = flow.geometry
    x_axis = np.linspace(g.x_reservoir_start_um + 1.0, g.x_outlet_um - 1.0, n_axis)
    x_in, x_out = g.roi_x_um
    w_in = float(g.width_at_um(x_in))
    y_prof = np.linspace(-0.5 * w_in, 0.5 * w_in, n_profile) * (1 - 1e-6)
    z_prof = np.linspace(-0.5 * g.height_um, 0.5 * g.height_um, n_profile) * (1 - 1e-6)
    eps = 1e-4 * g.channel_width_um
    py = np.vstack([np.full_like(y_prof, x_in), y_prof, np.full_like(y_prof, eps)]) * UM
    pz = np.vstack([np.full_like(z_prof, x_in), np.full_like(z_prof, eps), z_prof]) * UM
    if flow.model == "axisymmetric":
        from rtdc_analysis.sim.geometry import funnel_radius_um

        R = float(funnel_radius_um(g, x_in))
        py = py * np.array([[1.0], [2 * R / w_in], [1.0]])
        pz = pz * np.array([[1.0], [1.0], [2 * R / g.height_um]])
    return {
        "model": flow.model,
        "x_axis_um": x_axis.tolist(), "y_profile_um": y_prof.tolist(), "z_profile_um": z_prof.tolist(),
        "u_axis_m_s": flow.centreline_velocity_m_s(x_axis).tolist(),
        "u_roi_y_m_s": flow.velocity_at_m(py)[0].tolist(),
        "u_roi_z_m_s": flow.velocity_at_m(pz)[0].tolist(),
        "dp_roi_pa": flow.pressure_drop_pa(x_in, x_out),
        "dp_channel_pa": flow.pressure_drop_pa(0.0, g.channel_length_um),
        "u_max_channel_m_s": float(flow.centreline_velocity_m_s(0.5 * g.channel_length_um)[0]),
        "outlet_flow_ul_s": flow.outlet_flow_ul_s,
        "cost": flow.cost,
    }


def compare_samples(samples: dict, reference: str) -> dict:
    """Errors of each entry of ``samples`` (name -> :func:`comparison_samples`) against ``reference``.

    Adds to each entry: ``err_axis`` (max |Δu| on the centreline / max u),
    ``err_roi_y`` and ``err_roi_z`` (max |Δu| on the ROI inflow profiles / the
    reference's max there), ``err_dp_roi``, ``err_dp_channel`` and
    ``err_u_max_channel`` (relative, signed).
    """
    r = samples[reference]
    ra = np.asarray(r["u_axis_m_s"])
    scale_axis = np.max(np.abs(ra))
    scale_roi = max(np.max(np.abs(r["u_roi_y_m_s"])), 1e-300)
    out = {}
    for name, m in samples.items():
        m = dict(m)
        m["err_axis"] = float(np.max(np.abs(np.asarray(m["u_axis_m_s"]) - ra)) / scale_axis)
        m["err_roi_y"] = float(np.max(np.abs(np.subtract(m["u_roi_y_m_s"], r["u_roi_y_m_s"]))) / scale_roi)
        m["err_roi_z"] = float(np.max(np.abs(np.subtract(m["u_roi_z_m_s"], r["u_roi_z_m_s"]))) / scale_roi)
        m["err_dp_roi"] = float(m["dp_roi_pa"] / r["dp_roi_pa"] - 1.0)
        m["err_dp_channel"] = float(m["dp_channel_pa"] / r["dp_channel_pa"] - 1.0)
        m["err_u_max_channel"] = float(m["u_max_channel_m_s"] / r["u_max_channel_m_s"] - 1.0)
        out[name] = m
    return out


def compare_models(results: dict, reference: str = "3d", n_axis: int = 241, n_profile: int = 41) -> dict:
    """What each model gets wrong against ``reference`` (name -> :class:`ChipFlow`).

    Returns ``{"models": name -> samples with errors}`` (see :func:`comparison_samples`
    and :func:`compare_samples`); all flows must share one geometry.
    """
    geoms = {res.geometry for res in results.values()}
    if len(geoms) != 1:
        raise ValueError("compare_models needs flows of one ChipGeometry")
    samples = {name: comparison_samples(res, n_axis, n_profile) for name, res in results.items()}
    models = compare_samples(samples, reference)
    for m in models.values():
        for key in ("u_axis_m_s", "u_roi_y_m_s", "u_roi_z_m_s"):
            m[key] = np.asarray(m[key])
    return {"models": models, "x_axis_um": np.asarray(samples[reference]["x_axis_um"])}
