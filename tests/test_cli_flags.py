"""One spelling of every flag across the commands, units in the names, --overwrite/--quiet on writers."""
from __future__ import annotations

import argparse
import re

import pytest

from rtdc_analysis.cli import build_parser, main


def _commands():
    """(name, parser) of every command and sub-command (``flow developed`` …)."""
    out = []

    def walk(prefix, parser):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            out.append((prefix, parser))
        for action in subs:
            for name, sub in action.choices.items():
                walk(f"{prefix} {name}".strip(), sub)

    walk("", build_parser())
    return out


def _visible_flags(parser):
    return {flag: action for action in parser._actions if action.help != argparse.SUPPRESS
            for flag in action.option_strings if flag.startswith("--")}


COMMANDS = _commands()

#: quantities with a unit: every visible flag that names one ends in that unit
UNIT_PATTERNS = [
    (r"pixel-size", r"-um$"), (r"(width|height|length|radius)(-range)?(?!-)", r"-um"),
    (r"flow(-rate)?$|flow-rate|sample-flow|sheath-flow", r"-ul-s$"),
    (r"emodulus(-range)?$|emodulus-", r"-pa$"), (r"bulk-modulus", r"-pa$"),
    (r"frame-rate", r"-hz$"), (r"temperature-c|^--temperature", r"-c$"),
]


def test_every_command_is_walked():
    names = {name for name, _ in COMMANDS}
    assert {"measure", "emodulus", "fit", "segment", "track", "simulate stationary",
            "simulate inflow", "simulate outflow", "lut",
            "flow developed", "flow chip", "sweep", "charts", "demo"} <= names


@pytest.mark.parametrize("name, parser", COMMANDS, ids=[n for n, _ in COMMANDS])
def test_units_in_the_flag_names(name, parser):
    for flag in _visible_flags(parser):
        assert flag not in ("--viscosity", "--pixel-size", "--processes", "--no-progress",
                            "--viscosity-mpa-s", "--m", "--n", "--fast"), (name, flag)
        if "viscosity" in flag:
            assert flag in ("--buffer-viscosity-mpa-s", "--cell-viscosity-pa-s",
                            "--viscosity-model"), (name, flag)
        for quantity, unit in UNIT_PATTERNS:
            if re.search(quantity, flag):
                assert re.search(unit, flag), f"{name}: {flag} lacks its unit ({unit})"


@pytest.mark.parametrize("name, parser", COMMANDS, ids=[n for n, _ in COMMANDS])
def test_writers_have_overwrite_and_quiet(name, parser):
    flags = _visible_flags(parser)
    if "--output" in flags or name in ("lut", "sweep") or name.startswith("simulate"):
        assert "--overwrite" in flags or name == "sweep", name  # a sweep resumes its folder
        assert "--quiet" in flags, name
    assert "--processes" not in flags
    if any(w in flags for w in ("--workers",)):
        assert flags["--workers"].type is int


@pytest.mark.parametrize("argv, new", [
    (["simulate", "stationary", "--radius", "5", "--emodulus", "1e9", "--viscosity", "-1",
      "-o", "{tmp}/x.h5"], "--cell-viscosity-pa-s"),
    (["lut", "--radius", "5", "--emodulus", "1000", "--viscosity", "-6", "-o", "{tmp}/l.txt"],
     "--buffer-viscosity-mpa-s"),
    (["flow", "developed", "--flow-rate", "-1"], "--flow-rate-ul-s"),
    (["measure", "--example", "--pixel-size", "-1", "-o", "{tmp}/m.csv"], "--pixel-size-um"),
])
def test_old_spellings_warn_and_reach_the_new_flag(tmp_path, capsys, argv, new):
    """The old flag is accepted, says it is deprecated, and its value is checked as the new one."""
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "deprecated" in err
    assert f"use {new}" in err
    # the value check names the new flag
    assert err.strip().splitlines()[-1].count(new) >= 1
    assert not any(tmp_path.iterdir())


def test_removed_fit_fast_is_hidden():
    parser = dict(COMMANDS)["fit"]
    assert "--fast" not in _visible_flags(parser)
    assert "--fast" not in parser.format_help()


def test_simulate_stationary_help_shows_only_its_options():
    parsers = dict(COMMANDS)
    stationary = set(_visible_flags(parsers["simulate stationary"]))
    inflow = set(_visible_flags(parsers["simulate inflow"]))
    outflow = set(_visible_flags(parsers["simulate outflow"]))
    assert not stationary & {"--x-start-um", "--x-end-um", "--time-tol", "--outflow-start",
                             "--cell-viscosity-pa-s"}
    assert "--geometry" in stationary and "--geometry" in inflow  # passages run in 3D too
    assert {"--cell-viscosity-pa-s", "--x-end-um", "--time-tol"} <= inflow
    assert "--outflow-start" in outflow and "--outflow-start" not in inflow
