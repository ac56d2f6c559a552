"""Meshes of a spherical cell on the axis of a cylindrical channel (seed §3.2.4).

The axisymmetric meridian plane (x along the flow, r ≥ 0 radial) holds a
half-disk cell of radius ``a`` centred at the origin inside the rectangle
``[-L_up, L_down] × [0, R]``, R the equivalent channel radius (1.094 × the
square width in diameter, seed §3.4). gmsh meshes both regions at once, so the
fluid and the cell share every node on the interface Γ_c (boundary-fitted, as
the seed's ALE approach requires); the element size grows with the distance
from the cell (graded) and is refined towards the channel wall where the gap
between cell and wall carries the highest shear rates.

The gmsh triangles are returned as two quadratic scikit-fem meshes
(:class:`skfem.MeshTri2`): the fluid and the cell, with the midside nodes on
Γ_c snapped onto the exact circle, so the undeformed cell is round to the
accuracy of the quadratic geometry (a straight-sided mesh would give the
undeformed cell a spurious deformation of order (h/a)²). The two meshes share
the P2 nodes on Γ_c; :class:`CellChannelMesh` keeps the index maps.

SI units inside (metres); the builder takes µm.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from rtdc_analysis.sim.gmshtools import gmsh_model
from rtdc_analysis.sim.meshtools import boundary_nodes

__all__ = ["CellChannelMesh", "build_cell_channel_mesh", "mesh_sizes_for_level", "remesh_fluid_around"]

#: boundary tags of the fluid mesh
FLUID_BOUNDARIES = ("inlet", "outlet", "wall", "axis", "interface")
#: boundary tags of the cell mesh
CELL_BOUNDARIES = ("axis", "interface")


@dataclass
class CellChannelMesh:
    """A fluid mesh and a cell mesh in the meridian plane, sharing Γ_c.

    Attributes
    ----------
    fluid, cell
        :class:`skfem.MeshTri2` in metres with named boundaries
        (fluid: inlet, outlet, wall, axis, interface; cell: axis, interface).
    fluid_interface_nodes, cell_interface_nodes
        P2 node indices (columns of ``mesh.doflocs``) of the same interface
        points in both meshes, ordered along Γ_c from the rear (x = −a) to
        the front (x = +a) of the cell.
    cell_centre_node
        Cell-mesh node at the cell centre (0, 0); its axial displacement is
        held at zero so the cell does not drift in the co-moving frame.
    radius_m, channel_radius_m, upstream_m, downstream_m
        Geometry in metres.
    sizes_m
        Element sizes used (``interface``, ``cell``, ``wall``, ``far``).
    geometry
        ``"axisymmetric"`` (this module: meridian plane, :class:`skfem.MeshTri2`)
        or ``"square3d"`` (:mod:`.cellmesh3d`: quarter of a rectangular duct,
        :class:`skfem.MeshTet2`; ``channel_radius_m`` is then the smaller
        half-side, and the interface nodes are ordered lexicographically).
    channel_half_width_m, channel_half_height_m
        Half-sides of the rectangular duct (``"square3d"`` only).
    """

    fluid: object
    cell: object
    fluid_interface_nodes: np.ndarray
    cell_interface_nodes: np.ndarray
    cell_centre_node: int
    radius_m: float
    channel_radius_m: float
    upstream_m: float
    downstream_m: float
    sizes_m: dict = field(default_factory=dict)
    geometry: str = "axisymmetric"
    channel_half_width_m: Optional[float] = None
    channel_half_height_m: Optional[float] = None

    @property
    def dim(self) -> int:
        """Spatial dimension of the meshes (2 for the meridian plane, 3 for the quarter duct)."""
        return int(self.fluid.doflocs.shape[0])

    @property
    def n_elements(self) -> int:
        return int(self.fluid.t.shape[1] + self.cell.t.shape[1])


def mesh_sizes_for_level(level: int, radius_um: float, channel_radius_um: float) -> dict:
    """Element sizes [µm] for a mesh level (each level halves every size).

    Level 0 puts 12 elements on the half circumference of the cell; level
    ``k`` puts 12·2^k. The fluid far from the cell is ~6× coarser than Γ_c
    and the wall ~2.5× coarser, so the gap between cell and wall is resolved
    by a few elements at every level.
    """
    if level < 0:
        raise ValueError(f"mesh level must be ≥ 0, got {level}")
    n_arc = 12 * 2**level
    h_interface = np.pi * radius_um / n_arc
    gap = max(channel_radius_um - radius_um, 0.05 * channel_radius_um)
    return {
        "interface": h_interface,
        "cell": 2.0 * h_interface,
        "wall": min(2.5 * h_interface, gap / 2.0),
        "far": min(6.0 * h_interface, channel_radius_um / 3.0),
    }


def build_cell_channel_mesh(
    radius_um: float,
    channel_radius_um: float,
    *,
    level: int = 1,
    upstream_um: float | None = None,
    downstream_um: float | None = None,
    sizes_um: dict | None = None,
) -> CellChannelMesh:
    """Mesh a spherical cell of radius ``radius_um`` centred on the axis.

    Parameters
    ----------
    radius_um
        Undeformed cell radius a [µm].
    channel_radius_um
        Equivalent channel radius R [µm] (10.94 µm for a 20 µm square channel).
    level
        Mesh level (see :func:`mesh_sizes_for_level`); ignored where
        ``sizes_um`` gives explicit sizes.
    upstream_um, downstream_um
        Channel length before and after the cell centre [µm]; default 4·R
        each. Measured at r = 5 µm, E = 1.5 kPa: ±4R gives D within 0.03 %
        and U within 1e-7 of ±8R; ±2R changes D by 0.2 % (benchmarks/README.md).
    sizes_um
        Optional element sizes [µm] overriding the level (keys ``interface``,
        ``cell``, ``wall``, ``far``).
    """
    if not (radius_um > 0 and channel_radius_um > 0):
        raise ValueError(f"radii must be positive, got cell {radius_um} µm, channel {channel_radius_um} µm")
    if radius_um >= channel_radius_um:
        raise ValueError(
            f"cell radius {radius_um} µm does not fit into the channel of radius {channel_radius_um} µm"
        )
    up = 4.0 * channel_radius_um if upstream_um is None else float(upstream_um)
    down = 4.0 * channel_radius_um if downstream_um is None else float(downstream_um)
    if up <= radius_um or down <= radius_um:
        raise ValueError("the channel must extend beyond the cell up- and downstream")
    sizes = dict(mesh_sizes_for_level(level, radius_um, channel_radius_um))
    if sizes_um:
        sizes.update(sizes_um)

    p, tri, tri_tag, edges = _gmsh_triangles(radius_um, channel_radius_um, up, down, sizes)
    scale = 1e-6
    fluid, fluid_nodes = _submesh(p * scale, tri[:, tri_tag == 1], edges, FLUID_BOUNDARIES)
    cell, cell_nodes = _submesh(p * scale, tri[:, tri_tag == 2], edges, CELL_BOUNDARIES)
    a = radius_um * scale
    fluid = _snap_interface(fluid, a)
    cell = _snap_interface(cell, a)

    f_if = boundary_nodes(fluid, "interface")
    c_if = boundary_nodes(cell, "interface")
    f_order = np.argsort(-_polar_angle(fluid.doflocs[:, f_if]))
    c_order = np.argsort(-_polar_angle(cell.doflocs[:, c_if]))
    f_if, c_if = f_if[f_order], c_if[c_order]
    if f_if.size != c_if.size or not np.allclose(
        fluid.doflocs[:, f_if], cell.doflocs[:, c_if], atol=1e-9 * a
    ):
        raise RuntimeError("fluid and cell meshes do not share the interface nodes")
    return cell_channel_mesh(fluid, cell, f_if, c_if, a, channel_radius_um * scale, up * scale, down * scale,
                             {k: v * scale for k, v in sizes.items()})


def cell_channel_mesh(fluid, cell, f_if, c_if, radius_m: float, channel_radius_m: float, upstream_m: float,
                      downstream_m: float, sizes_m: dict, **geometry) -> "CellChannelMesh":
    """The :class:`CellChannelMesh` of matched fluid/cell meshes (interface nodes in matching order);
    finds the cell's centre node. ``geometry``: the 3D duct's fields."""
    centre = np.flatnonzero(np.all(np.abs(cell.doflocs) < 1e-9 * radius_m, axis=0))
    if centre.size != 1:
        raise RuntimeError("the cell mesh has no node at its centre")
    return CellChannelMesh(fluid=fluid, cell=cell, fluid_interface_nodes=f_if, cell_interface_nodes=c_if,
                           cell_centre_node=int(centre[0]), radius_m=radius_m, channel_radius_m=channel_radius_m,
                           upstream_m=upstream_m, downstream_m=downstream_m, sizes_m=sizes_m, **geometry)


def _polar_angle(xy: np.ndarray) -> np.ndarray:
    return np.arctan2(xy[1], xy[0])


def _gmsh_triangles(a, R, up, down, sizes):
    """Run gmsh; return vertices (2, N) [µm], triangles (3, M), region tags, tagged edges."""
    import gmsh

    with gmsh_model("cell_in_channel"):
        geo = gmsh.model.geo
        pt = {
            "in0": geo.addPoint(-up, 0, 0),
            "rear": geo.addPoint(-a, 0, 0),
            "centre": geo.addPoint(0, 0, 0),
            "front": geo.addPoint(a, 0, 0),
            "out0": geo.addPoint(down, 0, 0),
            "out1": geo.addPoint(down, R, 0),
            "in1": geo.addPoint(-up, R, 0),
            "top": geo.addPoint(0, a, 0),
        }
        ln = {
            "axis_up": geo.addLine(pt["in0"], pt["rear"]),
            "axis_cell_rear": geo.addLine(pt["rear"], pt["centre"]),
            "axis_cell_front": geo.addLine(pt["centre"], pt["front"]),
            "axis_down": geo.addLine(pt["front"], pt["out0"]),
            "outlet": geo.addLine(pt["out0"], pt["out1"]),
            "wall": geo.addLine(pt["out1"], pt["in1"]),
            "inlet": geo.addLine(pt["in1"], pt["in0"]),
            "arc_front": geo.addCircleArc(pt["front"], pt["centre"], pt["top"]),
            "arc_rear": geo.addCircleArc(pt["top"], pt["centre"], pt["rear"]),
        }
        fluid_loop = geo.addCurveLoop(
            [ln["axis_up"], -ln["arc_rear"], -ln["arc_front"], ln["axis_down"], ln["outlet"], ln["wall"], ln["inlet"]]
        )
        cell_loop = geo.addCurveLoop(
            [ln["axis_cell_rear"], ln["axis_cell_front"], ln["arc_front"], ln["arc_rear"]]
        )
        fluid_surf = geo.addPlaneSurface([fluid_loop])
        cell_surf = geo.addPlaneSurface([cell_loop])
        geo.synchronize()
        gmsh.model.addPhysicalGroup(2, [fluid_surf], 1)
        gmsh.model.addPhysicalGroup(2, [cell_surf], 2)
        groups = {
            "inlet": [ln["inlet"]],
            "outlet": [ln["outlet"]],
            "wall": [ln["wall"]],
            "axis": [ln["axis_up"], ln["axis_down"], ln["axis_cell_rear"], ln["axis_cell_front"]],
            "interface": [ln["arc_front"], ln["arc_rear"]],
        }
        for i, (name, curves) in enumerate(groups.items()):
            gmsh.model.addPhysicalGroup(1, curves, 10 + i, name)

        field = gmsh.model.mesh.field
        cell_only, fluid_only = _interface_size_fields(2, groups["interface"], cell_surf, fluid_surf, sizes,
                                                       fluid_grading_um=2.5 * R, cell_grading_um=0.5 * a,
                                                       sampling=400)
        wall_near_cell = _wall_size_field(groups["wall"], sizes, a, R)
        total = field.add("Min")
        field.setNumbers(total, "FieldsList", [cell_only, fluid_only, wall_near_cell])
        p, tris, edges = _generate_triangles(total, (fluid_surf, cell_surf), groups)
        tri_tags = [np.full(conn.shape[1], region) for region, conn in zip((1, 2), tris)]
    return p, np.hstack(tris), np.concatenate(tri_tags), edges


def _interface_size_fields(dim: int, interface, cell_entity: int, fluid_entity: int, sizes: dict, *,
                           fluid_grading_um: float, cell_grading_um: float, sampling: int):
    """gmsh size fields graded from the cell surface Γ_c, one for the cell and one for the fluid.

    ``dim`` is the mesh dimension (2: Γ_c is curves, regions are surfaces;
    3: Γ_c is surfaces, regions are volumes). The size grows from
    ``sizes["interface"]`` on Γ_c to ``sizes["far"]`` over
    ``fluid_grading_um`` in the fluid and to ``sizes["cell"]`` over
    ``cell_grading_um`` inside the cell (its stresses are smooth there).
    Returns the tags of the (cell, fluid) restricted fields.
    """
    import gmsh

    field = gmsh.model.mesh.field
    boundary_list, region_list = ("CurvesList", "SurfacesList") if dim == 2 else ("SurfacesList", "VolumesList")
    d_if = field.add("Distance")
    field.setNumbers(d_if, boundary_list, list(interface))
    field.setNumber(d_if, "Sampling", sampling)
    graded = {}
    for region, size_max, dist_max in (("fluid", sizes["far"], fluid_grading_um),
                                        ("cell", sizes["cell"], cell_grading_um)):
        th = field.add("Threshold")
        field.setNumber(th, "InField", d_if)
        field.setNumber(th, "SizeMin", sizes["interface"])
        field.setNumber(th, "SizeMax", size_max)
        field.setNumber(th, "DistMin", 0.0)
        field.setNumber(th, "DistMax", dist_max)
        graded[region] = th
    restricted = []
    for region, entity in (("cell", cell_entity), ("fluid", fluid_entity)):
        tag = field.add("Restrict")
        field.setNumber(tag, "InField", graded[region])
        field.setNumbers(tag, region_list, [entity])
        restricted.append(tag)
    return tuple(restricted)


def _distance_threshold(list_name: str, entities, size_min: float, size_max: float, dist_max: float,
                        sampling: Optional[int] = None) -> int:
    """gmsh size field [µm] growing linearly from ``size_min`` on ``entities`` (``list_name``:
    "CurvesList" or "SurfacesList") to ``size_max`` at the distance ``dist_max``. Returns its tag."""
    import gmsh

    field = gmsh.model.mesh.field
    dist = field.add("Distance")
    field.setNumbers(dist, list_name, list(entities))
    if sampling is not None:
        field.setNumber(dist, "Sampling", sampling)
    th = field.add("Threshold")
    field.setNumber(th, "InField", dist)
    field.setNumber(th, "SizeMin", size_min)
    field.setNumber(th, "SizeMax", size_max)
    field.setNumber(th, "DistMin", 0.0)
    field.setNumber(th, "DistMax", dist_max)
    return th


def _wall_size_field(wall_curves, sizes: dict, a: float, R: float) -> int:
    """gmsh size field [µm]: ``sizes["wall"]`` at the channel wall, growing to ``sizes["far"]`` over R/2,
    and only near the cell (|x| < a + R): the gap carries the highest shear rates. Returns its tag."""
    import gmsh

    field = gmsh.model.mesh.field
    th_wall = _distance_threshold("CurvesList", wall_curves, sizes["wall"], sizes["far"], 0.5 * R, sampling=400)
    d_x = field.add("MathEval")
    field.setString(d_x, "F", f"{sizes['far']} * Max(0, Fabs(x) - {a + R}) / {R}")
    wall_near_cell = field.add("Max")
    field.setNumbers(wall_near_cell, "FieldsList", [th_wall, d_x])
    return wall_near_cell


def _generate_triangles(background_field: int, surfaces, groups: dict):
    """Mesh the current gmsh model in 2D under ``background_field`` and read it back.

    Frontal-Delaunay (well-shaped triangles) sized only by the background
    field, then Laplace smoothing. Returns node coordinates (2, N) in the
    model's units, one (3, T) triangle array per surface of ``surfaces`` and
    the (2, E) edges of every named curve group of ``groups``, all in one
    node numbering.
    """
    import gmsh

    gmsh.model.mesh.field.setAsBackgroundMesh(background_field)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.Algorithm", 6)
    gmsh.model.mesh.generate(2)
    gmsh.model.mesh.optimize("Laplace2D")
    tags, coords, _ = gmsh.model.mesh.getNodes()
    index = np.zeros(int(tags.max()) + 1, dtype=np.int64)
    index[tags.astype(np.int64)] = np.arange(tags.size)
    p = coords.reshape(-1, 3)[:, :2].T.copy()
    tris = []
    for surf in surfaces:
        _, _, enodes = gmsh.model.mesh.getElements(2, surf)
        tris.append(index[np.asarray(enodes[0], dtype=np.int64)].reshape(-1, 3).T)
    edges = {}
    for name, curves in groups.items():
        segs = []
        for c in curves:
            _, _, enodes = gmsh.model.mesh.getElements(1, c)
            segs.append(index[np.asarray(enodes[0], dtype=np.int64)].reshape(-1, 2).T)
        edges[name] = np.hstack(segs)
    return p, tris, edges


def _submesh(p, tri, edges, names):
    """MeshTri2 of the given triangles (compact node numbering) with named boundaries."""
    from skfem import MeshTri1, MeshTri2

    used = np.unique(tri)
    local = -np.ones(p.shape[1], dtype=np.int64)
    local[used] = np.arange(used.size)
    t = np.ascontiguousarray(local[tri])
    # counter-clockwise orientation for positive Jacobians
    x, y = p[:, used][0], p[:, used][1]
    area2 = (x[t[1]] - x[t[0]]) * (y[t[2]] - y[t[0]]) - (x[t[2]] - x[t[0]]) * (y[t[1]] - y[t[0]])
    flip = area2 < 0
    t[1, flip], t[2, flip] = t[2, flip].copy(), t[1, flip].copy()
    m1 = MeshTri1(np.ascontiguousarray(p[:, used]), t)
    facet_key = {tuple(sorted(f)): i for i, f in enumerate(m1.facets.T.tolist())}
    boundaries = {}
    for name in names:
        segs = local[edges[name]]
        segs = segs[:, np.all(segs >= 0, axis=0)]
        ids = [facet_key.get(tuple(sorted(s))) for s in segs.T.tolist()]
        ids = np.array([i for i in ids if i is not None], dtype=np.int64)
        boundaries[name] = ids
    m2 = MeshTri2.from_mesh(m1)
    m2 = m2.with_boundaries(boundaries)
    return m2, used


def _snap_interface(mesh, a):
    """Move the midside nodes of Γ_c onto the circle of radius ``a``."""
    from dataclasses import replace

    nodes = mesh.dofs.get_facet_dofs(mesh.boundaries["interface"]).flatten()
    doflocs = mesh.doflocs.copy()
    doflocs[:, nodes] *= a / np.linalg.norm(doflocs[:, nodes], axis=0)
    return replace(mesh, doflocs=doflocs)


def remesh_fluid_around(mesh: CellChannelMesh, cell_interface_positions_m: np.ndarray) -> CellChannelMesh:
    """A new fluid mesh around the *deformed* cell; the cell mesh stays (its reference configuration).

    ``cell_interface_positions_m`` (2, n_interface): the deformed positions of
    ``mesh.cell_interface_nodes`` [m]. The new fluid boundary Γ_c runs
    through exactly those points: one straight gmsh segment between
    consecutive deformed interface vertices (so gmsh adds no node on Γ_c),
    whose midside node is then put on the cell's deformed midside node — the
    fluid's quadratic interface edges coincide with the cell's deformed ones
    and the two meshes still share every interface node. The element sizes
    are those of ``mesh.sizes_m``. The stationary fluid has no history, so a
    fresh, well-shaped mesh replaces the ALE-moved one when the latter gets
    distorted (:func:`rtdc_analysis.sim.stationary.solve_stationary`).

    Returns a :class:`CellChannelMesh` whose ``fluid`` is the new mesh (the
    deformed state is its reference) and whose ``cell`` is ``mesh.cell``.
    """
    from dataclasses import replace

    from scipy.spatial import cKDTree

    cell = mesh.cell
    c_if = np.asarray(mesh.cell_interface_nodes)
    pos = np.asarray(cell_interface_positions_m, dtype=float)
    if pos.shape != (2, c_if.size):
        raise ValueError(f"need (2, {c_if.size}) interface positions, got {pos.shape}")
    is_vertex = c_if < cell.nvertices
    # cell_interface_nodes run rear → front (polar angle of the reference positions)
    verts = c_if[is_vertex]
    vpos_um = pos[:, is_vertex] * 1e6
    if abs(vpos_um[1, 0]) > 1e-9 or abs(vpos_um[1, -1]) > 1e-9:
        raise ValueError("the deformed interface must start and end on the axis (r = 0)")
    sizes_um = {k: v * 1e6 for k, v in mesh.sizes_m.items()}
    R = mesh.channel_radius_m * 1e6
    up, down = mesh.upstream_m * 1e6, mesh.downstream_m * 1e6
    p, tri, edges = _gmsh_fluid_around(vpos_um, R, up, down, sizes_um, mesh.radius_m * 1e6)
    fluid, _ = _submesh(p * 1e-6, tri, edges, FLUID_BOUNDARIES)
    # midside nodes of Γ_c onto the cell's deformed midside nodes (matched by their edge's end points)
    cell_facets = cell.boundaries["interface"]
    ends = np.sort(cell.facets[:, cell_facets], axis=0)
    mids = cell.dofs.facet_dofs[0, cell_facets]
    node_pos = np.zeros((2, cell.doflocs.shape[1]))
    node_pos[:, c_if] = pos
    f_facets = fluid.boundaries["interface"]
    tree = cKDTree(pos[:, is_vertex].T)
    dist, vi = tree.query(fluid.doflocs[:, fluid.facets[:, f_facets].ravel()].T)
    if np.max(dist) > 1e-9 * mesh.radius_m:
        raise RuntimeError("the remeshed fluid interface does not run through the cell's deformed vertices")
    fluid_ends = np.sort(verts[vi].reshape(2, -1), axis=0)
    key = {(int(a), int(b)): int(m) for a, b, m in zip(ends[0], ends[1], mids)}
    doflocs = fluid.doflocs.copy()
    f_mids = fluid.dofs.facet_dofs[0, f_facets]
    for (a, b), fm in zip(fluid_ends.T.tolist(), f_mids):
        doflocs[:, fm] = node_pos[:, key[(a, b)]]
    fluid = replace(fluid, doflocs=doflocs)
    f_if = boundary_nodes(fluid, "interface")
    dist, idx = cKDTree(fluid.doflocs[:, f_if].T).query(pos.T)
    if np.max(dist) > 1e-9 * mesh.radius_m or np.unique(idx).size != idx.size:
        raise RuntimeError("the remeshed fluid does not share the cell's interface nodes")
    return replace(mesh, fluid=fluid, fluid_interface_nodes=f_if[idx])


def _gmsh_fluid_around(vertices_um, R, up, down, sizes, a):
    """gmsh triangles of the fluid outside a polygonal cell outline (rear → front vertices on/above the axis)."""
    import gmsh

    with gmsh_model("fluid_around_cell"):
        geo = gmsh.model.geo
        vp = [geo.addPoint(float(x), float(y), 0) for x, y in vertices_um.T]
        in0, out0 = geo.addPoint(-up, 0, 0), geo.addPoint(down, 0, 0)
        out1, in1 = geo.addPoint(down, R, 0), geo.addPoint(-up, R, 0)
        interface = [geo.addLine(vp[i], vp[i + 1]) for i in range(len(vp) - 1)]
        axis_up, axis_down = geo.addLine(in0, vp[0]), geo.addLine(vp[-1], out0)
        outlet, wall, inlet = geo.addLine(out0, out1), geo.addLine(out1, in1), geo.addLine(in1, in0)
        loop = geo.addCurveLoop([axis_up] + interface + [axis_down, outlet, wall, inlet])
        surf = geo.addPlaneSurface([loop])
        geo.synchronize()
        for c in interface:
            gmsh.model.mesh.setTransfiniteCurve(c, 2)
        groups = {"inlet": [inlet], "outlet": [outlet], "wall": [wall], "axis": [axis_up, axis_down],
                  "interface": interface}
        gmsh.model.addPhysicalGroup(2, [surf], 1)
        for i, (name, curves) in enumerate(groups.items()):
            gmsh.model.addPhysicalGroup(1, curves, 10 + i, name)
        field = gmsh.model.mesh.field
        th_if = _distance_threshold("CurvesList", interface, sizes["interface"], sizes["far"], 2.5 * R, sampling=20)
        wall_near_cell = _wall_size_field([wall], sizes, a, R)
        total = field.add("Min")
        field.setNumbers(total, "FieldsList", [th_if, wall_near_cell])
        p, (tri,), edges = _generate_triangles(total, (surf,), groups)
    return p, tri, edges
