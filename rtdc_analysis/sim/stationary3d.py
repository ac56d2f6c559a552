"""Stationary cell in the real square channel, 3D quarter domain (seed §3.2.4, Fig. 3.6b).

The same physics and the same code as the axisymmetric stationary scene
(:func:`rtdc_analysis.sim.scenes.simulate_stationary`): power-law Stokes or
Navier–Stokes (3.1)–(3.4) in the frame moving with the cell, the
incompressible neo-Hookean cell (3.5)–(3.9), velocity and traction continuity
on Γ_c (3.14)–(3.15), the cell velocity U from zero net axial force, solved
by the monolithic Newton of :mod:`.fsi` with stiffness continuation — only the
mesh (:mod:`.cellmesh3d`: the quarter box ``[-L_up, L_down] × [0, W/2] ×
[0, H/2]`` with the symmetry planes y = 0, z = 0 of (3.16)–(3.17): u·n = 0 and
w·n = 0 there), the forms' geometry (``"cartesian"``) and the in/outflow
profile differ: the developed power-law duct flow of :func:`.flow.developed_flow`
(the true square channel, no equivalent radius).

The camera contour is the silhouette projected along z (:mod:`.projection`),
measured by :func:`rtdc_analysis.contour.measure` exactly as an image contour.

Cost (benchmarks/README.md, "3D square channel"): P2/P1 Taylor–Hood on
tetrahedra; level 0 (8 edges on the half circumference) ≈ 20k unknowns,
each level ×~4–8. Before the first factorisation the memory it needs is
estimated (PARDISO's analysis phase); a system that would not fit stops with
``FSIError(reason="not enough memory")`` instead of an out-of-memory kill.
"""
from __future__ import annotations

import math
import time
from typing import Optional

import numpy as np
import pandas as pd

__all__ = ["simulate_stationary_square3d"]


def simulate_stationary_square3d(
    radius_um: float,
    emodulus_pa: float,
    *,
    viscosity_pa_s: Optional[float] = None,
    channel_width_um: float = 20.0,
    flow_rate_ul_s: float = 0.04,
    fluid_consistency_pa_sn: float = 0.4057,
    fluid_index: float = 0.6039,
    fluid_density_kg_m3: float = 1000.0,
    bulk_modulus_pa: Optional[float] = None,
    inertia: bool = False,
    mesh_level: int = 0,
    upstream_um: Optional[float] = None,
    downstream_um: Optional[float] = None,
    sizes_um: Optional[dict] = None,
    linear_method: str = "auto",
    memory_limit_gb: Optional[float] = None,
    newton_tol: float = 1e-8,
    progress: bool = False,
):
    """Stationary shape of a cell on the axis of the square channel (3D quarter domain).

    Parameters as :func:`rtdc_analysis.sim.scenes.simulate_stationary`, plus
    ``mesh_level`` (:func:`.cellmesh3d.duct_mesh_sizes_for_level`: 8·2^level
    element edges on the half circumference; level 0 default),
    ``sizes_um`` (explicit element sizes, keys ``interface``, ``cell``,
    ``wall``, ``far``), ``memory_limit_gb`` (refuse a factorisation
    estimated above it; default 90 % of the memory available now) and
    ``newton_tol`` (relative Newton step of every block).

    Returns a :class:`~rtdc_analysis.sim.result.SimulationResult` with one
    row of measures (``volume_um3`` of the whole cell, 4× the quarter), the
    projected camera contour, the mid-plane outline (z = 0) as the
    "meridian" and the surface stresses of the quarter surface.
    """
    t_start = time.perf_counter()
    from rtdc_analysis.contour import measure
    from rtdc_analysis.sim.cellmesh3d import build_cell_duct_mesh
    from rtdc_analysis.sim.flow import developed_flow
    from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid
    from rtdc_analysis.sim.fsi import CoMovingFluid, FSIError, MeshMotion, StationaryCell, solve_stationary_fsi
    from rtdc_analysis.sim.projection import silhouette_half_um
    from rtdc_analysis.sim.result import SimulationResult, camera_contour_um, completion_flags
    from rtdc_analysis.sim.scenes import _check_positive
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

    radius_um = _check_positive("radius_um", radius_um)
    emodulus_pa = _check_positive("emodulus_pa", emodulus_pa)
    channel_width_um = _check_positive("channel_width_um", channel_width_um)
    flow_rate_ul_s = _check_positive("flow_rate_ul_s", flow_rate_ul_s)
    eta_c = 0.0 if viscosity_pa_s is None else float(viscosity_pa_s)
    if not (math.isfinite(eta_c) and eta_c >= 0):
        raise ValueError(f"viscosity_pa_s (the cell viscosity) must be ≥ 0, got {viscosity_pa_s!r}")
    half_um = 0.5 * channel_width_um
    if radius_um >= 0.95 * half_um:
        raise ValueError(f"a cell of radius {radius_um} µm does not fit into the {channel_width_um:g} µm square "
                         f"channel (half-width {half_um:g} µm)")
    if memory_limit_gb is not None and not memory_limit_gb > 0:
        raise ValueError(f"memory_limit_gb must be positive, got {memory_limit_gb!r}")

    fluid = PowerLawFluid(fluid_consistency_pa_sn, fluid_index, fluid_density_kg_m3)
    forms = NavierStokesForms(fluid, "cartesian", inertia=inertia)
    duct = developed_flow(width_um=channel_width_um, height_um=channel_width_um, flow_rate_ul_s=flow_rate_ul_s,
                          m_pa_sn=fluid_consistency_pa_sn, n=fluid_index)
    u_mean, u_max = duct.u_mean_m_s, duct.u_max_m_s

    def profile(y_m, z_m):
        return duct.velocity_at_m(y_m, z_m)

    mesh = build_cell_duct_mesh(radius_um, channel_width_um, level=mesh_level, upstream_um=upstream_um,
                                downstream_um=downstream_um, sizes_um=sizes_um)
    t_mesh = time.perf_counter() - t_start
    memory_limit = None if memory_limit_gb is None else memory_limit_gb * 2**30
    _check_memory_before_assembly(mesh, memory_limit)
    material = NeoHookeanKelvinVoigt(emodulus_pa, bulk_modulus_pa, eta_c, "cartesian")
    co_fluid = CoMovingFluid(mesh.fluid, forms, profile, interface_nodes=mesh.fluid_interface_nodes,
                             linear_method=linear_method)
    cell = StationaryCell(mesh.cell, material, interface_nodes=mesh.cell_interface_nodes,
                          centre_node=mesh.cell_centre_node, linear_method=linear_method)
    motion = MeshMotion(mesh.fluid, mesh.fluid_interface_nodes, linear_method=linear_method)
    log = (lambda msg: print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)) if progress else None
    parameters = {
        "scene": "stationary",
        "geometry": "square3d",
        "radius_um": radius_um,
        "emodulus_pa": emodulus_pa,
        "viscosity_pa_s": eta_c,
        "channel_width_um": channel_width_um,
        "channel_height_um": channel_width_um,
        "flow_rate_ul_s": flow_rate_ul_s,
        "fluid_consistency_pa_sn": fluid_consistency_pa_sn,
        "fluid_index": fluid_index,
        "fluid_density_kg_m3": fluid_density_kg_m3,
        "bulk_modulus_pa": bulk_modulus_pa,
        "inertia": bool(inertia),
        "mesh_level": int(mesh_level),
        "upstream_um": mesh.upstream_m * 1e6,
        "downstream_um": mesh.downstream_m * 1e6,
        "n_elements": mesh.n_elements,
        "n_fluid_dofs": int(co_fluid.N),
        "n_cell_dofs": int(cell.basis.N),
        "element_sizes_um": {k: v * 1e6 for k, v in mesh.sizes_m.items()},
        "mean_velocity_m_s": u_mean,
        "centre_velocity_m_s": u_max,
        "coupling": "monolithic",
        "elements": "Taylor-Hood P2/P1 fluid, mixed P2/P1 neo-Hookean cell, quadratic tetrahedra, quarter domain",
    }

    def result(state, stopped=None):
        """The SimulationResult of a converged state (``stopped``: see :func:`.result.completion_flags`)."""
        parameters.update(completion_flags(stopped))
        node_disp = cell.node_displacement(state.solid_state)
        centroid_x_m = _centroid_x(cell, state.solid_state)
        half = silhouette_half_um(mesh.cell, node_disp, centre_x_m=centroid_x_m)
        contour_um = camera_contour_um(half)
        shape = measure(contour_um, pixel_size_um=1.0).reset_index(drop=True)
        row = {
            "time_s": 0.0,
            "x_um": centroid_x_m * 1e6,
            "velocity_m_s": state.velocity_m_s,
            "velocity_ratio": state.velocity_m_s / u_max,
            "volume_um3": 4.0 * state.volume_m3 * 1e18,
            "volume_change": state.volume_m3 / state.reference_volume_m3 - 1.0,
        }
        measures = pd.concat([pd.DataFrame([row]), shape], axis=1)
        mid_plane = _mid_plane_outline_um(mesh.cell, node_disp)
        linear = state.linear_solves
        parameters.update({
            "wall_time_s": time.perf_counter() - t_start,
            "mesh_time_s": t_mesh,
            "newton_iterations": state.coupling_iterations,
            "continuation_steps": state.continuation_steps,
            "reference_volume_um3": 4.0 * state.reference_volume_m3 * 1e18,
            "coupled_unknowns": int(linear[-1]["unknowns"]) if linear else 0,
            "factorisation_bytes_estimate": float(max((s["estimated_bytes"] or 0.0) for s in linear)) if linear else 0.0,
            "linear_solve_time_s": float(sum(s["time_s"] for s in linear)),
        })
        surface = _surface_pressure(co_fluid, state, centroid_x_m)
        return SimulationResult("stationary", parameters, measures, [contour_um], [mid_plane], [surface], state.history)

    try:
        state = solve_stationary_fsi(mesh, co_fluid, cell, motion, emodulus_pa=emodulus_pa, u_mean_m_s=u_mean,
                                     apparent_viscosity_pa_s=duct.apparent_viscosity_pa_s, progress=log,
                                     coupling="monolithic", tol=newton_tol, memory_limit_bytes=memory_limit,
                                     # a 3D Newton iteration costs ~10 s: give up on a continuation step after
                                     # 15 iterations (converging ones take 4-7) and below steps of 1/8
                                     max_coupling_iter=15, min_continuation_step=1.0 / 8)
    except FSIError as exc:
        exc.parameters = parameters
        exc.attach_partial(result)
        raise
    return result(state)


#: measured PARDISO factorisation memory of the coupled 3D system (benchmarks/README.md, 3D section):
#: 0.137 GiB at mesh level 0 (r = 5 µm; 23,872 DOFs counted by :func:`_coupled_unknowns`, 16,150 free),
#: 0.49 GiB at level 1 (53,404 counted): bytes ≈ a·N^1.585, extrapolated beyond
_FACTOR_GIB_AT, _FACTOR_N_AT, _FACTOR_EXPONENT = 0.137, 23872.0, 1.585


def _coupled_unknowns(mesh) -> int:
    """DOFs of the monolithic system before Dirichlet conditions: fluid P2³ + P1, cell P2³ + P1, mesh P2³, U."""
    nf, nc = mesh.fluid.doflocs.shape[1], mesh.cell.doflocs.shape[1]
    return int(3 * nf + mesh.fluid.nvertices + 3 * nc + mesh.cell.nvertices + 3 * nf + 1)


def _check_memory_before_assembly(mesh, memory_limit_bytes) -> None:
    """FSIError("not enough memory") when the factorisation would clearly not fit, before assembling.

    The exact check (PARDISO's own analysis) runs before the first
    factorisation in :func:`rtdc_analysis.sim.fsi.solve_stationary_monolithic`;
    this estimate only stops meshes so large that the assembly itself would
    exhaust the memory (2× safety for the matrices next to the factors).
    """
    from rtdc_analysis.sim.fsi import FSIError, _available_memory_bytes

    n = _coupled_unknowns(mesh)
    need = 2.0 * _FACTOR_GIB_AT * (n / _FACTOR_N_AT) ** _FACTOR_EXPONENT * 2**30
    avail = memory_limit_bytes
    if avail is None:
        m = _available_memory_bytes()
        avail = None if m is None else 0.9 * m
    if avail is not None and need > avail:
        raise FSIError(f"the 3D system ({n:,} unknowns) needs about {need / 2**30:.1f} GiB (factorisation and "
                       f"matrices), more than the {avail / 2**30:.1f} GiB available; use a coarser mesh_level or "
                       "a machine with more memory", "not enough memory")


def _centroid_x(cell, x_state) -> float:
    """Axial volume centroid of the deformed (quarter) cell [m]."""
    from rtdc_analysis.sim.tensors import det3 as _det3

    F, _, X = cell.material.kinematics(cell.basis, x_state)
    J = _det3(F)
    from rtdc_analysis.sim.assembly import interpolate as _interpolate

    w = _interpolate(cell.basis, np.asarray(x_state, dtype=float))[0]
    xq = X[0] + np.asarray(w)[0]
    wt = J * cell.basis.dx
    return float(np.sum(xq * wt) / np.sum(wt))


def _mid_plane_outline_um(cell_mesh, node_disp) -> np.ndarray:
    """Deformed interface nodes on the plane z = 0, (n, 2) (x, y) [µm], ordered rear → front by angle."""
    from rtdc_analysis.sim.fsi import boundary_nodes

    nodes = np.intersect1d(boundary_nodes(cell_mesh, "interface"), boundary_nodes(cell_mesh, "symmetry_z"))
    x = (cell_mesh.doflocs + node_disp)[:, nodes]
    order = np.argsort(-np.arctan2(cell_mesh.doflocs[1, nodes], cell_mesh.doflocs[0, nodes]))
    return x[:2, order].T * 1e6


def _surface_pressure(co_fluid, state, centroid_x_m: float) -> pd.DataFrame:
    """Fluid pressure (minus its surface average) and normal stress on the quarter surface Γ_c.

    θ = angle from the +x axis seen from the centroid, φ = atan2(z, y) the
    azimuth around the channel axis (0 in the camera plane z = 0).
    """
    from skfem import FacetBasis

    from rtdc_analysis.sim.fluid import shear_rate_squared_s2

    mesh, basis = state.fluid_mesh, state.fluid_basis
    fb = FacetBasis(mesh, basis.elem, facets=mesh.boundaries["interface"], intorder=co_fluid.intorder)
    u, p = fb.interpolate(state.fluid_state)
    X = np.asarray(fb.global_coordinates())
    eta = co_fluid.forms.fluid.viscosity_pa_s(shear_rate_squared_s2(u.grad))
    S = 0.5 * (u.grad + np.swapaxes(u.grad, 0, 1))
    n_cell = -fb.normals
    sigma = -np.asarray(p)[None, None] * np.eye(3)[:, :, None, None] + 2.0 * eta * S
    traction = np.einsum("ij...,j...->i...", sigma, n_cell)
    normal = np.einsum("i...,i...->...", traction, n_cell)
    shear = np.linalg.norm(traction - normal[None] * n_cell, axis=0)
    dA = fb.dx
    p_avg = float(np.sum(np.asarray(p) * dA) / np.sum(dA))
    theta = np.arctan2(np.hypot(X[1], X[2]), X[0] - centroid_x_m)
    order = np.argsort(theta.ravel())
    return pd.DataFrame({
        "theta_rad": theta.ravel()[order],
        "azimuth_rad": np.arctan2(X[2], X[1]).ravel()[order],
        "x_um": X[0].ravel()[order] * 1e6,
        "y_um": X[1].ravel()[order] * 1e6,
        "z_um": X[2].ravel()[order] * 1e6,
        "pressure_pa": (np.asarray(p) - p_avg).ravel()[order],
        "shear_stress_pa": shear.ravel()[order],
        "normal_stress_pa": normal.ravel()[order],
    })
