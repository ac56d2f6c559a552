"""What is measured on a simulated cell: its camera contour and the stresses on its surface.

* :func:`meridian_m` — the deformed meridian of an axisymmetric cell (the exact
  quadratic element boundary); :func:`camera_contour_um` mirrors it into the
  closed outline the camera sees (for a 3D cell the camera view is the
  silhouette of :mod:`.projection`).
* :func:`surface_stresses` — pressure (minus its surface average, seed §3.3.2),
  normal and shear stress of the fluid on Γ_c at the facet quadrature points,
  along the arc angle θ (0 at the front).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from rtdc_analysis.sim.meshtools import boundary_nodes

__all__ = ["meridian_m", "camera_contour_um", "mid_plane_outline_um", "surface_turn_max_deg", "surface_stresses",
           "surface_summary", "InterfaceSampler", "RESOLVED_TURN_DEG"]

#: largest turn of the outline between neighbouring points that still counts as resolved: at
#: level 0 the rear rim of a soft cell (r = 5 µm, E = 0.6 kPa) turns 27° / 41° at x = 200 / 250 µm
#: where its D is 3.8 % / 8.6 % off level 2; at level 1, 11° / 15° and 0.3 % / 0.5 %
RESOLVED_TURN_DEG = 25.0


def meridian_m(cell_mesh, node_displacement: np.ndarray, *, points_per_edge: int = 16) -> np.ndarray:
    """Meridian of the deformed axisymmetric cell, (n, 2) [m] from the rear (r = 0) to the front.

    Each interface edge of the quadratic cell mesh is the quadratic curve
    through its deformed end and midside nodes (the isoparametric element
    boundary), sampled at ``points_per_edge`` points.
    """
    if cell_mesh.doflocs.shape[0] != 2:
        raise ValueError("a meridian is the outline of an axisymmetric cell; for a 3D cell use "
                         "rtdc_analysis.sim.projection.silhouette_um")
    facets = cell_mesh.boundaries["interface"]
    ends = cell_mesh.facets[:, facets]
    mids = cell_mesh.dofs.facet_dofs[0, facets]
    X = cell_mesh.doflocs
    x = X + node_displacement
    ang = np.arctan2(X[1], X[0])  # the undeformed cell is centred at the origin
    # orient each edge from larger to smaller polar angle (rear → front)
    swap = ang[ends[0]] < ang[ends[1]]
    start = np.where(swap, ends[1], ends[0])
    stop = np.where(swap, ends[0], ends[1])
    order = np.argsort(-ang[mids])
    start, stop, mids = start[order], stop[order], mids[order]
    s = np.linspace(0.0, 1.0, points_per_edge, endpoint=False)
    n0 = (1 - s) * (1 - 2 * s)
    n1 = s * (2 * s - 1)
    nm = 4 * s * (1 - s)
    pts = (x[:, start][:, :, None] * n0 + x[:, stop][:, :, None] * n1 + x[:, mids][:, :, None] * nm)
    pts = pts.transpose(1, 2, 0).reshape(-1, 2)
    out = np.vstack([pts, x[:, stop[-1]][None, :]])
    out[0, 1] = 0.0
    out[-1, 1] = 0.0
    return out


def camera_contour_um(meridian_um: np.ndarray) -> np.ndarray:
    """Closed camera-view polygon (n, 2) [µm] from a meridian (x, r ≥ 0) running rear → front.

    The lower half is the mirror image (x, −r); the two axis points are not repeated.
    """
    m = np.asarray(meridian_um, dtype=float)
    if m.ndim != 2 or m.shape[1] != 2 or m.shape[0] < 3:
        raise ValueError(f"meridian must be an (n ≥ 3, 2) array of (x, r), got shape {m.shape}")
    lower = m[-2:0:-1].copy()
    lower[:, 1] *= -1.0
    return np.vstack([m, lower])


def surface_turn_max_deg(outline_um: np.ndarray) -> float:
    """The largest turn [°] of an open outline (n, 2) between successive segments.

    A resolution check of the surface: a smooth surface on a fine enough mesh
    turns by a few degrees per point; a kink (an under-resolved rim) shows as
    one large turn (:data:`RESOLVED_TURN_DEG`).
    """
    d = np.diff(np.asarray(outline_um, float), axis=0)
    d = d[np.hypot(d[:, 0], d[:, 1]) > 0]
    if len(d) < 2:
        return 0.0
    angle = np.diff(np.arctan2(d[:, 1], d[:, 0]))
    return float(np.degrees(np.max(np.abs((angle + np.pi) % (2 * np.pi) - np.pi))))


def mid_plane_outline_um(cell_mesh, node_displacement) -> np.ndarray:
    """Deformed interface nodes of a 3D quarter cell on the plane z = 0, (n, 2) (x, y) [µm], rear → front."""
    nodes = np.intersect1d(boundary_nodes(cell_mesh, "interface"), boundary_nodes(cell_mesh, "symmetry_z"))
    x = (cell_mesh.doflocs + node_displacement)[:, nodes]
    order = np.argsort(-np.arctan2(cell_mesh.doflocs[1, nodes], cell_mesh.doflocs[0, nodes]))
    return x[:2, order].T * 1e6


def surface_stresses(fluid_space, deformed_mesh, z: np.ndarray, centroid_x_m: float) -> pd.DataFrame:
    """Pressure (minus its surface average), shear and normal stress of the fluid on Γ_c.

    ``pressure_pa`` = p − p_avg, p_avg = ∫p dA / ∫dA over the cell surface
    (seed §3.3.2); ``normal_stress_pa`` = n·σ·n (σ of (3.2), n the cell's
    outward normal); ``shear_stress_pa``: axisymmetric, the tangential traction
    along the meridian from the rear to the front (t̂ = (n_r, −n_x)); 3D, the
    magnitude of the tangential traction. θ = angle from the +x axis seen from
    the centroid (0 at the front); 3D adds the azimuth φ = atan2(z, y).
    """
    from skfem import FacetBasis

    fb = FacetBasis(deformed_mesh, fluid_space.basis.elem, facets=deformed_mesh.boundaries["interface"],
                    intorder=fluid_space.intorder)
    u, p = fb.interpolate(z)
    return _stress_table(fluid_space.forms, np.asarray(fb.global_coordinates()), np.asarray(u), u.grad,
                         np.asarray(p), -fb.normals, fb.dx, centroid_x_m)


def _stress_table(forms, X, u, grad, p, n_cell, ds, centroid_x_m: float) -> pd.DataFrame:
    """The surface-stress table of :func:`surface_stresses` from the fluid at Γ_c's quadrature points
    (X, u, ∇u, p; the cell's outward normal ``n_cell``; the facet measure ``ds``, 2D without the 2πr)."""
    from rtdc_analysis.sim.fluid import shear_rate_squared_s2

    d = X.shape[0]
    axi = d == 2
    eta = forms.fluid.viscosity_pa_s(shear_rate_squared_s2(grad, u[1] / X[1] if axi else None))
    S = 0.5 * (grad + np.swapaxes(grad, 0, 1))
    sigma = -p[None, None] * np.eye(d)[:, :, None, None] + 2.0 * eta * S
    traction = np.einsum("ij...,j...->i...", sigma, n_cell)
    normal = np.einsum("i...,i...->...", traction, n_cell)
    if axi:
        shear = np.einsum("i...,i...->...", traction, np.stack([n_cell[1], -n_cell[0]]))
        dA = 2.0 * np.pi * X[1] * ds
        transverse = X[1]
    else:
        shear = np.linalg.norm(traction - normal[None] * n_cell, axis=0)
        dA = ds
        transverse = np.hypot(X[1], X[2])
    p_avg = float(np.sum(p * dA) / np.sum(dA))
    theta = np.arctan2(transverse, X[0] - centroid_x_m)
    order = np.argsort(theta.ravel())
    columns = {"theta_rad": theta.ravel()[order]}
    if not axi:
        columns["azimuth_rad"] = np.arctan2(X[2], X[1]).ravel()[order]
    columns["x_um"] = X[0].ravel()[order] * 1e6
    if axi:
        columns["r_um"] = X[1].ravel()[order] * 1e6
    else:
        columns["y_um"] = X[1].ravel()[order] * 1e6
        columns["z_um"] = X[2].ravel()[order] * 1e6
    columns["pressure_pa"] = (p - p_avg).ravel()[order]
    columns["shear_stress_pa"] = shear.ravel()[order]
    columns["normal_stress_pa"] = normal.ravel()[order]
    return pd.DataFrame(columns)


def surface_summary(surface: pd.DataFrame) -> dict:
    """Range of p − p_avg and of the shear stress on the surface (seed Fig. 3.5)."""
    p = surface["pressure_pa"].to_numpy()
    s = surface["shear_stress_pa"].to_numpy()
    return {"surface_pressure_min_pa": float(p.min()), "surface_pressure_max_pa": float(p.max()),
            "surface_shear_mean_pa": float(np.mean(np.abs(s))), "surface_shear_max_pa": float(np.max(np.abs(s)))}


class InterfaceSampler:
    """The fluid's velocity, gradient and pressure at the quadrature points of Γ_c, on any moved mesh.

    For one fluid mesh topology (MeshTri2 or MeshTet2): each interface facet's
    quadrature points have fixed coordinates in its fluid element's reference
    simplex, so the shape functions there are tabulated once and a moved mesh
    only needs its element maps — what scikit-fem's ``FacetBasis`` recomputes
    by inverting the map numerically on every mesh.
    """

    def __init__(self, fluid_space, intorder: int = 4):
        from skfem.quadrature import get_quadrature
        from skfem.refdom import RefLine, RefTri

        mesh = fluid_space.mesh
        d = mesh.doflocs.shape[0]
        self.dim = d
        self.space = fluid_space
        facets = mesh.boundaries["interface"]
        elem = mesh.f2t[0, facets]
        other = mesh.f2t[1, facets]
        elem = np.where(elem >= 0, elem, other)
        s_q, w_q = get_quadrature(RefLine if d == 2 else RefTri, intorder)
        corners = np.vstack([np.zeros(d), np.eye(d)]).T  # reference simplex vertices (d, d + 1)
        t = mesh.t[:, elem]
        local = [np.argmax(t == mesh.facets[k, facets], axis=0) for k in range(d)]
        Y0 = corners[:, local[0]]
        self.tangent_ref = [corners[:, local[k]] - Y0 for k in range(1, d)]  # (d, nf) each
        Y = Y0[:, :, None] + sum(T[:, :, None] * s_q[k][None, None, :] for k, T in enumerate(self.tangent_ref))
        scalar, pressure = p2_scalar_and_pressure(fluid_space)
        pts = Y.reshape(d, -1)
        ns = scalar.doflocs.shape[0]
        self.phi = np.array([scalar.lbasis(pts, a)[0] for a in range(ns)]).reshape(ns, *Y.shape[1:])
        self.dphi = np.array([scalar.lbasis(pts, a)[1] for a in range(ns)]).reshape(ns, d, *Y.shape[1:])
        npr = pressure.doflocs.shape[0]
        self.psi = np.array([pressure.lbasis(pts, c)[0] for c in range(npr)]).reshape(npr, *Y.shape[1:])
        self.weights = w_q
        self.elements = elem
        A = fluid_space.space
        self.nodes = A.nodes[:, elem]  # (ns, nf)
        self.udofs = A.udofs[:, elem]  # (ns·d, nf)
        self.pdofs = A.pdofs[:, elem]
        # the fluid element's other vertex: the outward normal points away from it
        self.opposite = t[d * (d + 1) // 2 - sum(local), np.arange(elem.size)]

    def sample(self, positions: np.ndarray, z: np.ndarray) -> dict:
        """x, u, ∇u, p, the fluid's outward unit normal n and the weight ds at the facet quadrature points."""
        from rtdc_analysis.sim import tensors as tn

        d = self.dim
        Xe = positions[:, self.nodes]  # (d, ns, nf)
        x = np.einsum("ian,anq->inq", Xe, self.phi)
        Jm = np.einsum("ian,ajnq->ijnq", Xe, self.dphi)
        inv, _ = tn.inverse_and_det(Jm)
        G = np.einsum("ajnq,jinq->ainq", self.dphi, inv)  # ∂φ_a/∂x_i
        nf = self.nodes.shape[1]
        U = z[self.udofs].reshape(self.nodes.shape[0], d, nf)  # [a, k, n]
        u = np.einsum("akn,anq->knq", U, self.phi)
        grad = np.einsum("akn,ainq->kinq", U, G)
        p = np.einsum("cn,cnq->nq", z[self.pdofs], self.psi)
        tangents = [np.einsum("ijnq,jn->inq", Jm, T) for T in self.tangent_ref]
        if d == 2:
            normal = np.stack([tangents[0][1], -tangents[0][0]])
        else:
            normal = np.cross(tangents[0], tangents[1], axis=0)
        size = np.linalg.norm(normal, axis=0)
        normal = normal / size
        away = x - positions[:, self.opposite][:, :, None]
        normal *= np.sign(np.einsum("inq,inq->nq", normal, away))[None]
        return {"x": x, "u": u, "grad": grad, "p": p, "normal": normal, "ds": size * self.weights[None, :]}


def p2_scalar_and_pressure(fluid_space):
    """(scalar P2 element, pressure element) of a Taylor–Hood fluid space."""
    from rtdc_analysis.sim.meshtools import p2_p1

    return p2_p1(fluid_space.mesh)[0](), fluid_space.basis.elem.elems[1]


def interface_stresses(sampler: InterfaceSampler, positions, z, centroid_x_m: float) -> pd.DataFrame:
    """:func:`surface_stresses` from an :class:`InterfaceSampler` (no scikit-fem basis on the moved mesh)."""
    v = sampler.sample(positions, z)
    return _stress_table(sampler.space.forms, v["x"], v["u"], v["grad"], v["p"], -v["normal"], v["ds"],
                         centroid_x_m)
