"""A self-contained HTML report (``rtdc-analysis report``): one file, no network.

Figures are embedded as base64 PNG, the style is inline, there is no script
and nothing is loaded from elsewhere, so the page shows everything offline.
A report is built from :class:`Section` s; :func:`report_of` makes them for an
analysed recording (fit results), a demo report folder, a sweep (its store) or
a simulation result.
"""
from __future__ import annotations

import base64
import html
import io
import pathlib
from dataclasses import dataclass, field

import pandas as pd

__all__ = ["Section", "render", "report_of", "figure_png"]

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2em auto;
max-width:1200px;padding:0 1em;color:#222;background:#fff;line-height:1.45}
h1{font-size:1.6em;border-bottom:2px solid #0072B2;padding-bottom:.2em}
h2{font-size:1.25em;margin-top:1.8em;color:#0072B2}
table{border-collapse:collapse;font-size:.85em;margin:.6em 0}
th,td{border:1px solid #ccc;padding:.2em .5em;text-align:right}
th{background:#f2f2f2}td.k,th.k{text-align:left}
figure{margin:1em 0}img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{font-size:.85em;color:#444}pre{background:#f7f7f7;padding:.6em;overflow-x:auto;
font-size:.8em}.note{color:#555;font-size:.85em}
"""


@dataclass
class Section:
    """One section: a heading, then paragraphs, key–value pairs, figures, tables, text."""

    title: str
    paragraphs: list = field(default_factory=list)
    items: dict = field(default_factory=dict)
    figures: list = field(default_factory=list)      # (png bytes, caption)
    tables: list = field(default_factory=list)       # (DataFrame, caption)
    preformatted: list = field(default_factory=list)  # text shown as is


def figure_png(fig, dpi: int = 110) -> bytes:
    """A matplotlib figure as PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def _table_html(df: pd.DataFrame, max_rows: int = 60) -> str:
    note = ""
    if len(df) > max_rows:
        note = f'<p class="note">{max_rows} of {len(df)} rows shown</p>'
        df = df.head(max_rows)
    return df.to_html(index=False, na_rep="—", float_format=lambda v: f"{v:.4g}",
                      border=0) + note


def render(title: str, sections: list) -> str:
    """The HTML page of ``sections``."""
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           '<meta name="viewport" content="width=device-width, initial-scale=1">',
           f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
           f"<h1>{html.escape(title)}</h1>"]
    for s in sections:
        out.append(f"<section><h2>{html.escape(s.title)}</h2>")
        out += [f"<p>{html.escape(p)}</p>" for p in s.paragraphs]
        if s.items:
            out.append("<table>")
            out += [f'<tr><th class="k">{html.escape(str(k))}</th>'
                    f'<td class="k">{html.escape(str(v))}</td></tr>' for k, v in s.items.items()]
            out.append("</table>")
        for png, caption in s.figures:
            data = base64.b64encode(png).decode("ascii")
            out.append(f'<figure><img alt="{html.escape(caption)}" '
                       f'src="data:image/png;base64,{data}">'
                       f"<figcaption>{html.escape(caption)}</figcaption></figure>")
        for df, caption in s.tables:
            out.append(f"<p><b>{html.escape(caption)}</b></p>{_table_html(df)}")
        out += [f"<pre>{html.escape(t)}</pre>" for t in s.preformatted]
        out.append("</section>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------
# sections of each kind of input
# ----------------------------------------------------------------------------
def _provenance_section(command: str, made_by: str = "", versions: dict | None = None):
    from rtdc_analysis import provenance

    s = Section("How this was made")
    items = {}
    if made_by:
        items["the result was made by"] = made_by
    items["this report was made by"] = command
    s.items = items
    for v, caption in ((versions, "package versions of the run that made the result"),
                       (provenance.package_versions(), "package versions of this report")):
        if v:
            s.tables.append((pd.DataFrame({"package": list(v), "version": list(v.values())}),
                             caption))
    return s


def _recording_sections(path, events=None, inlet_x_um=None):
    from rtdc_analysis.cli.plot import load_recording, recording_figures

    events, results, settings = load_recording(path, events=events, inlet_x_um=inlet_x_um)
    ok = results["identified"].astype(bool) if "identified" in results else None
    meta = Section("Recording and settings")
    meta.items = {"results table": str(path), "tracked sightings": settings["tracks"],
                  "tracks": len(results), "sightings": len(events),
                  "τ identified": "—" if ok is None else f"{int(ok.sum())} of {len(results)}"}
    for key, label in (("inlet_x_um", "channel inlet in the image [µm]"),
                       ("measure", "strain measure fitted"), ("window_um", "fit window [µm]"),
                       ("stationary_um", "stationary region [µm]"),
                       ("channel_width_um", "channel width [µm]"),
                       ("flow_rate_ul_s", "flow rate [µl/s]"),
                       ("pixel_size_um", "pixel size [µm]")):
        if key in settings:
            meta.items[label] = settings[key]
    model = Section("Look-up table and viscosity model")
    model.items = {
        "look-up table (Young's modulus)": settings.get("lut", "not recorded"),
        "medium": settings.get("medium") or "—",
        "medium viscosity [mPa s]": settings.get("viscosity_mpa_s") or "from the model",
        "viscosity model": settings.get("viscosity_model", "not recorded"),
        "temperature [°C]": settings.get("temperature_c", "not recorded")}
    figs = Section("Figures")
    captions = {"area_deform.png": "sightings in the stationary region in the area–deformation "
                "plane with the lines of equal Young's modulus",
                "curves.png": "shape along the channel per track with its Kelvin–Voigt fit",
                "distributions.png": "Young's modulus and viscosity per track"}
    figs.figures = [(figure_png(fig), captions[name])
                    for name, fig in recording_figures(events, results, settings)]
    cols = [c for c in ("track_id", "n_points", "tau_s", "identified", "emodulus_pa",
                        "radius_um", "eta_a_pa_s", "eta_corr_pa_s", "flags") if c in results]
    tables = Section("Per track")
    tables.tables.append((results[cols], "results of the fit (τ [s], E_a [Pa], η [Pa s])"))
    made_by = settings.get("command", "not recorded (no settings file beside the table)")
    return "Analysed recording", [meta, model, figs, tables], made_by, settings.get("versions")


def _demo_sections(folder: pathlib.Path):
    summary = (folder / "summary.txt").read_text(encoding="utf-8")
    lut = next((ln.split(":", 1)[1].strip() for ln in summary.splitlines()
                if ln.strip().startswith("look-up table:")), "not recorded")
    meta = Section("What was run")
    meta.paragraphs = ["A synthetic dRT-DC recording of cells of known size, stiffness and "
                       "viscosity, analysed end to end; the summary compares every "
                       "extracted quantity with the truth."]
    meta.preformatted = [summary]
    model = Section("Look-up table and viscosity model")
    model.items = {"look-up table (Young's modulus)": lut,
                   "medium viscosity": "the seed's buffer at the synthetic recording's "
                   "settings (known, not from a temperature model)"}
    figs = Section("Figures")
    for png in sorted(folder.glob("*.png")):
        figs.figures.append((png.read_bytes(), png.name))
    tables = Section("Per cell")
    cells = pd.read_csv(folder / "cells.csv")
    tables.tables.append((cells, "cells.csv: found and true values per cell"))
    return "Demo run", [meta, model, figs, tables], "rtdc-analysis demo (its settings: the summary above)", None


def _sweep_sections(store: pathlib.Path):
    import tempfile

    from rtdc_analysis.report import make_charts

    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "charts"
        make_charts([store], out)
        index = (out / "index.md").read_text(encoding="utf-8")
        figs = Section("Charts")
        figs.figures = [(p.read_bytes(), p.name) for p in sorted(out.glob("*.png"))]
        tables = Section("Tables behind the charts")
        for p in sorted(out.glob("*.csv"))[:12]:
            tables.tables.append((pd.read_csv(p), p.name))
    meta = Section("Sweep")
    meta.items = {"store": str(store)}
    meta.preformatted = [index]
    model = Section("Look-up table and viscosity model")
    model.paragraphs = ["Closed-loop runs use this project's look-up table "
                        "(lut_RA-HE-2D-FEM) or dclab's, as each run's parameters say (see the "
                        "tables); simulations take the buffer's power-law viscosity (seed: "
                        "m = 0.4057 Pa sⁿ, n = 0.6039)."]
    return ("Sweep", [meta, model, figs, tables],
            "rtdc-analysis sweep (the charts and their commands: the index above)", None)


def _simulation_sections(path: pathlib.Path):
    from rtdc_analysis import resultplots
    from rtdc_analysis.sim.result import SimulationResult

    res = SimulationResult.load(path)
    meta = Section("Simulation")
    meta.items = {"file": str(path), "scene": res.scene, "complete": res.complete,
                  **{k: v for k, v in res.parameters.items()
                     if isinstance(v, (int, float, str, bool))}}
    model = Section("Look-up table and viscosity model")
    model.items = {"look-up table": "none (a simulation has its modulus as input)",
                   "buffer viscosity": "power law, m = "
                   f"{res.parameters.get('consistency_pa_sn', '0.4057 (seed)')} Pa sⁿ, n = "
                   f"{res.parameters.get('flow_index', '0.6039 (seed)')}"}
    figs = Section("Figures")
    figs.figures = [(figure_png(resultplots.simulation_figure(res)),
                     "shape measures, contours and surface stresses of the run")]
    tables = Section("Measures")
    tables.tables.append((res.measures, "one row per stored state"))
    return f"Simulation result: {path.name}", [meta, model, figs, tables], \
        "rtdc-analysis simulate (parameters above)", None


def report_of(path, *, events=None, inlet_x_um=None, command: str = "") -> tuple[str, list]:
    """(title, sections) of the input at ``path``: a fit results table (with its settings
    sidecar, or ``events`` and ``inlet_x_um``), a demo report folder, a sweep folder or its
    store.h5, or a simulation result."""
    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.cli.plot import is_simulation

    p = pathlib.Path(path)
    if p.is_dir() and (p / "summary.txt").exists() and (p / "cells.csv").exists():
        title, sections, made_by, versions = _demo_sections(p)
    elif p.is_dir() and (p / "store.h5").exists():
        title, sections, made_by, versions = _sweep_sections(p / "store.h5")
    elif p.name == "store.h5":
        title, sections, made_by, versions = _sweep_sections(p)
    elif is_simulation(p):
        title, sections, made_by, versions = _simulation_sections(p)
    elif p.is_file():
        title, sections, made_by, versions = _recording_sections(p, events, inlet_x_um)
    else:
        raise CLIError(f"{p}: not a results table, demo folder, sweep or simulation result")
    return title, sections + [_provenance_section(command, made_by, versions)]
