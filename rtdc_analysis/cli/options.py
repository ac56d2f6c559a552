"""Flags shared by several commands: one spelling, the unit in the name.

``add_conditions`` adds the measurement conditions of the Young's-modulus
look-up (``--channel-width-um``, ``--flow-rate-ul-s``, ``--medium``,
``--temperature-c``, ``--buffer-viscosity-mpa-s``, ``--pixel-size-um``,
``--lut``, ``--viscosity-model``, ``--extrapolate-temperature``);
``add_output`` adds ``--overwrite`` and ``--quiet``. The buffer viscosity is in
mPa s (``--buffer-viscosity-mpa-s``), a cell's viscosity in Pa s
(``--cell-viscosity-pa-s``).
"""
from __future__ import annotations

import argparse
import sys

#: viscosity models of the MC-PBS buffers (rtdc_analysis.medium.VISCOSITY_MODELS)
VISCOSITY_MODELS = ("buyukurganci-2022", "herold-2017")

#: look-up tables named on the command line (or a lut_<ID>.txt path)
LUT_HELP = ("look-up table: ours (this package's simulated RA-HE-2D-FEM), HE-2D-FEM-22, "
            "HE-3D-FEM-22, LE-2D-FEM-19 (dclab's, need dclab installed) or the path of a "
            "lut_<ID>.txt file")


class DeprecatedAlias(argparse.Action):
    """An old spelling of a flag: stores into the new one and says so on stderr."""

    def __init__(self, option_strings, dest, new_flag: str = "", **kw):
        self.new_flag = new_flag
        kw.setdefault("help", argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"rtdc-analysis: warning: {option_string} is deprecated, use {self.new_flag}",
              file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_alias(parser, old: str, new: str, dest: str, **kw) -> None:
    """Accept ``old`` as a hidden, deprecated spelling of ``new`` (same ``dest``)."""
    parser.add_argument(old, dest=dest, action=DeprecatedAlias, new_flag=new, **kw)


def add_output(parser, *, quiet_help: str = "print nothing but warnings and errors") -> None:
    """``--overwrite`` and ``--quiet``, on every command that writes."""
    parser.add_argument("--overwrite", action="store_true",
                        help="replace existing output files (never the input)")
    parser.add_argument("--quiet", action="store_true", help=quiet_help)


def add_conditions(group, *, lut_default: str = "auto", pixel_help: str | None = None) -> None:
    """The measurement conditions and the look-up choices (overrides of the file's metadata)."""
    group.add_argument("--lut", default=lut_default, metavar="LUT",
                       help=LUT_HELP + (" (default: HE-2D-FEM-22 when dclab is installed, "
                                        "else ours)" if lut_default == "auto"
                                        else f" (default: {lut_default})"))
    group.add_argument("--viscosity-model", default="buyukurganci-2022",
                       choices=VISCOSITY_MODELS,
                       help="buffer viscosity model (default: buyukurganci-2022; files "
                       "written before 2022 store moduli made with herold-2017)")
    group.add_argument("--channel-width-um", type=float, metavar="UM",
                       help="channel width [µm] (default: metadata 'setup:channel width')")
    group.add_argument("--flow-rate-ul-s", type=float, metavar="UL_S",
                       help="total flow rate [µl/s] (default: metadata 'setup:flow rate')")
    group.add_argument("--medium", help="buffer name, e.g. CellCarrier, CellCarrierB, "
                       "'0.83%% MC-PBS', water (default: metadata 'setup:medium')")
    group.add_argument("--temperature-c", type=float, metavar="C",
                       help="buffer temperature [°C] (default: the per-event 'temp' feature, "
                       "else metadata 'setup:temperature')")
    group.add_argument("--buffer-viscosity-mpa-s", type=float, metavar="MPA_S",
                       help="buffer viscosity [mPa s] at the measurement, instead of "
                       "--medium (for a buffer without a model)")
    add_alias(group, "--viscosity-mpa-s", "--buffer-viscosity-mpa-s",
              "buffer_viscosity_mpa_s", type=float)
    group.add_argument("--extrapolate-temperature", action="store_true",
                       help="use the viscosity model outside its temperature range (by "
                       "default such a temperature is an error)")
    group.add_argument("--pixel-size-um", type=float, metavar="UM",
                       help=pixel_help or "camera pixel size [µm] for the pixelation "
                       "correction of the deformation (default: metadata 'imaging:pixel "
                       "size'); 0 disables it (simulated contours)")


def conditions_kwargs(args) -> dict:
    """The keyword arguments of :func:`rtdc_analysis.conditions.resolve_conditions`."""
    return dict(channel_width_um=args.channel_width_um, flow_rate_ul_s=args.flow_rate_ul_s,
                medium=args.medium, temperature_c=args.temperature_c,
                viscosity_mpa_s=args.buffer_viscosity_mpa_s, pixel_size_um=args.pixel_size_um)


def add_aliases(parser, renamed: dict) -> None:
    """Old spellings ``{old: new}`` of flags already on ``parser``, hidden and deprecated."""
    for old, new in renamed.items():
        action = parser._option_string_actions[new]  # noqa: SLF001 - argparse's own table
        kw = {"type": action.type} if action.type is not None else {}
        if action.nargs is not None:
            kw["nargs"] = action.nargs
        if action.nargs == 0:  # a switch (store_true)
            parser.add_argument(old, dest=action.dest, action=_DeprecatedSwitch, new_flag=new)
        else:
            add_alias(parser, old, new, action.dest, **kw)


class _DeprecatedSwitch(argparse.Action):
    def __init__(self, option_strings, dest, new_flag: str = "", **kw):
        self.new_flag = new_flag
        super().__init__(option_strings, dest, nargs=0, help=argparse.SUPPRESS)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"rtdc-analysis: warning: {option_string} is deprecated, use {self.new_flag}",
              file=sys.stderr)
        setattr(namespace, self.dest, True)
