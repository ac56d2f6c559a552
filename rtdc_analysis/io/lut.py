"""Young's-modulus look-up tables in dclab's text format (``lut_<ID>.txt``).

A look-up table (LUT) maps the stationary shape of a cell at the end of the
channel -- its convex area ``area_um`` [µm²] and deformation ``deform``
(seed Eq. 3.18) -- to the Young's modulus ``emodulus`` [kPa] that produced it
in a simulation (seed §3.4). The file format is dclab's::

    # free comment lines
    # BEGIN METADATA
    # { ...JSON: identifier, channel_width (um), flow_rate (uL/s),
    #   fluid_viscosity (mPa s), ... }
    # END METADATA
    #
    # area_um [um^2]<TAB>deform<TAB>emodulus [kPa]
    2.81747e+01<TAB>7.63400e-02<TAB>3.77000e-01
    ...

dclab ships three tables (LE-2D-FEM-19, HE-2D-FEM-22, HE-3D-FEM-22). They are
read from an installed dclab (located without importing it); they are never
copied into this repository. Our own tables (from the simulator) are written
with :func:`write_lut` and are read back by dclab's ``load_mtext`` unchanged.
The package ships one of its own, ``RA-HE-2D-FEM`` (alias ``"ours"``,
:data:`BUNDLED_LUTS`), in the same format.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
import json
import os
import pathlib
from typing import Mapping

import numpy as np

from rtdc_analysis.errors import InputError

__all__ = [
    "LookupTable",
    "read_lut",
    "write_lut",
    "dclab_lut_path",
    "available_luts",
    "resolve_lut",
    "BUNDLED_LUTS",
    "LUT_ALIASES",
    "default_lut",
]

#: columns a LUT may have, with the unit string the file format requires
COLUMN_UNITS = {"area_um": "um^2", "volume": "um^3", "deform": "", "emodulus": "kPa"}

#: metadata keys (and their fixed units) without which a table cannot be scaled
REQUIRED_META = {
    "channel_width": ("channel_width_unit", "um"),
    "flow_rate": ("flow_rate_unit", "uL/s"),
    "fluid_viscosity": ("fluid_viscosity_unit", "mPa s"),
}

_DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
#: identifier -> file of the tables this package ships (made by its simulator)
BUNDLED_LUTS = {"RA-HE-2D-FEM": _DATA / "lut_RA-HE-2D-FEM.txt"}
#: short names accepted wherever a LUT is named
LUT_ALIASES = {"ours": "RA-HE-2D-FEM"}

_BEGIN = "# BEGIN METADATA"
_END = "# END METADATA"


@dataclasses.dataclass(frozen=True, eq=False)
class LookupTable:
    """A Young's-modulus look-up table: ``data`` columns and JSON ``meta``.

    ``data`` is a read-only (N, 3) float array whose columns are named by
    ``columns`` (normally ``("area_um", "deform", "emodulus")`` with units
    µm², 1, kPa). ``meta`` holds the dclab metadata: at least ``identifier``,
    ``channel_width`` [µm], ``flow_rate`` [µl/s] and ``fluid_viscosity``
    [mPa s] -- the simulation conditions the table was computed for.
    """

    data: np.ndarray
    meta: Mapping
    columns: tuple = ("area_um", "deform", "emodulus")
    source: str = ""

    def __post_init__(self):
        data = np.array(self.data, dtype=float)
        if data.ndim != 2 or data.shape[1] != 3:
            raise InputError(f"LUT data must have shape (N, 3), got {data.shape}")
        if data.shape[0] < 3:
            raise InputError(f"LUT needs at least 3 points, got {data.shape[0]}")
        if not np.all(np.isfinite(data)):
            raise InputError("LUT data contain NaN or inf")
        columns = tuple(self.columns)
        if len(columns) != 3 or columns[2] != "emodulus" or "deform" not in columns:
            raise InputError(
                f"LUT columns must be (area_um|volume, deform, emodulus), got {columns}")
        for col in columns:
            if col not in COLUMN_UNITS:
                raise InputError(f"unknown LUT column {col!r}; known: {sorted(COLUMN_UNITS)}")
        meta = dict(self.meta)
        for key, (unit_key, unit) in REQUIRED_META.items():
            if key not in meta:
                raise InputError(f"LUT metadata lack {key!r} (needed to scale the table)")
            if meta.setdefault(unit_key, unit) != unit:
                raise InputError(
                    f"LUT metadata {unit_key!r} must be {unit!r}, got {meta[unit_key]!r}")
        data.setflags(write=False)
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "meta", meta)
        object.__setattr__(self, "columns", columns)

    @classmethod
    def from_arrays(cls, area_um, deform, emodulus_kpa, *, identifier: str,
                    channel_width_um: float, flow_rate_ul_s: float,
                    fluid_viscosity_mpa_s: float, **meta) -> "LookupTable":
        """Build a table from three equal-length arrays and the simulation conditions.

        Extra keyword arguments go into the metadata as they are (e.g.
        ``method="FEM"``, ``dimensionality="2Daxis"``, ``software=...``).
        """
        area_um, deform, emodulus_kpa = (np.asarray(v, dtype=float).ravel()
                                         for v in (area_um, deform, emodulus_kpa))
        if not area_um.size == deform.size == emodulus_kpa.size:
            raise InputError("area_um, deform and emodulus_kpa must have the same length, got "
                             f"{area_um.size}, {deform.size}, {emodulus_kpa.size}")
        full_meta = {
            "identifier": str(identifier),
            "channel_width": float(channel_width_um),
            "channel_width_unit": "um",
            "flow_rate": float(flow_rate_ul_s),
            "flow_rate_unit": "uL/s",
            "fluid_viscosity": float(fluid_viscosity_mpa_s),
            "fluid_viscosity_unit": "mPa s",
        }
        full_meta.update(meta)
        return cls(np.column_stack([area_um, deform, emodulus_kpa]), full_meta)

    # convenience views (units in the names)
    @property
    def identifier(self) -> str:
        return str(self.meta.get("identifier", pathlib.Path(self.source).stem or "unnamed"))

    @property
    def channel_width_um(self) -> float:
        return float(self.meta["channel_width"])

    @property
    def flow_rate_ul_s(self) -> float:
        return float(self.meta["flow_rate"])

    @property
    def fluid_viscosity_mpa_s(self) -> float:
        return float(self.meta["fluid_viscosity"])

    @property
    def area_um(self) -> np.ndarray:
        return self.data[:, 0]

    @property
    def deform(self) -> np.ndarray:
        return self.data[:, 1]

    @property
    def emodulus_kpa(self) -> np.ndarray:
        return self.data[:, 2]

    @functools.cached_property
    def digest(self) -> str:
        """Content hash (data and columns): the cache key of the interpolators."""
        h = hashlib.blake2b(np.ascontiguousarray(self.data).tobytes(), digest_size=16)
        h.update("|".join(self.columns).encode())
        return h.hexdigest()

    def __len__(self) -> int:
        return self.data.shape[0]

    def __repr__(self) -> str:
        return (f"LookupTable({self.identifier!r}, {len(self)} points, "
                f"W={self.channel_width_um} µm, Q={self.flow_rate_ul_s} µl/s, "
                f"η={self.fluid_viscosity_mpa_s} mPa s)")


def _dclab_emodulus_dir() -> pathlib.Path | None:
    """Folder of dclab's shipped LUTs, found without importing dclab."""
    try:
        spec = importlib.util.find_spec("dclab")
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = pathlib.Path(list(spec.submodule_search_locations)[0]) / "features" / "emodulus"
    return folder if folder.is_dir() else None


@functools.lru_cache(maxsize=1)
def _dclab_luts() -> tuple:
    folder = _dclab_emodulus_dir()
    if folder is None:
        return ()
    return tuple((p.name[4:-4], p) for p in sorted(folder.glob("lut_*.txt")))


def available_luts() -> dict[str, pathlib.Path]:
    """Identifiers and paths of the LUTs an installed dclab ships ({} without dclab)."""
    return dict(_dclab_luts())


def dclab_lut_path(identifier: str) -> pathlib.Path:
    """Path of dclab's shipped table ``lut_<identifier>.txt``.

    Raises ``FileNotFoundError`` naming the known identifiers when dclab is not
    installed or does not ship that table.
    """
    luts = available_luts()
    if identifier not in luts:
        if not luts:
            raise FileNotFoundError(
                f"LUT {identifier!r} is not a file and dclab, whose tables it may name, is not "
                "installed (pip install dclab); give the path of a lut_<ID>.txt file or "
                "'ours' (this package's RA-HE-2D-FEM)")
        raise FileNotFoundError(
            f"unknown LUT {identifier!r}: neither a file nor one of the tables "
            f"{sorted(luts) + sorted(BUNDLED_LUTS) + sorted(LUT_ALIASES)}")
    return luts[identifier]


def _parse_header(lines: list[str], path: pathlib.Path) -> tuple[dict, list[str], list[str], int]:
    """Metadata dict, column names, units and the index of the first data line."""
    json_lines: list[str] = []
    in_json = False
    last_comment = ""
    first_data = None
    for i, line in enumerate(lines):
        stripped = line.strip()
        if not stripped:
            continue
        if not stripped.startswith("#"):
            first_data = i
            break
        if line.startswith(_BEGIN):
            in_json = True
            continue
        if line.startswith(_END):
            in_json = False
            last_comment = ""
            continue
        if in_json:
            json_lines.append(stripped.lstrip("#").strip())
        else:
            last_comment = line
    if first_data is None:
        raise InputError(f"LUT file {path} has no data rows")
    if not json_lines:
        raise InputError(f"LUT file {path} has no metadata between '{_BEGIN}' and '{_END}'")
    try:
        meta = json.loads("\n".join(json_lines))
    except json.JSONDecodeError as exc:
        raise InputError(f"LUT file {path}: metadata are not valid JSON ({exc})") from None
    header = last_comment.strip().lstrip("#").strip()
    if not header:
        raise InputError(f"LUT file {path} has no column header line before the data")
    columns, units = [], []
    for item in header.split("\t"):
        item = item.strip()
        name, _, unit = item.partition(" ")
        unit = unit.strip().strip("[]")
        if name not in COLUMN_UNITS:
            raise InputError(f"LUT file {path}: unknown column {name!r} in header {header!r}")
        if unit != COLUMN_UNITS[name]:
            raise InputError(f"LUT file {path}: column {name!r} must have unit "
                             f"{COLUMN_UNITS[name]!r}, got {unit!r}")
        columns.append(name)
        units.append(unit)
    return meta, columns, units, first_data


@functools.lru_cache(maxsize=16)
def _read_lut_cached(path: str, mtime_ns: int, size: int) -> LookupTable:
    file = pathlib.Path(path)
    text = file.read_text(errors="replace")
    lines = text.splitlines()
    meta, columns, units, first = _parse_header(lines, file)
    rows = [ln for ln in lines[first:] if ln.strip() and not ln.lstrip().startswith("#")]
    try:
        data = np.loadtxt(rows, dtype=float, ndmin=2)
    except ValueError as exc:
        raise InputError(f"LUT file {file}: a data row is not numeric ({exc})") from None
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise InputError(f"LUT file {file}: rows must have {len(columns)} columns")
    meta["column features"] = columns
    meta["column units"] = units
    try:
        return LookupTable(data, meta, tuple(columns), source=str(file))
    except InputError as exc:
        raise InputError(f"LUT file {file}: {exc}") from None


def default_lut() -> str:
    """dclab's HE-2D-FEM-22 when dclab is installed, else this package's own table."""
    return "HE-2D-FEM-22" if "HE-2D-FEM-22" in available_luts() else "RA-HE-2D-FEM"


def read_lut(path_or_id: str | os.PathLike) -> LookupTable:
    """Read a LUT from a ``lut_<ID>.txt`` path, a bundled or a dclab identifier.

    An existing path wins over an identifier of the same name; ``"ours"``
    names the bundled ``RA-HE-2D-FEM`` and ``"auto"`` :func:`default_lut`.
    Reads are cached per path (re-read when the file changes on disk).
    """
    name = os.fspath(path_or_id)
    if name == "auto":
        name = default_lut()
    name = LUT_ALIASES.get(name, name)
    if os.path.isfile(name):
        path = os.path.realpath(name)
    elif name in BUNDLED_LUTS:
        path = str(BUNDLED_LUTS[name])
    else:
        path = str(dclab_lut_path(name))
    stat = os.stat(path)
    return _read_lut_cached(path, stat.st_mtime_ns, stat.st_size)


def resolve_lut(lut) -> LookupTable:
    """A :class:`LookupTable` from an identifier, a path, a table or dclab's ``(array, meta)``."""
    if isinstance(lut, LookupTable):
        return lut
    if isinstance(lut, (str, os.PathLike)):
        return read_lut(lut)
    if isinstance(lut, tuple) and len(lut) == 2:
        data, meta = lut
        columns = tuple(meta.get("column features", ("area_um", "deform", "emodulus")))
        return LookupTable(np.asarray(data, dtype=float), dict(meta), columns)
    raise TypeError("lut must be an identifier, a path, a LookupTable or a tuple "
                    f"(array (N, 3), metadata dict); got {type(lut).__name__}")


def write_lut(path: str | os.PathLike, lut: LookupTable, *, comment: str = "",
              float_format: str = "%.5e", overwrite: bool = False) -> pathlib.Path:
    """Write ``lut`` in dclab's text format; returns the path.

    ``comment`` (free text, several lines allowed) goes above the metadata, e.g.
    how the table was simulated. ``float_format`` defaults to dclab's 6
    significant digits; pass ``"%.17g"`` for a lossless round trip.
    The file is readable by :func:`read_lut` and by dclab's ``load_mtext`` /
    ``get_emodulus(lut_data=path)``. Written atomically; an existing file is
    replaced only with ``overwrite``.
    """
    from rtdc_analysis.io import atomic

    if not isinstance(lut, LookupTable):
        raise TypeError("write_lut needs a LookupTable (see LookupTable.from_arrays)")
    path = pathlib.Path(path)
    meta = {k: v for k, v in lut.meta.items() if k not in ("column features", "column units")}
    try:
        dump = json.dumps(meta, indent=2, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise InputError(f"LUT metadata must be JSON-serialisable ({exc})") from None
    out = []
    for line in comment.splitlines():
        out.append(f"# {line}".rstrip())
    if comment:
        out.append("#")
    out.append(_BEGIN)
    out.extend(f"# {line}" for line in dump.splitlines())
    out.append(_END)
    out.append("#")
    header = []
    for col in lut.columns:
        unit = COLUMN_UNITS[col]
        header.append(f"{col} [{unit}]" if unit else col)
    out.append("# " + "\t".join(header))
    body = "\n".join("\t".join(float_format % v for v in row) for row in lut.data)
    return atomic.write_text(path, "\n".join(out) + "\n" + body + "\n", overwrite=overwrite)
