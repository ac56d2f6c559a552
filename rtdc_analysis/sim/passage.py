"""The transient passage of a Kelvin–Voigt cell through the channel inlet or outlet (seed §3.2.3, §3.3.2, §3.4).

``"inflow"``: the undeformed sphere at rest at x = −100 µm in the wide inlet
region, carried through the taper into the channel and on to x = 300 µm
(x = 0 at the channel inlet); the inflow is ramped up over the first steps
(§3.2.3). ``"outflow"``: the stationary shape (:mod:`.stationary`, the same
cell mesh) at x = 250 µm with its Kelvin–Voigt state at rest, carried
through the outlet taper into the wide outlet region (§3.4.1); where the
stationary solver stops (large soft cells) the start is the shape an
elastic cell settles into in the channel under this solver
(``outflow_start``; the stationary shape does not depend on η_c).

The geometry (:mod:`.passage_geometry`): ``"axisymmetric"``, the funnel of
:mod:`.funnel` with the channel's equivalent radius; ``"square3d"``, the
quarter of the real chip (square channel, tapers, the 20 µm depth) with the
symmetry planes (3.16)–(3.17), cut to the stretch the cell passes
(:mod:`.duct_domain`). Everything else is one stepper.

What is modelled, and why no more (benchmarks/README.md, "Transient passage"):
the fluid is quasi-static power-law Stokes (at Re ≈ 0.3 its own time scale
ρh²/η ≈ 0.2 µs is far below the steps; ``inertia=True`` adds ρ(∂u/∂t +
(u − w_m)·∇u) with backward Euler on the moving mesh); the cell has no
inertia, its only memory is the Kelvin–Voigt term τṠ_iso of (3.7); it keeps
its Lagrangian mesh over the whole passage (total displacement including the
translation), so its volume is conserved by the mixed u–p form.

Each time step is one Newton solve of the coupled system of :mod:`.coupled`
in the lab frame (fluid, cell and the ALE mesh displacement, exact Jacobian
with the fluid's shape derivative): the fluid on Γ_c moves with the cell
surface, u = a₀w + a₁wⁿ + a₂wⁿ⁻¹ (3.14, BDF2 of :mod:`.timestepping`), and
τṠ_iso = τa₀(S_iso − S*), S* = −(a₁Sⁿ + a₂Sⁿ⁻¹)/a₀, enters the material as its
backward-Euler term with the effective step 1/a₀.

The mesh: the fluid mesh follows the cell from step to step by the harmonic
extension of :class:`~.meshtools.MeshMotion`, with the nodes on the walls
parallel to the flow sliding along them (the channel section travels with
the cell); when the moved mesh degrades below ``remesh_below`` (its smallest
element Jacobian ratio), or a step inverts an element, gmsh meshes the fluid
afresh around the cell (the geometry's ``fresh_fluid``) and the
fluid field is carried over as the Newton start. On one mesh the
factorisation of the last Jacobian is carried from step to step while it
contracts (:func:`~.newton.newton`'s chord).

Adaptive step: the local error of BDF2 on the cell's surface displacement,
split into shape (tolerance ``time_tol``·a) and translation (10× looser); the
step grows by ≤ 2× and is capped so that the cell travels at most
``max_travel_radii``·a per step. A Newton failure or an inverted element cuts
the step (to ``dt_min_s`` at most); the cell reaching the wall stops the run.
A run that stops raises :class:`~.errors.PassageError` with the states up to
the stop in ``partial`` (``complete=False``); ``on_failure="return"`` returns
that partial result instead.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np
import pandas as pd

from rtdc_analysis.sim.coupled import CellSpace, CoupledSystem, FluidOnly, FluidSpace, StepData
from rtdc_analysis.sim.errors import PassageError, SimulationError
from rtdc_analysis.sim.meshtools import MeshMotion
from rtdc_analysis.sim.newton import newton
from rtdc_analysis.sim.timestepping import bdf2_coefficients, bdf2_error_factor, extrapolation_weights, inflow_ramp

__all__ = ["Passage", "simulate_passage"]


@dataclass
class _Accepted:
    t: float
    solid: np.ndarray
    stress_iso: Optional[np.ndarray]
    dt: float  #: the step that led to this state


@dataclass
class _Mesh:
    """One fluid mesh topology with its system and the fluid history on it."""

    fluid: FluidSpace
    system: CoupledSystem
    reference_positions: np.ndarray  #: interface positions the fresh mesh was made for (d, n_if)
    states: list  #: (y, D, positions, ramp) of the accepted states on this mesh, newest last
    sampler: object  #: the surface-stress sampler of Γ_c on this mesh


class Passage:
    """A passage being simulated: state, one step at a time, accept/reject, the partial result.

    ``Passage(scene)`` sets up the domain, the cell and the initial state;
    :meth:`step` advances by one accepted step (retrying smaller steps as
    needed) and returns False when the cell has reached ``x_end_um``;
    :meth:`result` is the :class:`~.result.SimulationResult` so far.
    """

    def __init__(self, scene, *, progress=None):
        from rtdc_analysis.sim.fluid import NavierStokesForms
        from rtdc_analysis.sim.passage_geometry import passage_geometry
        from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

        self.t_wall0 = time.perf_counter()
        self.scene = scene
        n = scene.numerics
        self.numerics = n
        self.geometry = geometry = passage_geometry(scene)
        self.buffer = scene.buffer
        self.forms = NavierStokesForms(scene.buffer, geometry.coordinate, inertia=n.inertia)
        self.inflow = geometry.inflow()
        self.material = NeoHookeanKelvinVoigt(scene.cell.emodulus_pa, scene.cell.bulk_modulus_pa,
                                              scene.cell.viscosity_pa_s, geometry.coordinate)
        self.cell_mesh = geometry.cell_mesh
        self.cell = CellSpace(self.cell_mesh.cell, self.material, interface_nodes=geometry.interface_nodes)
        self.a = float(np.max(np.linalg.norm(self.cell_mesh.cell.doflocs[:, geometry.interface_nodes], axis=0)))
        self.sizes = geometry.sizes
        self.apparent_viscosity = geometry.apparent_viscosity
        self.kv_on = scene.cell.viscosity_pa_s > 0.0
        self.log = (lambda s: print(s, flush=True)) if progress is True else None
        self.callback = progress if callable(progress) else None
        self.x0_um, self.x1_um = scene.x_start_um, scene.x_end_um
        self.parameters = scene.parameters()
        L = geometry.channel_length_um
        self.parameters.update({
            "channel_length_um": L, "element_sizes_um": self.sizes, "inlet_x_um": 0.0, "outlet_x_um": L,
            "n_cell_dofs": int(self.cell.basis.N), "time_scheme": "BDF2 (variable step), Newton per step",
            **geometry.parameters})
        self.rows, self.contours, self.meridians, self.surfaces, self.history = [], [], [], [], []
        self.steps = self.rejected = self.remeshes = 0
        self.chord = None
        self.mesh = None
        self._initial_state()

    # -- set-up ------------------------------------------------------------------------
    def _initial_state(self):
        scene, cell = self.scene, self.cell
        solid0 = cell.translated(self.x0_um * 1e-6)
        velocity0 = 0.0
        if scene.kind == "outflow":
            solid0, velocity0, info = self._outflow_start()
            self.parameters.update(info)
            self.ramp_time = 0.0
        else:
            self.ramp_time = self.numerics.ramp_steps * self.numerics.dt_initial_s
        self.parameters["ramp_time_s"] = self.ramp_time
        S0 = cell.isochoric_stress(solid0) if self.kv_on else None
        self.reference_volume = self.geometry.volume_factor * cell.volume_m3(cell.translated(0.0))
        # virtual history: at rest (inflow) or steady translation at the stationary velocity (outflow)
        dt0 = self.numerics.dt_initial_s
        drift = cell.translated(velocity0)
        self.states = [_Accepted(-2 * dt0, solid0 - 2 * dt0 * drift, S0, dt0),
                       _Accepted(-dt0, solid0 - dt0 * drift, S0, dt0), _Accepted(0.0, solid0, S0, dt0)]
        self.dt = dt0
        # the state at t = 0 (fluid solved with the cell held in its initial motion)
        self.mesh = self._fresh_mesh(solid0)
        fluid = self.mesh.fluid
        v_if = np.zeros(fluid.coupled_f.size)
        v_if[np.isin(fluid.coupled_f, fluid.node_dofs[0])] = velocity0
        start = FluidOnly(fluid, self.forms, interface_velocity=v_if, ramp=1.0)
        y = self._solve_fluid(start)
        z_full = fluid.state(y, v_if, 1.0)
        z_record = z_full if scene.kind == "outflow" else fluid.state(np.zeros_like(y), v_if, 0.0)
        D0 = self.mesh.system.mesh_unknowns(np.zeros_like(fluid.mesh.doflocs))
        self.mesh.states.append((y, D0, fluid.mesh.doflocs.copy(), 1.0))
        self.transfer_ramp = 1.0
        self._record(self.states[-1], self.mesh, fluid.mesh.doflocs, z_record, velocity0,
                     {"dt_s": 0.0, "newton_iterations": 0, "error_estimate": 0.0,
                      "mesh_elements": int(fluid.mesh.t.shape[1])})
        self._z_last = z_full
        self._notify(self.x0_um, 0.0, 0.0)

    def _solve_fluid(self, start: FluidOnly):
        """The fluid alone (a start field): Newtonian Stokes first, then the power law."""
        from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid

        newtonian = NavierStokesForms(PowerLawFluid.newtonian(self.apparent_viscosity, self.buffer.density_kg_m3),
                                      self.geometry.coordinate, inertia=False)
        y = np.zeros(start.fluid.n_y)
        y = newton(FluidOnly(start.fluid, newtonian, interface_velocity=start.v_if, ramp=start.ramp), y,
                   tol=1e-10, max_iter=3, reuse_below=0.0, memory_check=False, label="fluid start").Y
        return newton(start, y, tol=1e-10, max_iter=40, memory_check=False, label="fluid start").Y

    def _fresh_mesh(self, solid_state) -> _Mesh:
        """A gmsh fluid mesh around the cell in ``solid_state`` and its coupled system."""
        cell = self.cell
        mesh, f_if = self.geometry.fresh_fluid(cell, solid_state)
        fluid = FluidSpace(mesh, self.forms, cell, interface_nodes=f_if, frame="lab", inflow=self.inflow)
        motion = MeshMotion(mesh, f_if, sliding_walls=True)
        system = CoupledSystem(fluid, cell, motion, solid_reference=solid_state[cell.free].copy(),
                               mesh_unknowns=self.numerics.exact_mesh_jacobian)
        if self.chord is not None:
            self.chord.free()
            self.chord = None
        return _Mesh(fluid, system, cell.interface_positions(solid_state), [], self.geometry.surface_sampler(fluid))

    def _outflow_start(self):
        if self.scene.outflow_start in ("auto", "stationary"):
            try:
                solid, velocity, info = self._stationary_start()
                info["outflow_start"] = "stationary scene"
                return solid, velocity, info
            except SimulationError as exc:
                if self.scene.outflow_start == "stationary":
                    raise
                error = exc
        else:
            error = None
        solid, velocity, info = self._settled_start()
        info["outflow_start"] = "settled in the channel" + (
            f" (the stationary solver failed: {error.reason})" if error is not None else "")
        return solid, velocity, info

    def _stationary_start(self):
        """The stationary scene's state on the same cell mesh, translated to x₀."""
        from rtdc_analysis.sim.fluid import NavierStokesForms
        from rtdc_analysis.sim.stationary import CHANNEL_MODELS, solve_stationary

        t0 = time.perf_counter()
        flow, model = self.geometry.stationary_flow()
        forms = NavierStokesForms(self.buffer, self.geometry.coordinate, inertia=self.numerics.inertia)
        state = solve_stationary(self.cell_mesh, forms, replace(self.material, viscosity_pa_s=0.0), flow,
                                 CHANNEL_MODELS[model], solver=self.numerics.linear_solver)
        solid = self.cell.translated(self.x0_um * 1e-6, state.solid_state)
        return solid, float(state.velocity_m_s), {
            "stationary_velocity_m_s": float(state.velocity_m_s),
            "stationary_newton_iterations": int(state.newton_iterations),
            "stationary_wall_time_s": time.perf_counter() - t0}

    def _settled_start(self):
        """An elastic cell released at rest at 0.3 L and carried 60 µm: the stationary shape of this solver."""
        t0 = time.perf_counter()
        x_s = 0.3 * self.geometry.channel_length_um
        settle = replace(self.scene, kind="inflow", cell=replace(self.scene.cell, viscosity_pa_s=0.0),
                         x_start_um=x_s, x_end_um=x_s + _SETTLE_DISTANCE_UM)
        run = Passage(settle)
        while run.step():
            pass
        D = np.asarray([r["deform"] for r in run._tail_measures()])
        change = float(np.ptp(D) / max(np.mean(D), 1e-12))
        if change > _SETTLE_TOLERANCE:
            raise SimulationError(f"the elastic cell released in the channel was not stationary after "
                                  f"{_SETTLE_DISTANCE_UM:g} µm (D varies by {change:.2%} over the last steps)",
                                  "settling did not become stationary")
        solid = self.cell.translated((self.x0_um - run.rows[-1]["x_um"]) * 1e-6, run.states[-1].solid)
        v = float(run.rows[-1]["velocity_m_s"])
        run.free()
        return solid, v, {"stationary_velocity_m_s": v, "settling_wall_time_s": time.perf_counter() - t0,
                          "settling_deform_change": change}

    def _tail_measures(self):
        from rtdc_analysis.contour import measure

        return measure(self.contours[-6:], pixel_size_um=1.0).to_dict("records")

    # -- recording ---------------------------------------------------------------------
    def _record(self, state: _Accepted, mesh: _Mesh, positions, z, velocity_m_s: float, info: dict):
        from rtdc_analysis.sim.observe import surface_summary, surface_turn_max_deg

        cell, geometry = self.cell, self.geometry
        cx = cell.centroid_x_m(state.solid)
        contour, outline = geometry.observe(cell, state.solid, cx)
        surf = mesh.sampler(positions, z, cx)
        vol = geometry.volume_factor * cell.volume_m3(state.solid)
        surface_um = cell.interface_positions(state.solid) * 1e6
        self.rows.append({"time_s": state.t, "x_um": cx * 1e6, "velocity_m_s": velocity_m_s,
                          "volume_um3": vol * 1e18, "volume_change": vol / self.reference_volume - 1.0,
                          "wall_gap_um": geometry.wall_gap_um(surface_um),
                          "local_radius_um": geometry.local_size_um(cx * 1e6), **geometry.extents_um(surface_um),
                          "surface_turn_max_deg": surface_turn_max_deg(outline),
                          **surface_summary(surf), **info})
        self.contours.append(contour)
        self.meridians.append(outline)
        self.surfaces.append(surf)

    def _notify(self, x_um, t_s, dt_s):
        if self.callback:
            self.callback({"x_um": x_um, "x_start_um": self.x0_um, "x_end_um": self.x1_um, "t_s": t_s,
                           "dt_s": dt_s, "steps": self.steps})

    def result(self, *, complete: bool = True, failure=None):
        """The :class:`~.result.SimulationResult` of the states so far."""
        from rtdc_analysis.contour import measure
        from rtdc_analysis.sim.result import SimulationResult

        params = dict(self.parameters)
        params.update({"complete": bool(complete), "stored_states": len(self.rows), "steps": self.steps,
                       "rejected_steps": self.rejected, "remeshes": self.remeshes,
                       "newton_iterations": int(sum(r["newton_iterations"] for r in self.rows)),
                       "wall_time_s": time.perf_counter() - self.t_wall0,
                       "reference_volume_um3": self.reference_volume * 1e18})
        if self.rows:
            from rtdc_analysis.sim.observe import RESOLVED_TURN_DEG

            turn = max(r["surface_turn_max_deg"] for r in self.rows)
            params.update({"surface_turn_max_deg": turn, "surface_resolved": bool(turn <= RESOLVED_TURN_DEG)})
        if failure is not None:
            params["failure_reason"], params["failure_message"] = failure
        table = pd.DataFrame(self.rows)
        if self.contours:
            shape = measure(self.contours, pixel_size_um=1.0).reset_index(drop=True)
            table = pd.concat([table.reset_index(drop=True), shape], axis=1)
        return SimulationResult(self.scene.kind, params, table, list(self.contours), list(self.meridians),
                                list(self.surfaces), list(self.history))

    def fail(self, reason: str, message: str, residual_history=()):
        partial = self.result(complete=False, failure=(reason, message))
        if self.log:
            self.log(f"[{self.scene.kind}] stopped: {message} [{reason}]")
        self.free()
        raise PassageError(message, reason, self.history, residual_history, partial=partial)

    def free(self):
        if self.chord is not None:
            self.chord.free()
            self.chord = None

    # -- stepping ----------------------------------------------------------------------
    def _start_on(self, mesh: _Mesh, solid_pred, ramp_new):
        """Newton start (y, D) on ``mesh`` for the predicted cell state."""
        system, fluid = mesh.system, mesh.fluid
        motion = system.motion
        pos_pred = self.cell.interface_positions(solid_pred)
        disp = None
        D = []
        if system.has_mesh_unknowns:
            disp = motion.extend(pos_pred - mesh.reference_positions)
            D = system.mesh_unknowns(disp)
        if mesh.states:
            ys = [s[0] for s in mesh.states[-3:]]
            ramp_last = mesh.states[-1][3]
            if ramp_last != ramp_new:  # the inflow ramp: the last field scaled to the new inflow
                y = self._scaled(mesh.fluid, ys[-1], ramp_new / ramp_last if ramp_last > 0 else 1.0)
            elif len(ys) == 3 and all(s[3] == ramp_new for s in mesh.states[-3:]):
                w = extrapolation_weights(self.dt, self.states[-1].dt, self.states[-2].dt)
                y = w[0] * ys[-1] + w[1] * ys[-2] + w[2] * ys[-3]
            else:
                y = ys[-1].copy()
            return y, D, disp
        # a fresh mesh: the old field shifted with the cell, scaled to the new inflow ramp
        old = self._previous_mesh
        transfer = self.geometry.transfer(old.fluid, old.states[-1][2], self._z_last)
        back = motion.extend(pos_pred - self.cell.interface_positions(self.states[-1].solid))
        X = fluid.mesh.doflocs
        scale = ramp_new / self.transfer_ramp if self.transfer_ramp > 0 else 1.0
        guess = np.zeros(fluid.N)
        guess[fluid.node_dofs] = scale * transfer.velocity(X - back)
        nv = fluid.mesh.nvertices
        guess[fluid.pressure_vertex_dofs] = scale**self.buffer.flow_index * transfer.pressure(X[:, :nv] - back[:, :nv])
        self._transfer_back = (transfer, back)
        return guess[fluid.free], D, disp

    def _scaled(self, fluid: FluidSpace, y, ratio: float):
        """A power-law flow scaled to ``ratio`` × its flow rate: velocities ∝ ratio, pressures ∝ ratioⁿ."""
        z = np.zeros(fluid.N)
        z[fluid.free] = y
        z[fluid.iu] *= ratio
        z[fluid.ip] *= ratio**self.buffer.flow_index
        return z[fluid.free]

    def _inertia_terms(self, mesh: _Mesh, dt):
        """The fluid's time-derivative data for ``inertia=True`` (backward Euler on the moving mesh)."""
        fluid = mesh.fluid
        pos = np.empty(fluid.N, dtype=np.int64)
        pos[fluid.iu] = np.arange(fluid.iu.size)
        if mesh.states:
            prev_positions = mesh.states[-1][2]
            u_prev = np.zeros(fluid.iu.size)
            u_prev[pos[fluid.node_dofs]] = fluid.node_velocity(self._z_last)
        else:
            transfer, back = self._transfer_back
            prev_positions = fluid.mesh.doflocs - back
            u_prev = np.zeros(fluid.iu.size)
            u_prev[pos[fluid.node_dofs]] = transfer.velocity(prev_positions)

        def terms(positions):
            wm = np.zeros(fluid.iu.size)
            wm[pos[fluid.node_dofs]] = (positions - prev_positions) / dt
            return {"u_previous": u_prev, "dt_s": dt, "frame_velocity": wm}

        return terms

    def step(self) -> bool:
        """Advance by one accepted step; False once the cell has reached ``x_end_um``."""
        n = self.numerics
        a = self.a
        if self.rows[-1]["x_um"] >= self.x1_um:
            return False
        while True:
            if self.steps >= n.max_steps:
                self.fail("too many steps", f"{n.max_steps} steps did not bring the cell to x = {self.x1_um} µm")
            s_n, s_p, s_pp = self.states[-1], self.states[-2], self.states[-3]
            v_est = abs(self.rows[-1]["velocity_m_s"])
            dt = self.dt
            if v_est > 0:
                dt = min(dt, n.max_travel_radii * a / v_est)
            dt = min(dt, n.dt_max_s)
            self.dt = dt
            a0, a1, a2 = bdf2_coefficients(dt, s_n.dt)
            cw = extrapolation_weights(dt, s_n.dt, s_p.dt)
            solid_pred = cw[0] * s_n.solid + cw[1] * s_p.solid + cw[2] * s_pp.solid
            t_new = s_n.t + dt
            kv = None
            if self.kv_on:
                kv = {"stress_iso_previous": -(a1 * s_n.stress_iso + a2 * s_p.stress_iso) / a0, "dt_s": 1.0 / a0}
            ramp_new = float(inflow_ramp(t_new, self.ramp_time))
            step_info = {"t_s": t_new, "dt_s": dt}
            t_step0 = time.perf_counter()
            if_pred = self.cell.interface_positions(solid_pred)
            gap = self.geometry.wall_gap_um(if_pred * 1e6)
            if gap < n.min_wall_gap_fraction * self.geometry.local_size_um(if_pred[0].mean() * 1e6):
                self.fail("cell touches wall", f"the predicted cell surface comes within {gap:.3f} µm of the wall")
            try:
                out, mesh = self._solve_step(solid_pred, a0, a1 * s_n.solid + a2 * s_p.solid, ramp_new, kv, dt)
            except SimulationError as exc:
                self.history.append({"accepted": False, "reason": exc.reason, "message": str(exc), **step_info,
                                     "residual_history": exc.residual_history})
                self.dt *= 0.5
                self.rejected += 1
                if self.dt < n.dt_min_s:
                    self.fail("time step too small",
                              f"the step fell below {n.dt_min_s:g} s at t = {s_n.t:.4g} s, x = "
                              f"{self.rows[-1]['x_um']:.2f} µm after: {exc}", exc.residual_history)
                continue
            t_step = time.perf_counter() - t_step0
            solid = out.state["x"]
            # local error estimate (shape and translation of the surface)
            nodes = self.cell.interface_nodes
            diff = bdf2_error_factor(dt, s_n.dt, s_p.dt) * (solid - solid_pred)[self.cell.node_dofs[:, nodes]]
            trans = float(np.mean(diff[0]))
            shape = diff.copy()
            shape[0] -= trans
            err = max(float(np.max(np.abs(shape))) / (n.time_tol * a), abs(trans) / (10.0 * n.time_tol * a))
            entry = {"accepted": err <= 1.0, "error_estimate": err, "newton_iterations": out.iterations,
                     "jacobians": out.jacobians, "mesh_elements": int(mesh.fluid.mesh.t.shape[1]),
                     "step_wall_s": t_step, **step_info}
            self.history.append(entry)
            factor = min(2.0, max(0.2, 0.9 * (1.0 / max(err, 1e-12)) ** (1.0 / 3.0)))
            if err > 1.0:
                self.rejected += 1
                self.dt *= min(factor, 0.7)
                if self.dt < n.dt_min_s:
                    self.fail("time step too small", f"the error estimate needs a step below {n.dt_min_s:g} s")
                continue
            self._accept(out, mesh, t_new, dt, a0, a1, a2, err, t_step)
            self.dt *= factor
            return self.rows[-1]["x_um"] < self.x1_um

    def _solve_step(self, solid_pred, a0, history, ramp_new, kv, dt):
        """Newton for the step on the current mesh, on a fresh one if the moved mesh inverts."""
        n = self.numerics
        for attempt in range(2):
            mesh = self.mesh
            y0, D0, _ = self._start_on(mesh, solid_pred, ramp_new)
            system = mesh.system
            Y0 = system.join(y0, solid_pred[self.cell.free], [], D0)
            system.step = StepData(a0=a0, history=history, ramp=ramp_new, kelvin_voigt=kv,
                                   inertia=self._inertia_terms(mesh, dt) if n.inertia else None,
                                   frame_rate_s=1.0 / dt if n.inertia else 0.0)
            try:
                out = newton(system, Y0, tol=n.newton_tol, max_iter=n.newton_max_iter, solver=n.linear_solver,
                             chord=self.chord, keep_chord=True, memory_check=False, label=f"t={self.states[-1].t:.3e}")
                self.chord = out.chord
                return out, mesh
            except SimulationError as exc:
                self.chord = None  # newton freed it
                if attempt == 0 and mesh.states and exc.reason in ("inverted fluid element", "Newton diverged"):
                    self._remesh()
                    continue
                raise

    def _remesh(self):
        self._previous_mesh = self.mesh
        self.mesh = self._fresh_mesh(self.states[-1].solid)
        self.remeshes += 1

    def _accept(self, out, mesh: _Mesh, t_new, dt, a0, a1, a2, err, t_step):
        cell = self.cell
        system = mesh.system
        solid = out.state["x"]
        self.steps += 1
        S_new = cell.isochoric_stress(solid) if self.kv_on else None
        new = _Accepted(t_new, solid, S_new, dt)
        s_p = self.states[-2]
        x_new = cell.centroid_x_m(solid)
        velocity = a0 * x_new + a1 * self.rows[-1]["x_um"] * 1e-6 + a2 * cell.centroid_x_m(s_p.solid)
        self.states = [self.states[-2], self.states[-1], new]
        y, _, _, D = system.split(out.Y)
        mesh.states = (mesh.states + [(y.copy(), [d.copy() for d in D], out.state["positions"].copy(),
                                       system.step.ramp)])[-3:]
        self._z_last = out.state["z"]
        self.transfer_ramp = system.step.ramp
        info = {"dt_s": dt, "newton_iterations": out.iterations, "error_estimate": err,
                "mesh_elements": int(mesh.fluid.mesh.t.shape[1])}
        self._record(new, mesh, out.state["positions"], out.state["z"], velocity, info)
        x_um = x_new * 1e6
        if self.log:
            from rtdc_analysis.contour import measure

            d_now = float(measure([self.contours[-1]], pixel_size_um=1.0)["deform"].iloc[0])
            self.log(f"[{self.scene.kind}] t = {t_new * 1e3:.4f} ms, x = {x_um:8.2f} µm, dt = {dt * 1e6:.2f} µs, "
                     f"D = {d_now:.5f}, Newton {out.iterations} ({out.jacobians} Jacobians), err {err:.2f}, "
                     f"{t_step:.2f} s")
        self._notify(x_um, t_new, dt)
        row = self.rows[-1]
        if row["wall_gap_um"] < self.numerics.min_wall_gap_fraction * row["local_radius_um"]:
            self.fail("cell touches wall", f"the cell surface comes within {row['wall_gap_um']:.3f} µm of the wall "
                                           f"at x = {x_um:.2f} µm")
        quality = float(np.min(out.state["geometry"]["det"] / system.reference_det))
        if (quality < self.numerics.remesh_below or self.numerics.remesh_below >= 1.0) and x_um < self.x1_um:
            self._remesh()


#: travel [µm] of the elastic cell released in the channel for the outflow's settled start: it
#: follows the flow within η_f/μ ≈ 20 µs (≈ 4 µm); D is checked to be stationary at the end
_SETTLE_DISTANCE_UM = 60.0
#: largest relative spread of D over the last five settling steps: large soft cells (r = 7 µm, E = 1 kPa,
#: D ≈ 0.052) still creep by ~0.4 % per 30 µm after 60 µm, so their outflow starts from a shape within 1 %
_SETTLE_TOLERANCE = 1e-2


def simulate_passage(scene, *, on_failure: str = "raise", progress=None):
    """Simulate the passage ``scene`` (:class:`~.inputs.Scene` of kind "inflow" or "outflow").

    ``on_failure``: ``"raise"`` (:class:`~.errors.PassageError` with
    ``.partial``) or ``"return"`` (the partial result, ``complete=False``).
    ``progress``: ``True`` (one line per accepted step) or a callable of
    {x_um, x_start_um, x_end_um, t_s, dt_s, steps}.
    """
    if on_failure not in ("raise", "return"):
        raise ValueError(f"on_failure must be 'raise' or 'return', got {on_failure!r}")
    try:
        run = Passage(scene, progress=progress)
        while run.step():
            pass
    except PassageError as exc:
        if on_failure == "return" and exc.partial is not None:
            return exc.partial
        raise
    run.free()
    return run.result()
