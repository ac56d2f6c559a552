"""The ``rtdc-analysis`` command line: thin wrappers over the library.

Each sub-command lives in its own module ``rtdc_analysis/cli/<name>.py`` that
defines ``HELP`` (one line), ``DESCRIPTION`` (the text of ``--help``),
``add_arguments(parser)`` and ``run(args) -> int``. Heavy imports belong inside
``run`` so that ``rtdc-analysis --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from rtdc_analysis.errors import InputError

#: sub-command name -> module under rtdc_analysis.cli (order = order in --help)
SUBCOMMANDS = {
    "measure": "measure",
    "emodulus": "emodulus",
    "fit": "fit",
    "segment": "segment",
    "track": "track",
    "sweep": "sweep",
    "demo": "demo",
    "charts": "charts",
    "plot": "plot",
    "report": "report",
    "flow": "flow",
    "simulate": "simulate",
    "lut": "lut",
}

_DESCRIPTION = """\
rtdc-analysis: turn deformability-cytometry recordings and simulations into cell mechanics
(shape features, Young's modulus, viscosity) and simulate cells in the channel.

Run 'rtdc-analysis <command> --help' for what a command needs and writes.
"""


class CLIError(InputError):
    """A user-facing error raised by a command: printed as one line, exit code 2."""


#: OS errors about a path the user gave: one line too (file, reason)
_PATH_ERRORS = (FileNotFoundError, FileExistsError, PermissionError, IsADirectoryError,
                NotADirectoryError)


def require_numbers(args, *, positive=(), non_negative=()) -> None:
    """Refuse a numeric flag that is not a finite number > 0 (or ≥ 0) before any work.

    Names are argparse destinations (``flow_rate`` for ``--flow-rate``), or
    ``(dest, name)`` pairs to also name the library parameter; None values
    (options not given) pass. Lists (``nargs``) are checked element-wise.
    """
    import math

    for bound, names in ((0.0, positive), (None, non_negative)):
        for item in names:
            dest, label = item if isinstance(item, tuple) else (item, None)
            values = getattr(args, dest, None)
            for value in values if isinstance(values, (list, tuple)) else [values]:
                if value is None:
                    continue
                ok = math.isfinite(value) and (value > 0 if bound is not None else value >= 0)
                if not ok:
                    flag = "--" + dest.replace("_", "-")
                    what = "positive" if bound is not None else "non-negative"
                    raise CLIError(f"{flag}{f' ({label})' if label else ''} must be a {what}, "
                                   f"finite number, got {value!r}")


def warn_nothing_written(command: str, reason: str) -> int:
    """Say on stderr why a command that was asked for events wrote nothing; returns exit code 1."""
    print(f"rtdc-analysis {command}: warning: {reason}; nothing written", file=sys.stderr)
    return 1


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    if isinstance(exc, OSError) and not isinstance(exc, InputError) and exc.filename:
        text = f"{exc.filename}: {exc.strerror or text}"
    return "; ".join(line.strip() for line in text.splitlines() if line.strip())


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rtdc-analysis",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from rtdc_analysis import __version__

    parser.add_argument("--version", action="version", version=f"rtdc-analysis {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    for name, modname in SUBCOMMANDS.items():
        mod = importlib.import_module(f"rtdc_analysis.cli.{modname}")
        p = sub.add_parser(
            name,
            help=mod.HELP,
            description=getattr(mod, "DESCRIPTION", mod.HELP),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args._argv = list(sys.argv[1:] if argv is None else argv)  # the command, for provenance
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (InputError, *_PATH_ERRORS) as exc:
        # user errors name what to fix: one line, no traceback; anything else is a
        # bug and keeps its traceback
        print(f"rtdc-analysis {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
