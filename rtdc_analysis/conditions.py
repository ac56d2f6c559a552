"""The measurement conditions of a recording: from its metadata, or given.

Channel width, flow rate, medium, temperature and pixel size decide the
Young's-modulus look-up (seed §3.4: the table is scaled to the measured W, Q
and medium viscosity η; D is corrected for pixelation). They are read from an
``.rtdc`` file's metadata (``setup:channel width``, ``setup:flow rate``,
``setup:medium``, ``setup:temperature`` or the per-event ``temp`` feature,
``imaging:pixel size``); a value given here overrides the file's. Every value
keeps where it came from, and a missing one is an
:class:`~rtdc_analysis.errors.InputError` naming the file, the metadata key,
the command-line flag and the Python keyword that supply it — checked before
any work.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from rtdc_analysis.errors import InputError

__all__ = ["Conditions", "resolve_conditions", "FLAGS"]

#: Python keyword -> (metadata key, what, command-line flag)
FLAGS = {
    "channel_width_um": ("setup:channel width", "channel width [µm]", "--channel-width-um"),
    "flow_rate_ul_s": ("setup:flow rate", "flow rate [µl/s]", "--flow-rate-ul-s"),
    "medium": ("setup:medium", "medium", "--medium"),
    "temperature_c": ("setup:temperature", "medium temperature [°C]", "--temperature-c"),
    "pixel_size_um": ("imaging:pixel size", "pixel size [µm]", "--pixel-size-um"),
    "viscosity_mpa_s": (None, "buffer viscosity [mPa s]", "--buffer-viscosity-mpa-s"),
}

#: media names that mean "not one of the known buffers": a viscosity must be given
_UNKNOWN_MEDIA = ("other", "", "unknown", "none")


@dataclasses.dataclass(frozen=True)
class Conditions:
    """Measurement conditions and where each came from.

    ``temperature_c`` is a float or one value per event (the ``temp``
    feature); ``medium`` is None when ``viscosity_mpa_s`` is given instead.
    ``sources`` maps each keyword to "metadata 'setup:flow rate'",
    "feature 'temp'", "given" or "not needed".
    """

    channel_width_um: float
    flow_rate_ul_s: float
    pixel_size_um: float
    medium: str | None
    temperature_c: float | np.ndarray | None
    viscosity_mpa_s: float | None
    sources: Mapping[str, str]

    def describe(self) -> dict:
        """JSON-able summary (a per-event temperature as its range)."""
        t = self.temperature_c
        if isinstance(t, np.ndarray):
            t = [float(np.nanmin(t)), float(np.nanmax(t))] if np.isfinite(t).any() else None
        return {"channel_width_um": self.channel_width_um, "flow_rate_ul_s": self.flow_rate_ul_s,
                "pixel_size_um": self.pixel_size_um, "medium": self.medium,
                "temperature_c": t, "viscosity_mpa_s": self.viscosity_mpa_s,
                "sources": dict(self.sources)}


def _missing(where, key: str) -> str:
    meta_key, what, flag = FLAGS[key]
    told = f"metadata '{meta_key}' ({what}) is missing" if meta_key else f"no {what}"
    return f"{where}: {told}: give {flag} ({key}= in Python)"


def _number(meta: Mapping, key: str, where) -> float | None:
    meta_key, what, flag = FLAGS[key]
    value = meta.get(meta_key)
    if value is None:
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{where}: metadata '{meta_key}' = {value!r} is not a number; "
                         f"give {flag} ({key}= in Python)") from None
    if not np.isfinite(value) or value <= 0:
        return None
    return value


def _positive(value, key: str) -> float:
    flag = FLAGS[key][2]
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{flag} ({key}) must be a number, got {value!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise InputError(f"{flag} ({key}) must be a positive, finite number, got {value!r}")
    return value


def resolve_conditions(meta: Mapping, *, where, temp=None, channel_width_um=None,
                       flow_rate_ul_s=None, medium=None, temperature_c=None,
                       viscosity_mpa_s=None, pixel_size_um=None,
                       need_pixel_size: bool = True) -> Conditions:
    """Conditions from ``meta`` (``section:key`` metadata), overridden by the arguments.

    ``temp``: the per-event temperature feature [°C] if the recording has one
    (used unless ``temperature_c`` is given). ``pixel_size_um=0`` disables the
    pixelation correction (simulated contours). ``where`` (the file) prefixes
    every message. Refuses recordings made in the reservoir (``setup:chip
    region``): cells there are not deformed by the channel.
    """
    sources = {}
    region = str(meta.get("setup:chip region", "channel")).strip().lower()
    if region not in ("channel", ""):
        raise InputError(f"{where}: was recorded in the {region} ('setup:chip region'), not "
                         "in the channel: its cells have no Young's modulus from a look-up "
                         "table")

    def number(key, given):
        if given is not None:
            sources[key] = "given"
            return _positive(given, key)
        value = _number(meta, key, where)
        if value is None:
            raise InputError(_missing(where, key))
        sources[key] = f"metadata '{FLAGS[key][0]}'"
        return value

    width = number("channel_width_um", channel_width_um)
    flow = number("flow_rate_ul_s", flow_rate_ul_s)
    if pixel_size_um is not None and float(pixel_size_um) == 0:
        px = 0.0
        sources["pixel_size_um"] = "given (0: no pixelation correction)"
    elif pixel_size_um is None and not need_pixel_size:
        px = _number(meta, "pixel_size_um", where) or 0.0
        sources["pixel_size_um"] = (f"metadata '{FLAGS['pixel_size_um'][0]}'" if px
                                    else "not given (no pixelation correction)")
    else:
        px = number("pixel_size_um", pixel_size_um)

    if viscosity_mpa_s is not None:
        if medium is not None:
            raise InputError("give either the medium (--medium) or the buffer viscosity "
                             "(--buffer-viscosity-mpa-s), not both")
        if temperature_c is not None:
            raise InputError("--temperature-c is used only with a medium; with "
                             "--buffer-viscosity-mpa-s give the viscosity at the "
                             "measurement temperature")
        eta = _positive(viscosity_mpa_s, "viscosity_mpa_s")
        sources.update(viscosity_mpa_s="given", medium="not needed", temperature_c="not needed")
        return Conditions(width, flow, px, None, None, eta, sources)

    if medium is not None:
        sources["medium"] = "given"
    else:
        medium = meta.get("setup:medium")
        if medium is None:
            raise InputError(_missing(where, "medium") + " or --buffer-viscosity-mpa-s")
        sources["medium"] = "metadata 'setup:medium'"
    medium = str(medium)
    if medium.strip().lower() in _UNKNOWN_MEDIA:
        raise InputError(f"{where}: the medium is {medium!r} (metadata 'setup:medium'), not a "
                         "buffer with a known viscosity: give its viscosity with "
                         "--buffer-viscosity-mpa-s (viscosity_mpa_s= in Python), or name it "
                         "with --medium")
    from rtdc_analysis.medium import canonical_medium

    canonical_medium(medium)  # an unknown name fails now, naming the known ones

    if temperature_c is not None:
        t = _finite_temperature(temperature_c)
        sources["temperature_c"] = "given"
    elif temp is not None and np.isfinite(np.asarray(temp, dtype=float)).any():
        t = np.asarray(temp, dtype=float)
        sources["temperature_c"] = "feature 'temp'"
    else:
        t = _number(meta, "temperature_c", where)
        if t is None:
            raise InputError(f"{where}: has no 'temp' feature, and " + _missing(
                "", "temperature_c")[2:])
        sources["temperature_c"] = "metadata 'setup:temperature'"
    return Conditions(width, flow, px, medium, t, None, sources)


def _finite_temperature(value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise InputError(f"--temperature-c (temperature_c) must be a number, got {value!r}") \
            from None
    if not np.isfinite(value):
        raise InputError(f"--temperature-c (temperature_c) must be finite, got {value!r}")
    return value
