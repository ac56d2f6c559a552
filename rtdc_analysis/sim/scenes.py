"""Scene drivers behind :func:`rtdc_analysis.sim.simulate` (seed §3.2–3.4).

``"stationary"``: the shape a cell reaches deep inside the narrow channel,
which is what a Young's-modulus look-up table records (seed §3.4: it does not
depend on the cell's viscosity). Solved directly as a steady state in the
frame moving with the cell (no time stepping), axisymmetric in a pipe of the
equivalent radius (1.094 × the square width in diameter, §3.4), with the
cell velocity from zero net axial force (:mod:`.fsi`).

``"inflow"`` and ``"outflow"``: the transient passage through the channel inlet
and outlet (the cell's shape history), :func:`rtdc_analysis.sim.transient.simulate_passage`.
"""
from __future__ import annotations

import math
import time
from typing import Optional

import numpy as np
import pandas as pd

from rtdc_analysis.sim.result import SimulationResult, camera_contour_um, completion_flags

__all__ = ["simulate", "simulate_stationary", "SCENES", "equivalent_radius_um", "pipe_profile"]

SCENES = ("stationary", "inflow", "outflow")

#: Newtonian equal-resistance radius of a square duct, R = 0.54693·a (reference.md)
_EQUIVALENT_RADIUS_FACTOR = 0.54693


def equivalent_radius_um(channel_width_um: float) -> float:
    """Radius [µm] of the pipe with the pressure drop of a square channel of width ``channel_width_um``.

    Uses :func:`rtdc_analysis.sim.flow.equivalent_radius_um` when that module
    is available, else the Newtonian equal-resistance factor 0.54693 (the
    seed's 1.094 diameter factor).
    """
    try:
        from rtdc_analysis.sim import flow  # noqa: F401

        fn = getattr(flow, "equivalent_radius_um")
    except (ImportError, AttributeError):
        return _EQUIVALENT_RADIUS_FACTOR * float(channel_width_um)
    try:
        return float(fn(channel_width_um))
    except TypeError:
        return float(fn(width_um=channel_width_um))


def pipe_profile(flow_rate_m3_s: float, radius_m: float, n: float):
    """Developed power-law pipe flow u(r) = u_max (1 − (r/R)^((n+1)/n)) [m/s].

    u_max = u_mean (3n + 1)/(n + 1), u_mean = Q/(πR²) (analytic; n = 1 is Poiseuille).
    """
    u_mean = flow_rate_m3_s / (math.pi * radius_m**2)
    u_max = u_mean * (3.0 * n + 1.0) / (n + 1.0)
    k = (n + 1.0) / n

    def profile(r):
        return u_max * (1.0 - (np.clip(np.asarray(r, dtype=float), 0.0, radius_m) / radius_m) ** k)

    return profile, u_mean, u_max


def simulate(
    scene: str,
    radius_um: float,
    emodulus_pa: float,
    viscosity_pa_s: Optional[float] = None,
    geometry: str = "axisymmetric",
    **kwargs,
) -> SimulationResult:
    """Simulate a cell in an RT-DC channel.

    Parameters
    ----------
    scene
        ``"stationary"``; ``"inflow"``/``"outflow"`` (the transient passage,
        keyword arguments of :func:`rtdc_analysis.sim.transient.simulate_passage`).
    radius_um
        Radius of the undeformed (spherical) cell [µm].
    emodulus_pa
        Young's modulus E of the cell [Pa] (neo-Hookean, μ = E/3).
    viscosity_pa_s
        The cell's viscosity η_c [Pa s] (Kelvin–Voigt, τ = η_c/E, (3.7)); the
        stationary shape does not depend on it.
    geometry
        ``"axisymmetric"`` (pipe of the equivalent radius) or, for the
        stationary scene, ``"square3d"`` (the square channel in 3D, quarter
        domain: :func:`rtdc_analysis.sim.stationary3d.simulate_stationary_square3d`).
    **kwargs
        See :func:`simulate_stationary`.
    """
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; choose one of {SCENES}")
    if scene in ("inflow", "outflow"):
        from rtdc_analysis.sim.transient import simulate_passage

        return simulate_passage(scene, radius_um, emodulus_pa, viscosity_pa_s=viscosity_pa_s, geometry=geometry,
                                **kwargs)
    if geometry == "square3d":
        from rtdc_analysis.sim.stationary3d import simulate_stationary_square3d

        return simulate_stationary_square3d(radius_um, emodulus_pa, viscosity_pa_s=viscosity_pa_s, **kwargs)
    if geometry != "axisymmetric":
        raise ValueError(f"unknown geometry {geometry!r}; choose 'axisymmetric' or 'square3d'")
    return simulate_stationary(radius_um, emodulus_pa, viscosity_pa_s=viscosity_pa_s, **kwargs)


def _check_positive(name, value):
    if value is None or not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def simulate_stationary(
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
    mesh_level: int = 1,
    upstream_um: Optional[float] = None,
    downstream_um: Optional[float] = None,
    coupling_tol: float = 1e-4,
    linear_method: str = "auto",
    progress: bool = False,
) -> SimulationResult:
    """Stationary shape of a cell in the channel (axisymmetric, co-moving frame).

    Parameters (besides those of :func:`simulate`)
    ----------------------------------------------
    channel_width_um
        Width of the square RT-DC channel [µm]; the pipe radius is
        :func:`equivalent_radius_um` of it (10.94 µm for 20 µm).
    flow_rate_ul_s
        Total flow rate Q [µl/s] (seed: 0.04).
    fluid_consistency_pa_sn, fluid_index, fluid_density_kg_m3
        Power-law buffer of (3.4): m [Pa sⁿ], n, ρ_f (seed: 0.4057, 0.6039,
        1000; HE-2D-FEM-22 uses the same).
    bulk_modulus_pa
        κ of (3.9) [Pa] (seed: 2.15e9); ``None`` = exactly incompressible
        (mixed u–p, J = 1). Both give the same shape to ~μ/κ ≈ 1e-6.
    inertia
        ``True`` solves Navier–Stokes (3.1), ``False`` (default) power-law
        Stokes; at Re ≈ 0.3 the deformation differs by ~0.1 % (see
        benchmarks/README.md), and Stokes is cheaper.
    mesh_level
        Mesh refinement (12·2^level elements on the half circumference of
        the cell). Level 1 (default) meets 1 % in D: 0.15 % from the level-3
        value at r = 5 µm, E = 1.5 kPa; level 2: 0.02 % (benchmarks/README.md).
    upstream_um, downstream_um
        Channel length before/after the cell [µm] (default 4 pipe radii).
    coupling_tol
        Relative tolerance of the fluid–cell fixed point on the interface
        displacement.
    linear_method
        ``"auto"`` (PARDISO when installed, else SuperLU), ``"pardiso"``,
        ``"superlu"``.
    progress
        Print one line per continuation step.
    """
    t_start = time.perf_counter()
    from rtdc_analysis.sim.cellmesh import build_cell_channel_mesh
    from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid
    from rtdc_analysis.sim.fsi import (
        CoMovingFluid, FSIError, MeshMotion, StationaryCell, interface_contour, solve_stationary_fsi,
    )
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

    radius_um = _check_positive("radius_um", radius_um)
    emodulus_pa = _check_positive("emodulus_pa", emodulus_pa)
    channel_width_um = _check_positive("channel_width_um", channel_width_um)
    flow_rate_ul_s = _check_positive("flow_rate_ul_s", flow_rate_ul_s)
    eta_c = 0.0 if viscosity_pa_s is None else float(viscosity_pa_s)
    if not (math.isfinite(eta_c) and eta_c >= 0):
        raise ValueError(f"viscosity_pa_s (the cell viscosity) must be ≥ 0, got {viscosity_pa_s!r}")
    R_um = equivalent_radius_um(channel_width_um)
    if radius_um >= 0.95 * R_um:
        raise ValueError(
            f"a cell of radius {radius_um} µm does not fit into the equivalent pipe of radius {R_um:.3f} µm "
            f"(channel width {channel_width_um} µm)"
        )

    fluid = PowerLawFluid(fluid_consistency_pa_sn, fluid_index, fluid_density_kg_m3)
    forms = NavierStokesForms(fluid, "axisymmetric", inertia=inertia)
    Q = flow_rate_ul_s * 1e-9
    profile, u_mean, u_max = pipe_profile(Q, R_um * 1e-6, fluid_index)
    mesh = build_cell_channel_mesh(radius_um, R_um, level=mesh_level, upstream_um=upstream_um,
                                   downstream_um=downstream_um)
    t_mesh = time.perf_counter() - t_start
    material = NeoHookeanKelvinVoigt(emodulus_pa, bulk_modulus_pa, eta_c, "axisymmetric")
    co_fluid = CoMovingFluid(mesh.fluid, forms, profile, interface_nodes=mesh.fluid_interface_nodes,
                             linear_method=linear_method)
    cell = StationaryCell(mesh.cell, material, interface_nodes=mesh.cell_interface_nodes,
                          centre_node=mesh.cell_centre_node, linear_method=linear_method)
    motion = MeshMotion(mesh.fluid, mesh.fluid_interface_nodes, linear_method=linear_method)
    log = print if progress else None

    parameters = {
        "scene": "stationary",
        "geometry": "axisymmetric",
        "radius_um": radius_um,
        "emodulus_pa": emodulus_pa,
        "viscosity_pa_s": eta_c,
        "channel_width_um": channel_width_um,
        "channel_radius_um": R_um,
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
        "coupling_tol": coupling_tol,
        "elements": "Taylor-Hood P2/P1 fluid, mixed P2/P1 neo-Hookean cell, quadratic geometry",
    }

    def result(state, stopped=None):
        """The SimulationResult of a converged state (``stopped``: see :func:`.result.completion_flags`)."""
        parameters.update(completion_flags(stopped))
        node_disp = cell.node_displacement(state.solid_state)
        meridian_um = interface_contour(mesh, node_disp) * 1e6
        contour_um = camera_contour_um(meridian_um)
        from rtdc_analysis.contour import measure

        shape = measure(contour_um, pixel_size_um=1.0).reset_index(drop=True)
        centroid_x_m = _centroid_x(cell, state.solid_state)
        surface = surface_stresses(co_fluid, state, centroid_x_m, fluid)
        row = {
            "time_s": 0.0,
            "x_um": centroid_x_m * 1e6,
            "velocity_m_s": state.velocity_m_s,
            "velocity_ratio": state.velocity_m_s / u_max,
            "volume_um3": state.volume_m3 * 1e18,
            "volume_change": state.volume_m3 / state.reference_volume_m3 - 1.0,
        }
        measures = pd.concat([pd.DataFrame([row]), shape], axis=1)
        parameters.update({
            "wall_time_s": time.perf_counter() - t_start,
            "mesh_time_s": t_mesh,
            "coupling_iterations": state.coupling_iterations,
            "continuation_steps": state.continuation_steps,
            "fluid_newton_iterations": co_fluid.newton_iterations,
            "solid_newton_iterations": cell.newton_iterations,
            "reference_volume_um3": state.reference_volume_m3 * 1e18,
        })
        return SimulationResult("stationary", parameters, measures, [contour_um], [meridian_um], [surface],
                                state.history)

    try:
        state = solve_stationary_fsi(mesh, co_fluid, cell, motion, emodulus_pa=emodulus_pa, u_mean_m_s=u_mean,
                                     apparent_viscosity_pa_s=_apparent_viscosity(fluid, u_mean, R_um * 1e-6),
                                     coupling_tol=coupling_tol, progress=log)
    except FSIError as exc:
        exc.parameters = parameters
        exc.attach_partial(result)
        raise
    return result(state)


def _apparent_viscosity(fluid, u_mean_m_s: float, radius_m: float) -> float:
    """η of (3.4) at the Newtonian mean wall shear rate 4·u_mean/R [Pa s] (start value only)."""
    return float(fluid.viscosity_at_shear_rate_pa_s(4.0 * u_mean_m_s / radius_m))


def _centroid_x(cell, x_state) -> float:
    """Axial volume centroid of the deformed cell [m]."""
    F, _, X = cell.material.kinematics(cell.basis, x_state)
    from rtdc_analysis.sim.tensors import det3 as _det3

    J = _det3(F)
    w = cell.basis.interpolate(x_state)[0]
    xq = X[0] + np.asarray(w)[0]
    wt = 2 * np.pi * X[1] * J * cell.basis.dx
    return float(np.sum(xq * wt) / np.sum(wt))


def surface_stresses(co_fluid, state, centroid_x_m: float, fluid) -> pd.DataFrame:
    """Pressure (minus its surface average) and shear stress on Γ_c along the arc angle θ.

    ``pressure_pa`` = p − p_avg with p_avg = ∫p dA / ∫dA over the cell
    surface (seed §3.3.2); ``shear_stress_pa`` = tangential traction of the
    fluid on the cell, positive along the meridian from the rear to the front
    (t̂ = (n_r, −n_x) for the outward cell normal n); ``normal_stress_pa`` =
    n·σ·n. θ = atan2(r, x − x_c) ∈ [0, π], 0 at the front.
    """
    from skfem import FacetBasis

    from rtdc_analysis.sim.fluid import shear_rate_squared_s2

    mesh = state.fluid_mesh
    basis = state.fluid_basis
    fb = FacetBasis(mesh, basis.elem, facets=mesh.boundaries["interface"], intorder=co_fluid.intorder)
    u, p = fb.interpolate(state.fluid_state)
    X = np.asarray(fb.global_coordinates())
    g = shear_rate_squared_s2(u.grad, np.asarray(u)[1] / X[1])
    eta = fluid.viscosity_pa_s(g)
    S = 0.5 * (u.grad + np.swapaxes(u.grad, 0, 1))
    n_cell = -fb.normals  # fluid's outward normal points into the cell
    sigma = -np.asarray(p)[None, None] * np.eye(2)[:, :, None, None] + 2.0 * eta * S
    traction = np.einsum("ij...,j...->i...", sigma, n_cell)
    tangent = np.stack([n_cell[1], -n_cell[0]])
    normal = np.einsum("i...,i...->...", traction, n_cell)
    shear = np.einsum("i...,i...->...", traction, tangent)
    dA = 2.0 * np.pi * X[1] * fb.dx
    p_avg = float(np.sum(np.asarray(p) * dA) / np.sum(dA))
    theta = np.arctan2(X[1], X[0] - centroid_x_m)
    order = np.argsort(theta.ravel())
    return pd.DataFrame({
        "theta_rad": theta.ravel()[order],
        "x_um": X[0].ravel()[order] * 1e6,
        "r_um": X[1].ravel()[order] * 1e6,
        "pressure_pa": (np.asarray(p) - p_avg).ravel()[order],
        "shear_stress_pa": shear.ravel()[order],
        "normal_stress_pa": normal.ravel()[order],
    })
