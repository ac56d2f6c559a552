"""Young's modulus of every event of an ordinary RT-DC recording (one sighting per cell).

:func:`recording_emodulus` takes an open recording
(:class:`~rtdc_analysis.io.rtdc.RTDCFile`), its conditions from the metadata
(:mod:`rtdc_analysis.conditions`; each can be overridden), a look-up table and
a viscosity model, and returns per event the apparent Young's modulus (seed
§3.4: pixelation-corrected D and the convex area A looked up in the table
scaled to the measured W, Q and η, Mietke 2015), the medium viscosity used
and whether the event lies outside the table. The steps and their order are
dclab's, so the values equal dclab's ``emodulus`` feature computed with the
same table and viscosity model.

What was used — the table (identifier, file, content hash), the viscosity
model, each condition and where it came from — is in
:attr:`RecordingEmodulus.settings`, printed by ``rtdc-analysis emodulus`` and
stored with its outputs (``user:emodulus …`` metadata and a log).
"""
from __future__ import annotations

import dataclasses
import warnings
from typing import TYPE_CHECKING

import numpy as np

from rtdc_analysis.errors import InputError

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["RecordingEmodulus", "recording_emodulus", "VISCOSITY_MODELS"]

VISCOSITY_MODELS = ("buyukurganci-2022", "herold-2017")


@dataclasses.dataclass
class RecordingEmodulus:
    """Per-event moduli of a recording and the settings that produced them.

    ``emodulus_pa`` [Pa] (NaN outside the table or where area/deform are
    NaN), ``viscosity_mpa_s`` [mPa s] (the medium viscosity at each event's
    temperature), ``outside_lut`` (bool), ``area_um`` and ``deform`` (the
    inputs, with ``feature_source`` saying whether they were stored or
    measured from masks/contours), ``settings`` (JSON-able).
    """

    emodulus_pa: np.ndarray
    viscosity_mpa_s: np.ndarray
    outside_lut: np.ndarray
    area_um: np.ndarray
    deform: np.ndarray
    settings: dict

    def table(self) -> pd.DataFrame:
        """One row per event: area_um, deform, emodulus_pa, viscosity and the flag."""
        import pandas as pd

        return pd.DataFrame(self.columns())

    def columns(self) -> dict:
        """:meth:`table` as a dict of arrays."""
        return {"area_um": self.area_um, "deform": self.deform,
                "emodulus_pa": self.emodulus_pa,
                "emodulus_viscosity_mpa_s": self.viscosity_mpa_s,
                "emodulus_outside_lut": self.outside_lut}

    def rtdc_features(self) -> dict:
        """Features for an .rtdc copy: dclab's ``emodulus`` [kPa] and ours."""
        return {"emodulus": self.emodulus_pa * 1e-3,
                "emodulus_viscosity_mpa_s": self.viscosity_mpa_s,
                "emodulus_outside_lut": self.outside_lut.astype(np.float64)}

    def meta(self) -> dict:
        """``user:emodulus …`` metadata recording the settings (dclab accepts the section)."""
        s = self.settings
        out = {"user:emodulus lut": s["lut"], "user:emodulus lut sha": s["lut_digest"],
               "user:emodulus viscosity model": s["viscosity_model"] or "none",
               "user:emodulus medium": s["medium"] or "none (viscosity given)",
               "user:emodulus channel width um": s["channel_width_um"],
               "user:emodulus flow rate ul s": s["flow_rate_ul_s"],
               "user:emodulus pixel size um": s["pixel_size_um"],
               "user:emodulus temperature source": s["sources"].get("temperature_c", ""),
               "user:emodulus software": s["software"]}
        if s["viscosity_given_mpa_s"] is not None:
            out["user:emodulus viscosity mpa s"] = s["viscosity_given_mpa_s"]
        return out

    def summary(self) -> str:
        """What was used and what came out, a few lines."""
        s = self.settings
        ok = np.isfinite(self.emodulus_pa)
        eta = self.viscosity_mpa_s[np.isfinite(self.viscosity_mpa_s)]
        visc = (f"{s['viscosity_model']} viscosity of {s['medium']}" if s["medium"]
                else "the given buffer viscosity")
        lines = [
            f"LUT {s['lut']} ({s['lut_source']}); {visc}: "
            + (f"{eta.min():.4g}–{eta.max():.4g} mPa s" if eta.size > 1 and eta.min() != eta.max()
               else f"{eta[0]:.4g} mPa s" if eta.size else "n/a"),
            f"W = {s['channel_width_um']:g} µm, Q = {s['flow_rate_ul_s']:g} µl/s, pixel size "
            f"{s['pixel_size_um']:g} µm, temperature {s['temperature']} "
            f"[{'; '.join(f'{k}: {v}' for k, v in s['sources'].items())}]",
            f"{ok.sum()} of {len(ok)} events: median E = "
            + (f"{np.median(self.emodulus_pa[ok]):.4g} Pa" if ok.any() else "n/a")
            + f"; {int(self.outside_lut.sum())} outside the LUT (NaN, flagged)",
        ]
        if s.get("stored_emodulus_ratio") is not None:
            lines.append(f"the file's stored emodulus: ours/stored median "
                         f"{s['stored_emodulus_ratio']:.4f}"
                         + ("" if abs(s["stored_emodulus_ratio"] - 1) < 1e-3 else
                            " (the stored values were computed with other settings, e.g. "
                            "another LUT or viscosity model; files before 2022 used "
                            "herold-2017)"))
        return "\n".join(lines)


def _shape_features(f, where):
    """area_um and deform of every event: stored, else measured from masks or contours."""
    if "area_um" in f.features and "deform" in f.features:
        return f["area_um"], f["deform"], "stored"
    from rtdc_analysis import contour

    try:
        px = f.pixel_size_um
    except InputError:
        raise InputError(f"{where}: has no area_um/deform features, and measuring them from "
                         "the masks needs metadata 'imaging:pixel size'") from None
    if f.has_stack("mask"):
        parts = [contour.mask_columns(chunk, px, columns="dclab")
                 for _, chunk in f.iter_chunks("mask", 5000, reuse=True)]
        source = "measured from the masks"
    elif f.has_contours:
        parts = [contour.measure_columns(f.contours(lo, lo + 5000), px, columns="dclab")
                 for lo in range(0, len(f), 5000)]
        source = "measured from the stored contours"
    else:
        raise InputError(f"{where}: has no area_um and deform features and no masks or "
                         "contours to measure them from")
    return (np.concatenate([p["area_um"] for p in parts]),
            np.concatenate([p["deform"] for p in parts]), source)


def recording_emodulus(recording, *, lut="auto", viscosity_model: str = "buyukurganci-2022",
                       channel_width_um=None, flow_rate_ul_s=None, medium=None,
                       temperature_c=None, viscosity_mpa_s=None, pixel_size_um=None,
                       extrapolate_temperature: bool = False) -> RecordingEmodulus:
    """Young's modulus of every event of an open recording, with its settings.

    Parameters
    ----------
    recording
        An :class:`~rtdc_analysis.io.rtdc.RTDCFile` (``io.read_rtdc(path)``)
        with ``area_um`` and ``deform`` (else they are measured from its masks
        or contours).
    lut
        ``"auto"`` (dclab's HE-2D-FEM-22 if dclab is installed, else
        ``"ours"``), ``"ours"`` (this package's simulated RA-HE-2D-FEM),
        ``"HE-2D-FEM-22"``, ``"HE-3D-FEM-22"``, ``"LE-2D-FEM-19"`` or the path
        of a ``lut_<ID>.txt`` file.
    viscosity_model
        ``"buyukurganci-2022"`` (default) or ``"herold-2017"`` (what files
        before 2022 used) for the MC-PBS media; water always uses Kestin 1978.
    channel_width_um, flow_rate_ul_s, medium, temperature_c, pixel_size_um
        Override the metadata (see :func:`rtdc_analysis.conditions.resolve_conditions`);
        ``pixel_size_um=0`` disables the pixelation correction.
    viscosity_mpa_s
        The buffer viscosity [mPa s] for a medium without a model (instead of
        ``medium``).
    extrapolate_temperature
        Allow a temperature outside the viscosity model's range (warns).
    """
    from rtdc_analysis import __version__, conditions, emodulus, medium as medium_mod
    from rtdc_analysis.io.lut import resolve_lut

    where = getattr(recording, "path", "the recording")
    if viscosity_model not in VISCOSITY_MODELS:
        raise InputError(f"unknown viscosity model {viscosity_model!r} (--viscosity-model); "
                         f"known: {', '.join(VISCOSITY_MODELS)}")
    temp = recording["temp"] if "temp" in recording.features else None
    cond = conditions.resolve_conditions(
        recording.meta, where=where, temp=temp, channel_width_um=channel_width_um,
        flow_rate_ul_s=flow_rate_ul_s, medium=medium, temperature_c=temperature_c,
        viscosity_mpa_s=viscosity_mpa_s, pixel_size_um=pixel_size_um)
    table = resolve_lut(lut)
    area, deform, feature_source = _shape_features(recording, where)
    n = len(area)
    if cond.medium is not None:
        model = "kestin-1978" if medium_mod.canonical_medium(cond.medium) == "water" \
            else viscosity_model
        eta = medium_mod.viscosity_mpa_s(cond.medium, cond.channel_width_um,
                                         cond.flow_rate_ul_s, temperature_c=cond.temperature_c,
                                         model=viscosity_model,
                                         extrapolate_temperature=extrapolate_temperature)
    else:
        model = None
        eta = cond.viscosity_mpa_s
    eta_events = np.broadcast_to(np.asarray(eta, dtype=float), (n,)).copy()
    with warnings.catch_warnings():
        # the count of events outside the table is reported through the flag
        warnings.simplefilter("ignore", emodulus.LUTRangeWarning)
        emod = emodulus.get_emodulus(area, deform, lut=table,
                                     channel_width_um=cond.channel_width_um,
                                     flow_rate_ul_s=cond.flow_rate_ul_s, viscosity_mpa_s=eta,
                                     pixel_size_um=cond.pixel_size_um or None)
    outside = emodulus.outside_lut(area, deform, lut=table,
                                   channel_width_um=cond.channel_width_um,
                                   pixel_size_um=cond.pixel_size_um or None)
    t = cond.temperature_c
    settings = {
        "lut": table.identifier,
        "lut_source": table.source or "given as data",
        "lut_digest": table.digest,
        "viscosity_model": model,
        "medium": cond.medium,
        "viscosity_given_mpa_s": cond.viscosity_mpa_s,
        "channel_width_um": cond.channel_width_um,
        "flow_rate_ul_s": cond.flow_rate_ul_s,
        "pixel_size_um": cond.pixel_size_um,
        "temperature": ("n/a" if t is None else f"{np.nanmin(t):.2f}–{np.nanmax(t):.2f} °C"
                        if np.ndim(t) and np.nanmin(t) != np.nanmax(t)
                        else f"{float(np.nanmean(t)):.2f} °C"),
        "sources": {**cond.sources, "area_um, deform": feature_source},
        "software": f"rtdc-analysis {__version__}",
        "n_events": n,
        "n_outside_lut": int(outside.sum()),
    }
    if "emodulus" in recording.features and n:
        stored = recording["emodulus"] * 1e3
        both = np.isfinite(stored) & np.isfinite(emod) & (stored > 0)
        if both.any():
            settings["stored_emodulus_ratio"] = float(np.median(emod[both] / stored[both]))
    return RecordingEmodulus(emodulus_pa=np.asarray(emod, dtype=float),
                             viscosity_mpa_s=eta_events, outside_lut=np.asarray(outside),
                             area_um=np.asarray(area, dtype=float),
                             deform=np.asarray(deform, dtype=float), settings=settings)
