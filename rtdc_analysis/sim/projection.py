"""The camera view of a simulated 3D cell: its silhouette projected along z (seed §3.2.4, Fig. 3.6).

The RT-DC camera looks along z (the channel height) onto the x–y plane; what
segmentation sees is the outline of the cell's shadow, i.e. of the projection
of the cell along z. For the quarter-domain model (symmetry planes y = 0 and
z = 0, (3.16)–(3.17)) the deformed interface Γ_c of the quarter cell projects
onto the half-plane y ≥ 0; the full outline is that half mirrored at y = 0
(the z-mirror projects onto the same points).

How the outline is found: every quadratic surface triangle of Γ_c (the exact
isoparametric boundary of the deformed P2 cell) is subdivided into flat
sub-triangles whose corners lie on the curved surface, all of them projected
onto x–y; the projection of the cell is the union of those (filled) 2D
triangles, and the outline along a ray from the centroid is the farthest
crossing of that ray with any projected sub-triangle edge. Rays are cast at
equally spaced angles (vectorised over edges × angles). This is exact up to
the subdivision for a projection that is star-shaped about the centroid (any
convex or bullet-shaped cell, including a concave rear: a rear dimple is
filled by its own rim in projection, as in a shadow), and, unlike the
mid-plane section z = 0, it is what the camera records.

Units: the mesh and displacements in metres, the returned contours in µm, the
form :func:`rtdc_analysis.contour.measure` takes with ``pixel_size_um=1``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["interface_surface_points", "silhouette_um", "silhouette_half_um"]


def _facet_nodes(mesh, facets):
    """(6, nf) P2 node indices of the boundary triangles: 3 vertices, then the midside nodes of
    the edges (v0, v1), (v1, v2), (v0, v2)."""
    verts = mesh.facets[:, facets]  # (3, nf)
    edges = mesh.f2e[:, facets]  # (3, nf), order not tied to the vertices
    ends = np.sort(mesh.edges[:, edges], axis=0)  # (2, 3, nf)
    pairs = [(0, 1), (1, 2), (0, 2)]
    mids = np.empty((3, verts.shape[1]), dtype=np.int64)
    for m, (i, j) in enumerate(pairs):
        want = np.sort(np.stack([verts[i], verts[j]]), axis=0)  # (2, nf)
        hit = np.all(ends == want[:, None, :], axis=0)  # (3, nf)
        if not np.all(hit.sum(axis=0) == 1):
            raise RuntimeError("boundary triangle edges do not match its vertices")
        mids[m] = edges[np.argmax(hit, axis=0), np.arange(verts.shape[1])]
    return np.vstack([verts, mesh.nvertices + mids])


def _subdivision(n: int):
    """Barycentric points (3, P) of an n-fold subdivided triangle and its sub-triangles (3, T)."""
    idx = {}
    lam = []
    for i in range(n + 1):
        for j in range(n + 1 - i):
            idx[i, j] = len(lam)
            lam.append((1.0 - (i + j) / n, i / n, j / n))
    tris = []
    for i in range(n):
        for j in range(n - i):
            tris.append((idx[i, j], idx[i + 1, j], idx[i, j + 1]))
            if i + j < n - 1:
                tris.append((idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]))
    return np.array(lam).T, np.array(tris).T


def _quadratic_shape(lam):
    """P2 Lagrange shape functions (6, P) at barycentric points: vertices 0-2, edges 01, 12, 02."""
    l0, l1, l2 = lam
    return np.stack([l0 * (2 * l0 - 1), l1 * (2 * l1 - 1), l2 * (2 * l2 - 1), 4 * l0 * l1, 4 * l1 * l2, 4 * l0 * l2])


def interface_surface_points(mesh, node_displacement_m: np.ndarray, *, subdivisions: int = 4):
    """Points on the deformed interface of a quadratic tetrahedral cell mesh.

    Returns ``(points (3, nf, P) [m], sub-triangles (3, T))``: ``P`` points per
    boundary triangle on the exact quadratic surface and the local
    connectivity of the flat sub-triangles between them.
    """
    facets = mesh.boundaries["interface"]
    nodes = _facet_nodes(mesh, facets)  # (6, nf)
    x = mesh.doflocs + np.asarray(node_displacement_m, dtype=float)
    lam, tris = _subdivision(subdivisions)
    N = _quadratic_shape(lam)  # (6, P)
    pts = np.einsum("dkf,kp->dfp", x[:, nodes], N)
    return pts, tris


def _auto_subdivisions(mesh, target_m: float = 0.1e-6) -> int:
    """Sub-triangles per edge so that their chords are ≤ ``target_m`` (0.1 µm: sagitta ≤ 2e-4 of a 5 µm cell)."""
    facets = mesh.boundaries["interface"]
    v = mesh.doflocs[:, mesh.facets[:, facets]]
    edge = float(np.mean(np.linalg.norm(v[:, 0] - v[:, 1], axis=0)))
    return int(np.clip(np.ceil(edge / target_m), 4, 24))


def silhouette_half_um(mesh, node_displacement_m: np.ndarray, *, centre_x_m: float, n_angles: int = 400,
                       subdivisions=None, chunk: int = 200_000) -> np.ndarray:
    """Upper half (y ≥ 0) of the camera outline, (n_angles + 1, 2) [µm], from the rear (x < x_c) to the front.

    Rays from (``centre_x_m``, 0) at angles θ_k = π(1 − k/n_angles) from the
    +x axis; the two axis points are on y = 0. ``subdivisions`` (default:
    sub-triangle chords ≤ 0.1 µm; on the undeformed 5 µm sphere the outline
    is then within 0.0006 µm of the circle and D ≤ 2e-5). Raises ValueError
    when a ray misses the projected cell (the centre lies outside it).
    """
    if subdivisions is None:
        subdivisions = _auto_subdivisions(mesh)
    pts, tris = interface_surface_points(mesh, node_displacement_m, subdivisions=subdivisions)
    xy = pts[:2]  # (2, nf, P)
    # the three edges of every sub-triangle, both directions irrelevant
    a = np.concatenate([xy[:, :, tris[0]], xy[:, :, tris[1]], xy[:, :, tris[2]]], axis=2).reshape(2, -1)
    b = np.concatenate([xy[:, :, tris[1]], xy[:, :, tris[2]], xy[:, :, tris[0]]], axis=2).reshape(2, -1)
    c = np.array([centre_x_m, 0.0])
    theta = np.pi * (1.0 - np.arange(n_angles + 1) / n_angles)
    # rays exactly along the axis are parallel to edges on y = 0; nudge them into y > 0
    eps = 1e-7
    theta = np.clip(theta, eps, np.pi - eps)
    d = np.stack([np.cos(theta), np.sin(theta)])  # (2, K)
    e = b - a  # (2, M)
    w = a - c[:, None]
    rho = np.full(theta.size, -np.inf)
    step = max(1, chunk // theta.size)
    for m0 in range(0, e.shape[1], step):
        sl = slice(m0, m0 + step)
        ex, ey, wx, wy = e[0, sl, None], e[1, sl, None], w[0, sl, None], w[1, sl, None]
        denom = d[0][None, :] * ey - d[1][None, :] * ex  # cross(d, e), (M_c, K)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (wx * ey - wy * ex) / denom
            s = (wx * d[1][None, :] - wy * d[0][None, :]) / denom
        ok = (np.abs(denom) > 0) & (s >= -1e-12) & (s <= 1.0 + 1e-12) & (t >= 0)
        t = np.where(ok, t, -np.inf)
        rho = np.maximum(rho, t.max(axis=0))
    if not np.all(np.isfinite(rho)):
        raise ValueError("a ray from the cell centre misses the projected cell: the outline is not "
                         "star-shaped about its centroid (or the centre is outside the cell)")
    out = np.stack([c[0] + rho * d[0], rho * d[1]], axis=1)
    out[0, 1] = 0.0
    out[-1, 1] = 0.0
    return out * 1e6


def silhouette_um(mesh, node_displacement_m: np.ndarray, *, centre_x_m: float, n_angles: int = 400,
                  subdivisions=None) -> np.ndarray:
    """Closed camera outline (n, 2) [µm] of the full cell: the projected quarter mirrored at y = 0.

    The polygon form of :func:`rtdc_analysis.sim.observe.camera_contour_um`
    (upper half rear → front, then the mirror image), ready for
    :func:`rtdc_analysis.contour.measure` with ``pixel_size_um=1``.
    """
    from rtdc_analysis.sim.observe import camera_contour_um

    half = silhouette_half_um(mesh, node_displacement_m, centre_x_m=centre_x_m, n_angles=n_angles,
                              subdivisions=subdivisions)
    return camera_contour_um(half)
