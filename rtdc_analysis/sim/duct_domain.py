"""The 3D quarter-chip ROI of a passage: the real square channel with its tapers (seed §3.2.4, Fig. 3.1).

The chip is 20 µm deep everywhere; its width narrows from the inlet
reservoir through the taper into the 20 × 20 µm channel and widens again
behind it (:class:`~.geometry.ChipGeometry`). The ROI [x_in, x_out] of that
chip is meshed as the quarter y ≥ 0, z ≥ 0 with the symmetry planes
(3.16)–(3.17): the side wall is the polyline y = W(x)/2, the top is
z = H/2. The fluid is meshed around the cell surface as it is (the cell
keeps its own Lagrangian mesh), by :func:`~.cellmesh3d.fluid_around_surface`.

SI units inside (metres); the dataclass and the builder take µm.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rtdc_analysis.sim.geometry import ChipGeometry

__all__ = ["DuctPassageDomain", "mesh_duct_fluid_around_cell", "duct_wall_gap_um"]


@dataclass(frozen=True)
class DuctPassageDomain:
    """The quarter ROI [x_in, x_out] (µm) of ``chip`` in 3D."""

    chip: ChipGeometry = field(default_factory=ChipGeometry)
    x_in_um: float = -100.0
    x_out_um: float = 400.0

    def __post_init__(self):
        xr0, xo = self.chip.x_reservoir_start_um, self.chip.x_outlet_um
        if not (xr0 <= self.x_in_um < self.x_out_um <= xo):
            raise ValueError(f"the 3D ROI [{self.x_in_um}, {self.x_out_um}] µm must lie between the inlet reservoir "
                             f"({xr0:g} µm) and the outlet ({xo:g} µm)")

    @property
    def half_height_um(self) -> float:
        return 0.5 * float(self.chip.height_um)

    @property
    def channel_half_width_um(self) -> float:
        return 0.5 * float(self.chip.channel_width_um)

    @property
    def channel_length_um(self) -> float:
        return float(self.chip.channel_length_um)

    @property
    def transverse_um(self) -> float:
        """The narrowest half-side of the channel [µm] (the room a centred cell has)."""
        return min(self.channel_half_width_um, self.half_height_um)

    def half_width_um(self, x_um):
        """y of the side wall at x [µm]."""
        return 0.5 * self.chip.width_at_um(x_um)

    def local_half_side_um(self, x_um):
        """The narrower half-side of the section at x [µm]."""
        return np.minimum(self.half_width_um(x_um), self.half_height_um)

    def wall_polyline_um(self) -> np.ndarray:
        """(K, 2) the side wall (x, y) [µm] from x_in to x_out, with the chip's kinks inside."""
        c = self.chip
        kinks = np.array([-c.taper_length_um, 0.0, c.channel_length_um, c.channel_length_um + c.taper_length_um])
        inner = kinks[(kinks > self.x_in_um) & (kinks < self.x_out_um)]
        x = np.unique(np.concatenate([[self.x_in_um], inner, [self.x_out_um]]))
        return np.column_stack([x, self.half_width_um(x)])


def duct_wall_gap_um(domain: DuctPassageDomain, points_um: np.ndarray) -> float:
    """Smallest distance [µm] between points (3, n) [µm] and the walls, across y and z (negative = outside).

    The distance across y, not the normal one, on the tapers: conservative
    by cos(wall slope).
    """
    P = np.asarray(points_um, float)
    return float(min(np.min(domain.half_width_um(P[0]) - P[1]), np.min(domain.half_height_um - P[2])))


def mesh_duct_fluid_around_cell(domain: DuctPassageDomain, cell_mesh, node_positions_m: np.ndarray,
                                interface_nodes: np.ndarray, *, sizes_um: dict, radius_um: float):
    """The fluid mesh of the 3D ROI around the cell whose (quadratic) mesh nodes are at ``node_positions_m``.

    ``cell_mesh``: the cell's :class:`skfem.MeshTet2` (boundary ``interface``);
    ``node_positions_m`` (3, n_nodes) [m]: its deformed node positions;
    ``interface_nodes``: the cell's P2 nodes on Γ_c. ``sizes_um``: the keys
    of :func:`~.cellmesh3d.duct_mesh_sizes_for_level`.

    Returns (fluid :class:`skfem.MeshTet2` [m], its P2 nodes at the cell's
    ``interface_nodes``, in that order). Raises ValueError when the cell
    leaves the ROI or crosses a wall.
    """
    from rtdc_analysis.sim.cellmesh3d import fluid_around_surface

    X = np.asarray(node_positions_m, float)
    nv = cell_mesh.nvertices
    facets = cell_mesh.boundaries["interface"]
    surface = X[:, np.unique(cell_mesh.facets[:, facets])] * 1e6
    margin = 0.5 * sizes_um["interface"]
    if surface[0].min() < domain.x_in_um + margin or surface[0].max() > domain.x_out_um - margin:
        raise ValueError(f"the cell ({surface[0].min():.2f} … {surface[0].max():.2f} µm) leaves the ROI "
                         f"[{domain.x_in_um:g}, {domain.x_out_um:g}] µm")
    if duct_wall_gap_um(domain, surface) <= 0.0:
        raise ValueError("the cell surface crosses the channel wall")
    midside = {}
    for e in np.unique(cell_mesh.f2e[:, facets]):
        a, b = sorted(int(v) for v in cell_mesh.edges[:, e])
        midside[(a, b)] = X[:, nv + int(e)]
    return fluid_around_surface(X[:, :nv], cell_mesh.facets[:, facets], midside, domain.wall_polyline_um(),
                                domain.half_height_um, sizes_um, radius_um, X[:, interface_nodes])
