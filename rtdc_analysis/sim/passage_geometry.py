"""What a passage needs of its model geometry: the axisymmetric funnel or the 3D quarter chip (seed §3.2.3–3.2.4).

:class:`~.passage.Passage` is one stepper for both; it asks its geometry
for the cell mesh, a fresh fluid mesh around the deformed cell, the inflow,
the wall gap, the camera view of the cell, the surface stresses and the
field transfer between meshes. :class:`FunnelGeometry`: the meridian plane
(x, r) of the funnel with the channel's equivalent radius. :class:`DuctGeometry`:
the quarter y ≥ 0, z ≥ 0 of the real chip with the symmetry planes
(3.16)–(3.17) (:mod:`.duct_domain`), its ROI cut to the stretch the cell
passes (:data:`DUCT_MARGINS_UM`).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["FunnelGeometry", "DuctGeometry", "passage_geometry", "FieldTransfer", "NodalTransfer", "SimplexLocator",
           "ordered_interface_nodes", "DUCT_MARGINS_UM"]

#: the 3D ROI: from this far upstream of the start to this far downstream of the end [µm] (within the
#: scene's ROI), with the developed flow of the local section imposed at the cut (the effect of the margins
#: is not measured yet; the stationary 3D scene's box has 60 µm on either side of the cell)
DUCT_MARGINS_UM = (50.0, 60.0)


def passage_geometry(scene):
    """The geometry adapter of ``scene.channel.geometry``."""
    return {"axisymmetric": FunnelGeometry, "square3d": DuctGeometry}[scene.channel.geometry](scene)


def _chip(scene):
    from rtdc_analysis.sim.geometry import ChipGeometry

    chip = scene.channel.chip
    return ChipGeometry(channel_width_um=scene.channel.width_um) if chip is None else chip


class FunnelGeometry:
    """The axisymmetric funnel of the chip (:mod:`.funnel`), the cell of :mod:`.cellmesh`."""

    coordinate = "axisymmetric"
    volume_factor = 1.0  #: the meshed cell is the whole cell

    def __init__(self, scene):
        from rtdc_analysis.errors import InputError
        from rtdc_analysis.sim.cellmesh import build_cell_channel_mesh
        from rtdc_analysis.sim.funnel import PassageDomain, mesh_sizes_um

        self.scene = scene
        chip = _chip(scene)
        self.domain = PassageDomain(chip, *scene.channel.roi_um)
        R_c_um = self.domain.channel_radius_um
        r_um = scene.cell.radius_um
        if r_um >= 0.95 * R_c_um:
            raise InputError(f"a cell of radius {r_um} µm does not fit into the channel of equivalent radius "
                             f"{R_c_um:.3f} µm")
        self.transverse_um = R_c_um
        self.channel_length_um = chip.channel_length_um
        self.cell_mesh = build_cell_channel_mesh(r_um, R_c_um, level=scene.numerics.mesh_level)
        verts, mids = ordered_interface_nodes(self.cell_mesh.cell)
        self.n_vertices_if = verts.size
        self.interface_nodes = np.concatenate([verts, mids])
        self.sizes = mesh_sizes_um(scene.numerics.mesh_level, r_um, R_c_um)
        Q = scene.channel.flow_rate_m3_s
        u_mean = Q / (math.pi * (R_c_um * 1e-6) ** 2)
        self.apparent_viscosity = float(scene.buffer.viscosity_at_shear_rate_pa_s(4.0 * u_mean / (R_c_um * 1e-6)))
        self.parameters = {"channel_radius_um": R_c_um, "roi_um": [self.domain.x_in_um, self.domain.x_out_um],
                           "elements": "Taylor-Hood P2/P1 fluid on an ALE mesh remeshed when distorted, mixed "
                                       "P2/P1 neo-Hookean cell (Lagrangian)"}

    def inflow(self):
        return _inflow_profile(self.domain, self.scene.channel.flow_rate_m3_s, self.scene.buffer,
                               self.scene.channel.inflow_profile)

    def fresh_fluid(self, cell, solid_state):
        """(fluid mesh, its nodes at the cell's interface nodes) around the cell in ``solid_state``."""
        from rtdc_analysis.sim.funnel import mesh_fluid_around_cell

        pos = cell.interface_positions(solid_state)
        nv = self.n_vertices_if
        V, M = pos[:, :nv].copy(), pos[:, nv:]
        V[1, 0] = V[1, -1] = 0.0
        fm = mesh_fluid_around_cell(self.domain, V, M, sizes_um=self.sizes)
        return fm.mesh, fm.interface_nodes

    def wall_gap_um(self, points_um) -> float:
        from rtdc_analysis.sim.funnel import wall_gap_um

        return wall_gap_um(self.domain, points_um)

    def local_size_um(self, x_um) -> float:
        return float(self.domain.radius_um(x_um))

    @staticmethod
    def extents_um(surface_um) -> dict:
        """The cell's largest radial extent [µm] from its surface nodes (d, n) [µm]."""
        return {"extent_r_um": float(np.max(surface_um[1]))}

    def observe(self, cell, solid, centroid_x_m):
        """(camera contour (n, 2) [µm], meridian (n, 2) [µm]) of the cell in ``solid``."""
        from rtdc_analysis.sim.observe import camera_contour_um, meridian_m

        meridian = meridian_m(cell.mesh, cell.node_displacement(solid)) * 1e6
        return camera_contour_um(meridian), meridian

    def surface_sampler(self, fluid):
        """(positions, z, centroid_x_m) -> the surface stresses on Γ_c (:func:`~.observe.interface_stresses`)."""
        from rtdc_analysis.sim.observe import InterfaceSampler, interface_stresses

        sampler = InterfaceSampler(fluid)
        return lambda positions, z, cx: interface_stresses(sampler, positions, z, cx)

    def transfer(self, fluid, positions, z):
        return FieldTransfer(fluid, positions, z)

    def stationary_flow(self):
        """The developed channel flow of the stationary scene and its model key."""
        from rtdc_analysis.sim.flow import power_law_pipe_profile
        from rtdc_analysis.sim.stationary import ChannelFlow

        R = self.transverse_um * 1e-6
        profile, u_mean, u_max = power_law_pipe_profile(self.scene.channel.flow_rate_m3_s, R,
                                                        self.scene.buffer.flow_index)
        return ChannelFlow(profile, u_mean, u_max, self.apparent_viscosity), "axisymmetric"


class DuctGeometry:
    """The 3D quarter of the chip's real square channel (:mod:`.duct_domain`), the cell of :mod:`.cellmesh3d`."""

    coordinate = "cartesian"
    volume_factor = 4.0  #: the meshed cell is the quarter y ≥ 0, z ≥ 0

    def __init__(self, scene):
        from rtdc_analysis.errors import InputError
        from rtdc_analysis.sim.cellmesh3d import build_cell_duct_mesh, duct_mesh_sizes_for_level
        from rtdc_analysis.sim.duct_domain import DuctPassageDomain
        from rtdc_analysis.sim.meshtools import boundary_nodes

        self.scene = scene
        if scene.channel.inflow_profile != "developed":
            raise InputError("the 3D passage takes the developed inflow profile (inflow_profile='developed'); "
                             "the chip-flow profile is available for the axisymmetric passage")
        chip = _chip(scene)
        x_in, x_out = scene.channel.roi_um
        x_in = max(x_in, scene.x_start_um - DUCT_MARGINS_UM[0], chip.x_reservoir_start_um)
        x_out = min(x_out, scene.x_end_um + DUCT_MARGINS_UM[1], chip.x_outlet_um)
        self.domain = DuctPassageDomain(chip, x_in, x_out)
        half = self.domain.transverse_um
        r_um = scene.cell.radius_um
        if r_um >= 0.95 * half:
            raise InputError(f"a cell of radius {r_um} µm does not fit into the channel of half-width {half:g} µm")
        self.transverse_um = half
        self.channel_length_um = chip.channel_length_um
        n = scene.numerics
        W, H = chip.channel_width_um, chip.height_um
        # the cell mesh of the stationary 3D scene (the same cell: the outflow starts from its state)
        self.cell_mesh = build_cell_duct_mesh(r_um, W, H, level=n.mesh_level, upstream_um=n.upstream_um,
                                              downstream_um=n.downstream_um, sizes_um=n.sizes_um)
        self.interface_nodes = boundary_nodes(self.cell_mesh.cell, "interface")
        self.sizes = dict(duct_mesh_sizes_for_level(n.mesh_level, r_um, 0.5 * W, 0.5 * H))
        if n.sizes_um:
            self.sizes.update(n.sizes_um)
        self._channel = None
        self.parameters = {"channel_half_width_um": 0.5 * W, "channel_half_height_um": 0.5 * H,
                           "roi_um": [x_in, x_out], "element_sizes_um": dict(self.sizes),
                           "elements": "Taylor-Hood P2/P1 fluid (3D quarter, symmetry planes y = 0 and z = 0) on "
                                       "an ALE mesh remeshed when distorted, mixed P2/P1 neo-Hookean cell "
                                       "(Lagrangian)"}

    @property
    def channel_flow(self):
        """The developed flow of the channel section (cached)."""
        if self._channel is None:
            from rtdc_analysis.sim.stationary import CHANNEL_MODELS

            self._channel = CHANNEL_MODELS["square3d"].flow(self.scene)
        return self._channel

    @property
    def apparent_viscosity(self) -> float:
        return float(self.channel_flow.apparent_viscosity_pa_s)

    def inflow(self):
        """The developed flow of the section at the inflow plane, (3, n) -> (3, n) [m/s]."""
        from rtdc_analysis.sim.flow import developed_flow

        b, ch = self.scene.buffer, self.scene.channel
        d = self.domain
        duct = developed_flow(width_um=2.0 * float(d.half_width_um(d.x_in_um)), height_um=2.0 * d.half_height_um,
                              flow_rate_ul_s=ch.flow_rate_ul_s, consistency_pa_sn=b.consistency_pa_sn,
                              flow_index=b.flow_index)

        def profile(X):
            X = np.asarray(X, float)
            u = np.zeros_like(X)
            u[0] = duct.velocity_at_m(X[1], X[2])
            return u

        return profile

    def fresh_fluid(self, cell, solid_state):
        from rtdc_analysis.sim.duct_domain import mesh_duct_fluid_around_cell

        X = cell.mesh.doflocs + cell.node_displacement(solid_state)
        return mesh_duct_fluid_around_cell(self.domain, cell.mesh, X, cell.interface_nodes, sizes_um=self.sizes,
                                           radius_um=self.scene.cell.radius_um)

    def wall_gap_um(self, points_um) -> float:
        from rtdc_analysis.sim.duct_domain import duct_wall_gap_um

        return duct_wall_gap_um(self.domain, points_um)

    def local_size_um(self, x_um) -> float:
        return float(self.domain.local_half_side_um(x_um))

    @staticmethod
    def extents_um(surface_um) -> dict:
        """The cell's half-extents across y and z [µm] (equal in the square channel by symmetry)."""
        return {"extent_y_um": float(np.max(surface_um[1])), "extent_z_um": float(np.max(surface_um[2]))}

    def observe(self, cell, solid, centroid_x_m):
        """(camera contour (n, 2) [µm], projected along z; outline on the mid-plane z = 0 (n, 2) (x, y) [µm])."""
        from rtdc_analysis.sim.stationary import CHANNEL_MODELS

        return CHANNEL_MODELS["square3d"].camera(cell, solid, centroid_x_m)

    surface_sampler = FunnelGeometry.surface_sampler

    def transfer(self, fluid, positions, z):
        return NodalTransfer(fluid, positions, z)

    def stationary_flow(self):
        return self.channel_flow, "square3d"


class SimplexLocator:
    """The simplex (triangle or tetrahedron) of a mesh that holds each point, with its barycentric coordinates.

    Candidates are the elements whose centroids are nearest (k-d tree),
    widened for points not yet found; a point in no element gets the one it
    is least outside of (``inside`` False). Overlapping elements (a folded
    mesh) are no obstacle: one of them is taken.
    """

    #: candidate elements per point (nearest centroids), widened for the points not found
    candidates = (16, 64, 256)

    def __init__(self, vertices, t):
        from scipy.spatial import cKDTree

        V = np.asarray(vertices, float)[:, t]          # (d, d+1, ne)
        self.n_elements = t.shape[1]
        self._origin = V[:, 0]
        edges = np.moveaxis(V[:, 1:] - V[:, :1], 2, 0)   # (ne, d, d): edge vectors as columns
        try:
            self._inverse = np.linalg.inv(edges)
        except np.linalg.LinAlgError:                     # a flat element: least squares for it
            self._inverse = np.linalg.pinv(edges)
        self._tree = cKDTree(V.mean(axis=1).T)

    def locate(self, points):
        """(element (n,), inside (n,), barycentric (d+1, n)) of points (d, n)."""
        d, n = points.shape
        element = np.zeros(n, dtype=np.int64)
        inside = np.zeros(n, dtype=bool)
        lam = np.zeros((d + 1, n))
        todo = np.arange(n)
        for k in self.candidates:
            k = min(k, self.n_elements)
            _, cand = self._tree.query(points[:, todo].T, k=k)
            cand = cand.reshape(todo.size, k)
            dp = points[:, todo].T[:, None, :] - self._origin[:, cand].transpose(1, 2, 0)  # (m, k, d)
            rest = np.einsum("nkij,nkj->nki", self._inverse[cand], dp)
            full = np.concatenate([1.0 - rest.sum(axis=2, keepdims=True), rest], axis=2)  # (m, k, d+1)
            worst = full.min(axis=2)
            best = np.argmax(worst, axis=1)
            rows = np.arange(todo.size)
            element[todo], lam[:, todo] = cand[rows, best], full[rows, best].T
            inside[todo] = worst[rows, best] >= -1e-9
            todo = todo[~inside[todo]]
            if todo.size == 0 or k == self.n_elements:
                break
        return element, inside, lam


class NodalTransfer:
    """A fluid state of one tetrahedral mesh at arbitrary points (exact P2 on straight elements, 3D).

    Points are located in the vertex tetrahedra (candidates: the elements
    whose centroids are nearest, by a k-d tree); the P2 velocity is evaluated
    with the quadratic shape functions of the barycentric coordinates (the
    few curved elements on Γ_c are treated as straight), the P1 pressure
    linearly. Points outside the old mesh take the value of the nearest node.
    """

    def __init__(self, fluid, doflocs, z):
        from scipy.spatial import cKDTree

        mesh = fluid.mesh
        self._t = mesh.t
        self._X = np.asarray(doflocs, float)
        self._nv = mesh.nvertices
        self._locator = SimplexLocator(self._X[:, :self._nv], mesh.t)
        self._node_tree = cKDTree(self._X.T)
        self._vertex_tree = cKDTree(self._X[:, :self._nv].T)
        # the P2 node on each of a tetrahedron's 6 edges, with its two local vertices
        ends = mesh.edges[:, mesh.t2e]  # (2, 6, ne)
        local = np.argmax(ends[:, :, None, :] == mesh.t[None, None, :, :], axis=2)  # (2, 6, ne)
        self._edge_local = local
        self._edge_node = self._nv + mesh.t2e  # (6, ne)
        self._velocity = fluid.node_velocity(z)
        self._pressure = fluid.vertex_pressure(z)

    def _locate(self, points):
        """(element, inside, barycentric (4, n)) of points (3, n) [m]."""
        return self._locator.locate(points)

    def velocity(self, points):
        """(3, n) velocity [m/s] at points (3, n) [m]."""
        points = np.asarray(points, float)
        e, inside, lam = self._locate(points)
        vertex_shape = lam * (2.0 * lam - 1.0)  # (4, n)
        li = np.take_along_axis(lam, self._edge_local[0][:, e], axis=0)
        lj = np.take_along_axis(lam, self._edge_local[1][:, e], axis=0)
        U = self._velocity
        out = np.einsum("an,kan->kn", vertex_shape, U[:, self._t[:, e]])
        out += np.einsum("an,kan->kn", 4.0 * li * lj, U[:, self._edge_node[:, e]])
        if not inside.all():
            out[:, ~inside] = U[:, self._node_tree.query(points[:, ~inside].T)[1]]
        return out

    def pressure(self, points):
        """Pressure [Pa] at points (3, n) [m]."""
        points = np.asarray(points, float)
        e, inside, lam = self._locate(points)
        out = np.einsum("an,an->n", lam, self._pressure[self._t[:, e]])
        if not inside.all():
            out[~inside] = self._pressure[self._vertex_tree.query(points[:, ~inside].T)[1]]
        return out


def ordered_interface_nodes(cell_mesh):
    """(vertices rear → front, midside nodes of the edges between them) of an axisymmetric cell's Γ_c."""
    X = cell_mesh.doflocs
    facets = cell_mesh.boundaries["interface"]
    ends = cell_mesh.facets[:, facets]
    ang = np.arctan2(X[1], X[0])
    verts = np.unique(ends)
    verts = verts[np.argsort(-ang[verts])]
    facet_of = {tuple(sorted(map(int, e))): f for e, f in zip(ends.T, facets)}
    mids = np.array([cell_mesh.dofs.facet_dofs[0, facet_of[tuple(sorted((int(verts[k]), int(verts[k + 1]))))]]
                     for k in range(verts.size - 1)], dtype=np.int64)
    return verts, mids


class FieldTransfer:
    """A fluid state of one mesh evaluated at arbitrary points (exact P2 on straight elements).

    Points are located in the straight-sided vertex triangles
    (:class:`SimplexLocator`; where a kinked cell surface folds them, in one
    of the overlapping ones: the transfer is a Newton start); the P2
    velocity is evaluated with the quadratic shape functions of the
    barycentric coordinates of the parent triangle (the few curved elements
    on Γ_c are treated as straight), the P1 pressure linearly. Points outside
    the old mesh take the value of the nearest old node.
    """

    def __init__(self, fluid, doflocs, z):
        mesh = fluid.mesh
        nv = mesh.nvertices
        self._t = mesh.t
        self._nodes6 = np.vstack([mesh.t, mesh.dofs.facet_dofs[0][mesh.t2f]])  # v0 v1 v2 m01 m12 m02
        self._X = doflocs
        self._locator = SimplexLocator(doflocs[:, :nv], mesh.t)
        self._nv = nv
        self._velocity = fluid.node_velocity(z)
        self._pressure = fluid.vertex_pressure(z)

    def _locate(self, points):
        return self._locator.locate(np.asarray(points, float))

    def _nearest(self, points, n):
        from scipy.spatial import cKDTree

        return cKDTree(self._X[:, :n].T).query(points.T)[1]

    def velocity(self, points):
        """(2, n) velocity [m/s] at points (2, n) [m]."""
        points = np.asarray(points, float)
        e, inside, (l0, l1, l2) = self._locate(points)
        shape = np.vstack([l0 * (2 * l0 - 1), l1 * (2 * l1 - 1), l2 * (2 * l2 - 1), 4 * l0 * l1, 4 * l1 * l2,
                           4 * l0 * l2])
        out = np.einsum("an,kan->kn", shape, self._velocity[:, self._nodes6[:, e]])
        if not inside.all():
            out[:, ~inside] = self._velocity[:, self._nearest(points[:, ~inside], self._X.shape[1])]
        return out

    def pressure(self, points):
        """Pressure [Pa] at points (2, n) [m]."""
        points = np.asarray(points, float)
        e, inside, lam = self._locate(points)
        out = np.einsum("an,an->n", lam, self._pressure[self._t[:, e]])
        if not inside.all():
            out[~inside] = self._pressure[self._nearest(points[:, ~inside], self._nv)]
        return out


def _inflow_profile(domain, flow_rate_m3_s, buffer, source: str):
    """Inflow velocity X (2, n) -> (u_x, u_r) (2, n) [m/s] on the ROI inflow plane."""
    from rtdc_analysis.sim.flow import power_law_pipe_profile

    R_in = float(domain.radius_um(domain.x_in_um)) * 1e-6
    if source == "developed":
        prof, _, _ = power_law_pipe_profile(flow_rate_m3_s, R_in, buffer.flow_index)
        return lambda X: np.vstack([prof(np.asarray(X[1])), np.zeros(np.shape(X)[1])])
    flow = _chip_flow(domain.chip, flow_rate_m3_s, buffer)
    r_s = np.linspace(0.0, R_in, 201)
    P = np.vstack([np.full(r_s.size, domain.x_in_um * 1e-6), r_s * (1 - 1e-9), np.zeros(r_s.size)])
    V = flow.velocity_at_m(P)
    ux, ur = V[0], V[1]
    ux[-1] = ur[-1] = 0.0
    def profile(X):
        r = np.asarray(X[1], float)
        return np.vstack([np.interp(r, r_s, ux), np.interp(r, r_s, ur)])

    return profile


_CHIP_CACHE: dict = {}


def _chip_flow(chip, flow_rate_m3_s, buffer):
    """The chip's axisymmetric funnel flow, cached per process."""
    key = (chip, round(flow_rate_m3_s * 1e18), buffer)
    if key not in _CHIP_CACHE:
        from rtdc_analysis.sim.chip import solve_chip_flow

        q_ul_s = flow_rate_m3_s * 1e9
        # the funnel model merges the three inlets; their split does not matter in it
        _CHIP_CACHE[key] = solve_chip_flow(chip, "axisymmetric", sample_flow_ul_s=q_ul_s / 4,
                                           sheath_flow_ul_s=3 * q_ul_s / 8,
                                           consistency_pa_sn=buffer.consistency_pa_sn, flow_index=buffer.flow_index,
                                           density_kg_m3=buffer.density_kg_m3,
                                           inertia=buffer.density_kg_m3 > 0)
    return _CHIP_CACHE[key]
