"""Which Young's-modulus look-up table the closed loop and the passage analyses use.

"default": dclab's HE-2D-FEM-22 when dclab is installed, else a table bundled
with the package; "ours": this project's own table (made by ``rtdc-analysis
lut`` from the stationary simulator); or an identifier, a path, a table.
"""
from __future__ import annotations

__all__ = ["default_lut", "our_lut", "resolve_loop_lut"]


def default_lut():
    """(LookupTable or None, note): dclab's HE-2D-FEM-22 when dclab is installed,
    else a table bundled with the package (``rtdc_analysis/data/lut_*.txt`` or
    ``rtdc_analysis/configs/lut_*.txt``, made by this project's simulator);
    None (with the reason) if neither."""
    import pathlib

    from rtdc_analysis.io.lut import read_lut

    try:
        return read_lut("HE-2D-FEM-22"), "HE-2D-FEM-22 (dclab)"
    except FileNotFoundError:
        pass
    here = pathlib.Path(__file__).parent
    bundled = sorted(here.glob("data/lut_*.txt")) + sorted(here.glob("configs/lut_*.txt"))
    if bundled:
        lut = read_lut(bundled[0])
        return lut, f"{lut.identifier} (bundled, made by this project's simulator)"
    return None, ("no look-up table: dclab is not installed and no table is bundled, so the "
                  "Young's modulus (and the viscosity) are not computed")


def our_lut():
    """This project's own Young's-modulus table (``rtdc_analysis/data/lut_*.txt``,
    made by ``rtdc-analysis lut`` from the stationary simulator); FileNotFoundError if
    the package ships none."""
    import pathlib

    from rtdc_analysis.io.lut import read_lut

    here = pathlib.Path(__file__).parent
    bundled = sorted(here.glob("data/lut_*.txt")) + sorted(here.glob("configs/lut_*.txt"))
    if not bundled:
        raise FileNotFoundError("this installation bundles no look-up table "
                                "(rtdc_analysis/data/lut_*.txt)")
    return read_lut(bundled[0])


def _resolve_loop_lut(lut):
    """(LookupTable or None, note) for the ``lut`` argument of the loop functions:
    "default" (:func:`default_lut`), "ours" (:func:`our_lut`), None/"none" (no
    modulus), an identifier, a path or a table."""
    if lut is None or (isinstance(lut, str) and lut.lower() in ("none", "")):
        return None, "no look-up table given: E_a and the viscosities are not computed"
    if isinstance(lut, str) and lut == "default":
        return default_lut()
    if isinstance(lut, str) and lut == "ours":
        t = our_lut()
        return t, f"{t.identifier} (bundled, made by this project's simulator)"
    from rtdc_analysis.io.lut import resolve_lut

    t = resolve_lut(lut)
    return t, t.identifier


resolve_loop_lut = _resolve_loop_lut
