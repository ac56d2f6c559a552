"""Small example data sets made by this package's own code (never copied).

:func:`example_path` returns a bundled file; :func:`make_example_events`
regenerates it deterministically (``python -m rtdc_analysis.examples``).
"""
from __future__ import annotations

import pathlib

import numpy as np

__all__ = ["example_path", "make_example_events", "EXAMPLE_EVENTS"]

DATA = pathlib.Path(__file__).parent / "data"
EXAMPLE_EVENTS = "example_events.rtdc"


def example_path(name: str = EXAMPLE_EVENTS) -> pathlib.Path:
    """Path of a bundled example file."""
    path = DATA / name
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: bundled example missing; regenerate with 'python -m rtdc_analysis.examples'")
    return path


def _cell_mask(shape_hw, cx, cy, r_px, elong, bullet, rng):
    """Mask of a bullet-like cell: r(φ) = r(1 + e·cos2φ + b·cos φ... ) in px."""
    h, w = shape_hw
    yy, xx = np.mgrid[:h, :w]
    dx, dy = xx - cx, yy - cy
    phi = np.arctan2(dy, dx)
    r = r_px * (1 + elong * np.cos(2 * phi) - bullet * np.cos(3 * phi)
                + 0.01 * rng.standard_normal() * np.cos(4 * phi))
    return np.hypot(dx, dy) < r


def make_example_events(path=None, n_events: int = 30, seed: int = 7):
    """Write an .rtdc file of ``n_events`` cell images, masks and features.

    Cells of radius 4–8 µm at 0.34 µm/px in an 80 × 250 px channel view with
    the stationary bullet shapes of RT-DC (even elongation plus an odd
    front–back asymmetry), a dark cell body with a bright rim on a textured
    background, and shot noise. Features are measured from the masks by
    :func:`rtdc_analysis.contour.measure_masks`.
    """
    from rtdc_analysis import contour, io

    rng = np.random.default_rng(seed)
    h, w, px = 80, 250, 0.34
    frame_rate = 2000.0
    bg = 100 + 6 * np.sin(np.arange(w) / 9.0)[None, :] + np.zeros((h, 1))
    bg[:6] = bg[-6:] = 70  # channel walls
    masks = np.zeros((n_events, h, w), bool)
    images = np.zeros((n_events, h, w), np.uint8)
    from scipy import ndimage

    for i in range(n_events):
        r_um = rng.uniform(4, 8)
        elong = rng.uniform(0.0, 0.12) * (r_um / 8) ** 2
        m = _cell_mask((h, w), rng.uniform(70, 180), rng.uniform(36, 44), r_um / px, elong,
                       0.3 * elong, rng)
        edge = m & ~ndimage.binary_erosion(m, iterations=2)
        halo = ndimage.binary_dilation(m, iterations=2) & ~m
        img = bg.copy()
        img[m] -= 18
        img[edge] -= 15
        img[halo] += 12
        img = ndimage.gaussian_filter(img, 0.7)
        img = rng.poisson(np.clip(img, 0, None)).astype(float)
        images[i] = np.clip(img, 0, 255).astype(np.uint8)
        masks[i] = m
    df = contour.measure_masks(masks, px, columns="all")
    df["frame"] = np.arange(n_events) * 7 + 1
    df["time"] = df["frame"] / frame_rate
    df = df.drop(columns=["error"])
    meta = io.make_meta(pixel_size_um=px, frame_rate_hz=frame_rate, channel_width_um=20,
                        flow_rate_ul_s=0.04, medium="CellCarrierB", roi_shape=(h, w),
                        sample="rtdc-analysis example cells", temperature_c=23.0)
    path = pathlib.Path(path) if path is not None else DATA / EXAMPLE_EVENTS
    io.write_rtdc(path, df, meta, images=images, masks=masks, overwrite=True,
                  logs={"rtdc-analysis-example": [
                      f"synthetic cells made by rtdc_analysis.examples (seed {seed})"]})
    return path


if __name__ == "__main__":  # pragma: no cover
    print(make_example_events())
