"""What a simulated scene is made of: the cell, the buffer, the channel and the numerics.

Small frozen dataclasses, checked when they are made (a bad value raises
:class:`rtdc_analysis.errors.InputError` naming the parameter, in well under a
second, before any mesh is built). The buffer is
:class:`rtdc_analysis.sim.fluid.PowerLawFluid` (3.4); the seed's buffer is
:data:`rtdc_analysis.sim.fluid.SEED_BUFFER`. :func:`scene_from_keywords`
builds a :class:`Scene` from the flat keywords that scripts and the command
line use (``radius_um``, ``emodulus_pa``, ``viscosity_pa_s`` of the cell,
``fluid_consistency_pa_sn``/``fluid_index`` of the buffer, …).

Units: µm, µl/s, Pa, Pa s at this edge; the solver works in SI units.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Optional

from rtdc_analysis.errors import InputError
from rtdc_analysis.sim.fluid import SEED_BUFFER, PowerLawFluid

__all__ = ["Cell", "Channel", "Numerics", "Scene", "scene_from_keywords", "SCENE_KINDS", "GEOMETRIES",
           "DEFAULT_POSITIONS_UM"]

SCENE_KINDS = ("stationary", "inflow", "outflow")
GEOMETRIES = ("axisymmetric", "square3d")
#: (start, end) of the cell's centroid x [µm] per passage (x = 0 at the channel inlet)
DEFAULT_POSITIONS_UM = {"inflow": (-100.0, 300.0), "outflow": (250.0, 400.0)}

#: the physically sensible ranges the simulator accepts (wider than any cell or RT-DC set-up)
RADIUS_RANGE_UM = (1.0, None)  # upper bound: the channel
EMODULUS_RANGE_PA = (100.0, 1e6)
VISCOSITY_RANGE_PA_S = (0.0, 100.0)
FLOW_RATE_RANGE_UL_S = (1e-3, 2.0)
WIDTH_RANGE_UM = (5.0, 200.0)


def _number(name: str, value, low=None, high=None, *, low_open=False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{name} must be finite, got {value!r}")
    if low is not None and (v <= low if low_open else v < low):
        raise InputError(f"{name} = {v:g} is below the accepted range ({'>' if low_open else '≥'} {low:g})")
    if high is not None and v > high:
        raise InputError(f"{name} = {v:g} is above the accepted range (≤ {high:g})")
    return v


@dataclass(frozen=True)
class Cell:
    """The cell: undeformed radius [µm], Young's modulus E [Pa] (μ = E/3), viscosity η_c [Pa s]
    (Kelvin–Voigt, τ = η_c/E, (3.7)) and bulk modulus κ [Pa] (None: exactly incompressible)."""

    radius_um: float
    emodulus_pa: float
    viscosity_pa_s: float = 0.0
    bulk_modulus_pa: Optional[float] = None

    def __post_init__(self):
        object.__setattr__(self, "radius_um", _number("radius_um (the cell radius)", self.radius_um,
                                                      RADIUS_RANGE_UM[0]))
        object.__setattr__(self, "emodulus_pa", _number("emodulus_pa (the cell's Young's modulus)", self.emodulus_pa,
                                                        *EMODULUS_RANGE_PA))
        object.__setattr__(self, "viscosity_pa_s", _number("viscosity_pa_s (the cell viscosity)", self.viscosity_pa_s,
                                                           *VISCOSITY_RANGE_PA_S))
        if self.bulk_modulus_pa is not None:
            object.__setattr__(self, "bulk_modulus_pa", _number(
                "bulk_modulus_pa", self.bulk_modulus_pa, 10.0 * self.emodulus_pa))

    @property
    def relaxation_time_s(self) -> float:
        return self.viscosity_pa_s / self.emodulus_pa


@dataclass(frozen=True)
class Channel:
    """The RT-DC channel: square width [µm], total flow rate [µl/s], the model geometry
    (``"axisymmetric"``: a pipe of the equivalent radius; ``"square3d"``: the square duct),
    and for passages the ROI (x_in, x_out) [µm], the chip and the inflow profile."""

    width_um: float = 20.0
    flow_rate_ul_s: float = 0.04
    geometry: str = "axisymmetric"
    roi_um: tuple = (-200.0, 500.0)
    inflow_profile: str = "developed"
    chip: object = None

    def __post_init__(self):
        object.__setattr__(self, "width_um", _number("channel_width_um", self.width_um, *WIDTH_RANGE_UM))
        object.__setattr__(self, "flow_rate_ul_s", _number("flow_rate_ul_s", self.flow_rate_ul_s,
                                                           *FLOW_RATE_RANGE_UL_S))
        if self.geometry not in GEOMETRIES:
            raise InputError(f"unknown geometry {self.geometry!r}; choose one of {GEOMETRIES}")
        if self.inflow_profile not in ("developed", "chip"):
            raise InputError(f"inflow_profile must be 'chip' or 'developed', got {self.inflow_profile!r}")
        roi = tuple(float(v) for v in self.roi_um)
        if len(roi) != 2 or not roi[0] < 0.0 < roi[1]:
            raise InputError(f"roi_um must be (x_in < 0, x_out > 0) µm around the inlet, got {self.roi_um!r}")
        object.__setattr__(self, "roi_um", roi)

    @property
    def flow_rate_m3_s(self) -> float:
        return self.flow_rate_ul_s * 1e-9

    @property
    def equivalent_radius_um(self) -> float:
        """The pipe radius with the square channel's pressure drop (1.094 × width in diameter, §3.4)."""
        from rtdc_analysis.sim.flow import equivalent_radius_um

        return float(equivalent_radius_um(self.width_um))

    @property
    def transverse_radius_um(self) -> float:
        """The room the cell has: the equivalent radius (the Newtonian equal-resistance factor 0.54693·W
        of :func:`.flow.equivalent_channel`), or the half-width of the square duct. For input checks:
        no mesh or solve."""
        return 0.54693 * self.width_um if self.geometry == "axisymmetric" else 0.5 * self.width_um


@dataclass(frozen=True)
class Numerics:
    """How a scene is solved.

    ``mesh_level``: 12·2^level (axisymmetric) or 8·2^level (3D) element edges on
    the cell's half circumference; ``None`` picks 1 (axisymmetric) or 0 (3D).
    ``newton_tol``: the relative Newton step of every block at convergence
    (1e-8; a passage at 1e-6 has the same D(x) to 1e-6 for 7 % less work, but
    its volume drifts by 1e-9 per step instead of 1e-12).
    ``linear_solver``: a backend of :mod:`.solvers` ("auto", "superlu",
    "pardiso", …). ``inertia``: Navier–Stokes (3.1) instead of power-law
    Stokes. Passages: ``time_tol`` (local error per step of the surface shape
    relative to the cell radius; translation 10× looser), ``dt_*_s`` (first,
    largest, smallest step), ``max_travel_radii`` (travel per step),
    ``ramp_steps`` (the inflow ramp in first steps), ``max_steps``,
    ``remesh_below`` (fluid mesh quality that triggers a fresh mesh),
    ``exact_mesh_jacobian`` (the mesh displacement among the unknowns with the
    exact shape derivative, as in the stationary scene; by default the mesh
    follows the cell and the Jacobian keeps the shape derivative on Γ_c:
    the same Newton contraction on a system half the size).
    """

    mesh_level: Optional[int] = None
    newton_tol: float = 1e-8
    linear_solver: str = "auto"
    inertia: bool = False
    memory_limit_gb: Optional[float] = None
    min_wall_gap_fraction: float = 0.02
    upstream_um: Optional[float] = None
    downstream_um: Optional[float] = None
    sizes_um: Optional[dict] = None
    remesh_3d: bool = False
    time_tol: float = 2e-4
    dt_initial_s: float = 1e-6
    dt_max_s: float = 1e-4
    dt_min_s: float = 1e-9
    max_travel_radii: float = 1.0
    ramp_steps: float = 5.0
    max_steps: int = 5000
    newton_max_iter: int = 25
    remesh_below: float = 0.25
    exact_mesh_jacobian: bool = False

    def __post_init__(self):
        if self.mesh_level is not None:
            if int(self.mesh_level) != self.mesh_level or not 0 <= self.mesh_level <= 4:
                raise InputError(f"mesh_level must be an integer from 0 to 4, got {self.mesh_level!r}")
            object.__setattr__(self, "mesh_level", int(self.mesh_level))
        for name in ("newton_tol", "time_tol", "dt_initial_s", "dt_max_s", "dt_min_s", "max_travel_radii"):
            _number(name, getattr(self, name), 0.0, low_open=True)
        if self.memory_limit_gb is not None:
            _number("memory_limit_gb", self.memory_limit_gb, 0.0, low_open=True)
        if not 0.0 < self.remesh_below <= 1.0:
            raise InputError(f"remesh_below must lie in (0, 1] (1: a fresh mesh every step), got {self.remesh_below!r}")

    def resolved(self, kind: str, geometry: str) -> "Numerics":
        """These numerics with the defaults of a scene kind and geometry filled in."""
        out = self
        if out.mesh_level is None:
            out = replace(out, mesh_level=1 if geometry == "axisymmetric" else 0)
        return out


@dataclass(frozen=True)
class Scene:
    """A scene to simulate: ``kind`` ("stationary", "inflow", "outflow") and its parts.

    Passages: ``x_start_um``/``x_end_um`` (the centroid's start and end; default
    :data:`DEFAULT_POSITIONS_UM`) and ``outflow_start`` ("auto", "stationary",
    "settle": how the outflow's stationary start shape is found).
    """

    kind: str
    cell: Cell
    buffer: PowerLawFluid = SEED_BUFFER
    channel: Channel = field(default_factory=Channel)
    numerics: Numerics = field(default_factory=Numerics)
    x_start_um: Optional[float] = None
    x_end_um: Optional[float] = None
    outflow_start: str = "auto"

    def __post_init__(self):
        if self.kind not in SCENE_KINDS:
            raise InputError(f"unknown scene {self.kind!r}; choose one of {SCENE_KINDS}")
        object.__setattr__(self, "numerics", self.numerics.resolved(self.kind, self.channel.geometry))
        room = self.channel.transverse_radius_um
        if self.cell.radius_um >= 0.95 * room:
            raise InputError(f"a cell of radius {self.cell.radius_um:g} µm does not fit into the channel "
                             f"({'equivalent radius' if self.channel.geometry == 'axisymmetric' else 'half-width'} "
                             f"{room:.3f} µm)")
        if self.outflow_start not in ("auto", "stationary", "settle"):
            raise InputError(f"outflow_start must be 'auto', 'stationary' or 'settle', got {self.outflow_start!r}")
        if self.kind != "stationary":
            x0, x1 = DEFAULT_POSITIONS_UM[self.kind]
            x0 = x0 if self.x_start_um is None else _number("x_start_um", self.x_start_um)
            x1 = x1 if self.x_end_um is None else _number("x_end_um", self.x_end_um)
            margin = 2.0 * self.cell.radius_um
            x_in, x_out = self.channel.roi_um
            if not (x_in + margin < x0 < x1 < x_out - margin):
                raise InputError(f"start {x0:g} µm and end {x1:g} µm must be increasing and at least {margin:g} µm "
                                 f"inside the ROI [{x_in:g}, {x_out:g}] µm")
            object.__setattr__(self, "x_start_um", x0)
            object.__setattr__(self, "x_end_um", x1)

    def parameters(self) -> dict:
        """The flat parameter record stored with a result (the names of :func:`scene_from_keywords`)."""
        c, b, ch, n = self.cell, self.buffer, self.channel, self.numerics
        out = {
            "scene": self.kind, "geometry": ch.geometry, "radius_um": c.radius_um, "emodulus_pa": c.emodulus_pa,
            "viscosity_pa_s": c.viscosity_pa_s, "relaxation_time_s": c.relaxation_time_s,
            "bulk_modulus_pa": c.bulk_modulus_pa, "channel_width_um": ch.width_um,
            "flow_rate_ul_s": ch.flow_rate_ul_s, "fluid_consistency_pa_sn": b.consistency_pa_sn,
            "fluid_index": b.flow_index, "fluid_density_kg_m3": b.density_kg_m3, "inertia": bool(n.inertia),
            "mesh_level": n.mesh_level, "newton_tol": n.newton_tol, "linear_solver": n.linear_solver,
        }
        if ch.geometry == "axisymmetric":
            out["channel_radius_um"] = ch.equivalent_radius_um
        else:
            out["channel_height_um"] = ch.width_um
        if self.kind != "stationary":
            out.update({"x_start_um": self.x_start_um, "x_end_um": self.x_end_um, "time_tol": n.time_tol,
                        "dt_initial_s": n.dt_initial_s, "dt_max_s": n.dt_max_s,
                        "max_travel_radii": n.max_travel_radii, "inflow_profile": ch.inflow_profile,
                        "roi_um": list(ch.roi_um), "remesh_below": n.remesh_below})
        return out


_CELL_KEYS = {"bulk_modulus_pa": "bulk_modulus_pa"}
_BUFFER_KEYS = {"fluid_consistency_pa_sn": "consistency_pa_sn", "fluid_index": "flow_index",
                "fluid_density_kg_m3": "density_kg_m3"}
_CHANNEL_KEYS = {"channel_width_um": "width_um", "flow_rate_ul_s": "flow_rate_ul_s", "roi_um": "roi_um",
                 "inflow_profile": "inflow_profile", "chip": "chip"}
_NUMERICS_KEYS = {f.name: f.name for f in fields(Numerics)} | {"linear_method": "linear_solver"}
_SCENE_KEYS = ("x_start_um", "x_end_um", "outflow_start")


def scene_from_keywords(kind: str, radius_um: float, emodulus_pa: float, viscosity_pa_s: Optional[float] = None,
                        geometry: str = "axisymmetric", **keywords) -> Scene:
    """A :class:`Scene` from the flat keywords of :func:`rtdc_analysis.sim.simulate`.

    Cell: ``radius_um``, ``emodulus_pa``, ``viscosity_pa_s`` (the cell's; the
    passages need it, 0 = elastic), ``bulk_modulus_pa``. Buffer:
    ``fluid_consistency_pa_sn``, ``fluid_index``, ``fluid_density_kg_m3``.
    Channel: ``channel_width_um``, ``flow_rate_ul_s``, ``geometry``,
    ``roi_um``, ``inflow_profile``, ``chip``. Numerics: the fields of
    :class:`Numerics` (``linear_method`` is accepted for ``linear_solver``).
    Passages: ``x_start_um``, ``x_end_um``, ``outflow_start``. An unknown
    keyword is an error.
    """
    if kind in ("inflow", "outflow") and viscosity_pa_s is None:
        raise InputError("the passages need the cell viscosity viscosity_pa_s [Pa s] (the Kelvin–Voigt relaxation "
                         "time τ = η_c/E of (3.7) is what they resolve); pass 0 for an elastic cell")
    groups = {"cell": {}, "buffer": {}, "channel": {"geometry": geometry}, "numerics": {}, "scene": {}}
    for key, value in keywords.items():
        if key in _CELL_KEYS:
            groups["cell"][_CELL_KEYS[key]] = value
        elif key in _BUFFER_KEYS:
            groups["buffer"][_BUFFER_KEYS[key]] = value
        elif key in _CHANNEL_KEYS:
            if value is not None:
                groups["channel"][_CHANNEL_KEYS[key]] = value
        elif key in _NUMERICS_KEYS:
            groups["numerics"][_NUMERICS_KEYS[key]] = value
        elif key in _SCENE_KEYS:
            groups["scene"][key] = value
        else:
            raise TypeError(f"simulate() got an unexpected keyword {key!r}")
    cell = Cell(radius_um, emodulus_pa, 0.0 if viscosity_pa_s is None else viscosity_pa_s, **groups["cell"])
    try:
        buffer = replace(SEED_BUFFER, **groups["buffer"])
    except ValueError as exc:
        raise InputError(str(exc)) from None
    return Scene(kind, cell, buffer, Channel(**groups["channel"]), Numerics(**groups["numerics"]), **groups["scene"])


def as_dict(scene: Scene) -> dict:
    """The scene as nested plain data (for records)."""
    out = asdict(scene)
    out["channel"].pop("chip", None)
    return out
