"""Our features and look-up table inside dclab and DCscope.

Two things for users of dclab (and DCscope, which uses dclab):

- **Plug-in features** — this file is a dclab plug-in feature file
  (dclab's ``PlugInFeature`` mechanism): ::

      import dclab
      from rtdc_analysis import dclab_plugin
      dclab.load_plugin_feature(dclab_plugin.plugin_path())
      ds = dclab.new_dataset("cells.rtdc")
      ds["deform_even"], ds["deform_odd"], ds["volume_rot"]

  (in DCscope: Preferences → Plugins → add :func:`plugin_path`). The
  features dclab lacks — :data:`FEATURES` — are computed from the event masks
  with :func:`rtdc_analysis.contour.measure_masks`, exactly as
  ``rtdc-analysis measure`` computes them.
- **Our look-up table** — :func:`register_luts` registers the bundled
  ``RA-HE-2D-FEM`` (this package's simulated table, with its metadata) with
  dclab's ``register_lut``, so ``ds.config["calculation"]["emodulus lut"] =
  "RA-HE-2D-FEM"`` gives in dclab the moduli that ``rtdc-analysis emodulus
  --lut ours`` gives.

Importing this module imports neither dclab nor the contour kernels; dclab
imports it when it loads the plug-in.
"""
from __future__ import annotations

import pathlib

__all__ = ["FEATURES", "info", "plugin_path", "register_luts", "compute_features"]

#: feature -> label: the measures of rtdc_analysis that dclab does not define
FEATURES = {
    "deform_even": "Deformation of the fore-aft symmetric Fourier part (D_even)",
    "deform_odd": "Deformation of the fore-aft asymmetric Fourier part (D_odd)",
    "volume_rot": "Volume of the contour rotated about its own axis [µm³]",
    "perimeter_um_raw": "Perimeter of the raw contour [µm]",
    "pos_x_raw": "Centroid x of the raw contour [µm]",
    "pos_y_raw": "Centroid y of the raw contour [µm]",
}


def compute_features(rtdc_ds) -> dict:
    """The :data:`FEATURES` of every event of a dclab dataset, from its masks."""
    import numpy as np

    from rtdc_analysis import contour

    px = float(rtdc_ds.config["imaging"]["pixel size"])
    masks = rtdc_ds["mask"]
    n = len(masks)
    out = {name: np.full(n, np.nan) for name in FEATURES}
    chunk = 5000
    for lo in range(0, n, chunk):
        block = np.asarray(masks[lo:lo + chunk]) > 0
        table = contour.measure_masks(block, px, columns="all")
        for name in FEATURES:
            out[name][lo:lo + len(block)] = table[name].to_numpy(dtype=float)
    return out


def _version() -> str:
    from rtdc_analysis import __version__

    return __version__


#: dclab's plug-in recipe (read by ``dclab.load_plugin_feature``)
info = {
    "method": compute_features,
    "description": "rtdc-analysis shape features dclab lacks (D_even, D_odd, rotational "
                   "volume, raw perimeter and centroid)",
    "long description": "Computed from the event masks by rtdc_analysis.contour."
                        "measure_masks (pixel-centre contour, Fourier shape analysis of "
                        "Wittwer et al.), the same values as 'rtdc-analysis measure'.",
    "feature names": list(FEATURES),
    "feature labels": list(FEATURES.values()),
    "features required": ["mask"],
    "config required": [["imaging", ["pixel size"]]],
    "scalar feature": [True] * len(FEATURES),
    "version": _version(),
}


def plugin_path() -> pathlib.Path:
    """This file: the path to give to ``dclab.load_plugin_feature`` or DCscope."""
    return pathlib.Path(__file__).resolve()


def register_luts() -> list[str]:
    """Register this package's look-up tables with dclab; returns their identifiers.

    Safe to call twice (a table already registered is left as it is).
    """
    from dclab.features.emodulus import load

    from rtdc_analysis.io.lut import BUNDLED_LUTS

    done = []
    for identifier, path in BUNDLED_LUTS.items():
        if identifier not in load.EXTERNAL_LUTS:
            load.register_lut(path, identifier=identifier)
        done.append(identifier)
    return done
