"""Chip, duct and funnel geometries and their gmsh meshes (seed Fig. 3.1, §3.2.3–3.2.4).

All lengths in the dataclass are µm; the meshes are returned in metres (SI
inside the solver). gmsh is imported inside the functions that mesh.

API
---
:class:`ChipGeometry`
    the RT-DC chip of Fig. 3.1 in one dataclass: sample inlet Γ_i, two sheath
    inlets Γ_s, an inlet reservoir tapering into the narrow channel
    (20 × 20 × 300 µm by default), an outlet taper and reservoir with the
    outlet Γ_o. The chip depth (``height_um``, 20 µm) is the same everywhere,
    as in the real PDMS chip. x = 0 is the channel inlet (the seed's origin),
    y is across the width, z across the height; the chip is symmetric about
    y = 0 and z = 0. ``.half_outline()`` gives the y ≥ 0 polygon with a
    boundary label per edge; ``.width_at_um(x)`` the local width.
:func:`chip_mesh_2d` (ChipGeometry, ...) -> skfem.MeshTri (y ≥ 0 half, metres)
:func:`chip_mesh_3d` (ChipGeometry, ...) -> skfem.MeshTet (quarter y, z ≥ 0)
:func:`funnel_mesh` (ChipGeometry, ...) -> skfem.MeshTri in the meridian plane
    (x, r) of the axisymmetric funnel with the local equivalent radius.
Boundary names on the meshes: ``sample_inlet``, ``sheath_inlet``,
``outlet``, ``wall`` (side walls; in 3D also the top z = h/2),
``symmetry_y`` (y = 0), ``symmetry_z`` (z = 0, 3D), ``axis`` (funnel r = 0).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np

from rtdc_analysis.sim.gmshtools import gmsh_model

__all__ = [
    "ChipGeometry",
    "chip_mesh_2d",
    "chip_mesh_3d",
    "funnel_mesh",
    "funnel_profile_um",
    "funnel_radius_um",
    "classify_boundary",
]

UM = 1e-6


@dataclass(frozen=True)
class ChipGeometry:
    """The RT-DC chip of seed Fig. 3.1 (all lengths in µm).

    The narrow channel runs from x = 0 to x = ``channel_length_um``. Upstream:
    a taper of ``taper_length_um`` widening to the inlet reservoir
    (``reservoir_width_um`` × ``reservoir_length_um``), fed by the sample inlet
    channel on the axis (Γ_i at its left end) and two sheath inlet channels
    from ±y (Γ_s at their far ends). Downstream: a taper of the same length
    into the outlet reservoir, which ends in the outlet Γ_o.
    ``roi_x_um`` are the planes x of the ROI boundary Γ_f (the FSI sub-model's
    inflow and outflow), which must lie in the tapers or the channel.
    """

    channel_width_um: float = 20.0
    height_um: float = 20.0
    channel_length_um: float = 300.0
    taper_length_um: float = 120.0
    reservoir_width_um: float = 200.0
    reservoir_length_um: float = 150.0
    sample_inlet_width_um: float = 40.0
    sample_inlet_length_um: float = 80.0
    sheath_inlet_width_um: float = 40.0
    sheath_inlet_length_um: float = 80.0
    sheath_inlet_offset_um: float = 40.0
    outlet_reservoir_length_um: float = 150.0
    roi_x_um: tuple = (-100.0, 400.0)

    def __post_init__(self):
        for f in fields(self):
            if f.name == "roi_x_um":
                continue
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ChipGeometry.{f.name} must be a positive length in µm, got {v!r}")
        w, W = self.channel_width_um, self.reservoir_width_um
        if W <= w:
            raise ValueError(f"reservoir_width_um ({W}) must exceed channel_width_um ({w})")
        if self.sample_inlet_width_um >= W:
            raise ValueError("sample_inlet_width_um must be narrower than the reservoir")
        if self.sheath_inlet_offset_um + self.sheath_inlet_width_um >= self.reservoir_length_um:
            raise ValueError("the sheath inlet (offset + width) must fit along the reservoir length")
        x0, x1 = self.roi_x_um
        if not (-self.taper_length_um < x0 < x1 < self.channel_length_um + self.taper_length_um):
            raise ValueError(
                f"roi_x_um {self.roi_x_um} must lie inside the tapers and channel "
                f"({-self.taper_length_um:g} < x0 < x1 < {self.channel_length_um + self.taper_length_um:g} µm)"
            )

    # -- key x positions (µm) ----------------------------------------------------------
    @property
    def x_reservoir_start_um(self) -> float:
        return -self.taper_length_um - self.reservoir_length_um

    @property
    def x_sample_inlet_um(self) -> float:
        return self.x_reservoir_start_um - self.sample_inlet_length_um

    @property
    def x_outlet_um(self) -> float:
        return self.channel_length_um + self.taper_length_um + self.outlet_reservoir_length_um

    @property
    def x_sheath_um(self) -> tuple:
        x0 = self.x_reservoir_start_um + self.sheath_inlet_offset_um
        return (x0, x0 + self.sheath_inlet_width_um)

    @property
    def y_sheath_inlet_um(self) -> float:
        return 0.5 * self.reservoir_width_um + self.sheath_inlet_length_um

    def half_outline(self):
        """Vertices (K, 2) [µm] of the y ≥ 0 half (counter-clockwise) and the label of each edge k→k+1."""
        w, W, ws = self.channel_width_um, self.reservoir_width_um, self.sample_inlet_width_um
        L, Lt = self.channel_length_um, self.taper_length_um
        xr0, xsi, xo = self.x_reservoir_start_um, self.x_sample_inlet_um, self.x_outlet_um
        xs0, xs1 = self.x_sheath_um
        ys = self.y_sheath_inlet_um
        pts = [
            (xsi, 0.0), (xo, 0.0),  # symmetry line
            (xo, W / 2),  # outlet
            (L + Lt, W / 2), (L, w / 2), (0.0, w / 2), (-Lt, W / 2),  # walls: outlet reservoir, taper, channel, taper
            (xs1, W / 2), (xs1, ys),  # reservoir top, sheath side wall
            (xs0, ys),  # sheath inlet
            (xs0, W / 2), (xr0, W / 2), (xr0, ws / 2), (xsi, ws / 2),  # walls
        ]
        labels = ["symmetry_y", "outlet", "wall", "wall", "wall", "wall", "wall", "wall",
                  "sheath_inlet", "wall", "wall", "wall", "wall", "sample_inlet"]
        return np.array(pts, dtype=float), labels

    def width_at_um(self, x_um):
        """Width of the channel/taper/reservoir cross-section at x [µm] (between the inlets)."""
        x = np.asarray(x_um, dtype=float)
        w, W, L, Lt = self.channel_width_um, self.reservoir_width_um, self.channel_length_um, self.taper_length_um
        up = W + (w - W) * np.clip((x + Lt) / Lt, 0, 1)
        down = w + (W - w) * np.clip((x - L) / Lt, 0, 1)
        return np.where(x <= 0, up, np.where(x >= L, down, w))

    def scaled(self, **changes) -> "ChipGeometry":
        """A copy with some lengths changed (e.g. a short channel for tests)."""
        from dataclasses import replace

        return replace(self, **changes)


def _segments(outline_um):
    pts, labels = outline_um
    a = pts
    b = np.roll(pts, -1, axis=0)
    return a * UM, b * UM, labels


def classify_boundary(mesh, geometry: ChipGeometry, dim3: bool = False):
    """Name the boundary facets of a chip mesh by the outline edge they lie on.

    2D: each boundary edge by its midpoint's nearest outline segment. 3D: facets
    in a plane z = const are ``symmetry_z`` (z = 0) or ``wall`` (z = h/2), the
    others by the (x, y) of their midpoint as in 2D.
    Returns a dict name -> facet indices (for ``mesh.with_boundaries``).
    """
    facets = mesh.boundary_facets()
    corners = mesh.p[:, mesh.facets[:, facets]]  # (dim, nodes per facet, n)
    mid = corners.mean(axis=1)
    a, b, labels = _segments(geometry.half_outline())
    xy = mid[:2]
    ab = b - a
    t = np.clip(np.einsum("kd,kdn->kn", ab, xy[None] - a[:, :, None]) / np.einsum("kd,kd->k", ab, ab)[:, None], 0, 1)
    proj = a[:, :, None] + t[:, None, :] * ab[:, :, None]
    dist = np.linalg.norm(xy[None] - proj, axis=1)  # (K, n)
    nearest = np.argmin(dist, axis=0)
    names = np.array([labels[k] for k in nearest], dtype=object)
    lateral = np.ones(facets.size, dtype=bool)
    if dim3:
        h2 = 0.5 * geometry.height_um * UM
        flat = np.ptp(corners[2], axis=0) < 1e-9 * h2
        lateral = ~flat
        names[flat & (mid[2] < 0.5 * h2)] = "symmetry_z"
        names[flat & (mid[2] >= 0.5 * h2)] = "wall"
    off = dist[nearest, np.arange(facets.size)] > 1e-6 * geometry.reservoir_width_um * UM
    if np.any(off & lateral):
        raise RuntimeError("chip mesh: boundary facets off the outline (mesh and geometry disagree)")
    return {name: facets[names == name] for name in sorted(set(names))}


def _mesh_sizes(geometry: ChipGeometry, channel_cells: int, far_factor: float):
    w = geometry.channel_width_um
    fine = 0.5 * w / channel_cells
    far = min(far_factor * fine, geometry.reservoir_width_um / 8)
    return fine, far


def _gmsh_half_chip(geometry: ChipGeometry, channel_cells: int, far_factor: float, layers: Optional[int]):
    """Run gmsh on the half outline (and extrude by h/2 if ``layers``); nodes [µm] and cells."""
    import gmsh

    fine, far = _mesh_sizes(geometry, channel_cells, far_factor)
    pts, labels = geometry.half_outline()
    with gmsh_model("rtdc_chip"):
        geo = gmsh.model.geo
        ptags = [geo.addPoint(float(x), float(y), 0.0) for x, y in pts]
        lines = [geo.addLine(ptags[k], ptags[(k + 1) % len(ptags)]) for k in range(len(ptags))]
        loop = geo.addCurveLoop(lines)
        surf = geo.addPlaneSurface([loop])
        if layers:
            geo.extrude([(2, surf)], 0, 0, 0.5 * geometry.height_um, numElements=[int(layers)], recombine=False)
        geo.synchronize()
        # refine along the narrow channel and the tapers (where the flow accelerates)
        field = gmsh.model.mesh.field
        wall_lines = [lines[k] for k in (3, 4, 5, 6)]
        dist = field.add("Distance")
        field.setNumbers(dist, "CurvesList", wall_lines)
        field.setNumber(dist, "Sampling", 200)
        thr = field.add("Threshold")
        field.setNumber(thr, "InField", dist)
        field.setNumber(thr, "SizeMin", fine)
        field.setNumber(thr, "SizeMax", far)
        field.setNumber(thr, "DistMin", geometry.channel_width_um)
        field.setNumber(thr, "DistMax", geometry.channel_width_um + 0.5 * geometry.reservoir_width_um)
        box = field.add("Box")
        field.setNumber(box, "VIn", fine)
        field.setNumber(box, "VOut", far)
        field.setNumber(box, "XMin", -0.25 * geometry.taper_length_um)
        field.setNumber(box, "XMax", geometry.channel_length_um + 0.25 * geometry.taper_length_um)
        field.setNumber(box, "YMin", -1.0)
        field.setNumber(box, "YMax", geometry.channel_width_um)
        field.setNumber(box, "ZMin", -1.0)
        field.setNumber(box, "ZMax", geometry.height_um)
        # the inlets carry prescribed duct profiles: a few elements across each
        ends = field.add("Distance")
        field.setNumbers(ends, "CurvesList", [lines[k] for k, lab in enumerate(labels) if lab.endswith("inlet")])
        field.setNumber(ends, "Sampling", 50)
        near_ends = field.add("Threshold")
        field.setNumber(near_ends, "InField", ends)
        inlet_size = min(far, 0.125 * min(geometry.sample_inlet_width_um, geometry.sheath_inlet_width_um))
        field.setNumber(near_ends, "SizeMin", max(fine, inlet_size))
        field.setNumber(near_ends, "SizeMax", far)
        field.setNumber(near_ends, "DistMin", 0.5 * geometry.sample_inlet_length_um)
        field.setNumber(near_ends, "DistMax", geometry.sample_inlet_length_um)
        total = field.add("Min")
        field.setNumbers(total, "FieldsList", [thr, box, near_ends])
        field.setAsBackgroundMesh(total)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.Algorithm", 6)
        gmsh.model.mesh.generate(3 if layers else 2)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        index = np.zeros(int(tags.max()) + 1, dtype=np.int64)
        index[tags.astype(np.int64)] = np.arange(tags.size)
        p = coords.reshape(-1, 3).T.copy()
        dim = 3 if layers else 2
        etypes, _, enodes = gmsh.model.mesh.getElements(dim)
        want = 4 if layers else 2  # gmsh element types: 2 = triangle, 4 = tetrahedron
        if want not in list(etypes):
            raise RuntimeError(f"gmsh produced no {'tetrahedra' if layers else 'triangles'} (types {list(etypes)})")
        conn = np.asarray(enodes[list(etypes).index(want)], dtype=np.int64)
        cells = index[conn].reshape(-1, 4 if layers else 3).T
    used = np.unique(cells)
    renum = -np.ones(p.shape[1], dtype=np.int64)
    renum[used] = np.arange(used.size)
    return p[:, used], renum[cells]


def chip_mesh_2d(geometry: ChipGeometry = ChipGeometry(), *, channel_cells: int = 4, far_factor: float = 8.0):
    """Triangular mesh [m] of the y ≥ 0 half of the chip outline (depth-averaged model).

    ``channel_cells``: elements across the channel half-width; ``far_factor``:
    how much larger the elements in the reservoirs are.
    """
    import skfem

    _check_cells(geometry, channel_cells)
    p, t = _gmsh_half_chip(geometry, channel_cells, far_factor, None)
    mesh = skfem.MeshTri(np.ascontiguousarray(p[:2] * UM), np.ascontiguousarray(t))
    return mesh.with_boundaries(classify_boundary(mesh, geometry))


def chip_mesh_3d(geometry: ChipGeometry = ChipGeometry(), *, channel_cells: int = 3, far_factor: float = 8.0,
                 layers: Optional[int] = None):
    """Tetrahedral mesh [m] of the quarter chip y ≥ 0, 0 ≤ z ≤ h/2 (3D model).

    The half outline is meshed in 2D and extruded in ``layers`` structured
    layers (default: ``channel_cells``, so the channel's elements are about
    as tall as wide); gmsh splits the prisms into tetrahedra.
    """
    import skfem

    _check_cells(geometry, channel_cells)
    nl = channel_cells if layers is None else int(layers)
    if nl < 1:
        raise ValueError(f"layers must be ≥ 1, got {layers!r}")
    p, t = _gmsh_half_chip(geometry, channel_cells, far_factor, nl)
    mesh = skfem.MeshTet(np.ascontiguousarray(p * UM), np.ascontiguousarray(t))
    return mesh.with_boundaries(classify_boundary(mesh, geometry, dim3=True))


def _check_cells(geometry, channel_cells):
    if not (isinstance(channel_cells, (int, np.integer)) and channel_cells >= 1):
        raise ValueError(f"channel_cells must be a positive integer, got {channel_cells!r}")
    fine = 0.5 * geometry.channel_width_um / channel_cells
    if fine > geometry.height_um:
        raise ValueError(f"the chip ({geometry.height_um} µm deep) is thinner than the mesh size {fine:g} µm")


FUNNEL_TAPER_POINTS = 16


def _equal_resistance_radius_um(geometry: ChipGeometry, width_um):
    from rtdc_analysis.sim.flow import equivalent_radius_um

    widths = np.linspace(geometry.channel_width_um, geometry.reservoir_width_um, 12)
    radii = np.array([equivalent_radius_um(float(w), geometry.height_um) for w in widths])
    return np.interp(width_um, widths, radii)


def funnel_profile_um(geometry: ChipGeometry, taper_points: int = FUNNEL_TAPER_POINTS):
    """(x, r) [µm] of the funnel wall polygon: the equal-resistance radius at the ends of the
    reservoirs and at ``taper_points`` positions along each taper."""
    L, Lt = geometry.channel_length_um, geometry.taper_length_um
    xs = np.concatenate([[geometry.x_reservoir_start_um], np.linspace(-Lt, 0, taper_points),
                         np.linspace(L, L + Lt, taper_points), [geometry.x_outlet_um]])
    return xs, _equal_resistance_radius_um(geometry, geometry.width_at_um(xs))


def funnel_radius_um(geometry: ChipGeometry, x_um):
    """Radius [µm] of the axisymmetric funnel at x [µm]: the equal-resistance radius of the local
    w(x) × h duct (computed with :func:`rtdc_analysis.sim.flow.equivalent_radius_um`), linear
    between the points of :func:`funnel_profile_um` — exactly the wall of :func:`funnel_mesh`."""
    xs, rs = funnel_profile_um(geometry)
    return np.interp(x_um, xs, rs)


def funnel_mesh(geometry: ChipGeometry = ChipGeometry(), *, channel_cells: int = 6, far_factor: float = 6.0):
    """Meridian-plane (x, r) triangular mesh [m] of the axisymmetric funnel model.

    Inlet at the reservoir start (the sample and sheath streams merged),
    outlet at the end of the outlet reservoir; the radius follows
    :func:`funnel_radius_um`. Boundaries: ``inlet``, ``outlet``, ``wall``, ``axis``.
    """
    import gmsh
    import skfem

    _check_cells(geometry, channel_cells)
    L, Lt = geometry.channel_length_um, geometry.taper_length_um
    x_in, x_out = geometry.x_reservoir_start_um, geometry.x_outlet_um
    xs, rs = funnel_profile_um(geometry)
    R_c = float(funnel_radius_um(geometry, 0.5 * L))
    fine = R_c / channel_cells
    far = far_factor * fine
    with gmsh_model("rtdc_funnel"):
        geo = gmsh.model.geo
        axis_pts = [geo.addPoint(x_in, 0, 0), geo.addPoint(x_out, 0, 0)]
        wall_pts = [geo.addPoint(float(x), float(r), 0) for x, r in zip(xs[::-1], rs[::-1])]
        lines = [geo.addLine(axis_pts[0], axis_pts[1]), geo.addLine(axis_pts[1], wall_pts[0])]
        lines += [geo.addLine(wall_pts[k], wall_pts[k + 1]) for k in range(len(wall_pts) - 1)]
        lines.append(geo.addLine(wall_pts[-1], axis_pts[0]))
        geo.addPlaneSurface([geo.addCurveLoop(lines)])
        geo.synchronize()
        field = gmsh.model.mesh.field
        box = field.add("Box")
        field.setNumber(box, "VIn", fine)
        field.setNumber(box, "VOut", far)
        field.setNumber(box, "XMin", -0.25 * Lt)
        field.setNumber(box, "XMax", L + 0.25 * Lt)
        field.setNumber(box, "YMin", -1.0)
        field.setNumber(box, "YMax", 2 * R_c)
        field.setNumber(box, "Thickness", 0.5 * Lt)
        field.setAsBackgroundMesh(box)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.Algorithm", 6)
        gmsh.model.mesh.generate(2)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        index = np.zeros(int(tags.max()) + 1, dtype=np.int64)
        index[tags.astype(np.int64)] = np.arange(tags.size)
        p = coords.reshape(-1, 3)[:, :2].T.copy()
        etypes, _, enodes = gmsh.model.mesh.getElements(2)
        t = index[np.asarray(enodes[list(etypes).index(2)], dtype=np.int64)].reshape(-1, 3).T
    used = np.unique(t)
    renum = -np.ones(p.shape[1], dtype=np.int64)
    renum[used] = np.arange(used.size)
    mesh = skfem.MeshTri(np.ascontiguousarray(p[:, used] * UM), np.ascontiguousarray(renum[t]))
    tol = 1e-6 * fine * UM  # relative to the smallest element (np.isclose's default is absolute 10 nm)
    mesh = mesh.with_boundaries({
        "inlet": lambda x: np.isclose(x[0], x_in * UM, atol=tol),
        "outlet": lambda x: np.isclose(x[0], x_out * UM, atol=tol),
        "axis": lambda x: np.isclose(x[1], 0.0, atol=tol),
    })
    bnd = mesh.boundary_facets()
    named = np.concatenate([mesh.boundaries[k] for k in ("inlet", "outlet", "axis")])
    boundaries = dict(mesh.boundaries)
    boundaries["wall"] = np.setdiff1d(bnd, named)
    return mesh.with_boundaries(boundaries)
