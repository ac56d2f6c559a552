"""The coupled fluid–cell–mesh system of every scene (seed §3.2.3–3.2.4, (3.1)–(3.17)).

One system, two frames:

``frame="co-moving"`` (the stationary scene): the fluid is seen from the
cell, which is at rest there (a solid does not tank-tread), so u = 0 on Γ_c
(3.14 with ∂ₜw = 0); the wall moves at −U and in- and outflow carry the
developed channel profile minus U. The cell velocity U is an unknown, closed
by zero net axial force on the cell (the sum of the axial fluid residuals at
the interface nodes — the consistent reaction force, exact for the discrete
solution); the cell's axial rigid translation is removed by ∫ w_x dV = 0
with a Lagrange multiplier.

``frame="lab"`` (the passage): the channel is at rest and the cell moves
through it; the fluid velocity on Γ_c is the velocity of the cell surface,
a₀w + h (3.14, a₀ and the history h from the time-stepping formula), the
inlet carries the inflow profile (scaled by the ramp), the outlet is
traction free in x (3.13) with the other components zero.

In both, the fluid's residuals at the interface nodes are added to the
cell's (3.15: the consistent nodal forces), u·n = 0 and w·n = 0 on the axis
or the symmetry planes (3.16)–(3.17), and the fluid mesh follows the cell by
the Jacobian-stiffened harmonic extension of :class:`~.meshtools.MeshMotion`,
whose displacement D is part of the unknowns. Newton on all unknowns at once
(:func:`rtdc_analysis.sim.newton.newton`) with the exact Jacobian, including
the fluid's shape derivative (:func:`rtdc_analysis.sim.assembly.shape_derivative`).

Unknowns, in this order: the fluid's free velocity and pressure DOFs, U
(co-moving), the cell's free DOFs, the translation multiplier (co-moving), and
per component k the free mesh displacements D_k.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Optional

import numpy as np
import scipy.sparse as sp

from rtdc_analysis.sim import assembly
from rtdc_analysis.sim.meshtools import boundary_nodes, dim, node_dofs, p2_p1, slip_boundaries, worst_element_location
from rtdc_analysis.sim.solid import InvertedElementError
from rtdc_analysis.sim.tensors import det3

__all__ = ["CellSpace", "FluidSpace", "CoupledSystem", "FluidOnly", "FRAMES"]

FRAMES = ("co-moving", "lab")


class CellSpace:
    """The cell's mesh, material and DOF bookkeeping (mixed P2ᵈ × P1 of :mod:`.solid`).

    The state is the displacement w from the undeformed mesh (in the lab
    frame including the translation: the cell's position is X + w) and the
    solid pressure. ``interface_nodes``: the cell-mesh P2 nodes on Γ_c, in the
    order the fluid mesh's interface nodes match. ``translation``: add the
    constraint ∫ w_x dV = 0 (co-moving frame).
    """

    def __init__(self, mesh, material, *, interface_nodes, translation: bool = False, intorder: int = 4):
        from skfem import Basis, ElementVector, LinearForm, asm

        P2, P1 = p2_p1(mesh)
        self.mesh = mesh
        self.dim = dim(mesh)
        self.material = material
        self.basis = Basis(mesh, ElementVector(P2()) * P1(), intorder=intorder)
        iu, ip = self.basis.split_indices()
        self.iu, self.ip = iu, ip
        self.node_dofs = iu[node_dofs(assembly.split_bases(self.basis)[0])]
        slips = [self.node_dofs[c, boundary_nodes(mesh, name)] for name, c in slip_boundaries(mesh).items()]
        self.fixed = np.unique(np.concatenate(slips)) if slips else np.zeros(0, dtype=np.int64)
        self.free = np.setdiff1d(np.arange(self.basis.N), self.fixed)
        self.interface_nodes = np.asarray(interface_nodes)
        free_u = np.isin(self.free, iu)
        self.blocks = [np.flatnonzero(free_u), np.flatnonzero(~free_u)]
        self.axisymmetric = material.geometry == "axisymmetric"
        self.translation_vector = None
        if translation:
            axi = self.axisymmetric

            @LinearForm
            def axial(v, q, w):
                return v[0] * (2.0 * np.pi * w.x[1] if axi else 1.0)

            # ∫ φ_x dV: the constraint row and the direction of the balancing body force
            self.translation_vector = asm(axial, self.basis)

    def with_material(self, material) -> "CellSpace":
        self.material = material
        return self

    def full_state(self, xs: np.ndarray) -> np.ndarray:
        x = np.zeros(self.basis.N)
        x[self.free] = xs
        return x

    def scaled_translation(self, K) -> np.ndarray:
        """The constraint vector on the free DOFs, scaled to the size of the stiffness entries."""
        c = self.translation_vector[self.free]
        k = float(np.abs(K.diagonal()[self.iu]).mean())
        return c * (k / float(np.abs(c).max()))

    def node_displacement(self, x: np.ndarray) -> np.ndarray:
        return x[self.node_dofs]

    def interface_positions(self, x: np.ndarray) -> np.ndarray:
        """(d, n_if) deformed positions [m] of the interface nodes."""
        nodes = self.interface_nodes
        return self.mesh.doflocs[:, nodes] + x[self.node_dofs[:, nodes]]

    def translated(self, x_m: float, x: Optional[np.ndarray] = None) -> np.ndarray:
        """The state ``x`` (default undeformed) moved along the axis by ``x_m`` [m]."""
        out = np.zeros(self.basis.N) if x is None else np.array(x, dtype=float)
        out[self.node_dofs[0]] += x_m
        return out

    def volume_m3(self, x: np.ndarray) -> float:
        """∫ J dV₀ [m³] of the meshed cell (the quarter in 3D)."""
        return self.material.deformed_volume_m3(self.basis, x)

    def centroid_x_m(self, x: np.ndarray) -> float:
        """Axial volume centroid of the deformed cell [m]."""
        F, _, X = self.material.kinematics(self.basis, x)
        J = det3(F)
        w = assembly.interpolate(self.basis, np.asarray(x, dtype=float))[0]
        xq = X[0] + np.asarray(w)[0]
        wt = (2 * np.pi * X[1] if self.axisymmetric else 1.0) * J * assembly.assembly_data(self.basis)["dx"]
        return float(np.sum(xq * wt) / np.sum(wt))

    def isochoric_stress(self, x: np.ndarray) -> np.ndarray:
        F, _, _ = self.material.kinematics(self.basis, x)
        return self.material.isochoric_stress(F)


class FluidSpace:
    """Taylor–Hood P2/P1 on one fluid mesh topology, with the Dirichlet data of a frame.

    ``mesh``: the reference fluid mesh [m] (boundaries inlet, outlet, wall,
    interface and axis or symmetry_y/symmetry_z); ``interface_nodes``: its P2
    nodes on Γ_c matching ``cell.interface_nodes``; ``profile``: the
    developed lab-frame axial velocity [m/s] as a function of the transverse
    coordinates (X[1] or (X[1], X[2])) — the in- and outflow of the
    co-moving frame; ``inflow``: the lab-frame inlet velocity, a function of
    the points (d, n) -> (d, n) [m/s] (lab frame).

    The fluid state is z = E·y + U·ψ + g·ramp + Q·(a₀ x_cell + h): free
    values y, the frame velocity U (co-moving), the Dirichlet data g and the
    interface velocities from the cell state.
    """

    def __init__(self, mesh, forms, cell: CellSpace, *, interface_nodes, frame: str,
                 profile: Optional[Callable] = None, inflow: Optional[Callable] = None, intorder: int = 4):
        from rtdc_analysis.sim.fluid import taylor_hood_basis

        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
        self.mesh = mesh
        self.forms = forms
        self.frame = frame
        self.dim = d = dim(mesh)
        if (d == 2) != (forms.geometry == "axisymmetric"):
            raise ValueError(f"a {d}D fluid mesh needs {'axisymmetric' if d == 2 else 'cartesian'} forms, "
                             f"got {forms.geometry!r}")
        self.intorder = intorder
        self.basis = taylor_hood_basis(mesh, intorder=intorder)
        self.space = assembly.MixedSpace(self.basis)
        self.N = self.basis.N
        self.iu, self.ip = self.basis.split_indices()
        ub, pb = assembly.split_bases(self.basis)
        self.velocity_element, self.pressure_element = self.basis.elem.elems
        nd = self.iu[node_dofs(ub)]
        self.node_dofs = nd
        self.pressure_vertex_dofs = self.ip[pb.nodal_dofs[0]]
        self.interface_nodes = f_if = np.asarray(interface_nodes)
        X = mesh.doflocs
        inlet, outlet, wall = (boundary_nodes(mesh, b) for b in ("inlet", "outlet", "wall"))
        slip = np.unique(np.concatenate([nd[c, boundary_nodes(mesh, name)]
                                         for name, c in slip_boundaries(mesh).items()]))
        # the interface velocities: a₀w + h from the cell (both components, but the slip ones)
        c_if = cell.interface_nodes
        f_dofs = nd[:, f_if].ravel()
        s_dofs = cell.node_dofs[:, c_if].ravel()
        keep = ~np.isin(f_dofs, slip)
        self.coupled_f, self.coupled_s = f_dofs[keep], s_dofs[keep]
        g = np.zeros(self.N)
        psi = np.zeros(self.N)
        if frame == "co-moving":
            outer = np.setdiff1d(np.union1d(np.union1d(inlet, outlet), wall), f_if)
            dirichlet = np.union1d(nd[:, outer].ravel(), slip)
            g[nd[0, np.setdiff1d(np.union1d(inlet, outlet), f_if)]] = self._profile_at(
                profile, X[:, np.setdiff1d(np.union1d(inlet, outlet), f_if)])
            psi[nd[0, outer]] = -1.0
            # the pressure level: zero at the wall above the cell centre (any point would do)
            target = np.zeros(d)
            target[1] = float(X[1].max())
            vert = X[:, : mesh.nvertices]
            pin = int(pb.nodal_dofs[0][np.argmin(np.sum((vert - target[:, None]) ** 2, axis=0))])
            dirichlet = np.union1d(dirichlet, [self.ip[pin]])
        else:
            inflow_nodes = np.setdiff1d(inlet, wall)
            dirichlet = np.unique(np.concatenate([nd[:, wall].ravel(), nd[:, inflow_nodes].ravel(), slip,
                                                  nd[1:, outlet].ravel()]))
            g[nd[:, inflow_nodes]] = np.asarray(inflow(X[:, inflow_nodes]), dtype=float)
            g[nd[:, wall].ravel()] = 0.0
        dirichlet = np.setdiff1d(dirichlet, self.coupled_f)
        self.g = g
        self.psi = psi
        self.free = np.setdiff1d(np.arange(self.N), np.union1d(dirichlet, self.coupled_f))
        nf = self.free.size
        self.E = sp.csr_matrix((np.ones(nf), (self.free, np.arange(nf))), shape=(self.N, nf))
        self.n_y = nf + (1 if frame == "co-moving" else 0)
        if frame == "co-moving":
            c = np.zeros(self.N)
            c[nd[0, f_if]] = 1.0
            self.force_selector = c
            self.T = sp.hstack([self.E, sp.csr_matrix(psi[:, None])]).tocsr()
            self.rows = sp.vstack([self.E.T, sp.csr_matrix(c[None, :])]).tocsr()
        else:
            self.T = self.E
            self.rows = self.E.T.tocsr()
        free_u = np.isin(self.free, self.iu)
        self.blocks = [np.flatnonzero(free_u), np.flatnonzero(~free_u)]
        if frame == "co-moving":
            self.blocks.append(np.array([nf]))

    def _profile_at(self, profile, X):
        return np.asarray(profile(X[1]) if self.dim == 2 else profile(X[1], X[2]), dtype=float)

    def state(self, y: np.ndarray, interface_velocity: np.ndarray, ramp: float = 1.0) -> np.ndarray:
        """The full fluid DOF vector from the reduced unknowns y and the interface velocities."""
        z = self.T @ y + self.g * ramp
        z[self.coupled_f] = interface_velocity
        return z

    def reduced(self, z: np.ndarray, U: Optional[float] = None) -> np.ndarray:
        """The reduced unknowns of a full state (and the frame velocity U, co-moving)."""
        y = z[self.free]
        return np.append(y, U) if self.frame == "co-moving" else y

    def initial_guess(self, u_mean_m_s: float, profile: Callable) -> np.ndarray:
        """Developed flow seen from a cell moving at U = 1.2·u_mean (co-moving)."""
        U0 = 1.2 * u_mean_m_s
        z = np.zeros(self.N)
        z[self.node_dofs[0]] = self._profile_at(profile, self.mesh.doflocs) - U0
        return np.append(z[self.free], U0)

    def node_velocity(self, z):
        return z[self.node_dofs]

    def vertex_pressure(self, z):
        return z[self.pressure_vertex_dofs]


@dataclass
class StepData:
    """What a lab-frame evaluation needs besides the unknowns: the time-stepping coefficients."""

    a0: float = 0.0  #: interface velocity a₀·w + h [1/s]
    history: Optional[np.ndarray] = None  #: h as a cell DOF vector [m/s]
    ramp: float = 1.0  #: inflow scale
    kelvin_voigt: Optional[dict] = None  #: stress_iso_previous, dt_s for the material
    inertia: Optional[Callable] = None  #: positions -> keywords of the fluid forms (u_previous, dt_s, frame)
    frame_rate_s: float = 0.0  #: ∂(mesh velocity)/∂(node position) with inertia


def _by_component(space, block: np.ndarray) -> tuple:
    """The positions ``block`` (into ``space.free``) of a vector field, split by component."""
    component = np.full(space.basis.N, -1)
    for k in range(space.dim):
        component[space.node_dofs[k]] = k
    of_block = component[space.free[block]]
    return tuple(block[of_block == k] for k in range(space.dim))


class CoupledSystem:
    """Residual and Jacobian of the coupled fluid, cell and mesh-motion equations.

    ``mesh_unknowns=True``: the mesh displacement D is part of the unknowns and
    the Jacobian is exact (the shape derivative on every element).
    ``mesh_unknowns=False``: the mesh follows the cell — D is the harmonic
    extension of the interface displacement at every evaluation — and the
    Jacobian keeps the shape derivative of the elements on Γ_c (the interior
    mesh motion is left out of it: measured on passage steps, Newton then
    contracts as fast as with the exact Jacobian, on a system half the size).
    """

    def __init__(self, fluid: FluidSpace, cell: CellSpace, motion, *, solid_reference: Optional[np.ndarray] = None,
                 mesh_unknowns: bool = True):
        self.fluid, self.cell, self.motion = fluid, cell, motion
        self.has_mesh_unknowns = bool(mesh_unknowns)
        self.mesh0 = fluid.mesh
        self.dim = d = fluid.dim
        self.co_moving = fluid.frame == "co-moving"
        self.n_nodes = n = fluid.mesh.doflocs.shape[1]
        self.n_y = fluid.n_y
        self.n_s = cell.free.size
        self.n_lam = 1 if (self.co_moving and cell.translation_vector is not None) else 0
        self.n_D = [f.size for f in motion.free] if mesh_unknowns else []
        self.offsets = np.cumsum([0, self.n_y, self.n_s, self.n_lam] + self.n_D)
        self.size = int(self.offsets[-1])
        s_pos = -np.ones(cell.basis.N, dtype=np.int64)
        s_pos[cell.free] = np.arange(self.n_s)
        f_if = fluid.interface_nodes
        sol_if = s_pos[cell.node_dofs[:, cell.interface_nodes]]  # (d, n_if), -1 where fixed
        keep = sol_if >= 0
        comp = np.broadcast_to(np.arange(d)[:, None], sol_if.shape)
        # C_Γ: cell free DOFs -> mesh node coordinates (k·n + node)
        self.C_gamma = sp.csr_matrix((np.ones(keep.sum()), ((comp * n + f_if[None, :])[keep], sol_if[keep])),
                                     shape=(d * n, self.n_s))
        rows = np.concatenate([k * n + motion.free[k] for k in range(d)])
        self.C_mesh = sp.csr_matrix((np.ones(rows.size), (rows, np.arange(rows.size))), shape=(d * n, rows.size))
        # P: fluid residual rows of the coupled interface DOFs -> cell free rows (3.15)
        cols = s_pos[fluid.coupled_s]
        ok = cols >= 0
        self.P = sp.csr_matrix((np.ones(ok.sum()), (cols[ok], fluid.coupled_f[ok])), shape=(self.n_s, fluid.N))
        # Q: cell free DOF -> coupled fluid DOF (the interface velocity a₀w)
        self.Q = self.P.T.tocsr()
        self.Q_full = sp.csr_matrix((np.ones(fluid.coupled_f.size), (fluid.coupled_f, fluid.coupled_s)),
                                    shape=(fluid.N, cell.basis.N))
        self.K_free = sp.block_diag([motion.K[motion.free[k]][:, motion.free[k]] for k in range(d)]).tocsr()
        self.K_gamma = sp.vstack([motion.K[motion.free[k]] @ self.C_gamma[k * n:(k + 1) * n]
                                  for k in range(d)]).tocsr()
        self.reference_det = assembly.moved_geometry(fluid.space, fluid.mesh.doflocs)["det"]
        #: the fluid elements with a node on Γ_c (the shape derivative of the interface's nodes)
        self.interface_elements = np.flatnonzero(np.any(np.isin(fluid.space.nodes, f_if), axis=0))
        self.translation = None
        #: cell DOFs at which the fluid mesh is undisplaced (non-zero after a remeshing, and in the lab frame)
        self.solid_reference = np.zeros(self.n_s) if solid_reference is None else np.asarray(solid_reference)
        self.step = StepData()

    # -- index maps ----------------------------------------------------------------
    def split(self, Y):
        o = self.offsets
        D = [Y[o[3 + k]:o[4 + k]] for k in range(len(self.n_D))]
        return Y[o[0]:o[1]], Y[o[1]:o[2]], Y[o[2]:o[3]], D

    def join(self, y, xs, lam, D) -> np.ndarray:
        return np.concatenate([y, xs, np.atleast_1d(lam)[: self.n_lam]] + list(D))

    def mesh_displacement(self, xs, D) -> np.ndarray:
        """(d, n_nodes) fluid-node displacement: free entries D (or the extension of Γ_c's), interface = the cell's."""
        if not self.has_mesh_unknowns:
            delta = self.cell.full_state(xs - self.solid_reference)[self.cell.node_dofs[:, self.cell.interface_nodes]]
            return self.motion.extend(delta)
        flat = self.C_gamma @ (xs - self.solid_reference) + self.C_mesh @ np.concatenate(D)
        return flat.reshape(self.dim, self.n_nodes)

    def mesh_unknowns(self, displacement: np.ndarray) -> list:
        """The free mesh unknowns D of a (d, n_nodes) node displacement (none when the mesh follows the cell)."""
        return [displacement[k, self.motion.free[k]] for k in range(len(self.n_D))]

    def _blocks_and_floors(self):
        o = self.offsets
        a = float(np.max(np.ptp(self.cell.mesh.doflocs, axis=1))) / 2.0
        mesh = np.arange(o[3], o[-1])
        cell_w, cell_p = o[1] + self.cell.blocks[0], o[1] + self.cell.blocks[1]
        # displacements: the cell radius per entry is their scale (D is zero right after a remeshing)
        pairs = [(b, 0.0) for b in self.fluid.blocks] + [(cell_w, a * np.sqrt(cell_w.size)), (cell_p, 0.0),
                                                         (mesh, a * np.sqrt(mesh.size))]
        return [(b, f) for b, f in pairs if b.size]

    def blocks(self):
        """Index groups for the relative-step test: fluid velocity, pressure, (U), cell w, cell p, mesh."""
        return [b for b, _ in self._blocks_and_floors()]

    def block_floors(self):
        """The 2-norm below which a block counts as zero in the step test (displacements: radius·√n)."""
        return [f for _, f in self._blocks_and_floors()]

    def fields(self) -> dict:
        """Named unknowns for block-preconditioned linear solvers; a vector field as one index array
        per component (block-krylov's AMG takes one constant per component as near-nullspace)."""
        o = self.offsets
        fl, cb = self.fluid.blocks, self.cell.blocks
        scalars = [o[2] + np.arange(self.n_lam)]
        if self.co_moving:
            scalars.append(fl[2])
        mesh = tuple(o[3 + k] + np.arange(n) for k, n in enumerate(self.n_D))
        return {"fluid_velocity": _by_component(self.fluid, fl[0]), "fluid_pressure": fl[1],
                "cell_displacement": tuple(o[1] + c for c in _by_component(self.cell, cb[0])),
                "cell_pressure": o[1] + cb[1], "mesh_displacement": mesh if mesh else np.zeros(0, dtype=np.int64),
                "constraints": np.concatenate(scalars).astype(np.int64)}

    # -- evaluation ----------------------------------------------------------------
    def interface_velocity(self, x: np.ndarray) -> np.ndarray:
        step = self.step
        v = step.a0 * x[self.fluid.coupled_s]
        if step.history is not None:
            v = v + step.history[self.fluid.coupled_s]
        return v

    def evaluate(self, Y, *, jacobian: bool = True):
        """Residual (and Jacobian) at Y; raises InvertedElementError for an inverted fluid or cell element."""
        fluid, cell, step = self.fluid, self.cell, self.step
        y, xs, lam, D = self.split(Y)
        disp = self.mesh_displacement(xs, D)
        positions = self.mesh0.doflocs + disp
        geometry = assembly.moved_geometry(fluid.space, positions)
        if np.min(geometry["det"] * np.sign(self.reference_det[:, :1])) <= 0.0:
            where = worst_element_location(self.reference_det, geometry["det"], positions, self.mesh0.t)
            raise InvertedElementError(f"inverted fluid element {where}")
        x = cell.full_state(xs)
        z = fluid.state(y, self.interface_velocity(x), step.ramp)
        extra = step.inertia(positions) if step.inertia is not None else {}
        kv = step.kelvin_voigt or {}
        if jacobian:
            Jf, Rf, Jx = fluid.forms.assemble_coupled(
                geometry, z, frame_rate_s=step.frame_rate_s,
                shape_elements=None if self.has_mesh_unknowns else self.interface_elements, **extra)
            Ks, Rs = cell.material.assemble(cell.basis, x, **kv)
        else:
            Rf = fluid.forms.assemble_residual(geometry, z, **extra)
            Rs = cell.material.assemble_residual(cell.basis, x, **kv)
        F = [fluid.rows @ Rf, Rs[cell.free] + self.P @ Rf]
        if self.n_lam:
            if self.translation is None:
                K0 = Ks if jacobian else cell.material.assemble(cell.basis, x, **kv)[0]
                self.translation = cell.scaled_translation(K0)
            F[1] = F[1] + self.translation * lam[0]
            F.append(np.array([self.translation @ xs]))
        if self.has_mesh_unknowns:
            F.append(self.K_free @ np.concatenate(D) + self.K_gamma @ (xs - self.solid_reference))
        R = np.concatenate(F)
        state = {"z": z, "x": x, "positions": positions, "geometry": geometry, "disp": disp, "Rf": Rf}
        if not jacobian:
            return R, None, state
        JfT = (Jf @ fluid.T).tocsr()
        Jfs = (Jx @ self.C_gamma).tocsr()
        if step.a0:
            Jfs = Jfs + step.a0 * (Jf @ self.Q)
        Kss = Ks[cell.free][:, cell.free]
        lam_col = [sp.csr_matrix(self.translation[:, None])] if self.n_lam else []
        none = [None] if self.n_lam else []
        mesh = self.has_mesh_unknowns
        JxM = [(Jx @ self.C_mesh).tocsr()] if mesh else []
        blocks = [
            [fluid.rows @ JfT, fluid.rows @ Jfs] + none + [fluid.rows @ M for M in JxM],
            [self.P @ JfT, Kss + self.P @ Jfs] + lam_col + [self.P @ M for M in JxM],
        ]
        if self.n_lam:
            blocks.append([None, sp.csr_matrix(self.translation[None, :]), None] + [None] * mesh)
        if mesh:
            blocks.append([None, self.K_gamma] + none + [self.K_free])
        return R, sp.bmat(blocks, format="csr"), state

    def structural_pattern(self) -> np.ndarray:
        """Row-major keys (row·n + col) of every entry the Jacobian can have on this mesh.

        The blocks' patterns with all-ones values (no cancellation, so no
        entry is lost), combined as in :meth:`evaluate`: the pattern a direct
        solver analyses once per mesh (:func:`rtdc_analysis.sim.newton.in_fixed_pattern`).
        """
        fluid, cell = self.fluid, self.cell
        ones = lambda M: sp.csr_matrix((np.ones_like(M.data), M.indices, M.indptr), shape=M.shape)  # noqa: E731
        pf = assembly.jacobian_pattern(fluid.space.reference_geometry)
        Jf = sp.csr_matrix((np.ones(pf["nnz"]), pf["indices"], pf["indptr"]), shape=(fluid.N, fluid.N))
        A = fluid.space.reference_geometry
        d, nsc, n_nodes = A["d"], A["ns"], A["n_nodes"]
        rows = np.vstack([A["udofs"], A["pdofs"]]).T  # (E, nloc)
        cols = (np.arange(d)[None, None, :] * n_nodes + A["nodes"].T[:, :, None]).reshape(rows.shape[0], nsc * d)
        r = np.repeat(rows, cols.shape[1], axis=1).ravel()
        c = np.tile(cols, (1, rows.shape[1])).ravel()
        Jx = ones(sp.csr_matrix((np.ones(r.size), (r, c)), shape=(fluid.N, d * n_nodes)))
        pc = assembly.jacobian_pattern(assembly.assembly_data(cell.basis))
        Ks = sp.csr_matrix((np.ones(pc["nnz"]), pc["indices"], pc["indptr"]), shape=(cell.basis.N, cell.basis.N))
        Ks = Ks + sp.identity(cell.basis.N, format="csr")  # the p–p block of a compressible cell
        T, rows_f = abs(fluid.T), abs(fluid.rows)
        JfT = Jf @ T
        Jfs = Jx @ abs(self.C_gamma) + Jf @ self.Q
        mesh = self.has_mesh_unknowns
        JxM = [Jx @ self.C_mesh] if mesh else []
        Kss = Ks[cell.free][:, cell.free]
        lam = [sp.csr_matrix(np.ones((self.n_s, 1)))] if self.n_lam else []
        none = [None] if self.n_lam else []
        blocks = [[rows_f @ JfT, rows_f @ Jfs] + none + [rows_f @ M for M in JxM],
                  [self.P @ JfT, Kss + self.P @ Jfs] + lam + [self.P @ M for M in JxM]]
        if self.n_lam:
            blocks.append([None, sp.csr_matrix(np.ones((1, self.n_s))), None] + [None] * mesh)
        if mesh:
            blocks.append([None, abs(self.K_gamma)] + none + [abs(self.K_free)])
        M = sp.bmat(blocks, format="csr")
        M.sort_indices()
        rows = np.repeat(np.arange(M.shape[0], dtype=np.int64), np.diff(M.indptr))
        return rows * M.shape[1] + M.indices.astype(np.int64)

    def moved_mesh(self, state):
        """The deformed fluid mesh of an evaluated state (a scikit-fem mesh, for surface integrals)."""
        return replace(self.mesh0, doflocs=np.ascontiguousarray(state["positions"]))


class FluidOnly:
    """The fluid alone around a frozen cell state (a start field): unknowns y (and U, co-moving).

    The interface velocities are ``interface_velocity`` (zero in the
    co-moving frame); the mesh is the reference mesh moved by ``positions``.
    """

    def __init__(self, fluid: FluidSpace, forms, *, interface_velocity=None, positions=None, ramp: float = 1.0,
                 extra: Optional[dict] = None):
        self.fluid, self.forms = fluid, forms
        self.dim = fluid.dim
        self.v_if = np.zeros(fluid.coupled_f.size) if interface_velocity is None else interface_velocity
        self.geometry = assembly.moved_geometry(fluid.space, fluid.mesh.doflocs if positions is None else positions)
        self.ramp = ramp
        self.extra = extra or {}

    def blocks(self):
        return [b for b in self.fluid.blocks if b.size]

    def evaluate(self, y, *, jacobian: bool = True):
        z = self.fluid.state(y, self.v_if, self.ramp)
        if jacobian:
            J, R = self.forms.assemble(self.geometry, z, **self.extra)
            return self.fluid.rows @ R, (self.fluid.rows @ J @ self.fluid.T).tocsr(), {"z": z, "Rf": R}
        R = self.forms.assemble_residual(self.geometry, z, **self.extra)
        return self.fluid.rows @ R, None, {"z": z, "Rf": R}
