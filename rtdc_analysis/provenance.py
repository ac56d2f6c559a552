"""What made a result: the command line, the package versions, the settings (JSON sidecars)."""
from __future__ import annotations

import json
import pathlib
import platform
import shlex
import sys

#: distributions whose versions a report lists (those installed)
PACKAGES = ("rtdc-analysis", "numpy", "scipy", "pandas", "matplotlib", "scikit-image",
            "opencv-python-headless", "h5py", "hdf5plugin", "lmfit", "scikit-fem", "numba",
            "dclab", "dcnum")


def package_versions() -> dict:
    """{distribution: version} of :data:`PACKAGES` that are installed, and Python."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def command_line(argv=None) -> str:
    """The command as typed: 'rtdc-analysis fit tracks.csv -o r.csv …'."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return shlex.join(["rtdc-analysis", *argv])


def settings_path(table_path) -> pathlib.Path:
    """The sidecar of a results table: ``results.csv`` → ``results_settings.json``."""
    p = pathlib.Path(table_path)
    return p.with_name(p.stem + "_settings.json")


def settings_json(settings: dict) -> str:
    def default(v):
        try:
            return float(v)
        except (TypeError, ValueError):
            return str(v)

    return json.dumps(settings, indent=2, ensure_ascii=False, default=default) + "\n"


def read_settings(table_path) -> dict:
    """The sidecar of ``table_path`` ({} when there is none)."""
    p = settings_path(table_path)
    if not p.exists():
        return {}
    return json.loads(p.read_text(encoding="utf-8"))
