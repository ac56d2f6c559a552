"""The bundled scikit-fem simulator (seed §3.2–3.3).

SI units inside (m, s, Pa, m³/s); the public entry points take µm, µl/s, Pa and
say so in their argument names. Importing this package is light; scikit-fem and
gmsh are imported by the sub-modules that need them.

Sub-modules (one concept each):
    flow       developed duct/pipe flow, equivalent radius
    geometry   gmsh geometries of the chip (2D half, 3D quarter, axisymmetric funnel)
    chip       full-chip flow (3D / depth-averaged / axisymmetric), ROI inflow export
    cellmesh   gmsh meshes of a cell in the equivalent-radius pipe; fluid remeshing
    cellmesh3d gmsh meshes of a cell in the quarter square duct (3.16–3.17)
    funnel     axisymmetric ROI of the transient scenes (inlet funnel, channel, outlet)
    fluid      power-law Navier–Stokes forms (3.1–3.4)
    solid      neo-Hookean Kelvin–Voigt forms (3.5–3.9)
    fsi        fluid–cell coupling (monolithic Newton), ALE mesh motion
    transient  the inflow / outflow passage: BDF2 with adaptive step (§3.2.3, §3.4)
    stationary3d  the stationary cell in the square channel (geometry="square3d")
    projection the camera silhouette of a 3D cell (projection along z)
    model_selection  the axisymmetric model's error against 3D; the cheapest adequate model
    scenes     stationary / inflow / outflow drivers behind :func:`simulate`
    solvers    linear-solver layer (SuperLU, pypardiso, pyamg) and Newton loop
    result     SimulationResult: measures, contours, surface stresses, HDF5
    lutgen     our own Young's-modulus look-up table from stationary runs
"""
from __future__ import annotations

__all__ = ["simulate"]


def simulate(scene, radius_um, emodulus_pa, viscosity_pa_s=None, geometry="axisymmetric", **kwargs):
    """Run a simulation scene; see :func:`rtdc_analysis.sim.scenes.simulate`."""
    from rtdc_analysis.sim.scenes import simulate as _simulate

    return _simulate(
        scene,
        radius_um=radius_um,
        emodulus_pa=emodulus_pa,
        viscosity_pa_s=viscosity_pa_s,
        geometry=geometry,
        **kwargs,
    )
