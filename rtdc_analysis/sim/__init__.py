"""The bundled scikit-fem simulator (seed §3.2–3.4).

SI units inside (m, s, Pa, m³/s); the public entry points take µm, µl/s, Pa and
say so in their argument names. Importing this package is light; scikit-fem and
gmsh are imported by the sub-modules that need them.

Sub-modules (one concept each):
    inputs       what a scene is made of: Cell, Channel, Numerics, Scene (checked inputs)
    scenes       :func:`simulate`: a Scene (or flat keywords) to a result
    stationary   the stationary scene, axisymmetric or square3d (continuation, remeshing)
    passage      the inflow / outflow passage: a stepper (BDF2, adaptive step, ALE mesh)
    coupled      the coupled fluid–cell–mesh system (co-moving or lab frame), exact Jacobian
    newton       the one damped Newton (monotonicity test, factorisation reuse)
    solvers      linear-solver backends (SuperLU, PARDISO, Krylov)
    timestepping BDF2 coefficients, error estimate, inflow ramp
    fluid        power-law Navier–Stokes forms (3.1–3.4); the seed buffer
    solid        neo-Hookean Kelvin–Voigt forms (3.5–3.9)
    assembly     vectorised assembly, fast geometry of moved meshes, the fluid's shape derivative
    tensors      small tensor helpers
    meshtools    quadratic-mesh bookkeeping, ALE mesh motion
    gmshtools    the gmsh session helper
    cellmesh     gmsh meshes of a cell in the equivalent-radius pipe; fluid remeshing
    cellmesh3d   gmsh meshes of a cell in the quarter square duct (3.16–3.17)
    funnel       the axisymmetric ROI of the passage (inlet funnel, channel, outlet)
    flow         developed duct/pipe flow, equivalent radius
    geometry     gmsh geometries of the chip (2D half, 3D quarter, axisymmetric funnel)
    chip         full-chip flow (3D / depth-averaged / axisymmetric), ROI inflow export
    observe      what is measured: camera contour, surface stresses
    projection   the camera silhouette of a 3D cell (projection along z)
    result       SimulationResult: measures, contours, surface stresses, HDF5
    errors       SimulationError / PassageError: a stopped run with its partial result
    model_selection  the axisymmetric model's error against 3D; the cheapest adequate model
    lutgen       our own Young's-modulus look-up table from stationary runs
"""
from __future__ import annotations

__all__ = ["simulate"]


def simulate(scene, radius_um=None, emodulus_pa=None, viscosity_pa_s=None, geometry="axisymmetric", **keywords):
    """Run a simulation scene; see :func:`rtdc_analysis.sim.scenes.simulate`."""
    from rtdc_analysis.sim.scenes import simulate as _simulate

    return _simulate(scene, radius_um, emodulus_pa, viscosity_pa_s, geometry, **keywords)
