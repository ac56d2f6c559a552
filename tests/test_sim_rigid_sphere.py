"""Force-free rigid sphere on the axis of a tube: the co-moving fluid solver alone.

References (independent of our code): Haberman & Sayre's series for the
sphere velocity in Poiseuille flow, U/U_max = (1 − ⅔λ² − 0.20217λ⁵)/(1 − 0.75857λ⁵),
accurate for λ = a/R ≲ 0.3, and the converged axisymmetric Taylor–Hood values of
reference.md (0.97340 at λ = 0.2, 0.94047 at λ = 0.3).
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("skfem")
pytest.importorskip("gmsh")


def haberman_sayre(lam):
    return (1 - 2 / 3 * lam**2 - 0.20217 * lam**5) / (1 - 0.75857 * lam**5)


class _Forces:
    """The consistent nodal forces of the fluid on the sphere (the residual rows of Γ_c)."""

    def __init__(self, fluid, Rf):
        self.fluid, self.Rf = fluid, Rf

    def interface_forces(self, Rf):
        return -Rf[self.fluid.node_dofs[:, self.fluid.interface_nodes]]


def rigid_sphere_velocity_ratio(lam, level=1, n=1.0):
    from rtdc_analysis.sim.cellmesh import build_cell_channel_mesh
    from rtdc_analysis.sim.coupled import CellSpace, FluidOnly, FluidSpace
    from rtdc_analysis.sim.flow import power_law_pipe_profile
    from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid
    from rtdc_analysis.sim.newton import newton
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

    R_um = 10.0
    mesh = build_cell_channel_mesh(lam * R_um, R_um, level=level)
    fluid = PowerLawFluid.newtonian(1e-3) if n == 1.0 else PowerLawFluid(0.4057, n)
    forms = NavierStokesForms(fluid, "axisymmetric", inertia=False)
    profile, u_mean, u_max = power_law_pipe_profile(3e-11, R_um * 1e-6, n)
    cell = CellSpace(mesh.cell, NeoHookeanKelvinVoigt(1e3), interface_nodes=mesh.cell_interface_nodes)
    space = FluidSpace(mesh.fluid, forms, cell, interface_nodes=mesh.fluid_interface_nodes, frame="co-moving",
                       profile=profile)
    newtonian = NavierStokesForms(PowerLawFluid.newtonian(6e-3), "axisymmetric", inertia=False)
    y0 = newton(FluidOnly(space, newtonian), space.initial_guess(u_mean, profile), tol=1e-9, max_iter=3).Y
    out = newton(FluidOnly(space, forms), y0, tol=1e-9, max_iter=30)
    return out.Y[-1] / u_max, _Forces(space, out.state["Rf"]), out.state["Rf"]


def test_rigid_sphere_haberman_sayre_lambda_02():
    ratio, co, R = rigid_sphere_velocity_ratio(0.2)
    assert ratio == pytest.approx(haberman_sayre(0.2), rel=1e-3)
    assert ratio == pytest.approx(0.97340, rel=2e-4)
    # force-free: the consistent axial force on the sphere vanishes, the drag does not
    forces = co.interface_forces(R)
    assert abs(forces[0].sum()) < 1e-10 * np.abs(forces[0]).sum()


def test_rigid_sphere_lambda_03_converged_reference():
    ratio, _, _ = rigid_sphere_velocity_ratio(0.3)
    assert ratio == pytest.approx(0.94047, rel=5e-4)
    assert ratio == pytest.approx(haberman_sayre(0.3), rel=2e-3)


def test_power_law_sphere_is_slower_relative_to_the_flatter_profile():
    # shear thinning flattens the profile: the sphere's speed relative to the centre velocity rises
    newtonian, _, _ = rigid_sphere_velocity_ratio(0.3, level=0)
    thinning, _, _ = rigid_sphere_velocity_ratio(0.3, level=0, n=0.6039)
    assert thinning > newtonian
