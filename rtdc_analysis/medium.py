"""Viscosity of RT-DC measurement media [mPa s].

The methyl-cellulose buffers (MC-PBS, "CellCarrier") are shear-thinning: their
viscosity depends on the shear rate, hence on channel width and flow rate, and
on temperature. The Young's-modulus look-up (:mod:`rtdc_analysis.emodulus`)
needs the medium viscosity to scale a table computed for one condition to the
measured one (seed §3.2.1 for the power-law fluid, Eq. 3.4; §3.4 for the LUT).

Models (the same formulas as dclab, written from the publications' equations):

- ``"buyukurganci-2022"`` (Büyükurgancı et al. 2023, adapted for RT-DC by
  Reichel et al. 2023): power law η = K·γ̇^(n−1) with the wall shear rate of a
  square channel; 0.49 %, 0.59 % and 0.83 % MC-PBS, 22–37 °C. The recommended
  model, and the default here.
- ``"herold-2017"`` (Herold 2017, arXiv:1704.00572, Eq. 5.2 and Fig. 9):
  0.49 % and 0.59 % MC-PBS, 18–26 °C. Kept to reproduce older analyses
  (Shape-In/dclab files before 2022 store E computed with it).
- water (Kestin et al. 1978, Eq. 15), 0–40 °C; shear rate and model ignored.

Flow rate in µl/s, channel width in µm, temperature in °C, result in mPa s.

A temperature outside a model's range is refused (an
:class:`~rtdc_analysis.errors.InputError` naming the range) unless
``extrapolate_temperature=True`` asks for the extrapolation, which then warns
(:class:`TemperatureRangeWarning`).
"""
from __future__ import annotations

import warnings

import numpy as np

from rtdc_analysis.errors import InputError

__all__ = [
    "MEDIUM_ALIASES",
    "VISCOSITY_MODELS",
    "TemperatureRangeWarning",
    "canonical_medium",
    "viscosity_mpa_s",
    "shear_rate_square_channel_s",
    "viscosity_mc_pbs_buyukurganci_2022_mpa_s",
    "viscosity_mc_pbs_herold_2017_mpa_s",
    "viscosity_water_kestin_1978_mpa_s",
]

#: canonical medium name -> names found in .rtdc metadata ("setup:medium")
MEDIUM_ALIASES = {
    "0.49% MC-PBS": ("0.49% MC-PBS", "0.5% MC-PBS", "0.50% MC-PBS", "CellCarrier"),
    # 6 g MC in 1010 g PBS
    "0.59% MC-PBS": ("0.59% MC-PBS", "0.6% MC-PBS", "0.60% MC-PBS", "CellCarrier B",
                     "CellCarrierB"),
    "0.83% MC-PBS": ("0.83% MC-PBS", "0.8% MC-PBS", "0.80% MC-PBS"),
    "water": ("water",),
}
_ALIAS_TO_MEDIUM = {alias.lower(): name for name, aliases in MEDIUM_ALIASES.items()
                    for alias in aliases}

VISCOSITY_MODELS = ("buyukurganci-2022", "herold-2017")

# Büyükurgancı 2022: K = A·exp(λ/T), n = α·T + β (T in K); (A [Pa sⁿ], β) per medium
_BUYUKURGANCI_ALPHA_PER_K = 0.00223
_BUYUKURGANCI_LAMBDA_K = 3379.7
_BUYUKURGANCI_A_BETA = {
    "0.49% MC-PBS": (2.30e-6, -0.0056),  # A as revised in Reichel 2023 (rev. 2)
    "0.59% MC-PBS": (5.70e-6, -0.0744),
    "0.83% MC-PBS": (16.52e-6, -0.1455),
}
# Herold 2017: η = K·(γ̇_w)^(n−1)·(T/T_ref)^(−0.866); (K [Pa sⁿ], n, T_ref [°C])
_HEROLD_K_N_TREF = {
    "0.49% MC-PBS": (0.179, 0.677, 23.2),
    "0.59% MC-PBS": (0.360, 0.634, 23.6),
}
_TEMPERATURE_RANGE_C = {
    "buyukurganci-2022": (22.0, 37.0),
    "herold-2017": (18.0, 26.0),
    "kestin-1978": (0.0, 40.0),
}


class TemperatureRangeWarning(UserWarning):
    """The temperature lies outside the range the viscosity model was fitted on."""


def canonical_medium(medium: str) -> str:
    """The canonical medium name for a name found in metadata (case-insensitive).

    >>> canonical_medium("CellCarrierB")
    '0.59% MC-PBS'
    """
    if not isinstance(medium, str):
        raise TypeError(f"medium must be a name, got {medium!r} (give a number as "
                        "viscosity_mpa_s instead)")
    try:
        return _ALIAS_TO_MEDIUM[medium.strip().lower()]
    except KeyError:
        known = sorted({a for aliases in MEDIUM_ALIASES.values() for a in aliases})
        raise InputError(f"unknown medium {medium!r}; known media: {known}. For another "
                         "medium give its viscosity in mPa s instead") from None


def _check_temperature(model: str, temperature_c, extrapolate: bool = False) -> None:
    lo, hi = _TEMPERATURE_RANGE_C[model]
    t = np.asarray(temperature_c, dtype=float)
    if not t.size or np.all(np.isnan(t)):
        return
    t_lo, t_hi = np.nanmin(t), np.nanmax(t)
    if t_lo >= lo and t_hi <= hi:
        return
    text = (f"the {model} viscosity model is valid for {lo:g}–{hi:g} °C; got "
            f"{t_lo:.1f}–{t_hi:.1f} °C")
    if not extrapolate:
        raise InputError(f"{text}: check the temperature (metadata 'setup:temperature', "
                         "feature 'temp', --temperature-c), give the viscosity instead "
                         "(--buffer-viscosity-mpa-s), or extrapolate the model on purpose "
                         "(extrapolate_temperature=True, --extrapolate-temperature)")
    warnings.warn(f"{text}; extrapolated as asked", TemperatureRangeWarning, stacklevel=3)


def _check_flow(channel_width_um, flow_rate_ul_s) -> None:
    if not np.all(np.asarray(channel_width_um, dtype=float) > 0):
        raise InputError(f"channel_width_um must be positive, got {channel_width_um}")
    if not np.all(np.asarray(flow_rate_ul_s, dtype=float) > 0):
        raise InputError(f"flow_rate_ul_s must be positive for a shear-thinning medium, "
                         f"got {flow_rate_ul_s}")


def shear_rate_square_channel_s(flow_rate_ul_s, channel_width_um, flow_index):
    """Wall shear rate [1/s] of a power-law fluid in a square channel.

    γ̇ = 8·Q/W³·(0.6671 + 0.2121/n) (Büyükurgancı 2022, with Q in µl/s = mm³/s
    and W in mm), n the flow-behaviour index (seed Eq. 3.4).
    """
    width_mm = np.asarray(channel_width_um, dtype=float) * 1e-3
    return 8.0 * np.asarray(flow_rate_ul_s, dtype=float) / width_mm**3 * (
        0.6671 + 0.2121 / flow_index)


def viscosity_mc_pbs_buyukurganci_2022_mpa_s(medium="0.49% MC-PBS", channel_width_um=20.0,
                                             flow_rate_ul_s=0.16, temperature_c=23.0, *,
                                             extrapolate_temperature: bool = False):
    """MC-PBS viscosity [mPa s] after Büyükurgancı et al. 2022 (0.49/0.59/0.83 %)."""
    medium = canonical_medium(medium)
    if medium not in _BUYUKURGANCI_A_BETA:
        raise InputError(f"the buyukurganci-2022 model has no parameters for {medium!r}")
    _check_flow(channel_width_um, flow_rate_ul_s)
    _check_temperature("buyukurganci-2022", temperature_c, extrapolate_temperature)
    a, beta = _BUYUKURGANCI_A_BETA[medium]
    kelvin = np.asarray(temperature_c, dtype=float) + 273.15
    consistency = a * np.exp(_BUYUKURGANCI_LAMBDA_K / kelvin)
    flow_index = _BUYUKURGANCI_ALPHA_PER_K * kelvin + beta
    shear_rate = shear_rate_square_channel_s(flow_rate_ul_s, channel_width_um, flow_index)
    return consistency * shear_rate ** (flow_index - 1) * 1e3


def viscosity_mc_pbs_herold_2017_mpa_s(medium="0.49% MC-PBS", channel_width_um=20.0,
                                       flow_rate_ul_s=0.16, temperature_c=23.0, *,
                                       extrapolate_temperature: bool = False):
    """MC-PBS viscosity [mPa s] after Herold 2017 (0.49 and 0.59 %).

    Herold's wall shear rate 1.1856·6·Q/W³·(2/3)·(0.6771/0.5928 + 0.2121/(0.5928·n))
    equals 8·Q/W³·(0.6671 + 0.2121/n) up to the rounding of its constants; the
    constants are kept as published so that stored values are reproduced.
    """
    medium = canonical_medium(medium)
    if medium not in _HEROLD_K_N_TREF:
        raise InputError(f"the herold-2017 model has no parameters for {medium!r}; "
                         "use viscosity_model='buyukurganci-2022'")
    _check_flow(channel_width_um, flow_rate_ul_s)
    _check_temperature("herold-2017", temperature_c, extrapolate_temperature)
    consistency, flow_index, t_ref_c = _HEROLD_K_N_TREF[medium]
    q_m3_s = np.asarray(flow_rate_ul_s, dtype=float) * 1e-9
    w_m = np.asarray(channel_width_um, dtype=float) * 1e-6
    term1 = 1.1856 * 6 * q_m3_s / w_m**3 * 2 / 3
    term2 = 0.6771 / 0.5928 + 0.2121 / (0.5928 * flow_index)
    temp_corr = (np.asarray(temperature_c, dtype=float) / t_ref_c) ** -0.866
    return consistency * (term1 * term2) ** (flow_index - 1) * temp_corr * 1e3


def viscosity_water_kestin_1978_mpa_s(temperature_c=23.0, *, extrapolate_temperature: bool = False):
    """Viscosity of water [mPa s] after Kestin et al. 1978, Eq. 15 (0–40 °C)."""
    _check_temperature("kestin-1978", temperature_c, extrapolate_temperature)
    t = np.asarray(temperature_c, dtype=float)
    dt = 20.0 - t
    exponent = dt / (t + 96.0) * (1.2364 - 1.37e-3 * dt + 5.7e-6 * dt**2)
    return 1.002 * 10**exponent


def viscosity_mpa_s(medium: str, channel_width_um=20.0, flow_rate_ul_s=0.16,
                    temperature_c=None, model: str = "buyukurganci-2022", *,
                    extrapolate_temperature: bool = False):
    """Viscosity [mPa s] of a named medium in a square channel.

    ``medium`` is a name as stored in .rtdc metadata ("CellCarrier",
    "0.59% MC-PBS", "water", ...). ``temperature_c`` is required (a scalar or
    one value per event); there is no silent default. ``model`` selects the
    MC-PBS model (see the module docstring); water ignores it. Returns a float
    for scalar inputs, else an array. A temperature outside the model's
    range is an error unless ``extrapolate_temperature`` (then a warning).
    """
    name = canonical_medium(medium)
    if temperature_c is None:
        raise InputError(f"the viscosity of {medium!r} depends on temperature: give "
                         "temperature_c (°C), e.g. the 'setup:temperature' metadata or "
                         "the per-event 'temp' feature")
    kw = {"extrapolate_temperature": extrapolate_temperature}
    if name == "water":
        eta = viscosity_water_kestin_1978_mpa_s(temperature_c, **kw)
    elif model == "buyukurganci-2022":
        eta = viscosity_mc_pbs_buyukurganci_2022_mpa_s(name, channel_width_um, flow_rate_ul_s,
                                                       temperature_c, **kw)
    elif model == "herold-2017":
        eta = viscosity_mc_pbs_herold_2017_mpa_s(name, channel_width_um, flow_rate_ul_s,
                                                 temperature_c, **kw)
    else:
        raise InputError(f"unknown viscosity model {model!r}; known: {VISCOSITY_MODELS}")
    eta = np.asarray(eta, dtype=float)
    return float(eta) if eta.ndim == 0 else eta
