"""The axisymmetric region of interest of the transient passage, meshed around the cell (seed §3.2.4, Fig. 3.2).

The ROI is the meridian plane (x along the flow, r ≥ 0) of the chip's
axisymmetric funnel model (:func:`rtdc_analysis.sim.geometry.funnel_radius_um`:
the equal-resistance radius of the local w(x) × h duct): the wide inlet
reservoir, the taper into the narrow channel of the equivalent radius
(10.94 µm for 20 × 20 µm, the seed's 1.094 diameter factor, §3.4), the 300 µm
channel, the outlet taper and the outlet reservoir. x = 0 is the channel
inlet. The default ROI runs from x = −200 µm (inside the cylindrical part of
the inlet reservoir, where the chip flow is the developed pipe flow) to
x = 500 µm (inside the cylindrical part of the outlet reservoir, where the
do-nothing outflow condition is exact for developed flow), so a cell between
x = −100 and 400 µm keeps ≥ 4 local radii from both ends.

The seed keeps one mesh and moves a box Ω_f,0 around the cell (ALE) because
remeshing was unstable in 3D. In the axisymmetric plane remeshing is cheap
and robust, and the fluid is quasi-static (no history), so
:func:`mesh_fluid_around_cell` regenerates the fluid mesh with gmsh around the
*current* cell shape at its *current* position, whenever the driver asks
(every time step in :mod:`.transient`): the cell boundary enters gmsh as
fixed points (one mesh edge per cell edge), so the fluid mesh shares every
interface node with the cell's Lagrangian mesh, and the curved (quadratic)
cell edges are copied onto the fluid's midside nodes. There is therefore no
moving region whose edge the cell could touch; what can fail is the gap to
the wall (:func:`wall_gap_um`).

Element size (µm), the minimum of: ``h_if + grade·d`` (d the distance to the
cell surface), ``h_wall + grade·d_wall`` on the wall within one channel
radius of the cell, ``h_wall + grade·d_corner`` at the channel inlet and
outlet corners, and a cap of a third of the local radius.

SI units inside (metres); the dataclass and the builder take µm.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rtdc_analysis.sim.gmshtools import gmsh_model

from rtdc_analysis.sim.geometry import ChipGeometry

__all__ = ["PassageDomain", "FluidMesh", "mesh_fluid_around_cell", "wall_gap_um", "FLUID_BOUNDARIES"]

#: boundary names of the fluid mesh
FLUID_BOUNDARIES = ("inlet", "outlet", "wall", "axis", "interface")


@dataclass(frozen=True)
class PassageDomain:
    """The axisymmetric ROI [x_in, x_out] of the funnel model of ``chip`` (µm).

    ``sizes`` of the mesh are set per cell by :meth:`mesh_sizes_um`.
    """

    chip: ChipGeometry = field(default_factory=ChipGeometry)
    x_in_um: float = -200.0
    x_out_um: float = 500.0

    def __post_init__(self):
        xr0, xo = self.chip.x_reservoir_start_um, self.chip.x_outlet_um
        if not (xr0 <= self.x_in_um < 0.0):
            raise ValueError(f"the ROI inflow plane x_in_um = {self.x_in_um} must lie in the inlet reservoir or "
                             f"taper ({xr0:g} ≤ x < 0 µm)")
        L = self.chip.channel_length_um
        if not (L < self.x_out_um <= xo):
            raise ValueError(f"the ROI outflow plane x_out_um = {self.x_out_um} must lie in the outlet taper or "
                             f"reservoir ({L:g} < x ≤ {xo:g} µm)")

    @property
    def channel_radius_um(self) -> float:
        """Equivalent radius of the narrow channel [µm]."""
        return float(self.radius_um(0.5 * self.chip.channel_length_um))

    @property
    def channel_length_um(self) -> float:
        return float(self.chip.channel_length_um)

    def radius_um(self, x_um):
        """Funnel radius at x [µm] (the wall of the chip's axisymmetric model)."""
        from rtdc_analysis.sim.geometry import funnel_radius_um

        return funnel_radius_um(self.chip, x_um)

    def wall_polygon_um(self) -> np.ndarray:
        """(n, 2) wall vertices (x, r) [µm] from x_in to x_out (the funnel's kinks inside)."""
        from rtdc_analysis.sim.geometry import funnel_profile_um

        xs, _ = funnel_profile_um(self.chip)
        inner = xs[(xs > self.x_in_um) & (xs < self.x_out_um)]
        x = np.unique(np.concatenate([[self.x_in_um], inner, [self.x_out_um]]))
        return np.column_stack([x, self.radius_um(x)])

    def corners_um(self) -> np.ndarray:
        """(2, 2) the channel inlet and outlet corners (x, R) [µm] (the flow's singular points)."""
        R = self.channel_radius_um
        return np.array([[0.0, R], [self.chip.channel_length_um, R]])


def mesh_sizes_um(level: int, radius_um: float, channel_radius_um: float) -> dict:
    """Element sizes [µm] of a mesh level (each level halves the sizes near the cell).

    Level ``k`` puts 12·2^k elements on the half circumference of the cell,
    as :func:`rtdc_analysis.sim.cellmesh.mesh_sizes_for_level` (so the cell
    mesh and the stationary scene's mesh agree); the wall near the cell gets
    2.5× that size, at most half the cell–wall gap.
    """
    if level < 0:
        raise ValueError(f"mesh level must be ≥ 0, got {level}")
    h_if = math.pi * radius_um / (12 * 2**level)
    gap = max(channel_radius_um - radius_um, 0.05 * channel_radius_um)
    return {"interface": h_if, "wall": min(2.5 * h_if, gap / 2.0), "grade": 0.2, "cap_fraction": 1.0 / 3.0}


@dataclass
class FluidMesh:
    """A fluid mesh of the ROI around one cell shape.

    ``mesh``: :class:`skfem.MeshTri2` [m] with boundaries inlet, outlet,
    wall, axis, interface; ``interface_nodes`` (n_if,) the fluid P2 nodes on
    Γ_c in the order of the cell's interface nodes handed to
    :func:`mesh_fluid_around_cell` (vertices first, then midside nodes).
    """

    mesh: object
    interface_nodes: np.ndarray
    sizes_um: dict

    @property
    def n_elements(self) -> int:
        return int(self.mesh.t.shape[1])


def _size_fields(domain: PassageDomain, lines: dict, corner_points: list, interface_um: np.ndarray, sizes: dict):
    """gmsh background field (µm) of the module docstring's element size; returns its tag.

    Native gmsh fields (Distance, Threshold, MathEval, Min/Max) are evaluated in
    C++: a Python size callback costs ~100 µs per call and gmsh calls it
    ~30 000 times per mesh.
    """
    import gmsh

    h_if, h_wall, grade = sizes["interface"], sizes["wall"], sizes["grade"]
    cap = sizes["cap_fraction"]
    poly = np.asarray(interface_um)
    centre_x = 0.5 * (poly[:, 0].min() + poly[:, 0].max())
    half_length = 0.5 * (poly[:, 0].max() - poly[:, 0].min())
    R_c = domain.channel_radius_um
    R_far = float(np.max(domain.wall_polygon_um()[:, 1]))
    L = domain.channel_length_um
    big = 10.0 * R_far
    field = gmsh.model.mesh.field

    def threshold(distance_field, size_min):
        th = field.add("Threshold")
        field.setNumber(th, "InField", distance_field)
        field.setNumber(th, "SizeMin", size_min)
        field.setNumber(th, "SizeMax", size_min + grade * big)
        field.setNumber(th, "DistMin", 0.0)
        field.setNumber(th, "DistMax", big)
        return th

    d_if = field.add("Distance")
    field.setNumbers(d_if, "CurvesList", lines["interface"])
    field.setNumber(d_if, "Sampling", 8)
    near_cell = threshold(d_if, h_if)
    d_wall = field.add("Distance")
    field.setNumbers(d_wall, "CurvesList", lines["wall"])
    field.setNumber(d_wall, "Sampling", 200)
    wall = threshold(d_wall, h_wall)
    # the wall refinement matters only within one channel radius of the cell
    away = field.add("MathEval")
    field.setString(away, "F", f"{big} * Max(0, Fabs(x - ({centre_x})) - {half_length + R_c})")
    wall_near_cell = field.add("Max")
    field.setNumbers(wall_near_cell, "FieldsList", [wall, away])
    d_corner = field.add("Distance")
    field.setNumbers(d_corner, "PointsList", corner_points)
    corners = threshold(d_corner, h_wall)
    # a third of the local radius; linear through the tapers (below the concave funnel radius)
    slope = (R_far - R_c) / domain.chip.taper_length_um
    cap_field = field.add("MathEval")
    field.setString(cap_field, "F", f"{cap} * Min({R_far}, {R_c} + {slope} * Max(0, Max(-x, x - {L})))")
    total = field.add("Min")
    field.setNumbers(total, "FieldsList", [near_cell, wall_near_cell, corners, cap_field])
    return total


def mesh_fluid_around_cell(domain: PassageDomain, interface_vertices_m: np.ndarray,
                           interface_midsides_m: np.ndarray, *, sizes_um: dict) -> FluidMesh:
    """The fluid mesh of the ROI around a cell whose surface is given by its mesh nodes.

    Parameters
    ----------
    interface_vertices_m
        (2, n+1) deformed positions [m] of the cell's interface vertices, in
        order from the rear axis point to the front axis point (both on r = 0).
    interface_midsides_m
        (2, n) deformed positions [m] of the midside nodes of the n interface
        edges (edge k joins vertices k and k+1).
    sizes_um
        :func:`mesh_sizes_um`.

    Returns a :class:`FluidMesh` whose ``interface_nodes`` are the fluid
    nodes of the same points: the n+1 vertices, then the n midside nodes.
    Raises ValueError when the cell leaves the ROI or crosses the wall.
    """
    import gmsh
    from skfem import MeshTri1, MeshTri2

    from rtdc_analysis.sim.cellmesh import _generate_triangles

    V = np.asarray(interface_vertices_m, float) * 1e6
    M = np.asarray(interface_midsides_m, float) * 1e6
    if V.ndim != 2 or V.shape[0] != 2 or M.shape != (2, V.shape[1] - 1):
        raise ValueError(f"interface vertices (2, n+1) and midsides (2, n) expected, got {V.shape} and {M.shape}")
    if abs(V[1, 0]) > 1e-9 or abs(V[1, -1]) > 1e-9:
        raise ValueError("the first and last interface vertices must lie on the axis r = 0")
    if not (V[0].min() > domain.x_in_um and V[0].max() < domain.x_out_um):
        raise ValueError(f"the cell (x from {V[0].min():.1f} to {V[0].max():.1f} µm) is not inside the ROI "
                         f"[{domain.x_in_um:g}, {domain.x_out_um:g}] µm")
    if wall_gap_um(domain, np.hstack([V, M])) <= 0.0:
        raise ValueError("the cell surface crosses the channel wall")
    wall = domain.wall_polygon_um()

    with gmsh_model("passage_roi"):
        geo = gmsh.model.geo
        p_in0 = geo.addPoint(domain.x_in_um, 0, 0)
        p_out0 = geo.addPoint(domain.x_out_um, 0, 0)
        p_if = [geo.addPoint(float(x), float(r), 0) for x, r in V.T]
        # wall from the outlet back to the inlet
        p_wall = [geo.addPoint(float(x), float(r), 0) for x, r in wall[::-1]]
        lines = {"axis": [], "interface": [], "outlet": [], "wall": [], "inlet": []}
        loop = []

        def line(a, b, name):
            tag = geo.addLine(a, b)
            lines[name].append(tag)
            loop.append(tag)
            return tag

        line(p_in0, p_if[0], "axis")
        # counter-clockwise around the fluid: axis, over the cell from rear to front, axis, outlet, wall, inlet
        for k in range(len(p_if) - 1):
            line(p_if[k], p_if[k + 1], "interface")
        line(p_if[-1], p_out0, "axis")
        line(p_out0, p_wall[0], "outlet")
        for k in range(len(p_wall) - 1):
            line(p_wall[k], p_wall[k + 1], "wall")
        line(p_wall[-1], p_in0, "inlet")
        surf = geo.addPlaneSurface([geo.addCurveLoop(loop)])
        for tag in lines["interface"]:
            geo.mesh.setTransfiniteCurve(tag, 2)
        geo.synchronize()
        for i, (name, tags) in enumerate(lines.items()):
            gmsh.model.addPhysicalGroup(1, tags, 10 + i, name)
        gmsh.model.addPhysicalGroup(2, [surf], 1)
        corner_tags = [p_wall[k] for k, (x, r) in enumerate(wall[::-1])
                       if min(abs(x), abs(x - domain.channel_length_um)) < 1e-9]
        total = _size_fields(domain, lines, corner_tags, np.hstack([V, M]).T, sizes_um)
        p, (tri,), edges = _generate_triangles(total, (surf,), lines)

    used = np.unique(tri)
    local = -np.ones(p.shape[1], dtype=np.int64)
    local[used] = np.arange(used.size)
    t = np.ascontiguousarray(local[tri])
    pts = np.ascontiguousarray(p[:, used])
    x, y = pts
    area2 = (x[t[1]] - x[t[0]]) * (y[t[2]] - y[t[0]]) - (x[t[2]] - x[t[0]]) * (y[t[1]] - y[t[0]])
    flip = area2 < 0
    t[1, flip], t[2, flip] = t[2, flip].copy(), t[1, flip].copy()
    m1 = MeshTri1(pts * 1e-6, t)
    facet_key = {tuple(f): i for i, f in enumerate(np.sort(m1.facets, axis=0).T.tolist())}
    boundaries = {}
    for name, segs in edges.items():
        seg = local[segs]
        ids = [facet_key.get(tuple(sorted(s))) for s in seg.T.tolist()]
        if any(i is None for i in ids):
            raise RuntimeError(f"gmsh boundary '{name}' has edges that are not mesh facets")
        boundaries[name] = np.array(ids, dtype=np.int64)
    m2 = MeshTri2.from_mesh(m1).with_boundaries(boundaries)

    # interface vertices: gmsh kept the given points as nodes (one mesh edge per cell edge)
    vert = m2.doflocs[:, : m2.nvertices] * 1e6
    dist = np.hypot(vert[0][None, :] - V[0][:, None], vert[1][None, :] - V[1][:, None])
    v_nodes = np.argmin(dist, axis=1)
    if np.max(dist[np.arange(V.shape[1]), v_nodes]) > 1e-9 * max(1.0, np.abs(V).max()):
        raise RuntimeError("gmsh moved an interface point of the cell")
    # midside node of the facet (v_k, v_k+1) of the fluid mesh
    facet_of = {tuple(sorted(f)): i for i, f in enumerate(m2.facets.T.tolist())}
    mids = np.empty(V.shape[1] - 1, dtype=np.int64)
    for k in range(V.shape[1] - 1):
        f = facet_of.get(tuple(sorted((int(v_nodes[k]), int(v_nodes[k + 1])))))
        if f is None:
            raise RuntimeError("gmsh split an interface edge of the cell")
        mids[k] = m2.dofs.facet_dofs[0, f]
    doflocs = m2.doflocs.copy()
    doflocs[:, mids] = M * 1e-6
    from dataclasses import replace

    m2 = replace(m2, doflocs=doflocs)
    return FluidMesh(m2, np.concatenate([v_nodes, mids]).astype(np.int64), dict(sizes_um))


def wall_gap_um(domain: PassageDomain, points_um: np.ndarray) -> float:
    """Smallest radial distance [µm] between points (2, n) (x, r) [µm] and the funnel wall (negative = outside).

    Radial distance, not the normal distance: conservative by the factor
    cos(wall slope) ≥ 0.5 in the default taper.
    """
    P = np.asarray(points_um, float)
    return float(np.min(domain.radius_um(P[0]) - P[1]))
