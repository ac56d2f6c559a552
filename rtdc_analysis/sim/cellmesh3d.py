"""Meshes of a spherical cell on the axis of the square RT-DC channel, quarter domain (seed §3.2.4).

The seed reduces the 3D problem fourfold by the symmetry planes y = 0 (the
x–z plane) and z = 0 (the x–y plane), (3.16)–(3.17). The quarter domain is the
box ``[-L_up, L_down] × [0, W/2] × [0, H/2]`` (x along the flow, y across the
width W, z across the height H, the camera looks along z) holding a quarter
ball of radius ``a`` centred at the origin, on the channel axis. gmsh's
OpenCASCADE kernel fragments box and ball, so the fluid and the cell share
every node on the interface Γ_c (boundary-fitted, as the seed's ALE approach
requires); a point embedded at the origin gives the cell a node at its centre
(held axially, as in :mod:`.cellmesh`). The element size grows with the
distance from Γ_c and is refined towards the walls near the cell, where the
gap between cell and wall carries the highest shear rates.

The tetrahedra come back as two quadratic scikit-fem meshes
(:class:`skfem.MeshTet2`) with the midside nodes on Γ_c snapped onto the exact
sphere, so the undeformed cell is round to the accuracy of the quadratic
geometry (the reasoning of :mod:`.cellmesh`). Both use the
:class:`~rtdc_analysis.sim.cellmesh.CellChannelMesh` container with
``geometry="square3d"``.

Boundary names: fluid ``inlet``, ``outlet``, ``wall`` (y = W/2 and z = H/2),
``symmetry_y`` (y = 0), ``symmetry_z`` (z = 0), ``interface``; cell
``symmetry_y``, ``symmetry_z``, ``interface``.

SI units inside (metres); the builder takes µm.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from rtdc_analysis.sim.gmshtools import gmsh_model
from rtdc_analysis.sim.meshtools import boundary_nodes

from rtdc_analysis.sim.cellmesh import CellChannelMesh, _distance_threshold, _interface_size_fields, cell_channel_mesh

__all__ = ["build_cell_duct_mesh", "duct_mesh_sizes_for_level", "remesh_duct_fluid_around",
           "FLUID_BOUNDARIES_3D", "CELL_BOUNDARIES_3D"]

FLUID_BOUNDARIES_3D = ("inlet", "outlet", "wall", "symmetry_y", "symmetry_z", "interface")
CELL_BOUNDARIES_3D = ("symmetry_y", "symmetry_z", "interface")


def duct_mesh_sizes_for_level(level: int, radius_um: float, half_width_um: float, half_height_um: float) -> dict:
    """Element sizes [µm] of the 3D quarter mesh for a level (each level halves every size).

    Level 0 puts 8 element edges on the half circumference of the cell
    (h = πa/8), level ``k`` 8·2^k. The cell interior and the walls near the
    cell are ~2× coarser than Γ_c, the fluid far from the cell ~6× (at most a
    third of the half-width). 3D costs grow as h⁻³, so the levels start
    coarser than the axisymmetric ones (:func:`.cellmesh.mesh_sizes_for_level`).
    """
    if level < 0:
        raise ValueError(f"mesh level must be ≥ 0, got {level}")
    n_arc = 8 * 2**level
    h = np.pi * radius_um / n_arc
    half = min(half_width_um, half_height_um)
    gap = max(half - radius_um, 0.05 * half)
    return {
        "interface": h,
        "cell": 2.0 * h,
        "wall": min(2.0 * h, gap / 1.5),
        "far": min(6.0 * h, half / 2.0),
    }


def build_cell_duct_mesh(
    radius_um: float,
    channel_width_um: float = 20.0,
    channel_height_um: Optional[float] = None,
    *,
    level: int = 1,
    upstream_um: Optional[float] = None,
    downstream_um: Optional[float] = None,
    sizes_um: Optional[dict] = None,
) -> CellChannelMesh:
    """Quarter-domain mesh of a spherical cell of radius ``radius_um`` on the axis of a rectangular duct.

    Parameters
    ----------
    radius_um
        Undeformed cell radius a [µm].
    channel_width_um, channel_height_um
        Channel cross-section W × H [µm] (height defaults to the width: the
        20 × 20 µm RT-DC channel).
    level
        Mesh level (:func:`duct_mesh_sizes_for_level`); ``sizes_um`` overrides
        single sizes (keys ``interface``, ``cell``, ``wall``, ``far``).
    upstream_um, downstream_um
        Channel length before and after the cell centre [µm]; default 3 W
        each (benchmarks/README.md, 3D section, for the measured effect).
    """
    H = float(channel_width_um if channel_height_um is None else channel_height_um)
    W = float(channel_width_um)
    if not (radius_um > 0 and W > 0 and H > 0):
        raise ValueError(f"sizes must be positive, got cell radius {radius_um} µm, channel {W} × {H} µm")
    half = 0.5 * min(W, H)
    if radius_um >= half:
        raise ValueError(
            f"a cell of radius {radius_um} µm does not fit into the {W:g} × {H:g} µm channel "
            f"(half-width {half:g} µm)"
        )
    up = 3.0 * W if upstream_um is None else float(upstream_um)
    down = 3.0 * W if downstream_um is None else float(downstream_um)
    if up <= 1.5 * radius_um or down <= 1.5 * radius_um:
        raise ValueError("the channel must extend beyond the cell up- and downstream (> 1.5 cell radii)")
    sizes = dict(duct_mesh_sizes_for_level(level, radius_um, 0.5 * W, 0.5 * H))
    if sizes_um:
        sizes.update(sizes_um)

    p, tets, tet_tag, tris = _gmsh_tetrahedra(radius_um, 0.5 * W, 0.5 * H, up, down, sizes)
    scale = 1e-6
    fluid = _submesh(p * scale, tets[:, tet_tag == 1], tris, FLUID_BOUNDARIES_3D)
    cell = _submesh(p * scale, tets[:, tet_tag == 2], tris, CELL_BOUNDARIES_3D)
    a = radius_um * scale
    fluid = _snap_interface(fluid, a)
    cell = _snap_interface(cell, a)

    f_if = boundary_nodes(fluid, "interface")
    c_if = boundary_nodes(cell, "interface")
    f_if, c_if = _match_nodes(fluid.doflocs, f_if, cell.doflocs, c_if, 1e-9 * a)
    return cell_channel_mesh(fluid, cell, f_if, c_if, a, half * scale, up * scale, down * scale,
                             {k: v * scale for k, v in sizes.items()}, geometry="square3d",
                             channel_half_width_m=0.5 * W * scale, channel_half_height_m=0.5 * H * scale)


def _match_nodes(xf, f_nodes, xc, c_nodes, tol):
    """Order both interface node lists so that equal positions share an index."""
    from scipy.spatial import cKDTree

    if f_nodes.size != c_nodes.size:
        raise RuntimeError("fluid and cell meshes do not share the interface nodes "
                           f"({f_nodes.size} vs {c_nodes.size})")
    order = np.lexsort(xf[:, f_nodes][::-1])
    f_nodes = f_nodes[order]
    dist, idx = cKDTree(xc[:, c_nodes].T).query(xf[:, f_nodes].T)
    if np.max(dist) > tol or np.unique(idx).size != idx.size:
        raise RuntimeError("fluid and cell meshes do not share the interface nodes")
    return f_nodes, c_nodes[idx]


def _gmsh_tetrahedra(a, hw, hh, up, down, sizes):
    """Run gmsh (OpenCASCADE); vertices (3, N) [µm], tets (4, M), region tags, tagged boundary triangles."""
    import gmsh

    with gmsh_model("cell_in_duct"):
        occ = gmsh.model.occ
        box = occ.addBox(-up, 0.0, 0.0, up + down, hw, hh)
        ball = occ.addSphere(0.0, 0.0, 0.0, a)
        cut = occ.addBox(-2.0 * a, 0.0, 0.0, 4.0 * a, 2.0 * a, 2.0 * a)
        quarter, _ = occ.intersect([(3, ball)], [(3, cut)])
        centre = occ.addPoint(0.0, 0.0, 0.0)
        occ.fragment([(3, box)], quarter + [(0, centre)])
        occ.synchronize()
        vols = [t for _, t in gmsh.model.getEntities(3)]
        if len(vols) != 2:
            raise RuntimeError(f"gmsh fragment produced {len(vols)} volumes instead of fluid + cell")
        com = {v: occ.getCenterOfMass(3, v) for v in vols}
        cell_vol = min(vols, key=lambda v: np.linalg.norm(com[v]))
        fluid_vol = [v for v in vols if v != cell_vol][0]
        gmsh.model.addPhysicalGroup(3, [fluid_vol], 1)
        gmsh.model.addPhysicalGroup(3, [cell_vol], 2)

        groups = {name: [] for name in ("inlet", "outlet", "wall", "symmetry_y", "symmetry_z", "interface")}
        tol = 1e-6 * max(up, down)
        for _, s in gmsh.model.getEntities(2):
            x0, y0, z0, x1, y1, z1 = gmsh.model.getBoundingBox(2, s)
            if abs(x1 - x0) < tol and abs(x0 + up) < tol:
                groups["inlet"].append(s)
            elif abs(x1 - x0) < tol and abs(x0 - down) < tol:
                groups["outlet"].append(s)
            elif abs(y1 - y0) < tol and abs(y0 - hw) < tol or abs(z1 - z0) < tol and abs(z0 - hh) < tol:
                groups["wall"].append(s)
            elif abs(y1 - y0) < tol and abs(y0) < tol:
                groups["symmetry_y"].append(s)
            elif abs(z1 - z0) < tol and abs(z0) < tol:
                groups["symmetry_z"].append(s)
            else:
                groups["interface"].append(s)
        if not all(groups.values()):
            raise RuntimeError(f"gmsh surfaces not classified: {groups}")
        for i, (name, surfs) in enumerate(groups.items()):
            gmsh.model.addPhysicalGroup(2, surfs, 10 + i, name)

        cell_only, fluid_only = _interface_size_fields(3, groups["interface"], cell_vol, fluid_vol, sizes,
                                                       fluid_grading_um=2.5 * min(hw, hh) + 0.5 * a,
                                                       cell_grading_um=0.5 * a, sampling=60)
        _background_size([cell_only, fluid_only], sizes, a, hw, hh)
        gmsh.model.mesh.generate(3)

        tags, coords, _ = gmsh.model.mesh.getNodes()
        index = np.zeros(int(tags.max()) + 1, dtype=np.int64)
        index[tags.astype(np.int64)] = np.arange(tags.size)
        p = coords.reshape(-1, 3).T.copy()
        tets, tet_tags = [], []
        for region, vol in ((1, fluid_vol), (2, cell_vol)):
            etypes, _, enodes = gmsh.model.mesh.getElements(3, vol)
            if 4 not in list(etypes):
                raise RuntimeError("gmsh produced no tetrahedra")
            conn = index[np.asarray(enodes[list(etypes).index(4)], dtype=np.int64)].reshape(-1, 4).T
            tets.append(conn)
            tet_tags.append(np.full(conn.shape[1], region))
        tris = {}
        for name, surfs in groups.items():
            segs = []
            for s in surfs:
                etypes, _, enodes = gmsh.model.mesh.getElements(2, s)
                segs.append(index[np.asarray(enodes[list(etypes).index(2)], dtype=np.int64)].reshape(-1, 3).T)
            tris[name] = np.hstack(segs)
    return p, np.hstack(tets), np.concatenate(tet_tags), tris


def _facet_keys(facets, n):
    f = np.sort(facets, axis=0).astype(np.int64)
    return (f[0] * n + f[1]) * n + f[2]


def _submesh(p, tets, tris, names):
    """MeshTet2 of the given tetrahedra (compact numbering, positive orientation) with named boundaries."""
    from skfem import MeshTet1, MeshTet2

    used = np.unique(tets)
    local = -np.ones(p.shape[1], dtype=np.int64)
    local[used] = np.arange(used.size)
    t = np.ascontiguousarray(local[tets])
    x = p[:, used]
    e1, e2, e3 = (x[:, t[k]] - x[:, t[0]] for k in (1, 2, 3))
    vol6 = np.einsum("ij,ij->j", np.cross(e1, e2, axis=0), e3)
    flip = vol6 < 0
    t[1, flip], t[2, flip] = t[2, flip].copy(), t[1, flip].copy()
    m1 = MeshTet1(np.ascontiguousarray(x), t)
    n = used.size
    keys = _facet_keys(m1.facets, n)
    order = np.argsort(keys)
    boundaries = {}
    for name in names:
        tri = local[tris[name]]
        tri = tri[:, np.all(tri >= 0, axis=0)]
        k = _facet_keys(tri, n)
        pos = np.searchsorted(keys[order], k)
        pos = np.clip(pos, 0, keys.size - 1)
        hit = keys[order][pos] == k
        boundaries[name] = np.sort(order[pos[hit]]).astype(np.int64)
    m2 = MeshTet2.from_mesh(m1)
    return m2.with_boundaries(boundaries)


def _snap_interface(mesh, a):
    """Move the midside nodes of Γ_c onto the sphere of radius ``a``."""
    from dataclasses import replace

    facets = mesh.boundaries["interface"]
    edges = np.unique(mesh.f2e[:, facets])
    nodes = mesh.nvertices + edges
    doflocs = mesh.doflocs.copy()
    doflocs[:, nodes] *= a / np.linalg.norm(doflocs[:, nodes], axis=0)
    return replace(mesh, doflocs=doflocs)


def remesh_duct_fluid_around(mesh: CellChannelMesh, moved_fluid) -> CellChannelMesh:
    """Fresh fluid tetrahedra inside the boundary of the ALE-moved fluid mesh; the cell mesh stays.

    ``moved_fluid`` is ``mesh.fluid`` with the current mesh displacement
    applied (its interface runs through the deformed cell's P2 nodes). The
    fluid is meshed afresh around its Γ_c by :func:`fluid_around_surface`.
    The 3D counterpart of :func:`rtdc_analysis.sim.cellmesh.remesh_fluid_around`:
    the stationary fluid has no history, so a well-shaped mesh may replace a
    distorted one.

    Returns a :class:`CellChannelMesh` whose ``fluid`` is the new mesh (the
    deformed state is its reference) and whose ``cell`` is ``mesh.cell``.
    """
    from dataclasses import replace

    fl = moved_fluid
    nv = fl.nvertices
    facets = fl.facets[:, fl.boundaries["interface"]]
    hw, hh = mesh.channel_half_width_m * 1e6, mesh.channel_half_height_m * 1e6
    up, down = mesh.upstream_m * 1e6, mesh.downstream_m * 1e6
    midside = {}
    for e in np.unique(fl.f2e[:, fl.boundaries["interface"]]):
        a, b = sorted(int(v) for v in fl.edges[:, e])
        midside[(a, b)] = fl.doflocs[:, nv + int(e)]
    fluid, f_if = fluid_around_surface(fl.doflocs[:, :nv], facets, midside, np.array([[-up, hw], [down, hw]]), hh,
                                       {k: v * 1e6 for k, v in mesh.sizes_m.items()}, mesh.radius_m * 1e6,
                                       fl.doflocs[:, mesh.fluid_interface_nodes])
    return replace(mesh, fluid=fluid, fluid_interface_nodes=f_if)


def fluid_around_surface(vertices_m, triangles, midside_m: dict, wall_um, half_height_um: float, sizes_um: dict,
                         radius_um: float, interface_points_m):
    """The quadratic quarter-duct fluid mesh around a closed-by-symmetry cell surface, sharing its nodes.

    ``vertices_m`` (3, n) [m] with ``triangles`` (3, m) (indices into them):
    the cell surface Γ_c, kept exactly (a gmsh discrete surface);
    ``midside_m`` {(i, j) sorted vertex pair: (3,) [m]}: the curved midside
    nodes of Γ_c's edges. ``wall_um`` (K, 2) [µm]: the side wall's polyline
    (x, y) from the inflow plane to the outflow plane (a straight duct: two
    points), ``half_height_um``: the top wall z = H/2. The flat faces —
    symmetry planes, walls, inflow and outflow planes — are triangulated
    afresh through Γ_c's outline on the symmetry planes and the volume is
    tetrahedralised, graded from Γ_c and refined at the walls near the cell
    (the sizes of :func:`duct_mesh_sizes_for_level`).

    Returns the fluid :class:`skfem.MeshTet2` [m] (boundaries
    :data:`FLUID_BOUNDARIES_3D`) and its P2 node indices at
    ``interface_points_m`` (3, n_if) [m], in that order.
    """
    from dataclasses import replace

    from scipy.spatial import cKDTree

    from rtdc_analysis.sim.meshtools import MeshMotion

    x_um = np.asarray(vertices_m, float) * 1e6
    wall = np.asarray(wall_um, float)
    hh = float(half_height_um)
    p, tets, new_tris = _gmsh_fill_boundary(x_um, triangles, sizes_um, radius_um, wall, hh)
    # gmsh meshes a flat face in its parametrisation: put its nodes back onto the exact plane
    for name, k, value in (("symmetry_y", 1, 0.0), ("symmetry_z", 2, 0.0), ("inlet", 0, wall[0, 0]),
                           ("outlet", 0, wall[-1, 0])):
        p[k, np.unique(new_tris[name])] = value
    on_wall = np.unique(new_tris["wall"])
    top = on_wall[np.abs(p[2, on_wall] - hh) < 1e-6 * hh]
    p[2, top] = hh
    _snap_to_side_wall(p, on_wall, wall)
    fluid = _submesh(p * 1e-6, tets, new_tris, FLUID_BOUNDARIES_3D)
    # midside nodes of Γ_c onto the curved surface's, matched by the edge's end points; the tets were built
    # on Γ_c's straight triangles, and curving only Γ_c's midside nodes can turn a thin neighbour inside out,
    # so the curving is spread into the fluid by the ALE extension (its stiffening keeps the small elements
    # at Γ_c nearly rigid)
    _, old_of_new = cKDTree(x_um.T).query(fluid.doflocs[:, :fluid.nvertices].T * 1e6)
    f_if = boundary_nodes(fluid, "interface")
    curving = np.zeros((3, fluid.doflocs.shape[1]))
    for e in np.unique(fluid.f2e[:, fluid.boundaries["interface"]]):
        a, b = sorted(int(old_of_new[v]) for v in fluid.edges[:, e])
        node = fluid.nvertices + e
        curving[:, node] = midside_m[(a, b)] - fluid.doflocs[:, node]
    spread = MeshMotion(fluid, f_if).extend(curving[:, f_if])
    fluid = replace(fluid, doflocs=fluid.doflocs + spread)
    f_if = boundary_nodes(fluid, "interface")
    target = np.asarray(interface_points_m, float)
    dist, idx = cKDTree(fluid.doflocs[:, f_if].T).query(target.T)
    if np.max(dist) > 1e-9 * radius_um * 1e-6 or np.unique(idx).size != idx.size:
        raise RuntimeError("the remeshed fluid does not share the cell's interface nodes")
    return fluid, f_if[idx]


def _snap_to_side_wall(p, nodes, wall):
    """Project the nodes (columns of p [µm]) lying on a segment of the side-wall polyline onto its plane."""
    for (x0, y0), (x1, y1) in zip(wall[:-1], wall[1:]):
        t = np.array([x1 - x0, y1 - y0])
        length = float(np.hypot(*t))
        t /= length
        d = p[:2, nodes] - np.array([[x0], [y0]])
        s = t @ d
        off = t[0] * d[1] - t[1] * d[0]
        on = (np.abs(off) < 1e-6 * length) & (s > -1e-6 * length) & (s < length * (1 + 1e-6))
        p[0, nodes[on]] = x0 + s[on] * t[0]
        p[1, nodes[on]] = y0 + s[on] * t[1]


def _gmsh_fill_boundary(x_um, tri_if, sizes, a, wall, hh):
    """Fluid tetrahedra of the quarter duct around the cell surface ``tri_if`` (3, n) (vertex indices
    into ``x_um`` [µm]), which is kept as it is. The duct: the side wall's polyline ``wall`` (K, 2)
    (x, y) [µm] from the inflow to the outflow plane, the top z = ``hh``, the symmetry planes y = 0 and
    z = 0. The flat faces are triangulated afresh, their edges on Γ_c running through Γ_c's vertices.
    Returns vertices (3, N) [µm], tets (4, M) and the named boundary triangles in the new numbering."""
    import gmsh

    with gmsh_model("fluid_refill"):
        nodes = np.unique(tri_if)
        tol = 1e-9 * a
        x = x_um
        on_axis = nodes[(np.abs(x[1, nodes]) < tol) & (np.abs(x[2, nodes]) < tol)]
        if on_axis.size != 2:
            raise RuntimeError(f"the cell surface meets the channel axis in {on_axis.size} vertices, not 2")
        rear, front = sorted(on_axis.tolist(), key=lambda v: x[0, v])
        centre_x = 0.5 * (x[0, rear] + x[0, front])

        def outline(k):  # Γ_c's vertices in the plane x_k = 0, rear → front (by the angle from the rear)
            v = nodes[np.abs(x[k, nodes]) < tol]
            other = 2 if k == 1 else 1
            ang = np.arctan2(np.abs(x[other, v]), -(x[0, v] - centre_x))
            return v[np.argsort(ang)]

        geo = gmsh.model.geo
        pt = {}

        def point(v):
            if v not in pt:
                pt[v] = geo.addPoint(*(float(c) for c in x[:, v]))
            return pt[v]

        def chain(vs):
            return [geo.addLine(point(int(p)), point(int(q))) for p, q in zip(vs[:-1], vs[1:])]

        out_y, out_z = outline(1), outline(2)
        if out_y[0] != rear or out_y[-1] != front or out_z[0] != rear or out_z[-1] != front:
            raise RuntimeError("the cell outline on a symmetry plane does not run from the rear to the front")
        c_y, c_z = chain(out_y), chain(out_z)
        x_in, x_out = float(wall[0, 0]), float(wall[-1, 0])
        bottom = [geo.addPoint(float(xk), float(yk), 0.0) for xk, yk in wall]  # side wall at z = 0
        top = [geo.addPoint(float(xk), float(yk), hh) for xk, yk in wall]  # side wall at z = hh
        i0, iz = geo.addPoint(x_in, 0.0, 0.0), geo.addPoint(x_in, 0.0, hh)
        o0, oz = geo.addPoint(x_out, 0.0, 0.0), geo.addPoint(x_out, 0.0, hh)
        line = geo.addLine
        axis_up, axis_down = line(i0, point(rear)), line(point(front), o0)
        i_y, i_z, i_zy = line(i0, bottom[0]), line(i0, iz), line(iz, top[0])
        o_y, o_z, o_zy = line(o0, bottom[-1]), line(o0, oz), line(oz, top[-1])
        x_z = line(iz, oz)
        b_k = [line(p, q) for p, q in zip(bottom[:-1], bottom[1:])]
        t_k = [line(p, q) for p, q in zip(top[:-1], top[1:])]
        v_k = [line(p, q) for p, q in zip(bottom, top)]
        plane = lambda curves: geo.addPlaneSurface([geo.addCurveLoop(curves)])
        flat = {
            # z = 0 (x–y plane): axis, Γ_c outline, axis, outflow edge, side wall back, inflow edge
            "symmetry_z": plane([axis_up] + c_z + [axis_down, o_y] + [-c for c in b_k[::-1]] + [-i_y]),
            "symmetry_y": plane([axis_up] + c_y + [axis_down, o_z, -x_z, -i_z]),
            "inlet": plane([i_y, v_k[0], -i_zy, -i_z]),
            "outlet": plane([o_y, v_k[-1], -o_zy, -o_z]),
            "wall_top": plane([i_zy] + t_k + [-o_zy, -x_z]),
        }
        for k, (b, t) in enumerate(zip(b_k, t_k)):
            flat[f"wall_side{k}"] = plane([b, v_k[k + 1], -t, -v_k[k]])
        geo.synchronize()
        for c in c_y + c_z:
            gmsh.model.mesh.setTransfiniteCurve(c, 2)
        s_if = gmsh.model.addDiscreteEntity(2)
        tag0 = 10**7  # the discrete surface's node tags, apart from those gmsh gives the flat faces
        gmsh.model.mesh.addNodes(2, s_if, (nodes + tag0).tolist(), x[:, nodes].T.ravel().tolist())
        gmsh.model.mesh.addElementsByType(s_if, 2, [], (tri_if.T.ravel() + tag0).tolist())
        surfaces = dict(flat, interface=s_if)
        frame = (centre_x, float(np.max(wall[:, 1])))
        half = min(float(np.min(wall[:, 1])), hh)
        _size_field(s_if, sizes, a, half, frame)
        gmsh.model.mesh.generate(2)
        # the flat faces' nodes on Γ_c's outline coincide with the discrete surface's: merge them
        gmsh.model.mesh.removeDuplicateNodes()
        X, faces = _read_triangles(surfaces)
        gmsh.model.remove()
        if faces["interface"].shape[1] != tri_if.shape[1]:
            raise RuntimeError("gmsh changed the cell surface's triangulation while remeshing the fluid")
        faces["wall"] = np.hstack([faces.pop(k) for k in list(faces) if k.startswith("wall_")])
        # a volume bounded by discrete surfaces keeps their triangles exactly
        gmsh.model.add("fluid_refill_volume")
        used = np.unique(np.concatenate([f.ravel() for f in faces.values()]))
        discrete = {}
        for name in FLUID_BOUNDARIES_3D:
            s = gmsh.model.addDiscreteEntity(2)
            if not discrete:  # node tags are global; classify every boundary node on the first surface
                gmsh.model.mesh.addNodes(2, s, (used + 1).tolist(), X[:, used].T.ravel().tolist())
            gmsh.model.mesh.addElementsByType(s, 2, [], (faces[name].T.ravel() + 1).tolist())
            discrete[name] = s
        vol = gmsh.model.geo.addVolume([gmsh.model.geo.addSurfaceLoop(list(discrete.values()))])
        gmsh.model.geo.synchronize()
        _size_field(discrete["interface"], sizes, a, half, frame)
        gmsh.model.mesh.generate(3)
        p, new_tris = _read_triangles(discrete)
        etypes, _, enodes = gmsh.model.mesh.getElements(3, vol)
        if 4 not in list(etypes):
            raise RuntimeError("gmsh produced no tetrahedra")
        tags, _, _ = gmsh.model.mesh.getNodes()
        index = np.zeros(int(tags.max()) + 1, dtype=np.int64)
        index[tags.astype(np.int64)] = np.arange(tags.size)
        tets = index[np.asarray(enodes[list(etypes).index(4)], dtype=np.int64)].reshape(-1, 4).T
    return p, tets, new_tris


def _read_triangles(surfaces: dict):
    """All mesh nodes (3, N) of the current gmsh model and each named surface's triangles (3, n_k) in
    that numbering."""
    import gmsh

    tags, coords, _ = gmsh.model.mesh.getNodes()
    index = np.zeros(int(tags.max()) + 1, dtype=np.int64)
    index[tags.astype(np.int64)] = np.arange(tags.size)
    faces = {}
    for name, s in surfaces.items():
        etypes, _, enodes = gmsh.model.mesh.getElements(2, s)
        faces[name] = index[np.asarray(enodes[list(etypes).index(2)], dtype=np.int64)].reshape(-1, 3).T
    return coords.reshape(-1, 3).T.copy(), faces


def _size_field(interface_surface: int, sizes: dict, a: float, half: float, frame: tuple) -> None:
    """Background size [µm] of the refilled fluid: graded from Γ_c, refined at the walls near the cell.

    ``half``: the narrowest half-side of the channel [µm]; ``frame`` = (x of the cell centre, largest y
    of the side wall) [µm]."""
    th = _distance_threshold("SurfacesList", [interface_surface], sizes["interface"], sizes["far"],
                             2.5 * half + 0.5 * a)
    _background_size([th], sizes, a, half, half, centre_x=frame[0], y_max=frame[1])


def _background_size(fields: list, sizes: dict, a: float, hw: float, hh: float, *, centre_x: float = 0.0,
                     y_max: float = None) -> None:
    """The minimum of ``fields`` and the wall refinement near the cell as gmsh's background size, and
    the tetrahedral meshing options (sizes from the field only)."""
    import gmsh

    field = gmsh.model.mesh.field
    # walls near the cell: the gap carries the highest shear rates
    wall_near = field.add("Box")
    field.setNumber(wall_near, "VIn", sizes["wall"])
    field.setNumber(wall_near, "VOut", sizes["far"])
    field.setNumber(wall_near, "XMin", centre_x - (a + min(hw, hh)))
    field.setNumber(wall_near, "XMax", centre_x + a + min(hw, hh))
    field.setNumber(wall_near, "YMin", -1.0)
    field.setNumber(wall_near, "YMax", 2.0 * (hw if y_max is None else y_max))
    field.setNumber(wall_near, "ZMin", -1.0)
    field.setNumber(wall_near, "ZMax", 2.0 * hh)
    field.setNumber(wall_near, "Thickness", min(hw, hh))
    total = field.add("Min")
    field.setNumbers(total, "FieldsList", list(fields) + [wall_near])
    field.setAsBackgroundMesh(total)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.Algorithm", 6)
    gmsh.option.setNumber("Mesh.Algorithm3D", 1)
    gmsh.option.setNumber("Mesh.Optimize", 1)
    gmsh.option.setNumber("Mesh.OptimizeNetgen", 1)
