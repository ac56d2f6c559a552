"""Quadratic-mesh bookkeeping and the ALE mesh motion (seed §3.2.4: "the grid movement on Γ_c
is smoothly extended into the interior of the domain").

Meshes are scikit-fem ``MeshTri2`` (axisymmetric meridian plane x–r) or
``MeshTet2`` (3D quarter duct) in metres, with named boundaries. Their P2
nodes are the vertices followed by one midside node per edge, the numbering
scikit-fem gives the P2 DOFs.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from rtdc_analysis.sim.solvers import factorize

__all__ = [
    "dim", "node_dofs", "boundary_nodes", "slip_boundaries", "moved", "element_jacobians",
    "orientation_kept", "worst_element_location", "MeshMotion", "OUTER_BOUNDARIES",
]

OUTER_BOUNDARIES = ("inlet", "outlet", "wall")


def dim(mesh) -> int:
    return int(mesh.doflocs.shape[0])


def p2_p1(mesh):
    """(scalar P2 element, P1 element) classes for a triangle or tetrahedron mesh."""
    from skfem import ElementTetP1, ElementTetP2, ElementTriP1, ElementTriP2

    return (ElementTetP2, ElementTetP1) if dim(mesh) == 3 else (ElementTriP2, ElementTriP1)


def node_dofs(vector_basis) -> np.ndarray:
    """(d, n_nodes) DOF indices of a vector P2 basis on a MeshTri2/MeshTet2, columns = mesh nodes."""
    parts = [vector_basis.nodal_dofs]
    for extra in (vector_basis.edge_dofs, vector_basis.facet_dofs):
        if extra.size:
            parts.append(extra)
    return np.hstack(parts)


def boundary_nodes(mesh, name: str) -> np.ndarray:
    """P2 node indices (vertices and midside nodes) on the named boundary of a quadratic mesh."""
    facets = mesh.boundaries[name]
    if dim(mesh) == 3:
        mids = mesh.nvertices + mesh.f2e[:, facets]
    else:
        mids = mesh.dofs.facet_dofs[:, facets]
    return np.unique(np.concatenate([mesh.facets[:, facets].ravel(), np.asarray(mids).ravel()])).astype(np.int64)


def slip_boundaries(mesh) -> dict:
    """{boundary name: normal component} of the boundaries with u·n = 0 and w·n = 0 (3.16)–(3.17).

    Axisymmetric meridian plane: the axis r = 0 (component 1). 3D quarter
    duct: the symmetry planes y = 0 (component 1) and z = 0 (component 2).
    """
    candidates = {"symmetry_y": 1, "symmetry_z": 2} if dim(mesh) == 3 else {"axis": 1}
    return {name: comp for name, comp in candidates.items() if name in mesh.boundaries}


def moved(mesh, node_displacement):
    return replace(mesh, doflocs=np.ascontiguousarray(mesh.doflocs + node_displacement))


def element_jacobians(mesh) -> np.ndarray:
    """det(dx/dξ) at the quadrature points, (nelems, nqp); the sign is the element orientation."""
    from skfem import Basis

    b = Basis(mesh, p2_p1(mesh)[1](), intorder=4)
    return b.mapping.detDF(b.X)


def orientation_kept(reference_det: np.ndarray, det: np.ndarray) -> bool:
    """True when no element turned inside out (or degenerated) against the reference orientation."""
    return bool(np.min(det * np.sign(reference_det[:, :1])) > 0.0)


def worst_element_location(reference_det: np.ndarray, det: np.ndarray, doflocs, t) -> str:
    """Where the most inverted element of a moved mesh is: its centroid [µm], for error messages."""
    signed = np.min(det * np.sign(reference_det[:, :1]), axis=1)
    worst = int(np.argmin(signed))
    centre = doflocs[:, t[:, worst]].mean(axis=1) * 1e6
    return "(centroid at " + ", ".join(f"{c:.2f}" for c in centre) + " µm)"


def _straight_wall_normals(mesh) -> dict:
    """{node: set of fixed components} for the wall nodes on facets normal to a coordinate axis.

    A wall facet whose nodes all share one coordinate k (a wall parallel to
    the flow: the channel, the reservoirs; the 3D duct's walls) lets its nodes
    slide in the other directions, component k fixed; a node on any other wall
    facet (a taper, a corner) is fixed in every component.
    """
    facets = mesh.boundaries["wall"]
    d = dim(mesh)
    X = mesh.doflocs
    ends = mesh.facets[:, facets]
    mids = (mesh.nvertices + mesh.f2e[:, facets]) if d == 3 else mesh.dofs.facet_dofs[:, facets]
    nodes = np.vstack([ends, np.asarray(mids)])
    scale = float(np.max(np.ptp(X, axis=1)))
    fixed: dict = {}
    for f in range(nodes.shape[1]):
        pts = X[:, nodes[:, f]]
        flat = [k for k in range(d) if np.ptp(pts[k]) <= 1e-9 * scale]
        comps = set(flat) if len(flat) == 1 else set(range(d))
        for n in nodes[:, f]:
            fixed.setdefault(int(n), set()).update(comps)
    return fixed


class MeshMotion:
    """Jacobian-stiffened harmonic extension of the interface displacement (ALE).

    Dirichlet data: the given displacement on Γ_c, zero on inlet, outlet and
    wall; on the axis / symmetry planes only the normal component is zero
    (nodes slide along them). ``sliding_walls``: wall nodes on walls parallel
    to the flow slide along them too (a translating cell carries the channel
    section with it instead of shearing it). ``K`` is the (scalar, per
    component) stiffness matrix, ``fixed[k]``/``free[k]`` the node sets of
    component k.
    """

    #: element stiffness ∝ (largest element / element)^exponent: small elements near Γ_c move rigidly
    stiffening_exponent = 1.5

    def __init__(self, fluid_mesh, interface_nodes: np.ndarray, linear_method: str = "auto", *,
                 sliding_walls: bool = False):
        from skfem import Basis, BilinearForm, asm
        from skfem.helpers import dot, grad

        self.mesh = fluid_mesh
        self.interface_nodes = np.asarray(interface_nodes)
        self.linear_method = linear_method
        d = dim(fluid_mesh)
        self.dim = d
        basis = Basis(fluid_mesh, p2_p1(fluid_mesh)[0](), intorder=4)
        area = np.sum(basis.dx, axis=1)
        stiffening = np.broadcast_to(((area.max() / area) ** self.stiffening_exponent)[:, None],
                                     basis.dx.shape).copy()

        @BilinearForm
        def laplace(u, v, w):
            return w["k"] * dot(grad(u), grad(v))

        K = asm(laplace, basis, k=stiffening).tocsr()
        n = basis.N
        if n != fluid_mesh.doflocs.shape[1]:
            raise RuntimeError("mesh motion expects a quadratic mesh with P2 nodes = DOFs")
        self.K = K
        boundaries = [b for b in OUTER_BOUNDARIES if b in fluid_mesh.boundaries and not (sliding_walls and b == "wall")]
        outer = np.unique(np.concatenate([boundary_nodes(fluid_mesh, b) for b in boundaries]))
        base = np.union1d(outer, self.interface_nodes)
        slip = slip_boundaries(fluid_mesh)
        wall_fixed = _straight_wall_normals(fluid_mesh) if sliding_walls else {}
        self.fixed, self.free = [], []
        for comp in range(d):
            fixed = base
            for name, c in slip.items():
                if c == comp:
                    fixed = np.union1d(fixed, boundary_nodes(fluid_mesh, name))
            if wall_fixed:
                fixed = np.union1d(fixed, [n for n, comps in wall_fixed.items() if comp in comps])
            self.fixed.append(fixed.astype(np.int64))
            self.free.append(np.setdiff1d(np.arange(n), fixed))
        self._parts = None

    def _factorised(self):
        if self._parts is None:
            self._parts = []
            for free, fixed in zip(self.free, self.fixed):
                fac = factorize(self.K[free][:, free], self.linear_method, symmetric_structure=True)
                self._parts.append((free, fixed, fac,
                                    self.K[free][:, fixed]))
        return self._parts

    def extend(self, interface_displacement: np.ndarray) -> np.ndarray:
        """(d, n_nodes) displacement of every fluid node for a (d, n_interface) interface displacement."""
        d = np.asarray(interface_displacement, dtype=float)
        n = self.mesh.doflocs.shape[1]
        out = np.zeros((self.dim, n))
        for comp, (free, fixed, fac, K_fb) in enumerate(self._factorised()):
            g = np.zeros(n)
            g[self.interface_nodes] = d[comp]
            out[comp, fixed] = g[fixed]
            out[comp, free] = fac.solve(-(K_fb @ g[fixed]))
        return out

    def free_memory(self):
        if self._parts is not None:
            for _, _, fac, _ in self._parts:
                fac.free()
            self._parts = None
