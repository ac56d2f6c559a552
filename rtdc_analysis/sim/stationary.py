"""The stationary cell shape deep inside the channel (seed §3.4, the shape a look-up table records).

Solved directly as a steady state in the frame moving with the cell (no time
stepping): the coupled system of :mod:`.coupled` in the co-moving frame, by
:func:`rtdc_analysis.sim.newton.newton`, with continuation in the stiffness
(E/λ, λ → 1; a failed step is retried from the last converged state with half
the step, a converged one grows it by 1.5) and a fresh fluid mesh around the
current shape when the ALE-moved one degrades (the steady fluid has no
history to transfer).

Two geometries, which differ only in what :class:`ChannelModel` holds: the
mesh builder, the developed in/outflow, the remesher, the camera view and the
volume factor —

``"axisymmetric"``: a pipe of the equivalent radius (1.094 × the square width
in diameter, §3.4), the meridian plane (:mod:`.cellmesh`); the camera contour
is the meridian mirrored.
``"square3d"``: the real square channel, the quarter domain with the symmetry
planes (3.16)–(3.17) (:mod:`.cellmesh3d`), the developed power-law duct flow;
the camera contour is the silhouette projected along z (:mod:`.projection`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Callable, Optional

import numpy as np
import pandas as pd

from rtdc_analysis.sim.coupled import CellSpace, CoupledSystem, FluidOnly, FluidSpace
from rtdc_analysis.sim.errors import SimulationError
from rtdc_analysis.sim.meshtools import MeshMotion
from rtdc_analysis.sim.newton import newton
from rtdc_analysis.sim.result import SimulationResult, completion_flags

__all__ = ["ChannelModel", "CHANNEL_MODELS", "ChannelFlow", "solve_stationary", "simulate_stationary"]


@dataclass(frozen=True)
class ChannelFlow:
    profile: Callable  #: developed lab-frame axial velocity of the transverse coordinates [m/s]
    u_mean_m_s: float
    u_max_m_s: float
    apparent_viscosity_pa_s: float  #: η of (3.4) at a typical wall shear rate (the Newtonian start)


@dataclass(frozen=True)
class ChannelModel:
    """What the axisymmetric and the 3D stationary scene do differently."""

    name: str
    forms_geometry: str
    volume_factor: float  #: whole cell / meshed part (4 for the quarter domain)
    build_mesh: Callable  #: (scene) -> CellChannelMesh
    flow: Callable  #: (scene) -> ChannelFlow
    remesh: Callable  #: (mesh, system, Y, cell) -> CellChannelMesh
    camera: Callable  #: (cell, x, centroid_x_m) -> (contour_um, outline_um)
    newton_iterations: int  #: Newton steps with a fresh Jacobian per continuation step
    min_continuation_step: float


def _axisymmetric_mesh(scene):
    from rtdc_analysis.sim.cellmesh import build_cell_channel_mesh

    n = scene.numerics
    return build_cell_channel_mesh(scene.cell.radius_um, scene.channel.equivalent_radius_um, level=n.mesh_level,
                                   upstream_um=n.upstream_um, downstream_um=n.downstream_um)


def _axisymmetric_flow(scene) -> ChannelFlow:
    from rtdc_analysis.sim.flow import power_law_pipe_profile

    R = scene.channel.equivalent_radius_um * 1e-6
    profile, u_mean, u_max = power_law_pipe_profile(scene.channel.flow_rate_m3_s, R, scene.buffer.flow_index)
    eta = float(scene.buffer.viscosity_at_shear_rate_pa_s(4.0 * u_mean / R))
    return ChannelFlow(profile, u_mean, u_max, eta)


def _axisymmetric_remesh(mesh, system, Y, cell):
    from rtdc_analysis.sim.cellmesh import remesh_fluid_around

    _, xs, _, _ = system.split(Y)
    return remesh_fluid_around(mesh, cell.interface_positions(cell.full_state(xs)))


def _axisymmetric_camera(cell, x, centroid_x_m):
    from rtdc_analysis.sim.observe import camera_contour_um, meridian_m

    meridian_um = meridian_m(cell.mesh, cell.node_displacement(x)) * 1e6
    return camera_contour_um(meridian_um), meridian_um


def _duct_mesh(scene):
    from rtdc_analysis.sim.cellmesh3d import build_cell_duct_mesh

    n = scene.numerics
    return build_cell_duct_mesh(scene.cell.radius_um, scene.channel.width_um, level=n.mesh_level,
                                upstream_um=n.upstream_um, downstream_um=n.downstream_um, sizes_um=n.sizes_um)


def _duct_flow(scene) -> ChannelFlow:
    from rtdc_analysis.sim.flow import developed_flow

    b = scene.buffer
    duct = developed_flow(width_um=scene.channel.width_um, height_um=scene.channel.width_um,
                          flow_rate_ul_s=scene.channel.flow_rate_ul_s, consistency_pa_sn=b.consistency_pa_sn,
                          flow_index=b.flow_index)
    return ChannelFlow(lambda y_m, z_m: duct.velocity_at_m(y_m, z_m), duct.u_mean_m_s, duct.u_max_m_s,
                       duct.apparent_viscosity_pa_s)


def _duct_remesh(mesh, system, Y, cell):
    from rtdc_analysis.sim.cellmesh3d import remesh_duct_fluid_around
    from rtdc_analysis.sim.meshtools import moved

    _, xs, _, D = system.split(Y)
    return remesh_duct_fluid_around(mesh, moved(mesh.fluid, system.mesh_displacement(xs, D)))


def _duct_camera(cell, x, centroid_x_m):
    from rtdc_analysis.sim.observe import camera_contour_um, mid_plane_outline_um
    from rtdc_analysis.sim.projection import silhouette_half_um

    disp = cell.node_displacement(x)
    half = silhouette_half_um(cell.mesh, disp, centre_x_m=centroid_x_m)
    return camera_contour_um(half), mid_plane_outline_um(cell.mesh, disp)


CHANNEL_MODELS = {
    # a 3D Newton iteration costs ~10 s: give up on a continuation step after 15 iterations
    # (converging ones take 4-7) and below steps of 1/8
    "axisymmetric": ChannelModel("axisymmetric", "axisymmetric", 1.0, _axisymmetric_mesh, _axisymmetric_flow,
                                 _axisymmetric_remesh, _axisymmetric_camera, 40, 1.0 / 32),
    "square3d": ChannelModel("square3d", "cartesian", 4.0, _duct_mesh, _duct_flow, _duct_remesh, _duct_camera,
                             15, 1.0 / 8),
}


@dataclass
class StationaryState:
    """A converged stationary state (SI units)."""

    velocity_m_s: float
    fluid_state: np.ndarray
    fluid_mesh: object  #: the deformed fluid mesh
    fluid: FluidSpace
    solid_state: np.ndarray
    volume_m3: float
    reference_volume_m3: float
    history: list
    newton_iterations: int
    continuation_steps: list
    wall_time_s: float
    linear_solves: list
    mesh: object  #: the CellChannelMesh it was solved on (after remeshing: the new fluid)


def _fluid_start(fluid: FluidSpace, flow: ChannelFlow, forms, tol=1e-9, *, where="around the undeformed cell",
                 history=None):
    """The power-law flow around the cell, from the Newtonian Stokes flow (one linear solve)."""
    from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid

    newtonian = NavierStokesForms(PowerLawFluid.newtonian(flow.apparent_viscosity_pa_s, forms.fluid.density_kg_m3),
                                  forms.geometry, inertia=False)
    y0 = fluid.initial_guess(flow.u_mean_m_s, flow.profile)
    try:
        y0 = newton(FluidOnly(fluid, newtonian), y0, tol=tol, max_iter=3, reuse_below=0.0, label="Newtonian start").Y
        # start from the power-law flow in equilibrium: from the Newtonian field the first coupled
        # step carries node-to-node oscillations of the surface (r = 7 µm, E = 1.5 kPa, level 2)
        return newton(FluidOnly(fluid, forms), y0, tol=tol, max_iter=30, label="power-law start").Y
    except SimulationError as exc:
        raise SimulationError(f"the flow {where} did not converge: {exc}", "fluid Newton diverged",
                              history) from exc


def _wall_gap_m(mesh, surface_positions: np.ndarray) -> float:
    """Smallest distance [m] of the deformed cell surface (d, n) to the channel wall."""
    if mesh.geometry == "square3d":
        return float(min(mesh.channel_half_width_m - surface_positions[1].max(),
                         mesh.channel_half_height_m - surface_positions[2].max()))
    return float(mesh.channel_radius_m - surface_positions[1].max())


def _mesh_quality(system, state) -> float:
    """Smallest ratio det(moved) / det(reference) of the fluid element Jacobians (1 = undistorted)."""
    return float(np.min(state["geometry"]["det"] / system.reference_det))


def solve_stationary(mesh, forms, material, flow: ChannelFlow, model: ChannelModel, *, tol: float = 1e-8,
                     solver: str = "auto", memory_limit_bytes: Optional[float] = None,
                     min_wall_gap_fraction: float = 0.02, remesh_below: Optional[float] = 0.6,
                     remesh_3d: bool = False, progress: Optional[Callable[[str], None]] = None) -> StationaryState:
    """Stationary fluid–cell state by Newton on the coupled system, with stiffness continuation.

    Remeshing: when the ALE-moved fluid mesh degrades (its smallest Jacobian
    ratio falls below ``remesh_below`` after a converged continuation step,
    or a step fails on a moved mesh), a fresh mesh is built around the current
    shape (``model.remesh``), the flow re-solved on it and the continuation
    goes on from there; in 3D only with ``remesh_3d`` (measured at r = 6 µm,
    1 kPa, level 0, it does not move the limit: benchmarks/README.md). A
    system whose factorisation would not fit in memory stops with
    ``SimulationError(reason="not enough memory")`` before the solve.
    """
    t0 = time.perf_counter()
    log = progress or (lambda msg: None)
    history: list = []
    linear_log: list = []
    emodulus_pa = material.emodulus_pa
    cell = CellSpace(mesh.cell, material, interface_nodes=mesh.cell_interface_nodes, translation=True)
    ref_volume = cell.volume_m3(np.zeros(cell.basis.N))

    def assemble_system(mesh, xs_reference=None):
        fluid = FluidSpace(mesh.fluid, forms, cell, interface_nodes=mesh.fluid_interface_nodes, frame="co-moving",
                           profile=flow.profile)
        motion = MeshMotion(mesh.fluid, mesh.fluid_interface_nodes, linear_method=solver)
        return fluid, CoupledSystem(fluid, cell, motion, solid_reference=xs_reference)

    fluid, system = assemble_system(mesh)
    y0 = _fluid_start(fluid, flow, forms, history=history)
    Y = np.zeros(system.size)
    Y[: system.n_y] = y0
    min_gap = min_wall_gap_fraction * mesh.channel_radius_m
    remesh_allowed = remesh_below is not None and (mesh.dim == 2 or remesh_3d)

    def remeshed(mesh, system, Y):
        """(mesh, fluid, system, Y) on a fresh fluid mesh around the shape of Y, or None if it is not valid."""
        t_r = time.perf_counter()
        new_mesh = model.remesh(mesh, system, Y, cell)
        _, xs, _, _ = system.split(Y)
        new_fluid, new_system = assemble_system(new_mesh, xs.copy())
        if np.min(new_system.reference_det * np.sign(new_system.reference_det[:, :1])) <= 0.0:
            history.append({"remeshed": False, "reason": "the new fluid mesh has an inverted element"})
            log("  remeshing gave an inverted element; going on with the moved mesh")
            return None
        y_new = _fluid_start(new_fluid, flow, forms, where="on the remeshed fluid", history=history)
        Y_new = np.zeros(new_system.size)
        Y_new[: new_system.n_y] = y_new
        o = new_system.offsets
        Y_new[o[1]:o[2]] = xs
        history.append({"remeshed": True, "fluid_elements": int(new_mesh.fluid.t.shape[1]),
                        "time_s": time.perf_counter() - t_r})
        log(f"  remeshed the fluid around the current shape: {new_mesh.fluid.t.shape[1]} elements "
            f"({time.perf_counter() - t_r:.1f} s)")
        return new_mesh, new_fluid, new_system, Y_new

    converged_lam, step, total = 0.0, 1.0, 0
    steps_done: list = []
    state = None
    fresh_mesh = False
    last_converged = None
    while converged_lam < 1.0:
        lam = min(1.0, converged_lam + step)
        cell.with_material(replace(material, emodulus_pa=emodulus_pa / lam))
        system.translation = None
        try:
            out = newton(system, Y.copy(), tol=tol, max_iter=model.newton_iterations, solver=solver,
                         memory_limit_bytes=memory_limit_bytes, history=history, linear_log=linear_log, log=log,
                         label=f"λ={lam:.3f}")
            surface = cell.interface_positions(out.state["x"])
            gap = _wall_gap_m(mesh, surface)
            if gap < min_gap:
                raise SimulationError(f"λ = {lam:.4f}: the cell comes within {gap * 1e6:.3f} µm of the channel wall",
                                      "cell touches wall", history)
        except SimulationError as exc:
            history.append({"lambda": lam, "failed": exc.reason, "message": str(exc)})
            log(f"λ={lam:.3f} failed: {exc.reason}")
            if exc.reason == "not enough memory":
                raise
            if remesh_allowed and state is not None and not fresh_mesh and _mesh_quality(system, state) < 0.95:
                # the ALE-moved mesh may be what stops Newton: retry on a fresh fluid mesh around
                # the last converged shape
                cell.with_material(replace(material, emodulus_pa=emodulus_pa / converged_lam))
                fresh = remeshed(mesh, system, Y)
                if fresh is not None:
                    mesh, fluid, system, Y = fresh
                    fresh_mesh, state = True, None
                    continue
            fresh_mesh = False
            step *= 0.5
            if step < model.min_continuation_step:
                err = SimulationError(
                    f"continuation stopped at λ = {converged_lam:.4f} (E/λ = "
                    f"{emodulus_pa / max(converged_lam, 1e-300):.4g} Pa) after the step fell below "
                    f"{model.min_continuation_step:g}; last failure: {exc}", exc.reason, history, exc.residual_history)
                if last_converged is not None:
                    err.partial_state = _state(*last_converged[:4], cell, ref_volume, history, total, steps_done, t0,
                                               linear_log)
                    err.partial_emodulus_pa = emodulus_pa / last_converged[4]
                raise err from exc
            continue
        Y, state = out.Y, out.state
        fresh_mesh = False
        total += out.iterations
        converged_lam = lam
        steps_done.append(lam)
        last_converged = (system, fluid, mesh, (Y.copy(), state), lam)
        quality = _mesh_quality(system, state)
        history.append({"lambda": lam, "converged": True, "iterations": out.iterations, "fluid_mesh_quality": quality})
        log(f"λ={lam:.3f} converged in {out.iterations} Newton iterations, U={Y[system.n_y - 1]:.5f} m/s, "
            f"fluid mesh quality {quality:.2f}")
        step = min(1.0, 1.5 * step)
        if converged_lam < 1.0 and remesh_allowed and quality < remesh_below:
            fresh = remeshed(mesh, system, Y)
            if fresh is not None:
                mesh, fluid, system, Y = fresh
                state = None
    cell.with_material(material)
    return _state(system, fluid, mesh, (Y, state), cell, ref_volume, history, total, steps_done, t0, linear_log)


def _state(system, fluid, mesh, solution, cell, ref_volume, history, total, steps_done, t0, linear_log):
    Y, state = solution
    x = state["x"]
    return StationaryState(
        velocity_m_s=float(Y[system.n_y - 1]), fluid_state=state["z"], fluid_mesh=system.moved_mesh(state),
        fluid=fluid, solid_state=x, volume_m3=cell.volume_m3(x), reference_volume_m3=ref_volume,
        history=list(history), newton_iterations=total, continuation_steps=list(steps_done),
        wall_time_s=time.perf_counter() - t0, linear_solves=list(linear_log), mesh=mesh)


def simulate_stationary(scene, *, progress: bool = False) -> SimulationResult:
    """The stationary shape of ``scene`` (:class:`rtdc_analysis.sim.inputs.Scene`, kind "stationary")."""
    from rtdc_analysis.contour import measure
    from rtdc_analysis.sim.fluid import NavierStokesForms
    from rtdc_analysis.sim.observe import surface_stresses
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

    t_start = time.perf_counter()
    model = CHANNEL_MODELS[scene.channel.geometry]
    numerics = scene.numerics
    flow = model.flow(scene)
    mesh = model.build_mesh(scene)
    t_mesh = time.perf_counter() - t_start
    memory_limit = None if numerics.memory_limit_gb is None else numerics.memory_limit_gb * 2**30
    if mesh.dim == 3:
        _check_memory_before_assembly(mesh, memory_limit)
    forms = NavierStokesForms(scene.buffer, model.forms_geometry, inertia=numerics.inertia)
    material = NeoHookeanKelvinVoigt(scene.cell.emodulus_pa, scene.cell.bulk_modulus_pa, scene.cell.viscosity_pa_s,
                                     "axisymmetric" if mesh.dim == 2 else "cartesian")
    log = None
    if progress:
        log = (lambda msg: print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)) if mesh.dim == 3 else print
    parameters = scene.parameters()
    parameters.update({
        "upstream_um": mesh.upstream_m * 1e6, "downstream_um": mesh.downstream_m * 1e6,
        "n_elements": mesh.n_elements, "element_sizes_um": {k: v * 1e6 for k, v in mesh.sizes_m.items()},
        "mean_velocity_m_s": flow.u_mean_m_s, "centre_velocity_m_s": flow.u_max_m_s,
        "elements": "Taylor-Hood P2/P1 fluid, mixed P2/P1 neo-Hookean cell, quadratic geometry"
                    + (", quarter domain" if mesh.dim == 3 else ""),
    })

    def result(state: StationaryState, stopped=None) -> SimulationResult:
        parameters.update(completion_flags(stopped))
        cell = CellSpace(mesh.cell, material, interface_nodes=mesh.cell_interface_nodes)
        x = state.solid_state
        centroid_x_m = cell.centroid_x_m(x)
        contour_um, outline_um = model.camera(cell, x, centroid_x_m)
        shape = measure(contour_um, pixel_size_um=1.0).reset_index(drop=True)
        row = {
            "time_s": 0.0, "x_um": centroid_x_m * 1e6, "velocity_m_s": state.velocity_m_s,
            "velocity_ratio": state.velocity_m_s / flow.u_max_m_s,
            "volume_um3": model.volume_factor * state.volume_m3 * 1e18,
            "volume_change": state.volume_m3 / state.reference_volume_m3 - 1.0,
        }
        measures = pd.concat([pd.DataFrame([row]), shape], axis=1)
        linear = state.linear_solves
        parameters.update({
            "wall_time_s": time.perf_counter() - t_start, "mesh_time_s": t_mesh,
            "newton_iterations": state.newton_iterations, "continuation_steps": state.continuation_steps,
            "reference_volume_um3": model.volume_factor * state.reference_volume_m3 * 1e18,
            "n_fluid_dofs": int(state.fluid.N), "n_cell_dofs": int(cell.basis.N),
            "coupled_unknowns": int(linear[-1]["unknowns"]) if linear else 0,
            "factorisation_bytes_estimate": (float(max((s["estimated_bytes"] or 0.0) for s in linear))
                                             if linear else 0.0),
            "linear_solve_time_s": float(sum(s["time_s"] for s in linear)),
        })
        surface = surface_stresses(state.fluid, state.fluid_mesh, state.fluid_state, centroid_x_m)
        return SimulationResult("stationary", parameters, measures, [contour_um], [outline_um], [surface],
                                state.history)

    try:
        state = solve_stationary(mesh, forms, material, flow, model, tol=numerics.newton_tol,
                                 solver=numerics.linear_solver, memory_limit_bytes=memory_limit,
                                 min_wall_gap_fraction=numerics.min_wall_gap_fraction,
                                 remesh_3d=numerics.remesh_3d, progress=log)
    except SimulationError as exc:
        exc.parameters = parameters
        exc.attach_partial(result)
        raise
    return result(state)


#: measured PARDISO factorisation memory of the coupled 3D system (benchmarks/README.md, 3D section):
#: 0.137 GiB at mesh level 0 (r = 5 µm; 23,872 DOFs counted by :func:`_coupled_unknowns`),
#: 0.49 GiB at level 1 (53,404): bytes ≈ a·N^1.585, extrapolated beyond
_FACTOR_GIB_AT, _FACTOR_N_AT, _FACTOR_EXPONENT = 0.137, 23872.0, 1.585


def _coupled_unknowns(mesh) -> int:
    """DOFs of the monolithic system before Dirichlet conditions: fluid P2³ + P1, cell P2³ + P1, mesh P2³, U."""
    nf, nc = mesh.fluid.doflocs.shape[1], mesh.cell.doflocs.shape[1]
    return int(3 * nf + mesh.fluid.nvertices + 3 * nc + mesh.cell.nvertices + 3 * nf + 1)


def _check_memory_before_assembly(mesh, memory_limit_bytes) -> None:
    """SimulationError("not enough memory") when a 3D factorisation would clearly not fit, before assembling.

    The exact check (the solver's own estimate) runs before the first
    factorisation; this one only stops meshes so large that the assembly
    itself would exhaust the memory (2× safety for the matrices next to the factors).
    """
    from rtdc_analysis.sim.newton import available_memory_bytes

    n = _coupled_unknowns(mesh)
    need = 2.0 * _FACTOR_GIB_AT * (n / _FACTOR_N_AT) ** _FACTOR_EXPONENT * 2**30
    avail = memory_limit_bytes
    if avail is None:
        m = available_memory_bytes()
        avail = None if m is None else 0.9 * m
    if avail is not None and need > avail:
        raise SimulationError(f"the 3D system ({n:,} unknowns) needs about {need / 2**30:.1f} GiB (factorisation and "
                              f"matrices), more than the {avail / 2**30:.1f} GiB available; use a coarser mesh_level "
                              "or a machine with more memory", "not enough memory")
