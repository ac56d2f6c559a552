"""Synthetic RT-DC camera frames from cell contours, with the ground truth kept beside them.

Real RT-DC images (see the recordings in ``../shared/data``) show a channel of
about 147 grey levels between two dark walls with a bright band inside each
wall; a cell is a darker region (−30 to −40 grey levels against the
background) with a darker rim just inside its edge and a bright halo of
+10…+16 grey levels decaying over a few pixels outside it; shot noise is
about 2.3 grey levels. The renderer reproduces that look:

1. **background** (:func:`render_background`): walls of a channel of
   ``channel_width_um`` as dark lines with a bright band inside, a slight
   vignetting along the channel and a few static dust specks (removed by any
   median background, as in real data);
2. **cells** (:func:`render_cell`): the grey-level offset as a function of the
   signed distance *d* to the true contour (negative inside): interior
   contrast and a dark rim inside, an exponential bright halo outside,
   averaged over each pixel's area (3 × 3 sub-samples), smeared along the
   flow by the flash duration × velocity (motion blur) and blurred by a
   Gaussian point-spread function; the offsets are chosen so that the
   background-corrected image crosses dcnum's threshold (−6) at the true
   edge, i.e. a pixel belongs to the mask when its centre lies inside the
   contour;
3. **noise**: shot noise (variance ∝ grey level, ``electrons_per_level``),
   read noise, an optional per-frame flicker of the illumination.

Geometry and units: contours are given in µm in image coordinates — x along
the channel (flow direction, image columns), y across (image rows), the
centre of pixel (row r, column c) at (x, y) = (c, r) × ``pixel_size_um`` —
exactly the convention of dclab's ``pos_x``/``pos_y``.

:func:`flow_scene` makes whole recordings: cells arriving at random, flowing
at their own velocities (so faster cells overtake slower ones at another y),
relaxing their deformation along the channel, sometimes not rendered (missed
detections); :class:`SyntheticStack` holds frames, the noise-free
background, the true contours and the truth table (track id, position,
area, deformation …). :func:`demo_stack` renders the small deterministic
example used in the README.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

__all__ = [
    "Optics",
    "Channel",
    "SyntheticStack",
    "cell_contour",
    "render_background",
    "render_cell",
    "render_frames",
    "flow_scene",
    "demo_stack",
    "truth_measures",
]


@dataclass(frozen=True)
class Optics:
    """Camera and illumination model (grey levels, px, µs).

    ``interior_contrast`` + ``rim_contrast`` just inside the edge and
    ``halo_amplitude`` just outside straddle ``edge_level`` (−6, dcnum's
    threshold) symmetrically, so the threshold crossing sits on the true
    contour; ``rim_width_px`` and ``halo_width_px`` are their decay lengths.
    """

    pixel_size_um: float = 0.34
    background_level: float = 147.0
    interior_contrast: float = -34.0
    rim_contrast: float = -8.0
    rim_width_px: float = 1.2
    halo_amplitude: float = 30.0
    halo_width_px: float = 3.0
    psf_sigma_px: float = 0.7
    flash_duration_us: float = 2.0
    electrons_per_level: float = 28.0
    read_noise: float = 0.8
    flicker: float = 0.0
    texture_amplitude: float = 3.0
    supersample: int = 3

    @property
    def edge_level(self) -> float:
        """Grey-level offset at the true edge: the mean of the two sides."""
        return 0.5 * (self.interior_contrast + self.rim_contrast + self.halo_amplitude)


@dataclass(frozen=True)
class Channel:
    """The imaged region: ``roi_shape_px`` (rows, columns), channel width [µm].

    The channel is centred in the ROI unless ``centre_y_um`` is given; the
    walls are dark lines with a bright band ``band_offset_px`` inside.
    """

    roi_shape_px: tuple[int, int] = (80, 250)
    channel_width_um: float = 20.0
    centre_y_um: float | None = None
    wall_contrast: float = -45.0
    wall_width_px: float = 1.6
    band_contrast: float = 20.0
    band_offset_px: float = 8.0
    band_width_px: float = 3.0
    outside_level: float = 5.0
    vignetting: float = 0.02
    n_specks: int = 6

    def centre_y(self, pixel_size_um: float) -> float:
        if self.centre_y_um is not None:
            return float(self.centre_y_um)
        return (self.roi_shape_px[0] - 1) / 2 * pixel_size_um


# ----------------------------------------------------------------------------
# shapes
# ----------------------------------------------------------------------------
def cell_contour(radius_um: float, *, elongation: float = 0.0, asymmetry: float = 0.0,
                 n_points: int = 256, centre_um=(0.0, 0.0)) -> np.ndarray:
    """A cell outline (N, 2) in µm: an area-preserving ellipse with an optional egg shape.

    ``elongation`` e stretches along x: semi-axes R·(1+e) and R/(1+e);
    ``asymmetry`` adds a cos 3θ-free egg term r ∝ 1 + a·cos θ·(1 − cos 2θ)/2
    that makes the front (+x) blunter and the rear pointed, like cells in a
    channel. Counter-clockwise in the (x, y) plane.
    """
    if radius_um <= 0 or n_points < 8:
        raise ValueError("radius_um must be > 0 and n_points >= 8")
    if not -0.9 < elongation < 5 or abs(asymmetry) >= 0.5:
        raise ValueError(f"elongation must lie in (-0.9, 5) and |asymmetry| < 0.5, got "
                         f"{elongation}, {asymmetry}")
    t = np.linspace(0, 2 * np.pi, n_points, endpoint=False)
    k = 1.0 + elongation
    x = radius_um * k * np.cos(t)
    y = radius_um / k * np.sin(t)
    if asymmetry:
        rho = np.hypot(x, y)
        theta = np.arctan2(y, x)
        rho = rho * (1 + asymmetry * np.cos(theta) * (1 - np.cos(2 * theta)) / 2)
        x, y = rho * np.cos(theta), rho * np.sin(theta)
    return np.column_stack([x + centre_um[0], y + centre_um[1]])


def truth_measures(contours_um, **kw) -> pd.DataFrame:
    """Measures of true contours in µm (``pixel_size_um = 1``), as the events table names them."""
    from rtdc_analysis.contour import measure

    return measure(contours_um, 1.0, **kw)


# ----------------------------------------------------------------------------
# rendering
# ----------------------------------------------------------------------------
def render_background(channel: Channel, optics: Optics, seed=0) -> np.ndarray:
    """Noise-free channel background (H, W) float, grey levels."""
    rng = np.random.default_rng(seed)
    h, w = channel.roi_shape_px
    px = optics.pixel_size_um
    y = np.arange(h)
    yc = channel.centre_y(px) / px
    half = channel.channel_width_um / px / 2
    rows = np.full(h, optics.background_level, float)
    for wall, inward in ((yc - half, 1.0), (yc + half, -1.0)):
        rows += channel.wall_contrast * np.exp(-0.5 * ((y - wall) / channel.wall_width_px) ** 2)
        band = wall + inward * channel.band_offset_px
        rows += channel.band_contrast * np.exp(-0.5 * ((y - band) / channel.band_width_px) ** 2)
        outside = (y - wall) * inward < -2 * channel.wall_width_px
        rows[outside] += channel.outside_level
    x = np.arange(w)
    cols = 1 - channel.vignetting * ((x - (w - 1) / 2) / max(w / 2, 1)) ** 2
    bg = rows[:, None] * cols[None, :]
    yy, xx = np.mgrid[:h, :w]
    for _ in range(channel.n_specks):
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        amp, sig = rng.uniform(-12, -4), rng.uniform(0.7, 1.5)
        bg += amp * np.exp(-0.5 * (((yy - cy) ** 2 + (xx - cx) ** 2) / sig**2))
    return bg


class _StarOutline:
    """Polar description R(θ) of an outline that is star-shaped about its centroid."""

    def __init__(self, poly: np.ndarray):
        self.cx, self.cy = poly.mean(axis=0)
        th = np.arctan2(poly[:, 1] - self.cy, poly[:, 0] - self.cx)
        r = np.hypot(poly[:, 0] - self.cx, poly[:, 1] - self.cy)
        dth = np.diff(np.unwrap(np.concatenate([th, th[:1]])))
        # star-shaped ⇔ the polar angle turns monotonically once around the centroid
        self.ok = bool((np.all(dth > 0) or np.all(dth < 0)) and np.all(r > 0))
        if not self.ok:
            return
        order = np.argsort(th)
        th_s, r_s = th[order], r[order]
        self.th = np.concatenate([th_s[-1:] - 2 * np.pi, th_s, th_s[:1] + 2 * np.pi])
        self.r = np.concatenate([r_s[-1:], r_s, r_s[:1]])
        self.dr = np.gradient(self.r, self.th)

    def signed_distance(self, x, y):
        """(ρ − R(θ)) · R/√(R² + R'²): exact on the outline, first order near it."""
        phi = np.arctan2(y - self.cy, x - self.cx)
        rho = np.hypot(x - self.cx, y - self.cy)
        R = np.interp(phi, self.th, self.r)
        dR = np.interp(phi, self.th, self.dr)
        return (rho - R) * R / np.sqrt(R * R + dR * dR)


def _signed_distance_general(x, y, poly):
    """Signed distance [px] to any simple polygon (inside test + nearest boundary point)."""
    from matplotlib.path import Path
    from scipy.spatial import cKDTree

    closed = np.vstack([poly, poly[:1]])
    seg = np.diff(closed, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    steps = np.maximum(1, np.ceil(length / 0.05).astype(int))
    dense = np.concatenate([closed[i] + seg[i] * np.linspace(0, 1, s, endpoint=False)[:, None]
                            for i, s in enumerate(steps)])
    pts = np.column_stack([np.ravel(x), np.ravel(y)])
    dist, _ = cKDTree(dense).query(pts)
    inside = Path(closed).contains_points(pts)
    return np.where(inside, -dist, dist).reshape(np.shape(x))


def _profile(d, optics: Optics):
    """Grey-level offset at signed distance d [px] from the outline (negative inside)."""
    inside = d < 0
    return np.where(
        inside,
        optics.interior_contrast + optics.rim_contrast * np.exp(np.minimum(d, 0)
                                                               / optics.rim_width_px),
        optics.halo_amplitude * np.exp(-np.maximum(d, 0) / optics.halo_width_px))


def render_cell(contour_px: np.ndarray, shape_hw, optics: Optics, *, velocity_px_per_us=0.0,
                texture_seed=None):
    """Grey-level offsets of one cell: ``(patch, row0, col0)`` to add to a frame.

    ``contour_px`` (N, 2) in pixel coordinates (x = column, y = row);
    ``velocity_px_per_us`` smears the cell along x over the flash. Pixels
    the outline passes through are averaged over ``supersample``² points;
    the others are evaluated at their centre.
    """
    import cv2

    h, w = shape_hw
    poly = np.asarray(contour_px, float)
    margin = int(np.ceil(4.5 * optics.halo_width_px + 3 * optics.psf_sigma_px
                         + abs(velocity_px_per_us) * optics.flash_duration_us)) + 2
    c0 = int(np.floor(poly[:, 0].min())) - margin
    c1 = int(np.ceil(poly[:, 0].max())) + margin + 1
    r0 = int(np.floor(poly[:, 1].min())) - margin
    r1 = int(np.ceil(poly[:, 1].max())) + margin + 1
    if c1 <= 0 or r1 <= 0 or c0 >= w or r0 >= h:
        return None
    star = _StarOutline(poly)

    def sd(x, y):
        return star.signed_distance(x, y) if star.ok else _signed_distance_general(x, y, poly)

    X, Y = np.meshgrid(np.arange(c0, c1, dtype=float), np.arange(r0, r1, dtype=float))
    d = sd(X, Y)
    patch = _profile(d, optics)
    near = np.abs(d) < 1.0  # pixels cut by the outline (half-diagonal 0.71 px)
    s = int(optics.supersample)
    if s > 1 and near.any():
        sub = (np.arange(s) + 0.5) / s - 0.5
        oy, ox = np.meshgrid(sub, sub, indexing="ij")
        xs = X[near][:, None] + ox.ravel()[None, :]
        ys = Y[near][:, None] + oy.ravel()[None, :]
        patch[near] = _profile(sd(xs, ys), optics).mean(axis=1)
    if optics.texture_amplitude and texture_seed is not None:
        rng = np.random.default_rng(texture_seed)
        tex = cv2.GaussianBlur(rng.standard_normal(patch.shape), (0, 0), 2.0)
        tex *= optics.texture_amplitude / max(tex.std(), 1e-12)
        # texture fades out towards the edge so that it never moves the outline
        patch += np.where(d < 0, tex * (1 - np.exp(np.minimum(d, 0) / 2.0)), 0)
    blur_len = abs(velocity_px_per_us) * optics.flash_duration_us
    if blur_len > 0.05:
        n = int(np.ceil(blur_len)) | 1
        k = np.ones(n)
        excess = (n - blur_len) / 2  # fractional box of length blur_len
        k[0] = k[-1] = max(0.0, 1 - excess)
        k /= k.sum()
        patch = cv2.filter2D(patch, -1, k[None, :], borderType=cv2.BORDER_CONSTANT)
    if optics.psf_sigma_px > 0:
        patch = cv2.GaussianBlur(patch, (0, 0), optics.psf_sigma_px,
                                 borderType=cv2.BORDER_CONSTANT)
    return patch, r0, c0


def _add_patch(frame, patch, r0, c0):
    h, w = frame.shape
    ph, pw = patch.shape
    fr0, fc0 = max(r0, 0), max(c0, 0)
    fr1, fc1 = min(r0 + ph, h), min(c0 + pw, w)
    if fr1 <= fr0 or fc1 <= fc0:
        return
    frame[fr0:fr1, fc0:fc1] += patch[fr0 - r0:fr1 - r0, fc0 - c0:fc1 - c0]


def render_frames(contours_per_frame, *, optics: Optics = Optics(), channel: Channel = Channel(),
                  velocities_m_s=None, seed=0, background=None, texture_ids=None):
    """Camera frames (n, H, W) uint8 from true contours in µm.

    ``contours_per_frame``: for each frame a list of (N, 2) contours [µm];
    ``velocities_m_s`` the same nesting of cell velocities for motion blur;
    ``texture_ids`` the same nesting of integers (one per cell) so that a
    cell keeps its interior texture from frame to frame.
    Returns ``(frames, background)`` with the noise-free background (H, W) float.
    """
    rng = np.random.default_rng(seed)
    h, w = channel.roi_shape_px
    px = optics.pixel_size_um
    bg = render_background(channel, optics, seed=rng.integers(1 << 31)) \
        if background is None else np.asarray(background, float)
    frames = np.empty((len(contours_per_frame), h, w), np.uint8)
    for i, conts in enumerate(contours_per_frame):
        delta = np.zeros((h, w))
        for j, c in enumerate(conts):
            v = 0.0 if velocities_m_s is None else velocities_m_s[i][j]
            tid = None if texture_ids is None else int(texture_ids[i][j])
            # m/s → px/µs: 1 m/s = 1 µm/µs
            out = render_cell(np.asarray(c) / px, (h, w), optics, velocity_px_per_us=v / px,
                              texture_seed=tid)
            if out is not None:
                _add_patch(delta, *out)
        gain = 1.0 + (optics.flicker * rng.standard_normal() if optics.flicker else 0.0)
        level = np.maximum((bg + delta) * gain, 0)
        noisy = level + rng.standard_normal((h, w)) * np.sqrt(
            level / optics.electrons_per_level + optics.read_noise**2)
        frames[i] = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    return frames, bg


# ----------------------------------------------------------------------------
# scenes with ground truth
# ----------------------------------------------------------------------------
@dataclass
class SyntheticStack:
    """Rendered frames and their ground truth.

    ``frames`` (n, H, W) uint8; ``background`` (H, W) noise-free background
    [grey levels]; ``truth``: one row per (frame, cell) with ``frame``,
    ``time`` [s], ``track_id``, ``visible`` (rendered in that frame),
    ``cut_by_border`` (outline leaves the ROI), ``velocity_m_s`` and the
    measures of the true contour (``pos_x``, ``pos_y`` [µm], ``area_um``
    [µm²], ``deform``, ``inert_ratio_raw``, ``deform_even``, ``deform_odd``
    …); ``contours``: the true (N, 2) contour [µm] of every truth row.
    """

    frames: np.ndarray
    background: np.ndarray
    truth: pd.DataFrame
    contours: list
    pixel_size_um: float
    frame_rate_hz: float
    meta: dict = field(default_factory=dict)

    def match(self, events: pd.DataFrame, max_distance_um: float = 3.0) -> np.ndarray:
        """Truth row of every event (same frame, nearest centre within ``max_distance_um``).

        Returns an int array, −1 where no visible true cell is close enough
        (debris, merged blobs far from both centres, false detections).
        """
        from scipy.spatial import cKDTree

        vis = self.truth[self.truth["visible"]]
        if len(vis) == 0 or len(events) == 0:
            return np.full(len(events), -1, np.int64)
        sep = 1e4 + 10 * max_distance_um  # keeps frames apart in the search space
        tree = cKDTree(np.column_stack([vis["frame"].to_numpy() * sep, vis["pos_x"], vis["pos_y"]]))
        q = np.column_stack([events["frame"].to_numpy() * sep, events["pos_x"], events["pos_y"]])
        dist, j = tree.query(q, distance_upper_bound=max_distance_um)
        out = np.full(len(events), -1, np.int64)
        hit = np.isfinite(dist)
        out[hit] = vis.index.to_numpy()[j[hit]]
        return out

    def touching(self, gap_um: float = 0.5) -> np.ndarray:
        """Truth rows whose outline comes within ``gap_um`` of another visible cell's.

        Such a cell is merged with its neighbour into one blob in the image
        (bounding boxes of the true contours, per frame): it is not a sighting
        of either cell. Boolean, one per truth row.
        """
        truth = self.truth
        out = np.zeros(len(truth), bool)
        if len(truth) < 2:
            return out
        lens = np.array([len(c) for c in self.contours])
        off = np.r_[0, np.cumsum(lens)[:-1]]
        pts = np.concatenate(self.contours)
        box = pd.DataFrame({"frame": truth["frame"].to_numpy(), "row": np.arange(len(truth)),
                            "x0": np.minimum.reduceat(pts[:, 0], off),
                            "x1": np.maximum.reduceat(pts[:, 0], off),
                            "y0": np.minimum.reduceat(pts[:, 1], off),
                            "y1": np.maximum.reduceat(pts[:, 1], off)})
        box = box[truth["visible"].to_numpy()]
        pair = box.merge(box, on="frame")
        pair = pair[pair["row_x"] != pair["row_y"]]
        hit = ((pair["x0_x"] < pair["x1_y"] + gap_um) & (pair["x0_y"] < pair["x1_x"] + gap_um)
               & (pair["y0_x"] < pair["y1_y"] + gap_um) & (pair["y0_y"] < pair["y1_x"] + gap_um))
        out[np.unique(pair["row_x"][hit].to_numpy())] = True
        return out

    def identities(self, events: pd.DataFrame, max_distance_um: float = 3.0) -> np.ndarray:
        """True cell (``truth.track_id``) of every event; −1 for a blob, debris or a miss.

        An event is a sighting of a cell when its centre is within
        ``max_distance_um`` of that cell's (:meth:`match`) and the cell does not
        touch another one in that frame (:meth:`touching`).
        """
        row = self.match(events, max_distance_um)
        ok = row >= 0
        ok[ok] = ~self.touching()[row[ok]]
        return np.where(ok, self.truth["track_id"].to_numpy()[np.maximum(row, 0)], -1)

    def as_stack(self):
        """The frames as an :class:`~rtdc_analysis.io.stacks.ArrayStack`."""
        from rtdc_analysis.io.stacks import ArrayStack

        return ArrayStack(self.frames, frame_rate_hz=self.frame_rate_hz,
                          pixel_size_um=self.pixel_size_um)

    def rtdc_meta(self, **overrides) -> dict:
        """Complete .rtdc metadata for these frames (see :func:`rtdc_analysis.io.make_meta`)."""
        from rtdc_analysis.io import make_meta

        kw = dict(pixel_size_um=self.pixel_size_um, frame_rate_hz=self.frame_rate_hz,
                  channel_width_um=self.meta.get("channel_width_um", 20.0),
                  flow_rate_ul_s=self.meta.get("flow_rate_ul_s", 0.04),
                  medium=self.meta.get("medium", "CellCarrierB"),
                  roi_shape=self.frames.shape[1:], sample="synthetic (rtdc_analysis.synth)")
        kw.update(overrides)
        return make_meta(**kw)

    def to_rtdc(self, path, *, overwrite: bool = False, **meta_overrides):
        """Write the frames as ``events/image`` of an .rtdc file (one event per frame).

        The truth goes beside them into ``tables/truth``; ``frame`` and
        ``time`` are the frame features, so the file is a raw recording that
        :func:`rtdc_analysis.segment.segment_stack` can read.
        """
        from rtdc_analysis.io import write_rtdc

        n = len(self.frames)
        feats = {"frame": np.arange(n, dtype=np.int64), "time": np.arange(n) / self.frame_rate_hz}
        cols = [c for c in self.truth.columns if self.truth[c].dtype != object]
        tab = self.truth[cols].to_records(index=False)
        return write_rtdc(path, feats, self.rtdc_meta(**meta_overrides), images=self.frames,
                          tables={"truth": np.asarray(tab)}, overwrite=overwrite)


def flow_scene(n_frames: int = 500, *, frame_rate_hz: float = 10_000.0,
               roi_shape_px=(80, 500), pixel_size_um: float = 0.34,
               cells_per_frame: float = 2.0, velocity_m_s: float = 0.1,
               velocity_spread: float = 0.1, radius_um=(5.0, 7.0), y_spread_um: float = 3.0,
               elongation=(0.05, 0.25), relaxation_time_s=(1e-4, 1e-3),
               asymmetry: float = 0.05, missed_fraction: float = 0.0,
               optics: Optics | None = None, channel_width_um: float = 20.0,
               avoid_overlap: bool = True, min_gap_um: float = 1.0,
               velocity_range_m_s: tuple | None = None,
               render: bool = True, seed=0) -> SyntheticStack:
    """A recording of cells flowing through the imaged region, with ground truth.

    Cells arrive at random times (Poisson) at a rate that keeps on average
    ``cells_per_frame`` cells in the ROI; each has its own velocity
    (``velocity_m_s`` × (1 ± ``velocity_spread``), normally distributed, so
    fast cells overtake slow ones), a constant lateral position within
    ± ``y_spread_um`` of the channel centre, a radius drawn from
    ``radius_um`` and an elongation that relaxes from its entry value to
    30 % of it with a time constant drawn from ``relaxation_time_s``.
    ``missed_fraction`` of the sightings are not rendered (missed detections:
    the truth keeps them with ``visible = False``). ``avoid_overlap`` delays
    arrivals so that no two cells ever overlap in x inside the region (cells
    cannot pass each other in a 20 µm channel; with ``False`` faster cells
    overtake slower ones — crossings — which only makes sense without
    images). ``render=False`` skips the images (truth only, for tracking
    tests). ``velocity_range_m_s = (lo, hi)`` draws the velocities uniformly
    from that range instead (e.g. (0.1, 0.2): speeds differing by up to 2×);
    with ``avoid_overlap=False`` fast cells then overtake slow ones and, where
    their outlines touch, the camera sees one merged blob (a wide channel).
    """
    rng = np.random.default_rng(seed)
    optics = optics or Optics(pixel_size_um=pixel_size_um)
    if optics.pixel_size_um != pixel_size_um:
        optics = Optics(**{**optics.__dict__, "pixel_size_um": pixel_size_um})
    h, w = roi_shape_px
    channel = Channel(roi_shape_px=(h, w), channel_width_um=channel_width_um)
    length_um = w * pixel_size_um
    dt = 1.0 / frame_rate_hz
    duration = n_frames * dt
    r_max = max(radius_um) * 1.6
    transit = (length_um + 2 * r_max) * 1e-6 / velocity_m_s
    rate = cells_per_frame / (length_um * 1e-6 / velocity_m_s)  # cells per second
    t = -transit
    arrivals = []
    while True:
        t += rng.exponential(1 / rate)
        if t > duration:
            break
        arrivals.append(t)
    n_cells = len(arrivals)
    if velocity_range_m_s is not None:
        v = rng.uniform(*velocity_range_m_s, n_cells)
    else:
        v = velocity_m_s * (1 + velocity_spread * rng.standard_normal(n_cells))
        v = np.clip(v, 0.3 * velocity_m_s, None)
    yc = channel.centre_y(pixel_size_um)
    y = yc + rng.uniform(-y_spread_um, y_spread_um, n_cells)
    rad = rng.uniform(*radius_um, n_cells)
    e0 = rng.uniform(*elongation, n_cells)
    tau = np.exp(rng.uniform(np.log(relaxation_time_s[0]), np.log(relaxation_time_s[1]), n_cells))
    arrivals = np.asarray(arrivals)
    if avoid_overlap and n_cells > 1:
        arrivals = _space_arrivals(arrivals, v * 1e6, rad * (1 + e0) + min_gap_um,
                                   length_um + 2 * r_max)
    times = np.arange(n_frames) * dt
    rows, contours = [], []
    per_frame = [[] for _ in range(n_frames)]
    per_frame_v = [[] for _ in range(n_frames)]
    per_frame_id = [[] for _ in range(n_frames)]
    for i in range(n_cells):
        x0 = -r_max
        # frames in which the centre lies within [-r_max, length + r_max]
        x_t = x0 + v[i] * 1e6 * (times - arrivals[i])
        sel = np.flatnonzero((x_t >= -r_max) & (x_t <= length_um + r_max))
        for f in sel:
            age = times[f] - arrivals[i]
            e = e0[i] * (0.3 + 0.7 * np.exp(-age / tau[i]))
            c = cell_contour(rad[i], elongation=e, asymmetry=asymmetry,
                             centre_um=(x_t[f], y[i]))
            visible = rng.random() >= missed_fraction
            cut = (c[:, 0].min() < -0.5 * pixel_size_um
                   or c[:, 0].max() > (w - 0.5) * pixel_size_um
                   or c[:, 1].min() < -0.5 * pixel_size_um
                   or c[:, 1].max() > (h - 0.5) * pixel_size_um)
            rows.append((f, times[f], i, visible, cut, v[i], age))
            contours.append(c)
            if visible:
                per_frame[f].append(c)
                per_frame_v[f].append(v[i])
                per_frame_id[f].append(1000 * seed + i if isinstance(seed, int) else i)
    truth = pd.DataFrame(rows, columns=["frame", "time", "track_id", "visible",
                                        "cut_by_border", "velocity_m_s", "age_s"])
    if len(contours):
        m = truth_measures(contours)
        keep = ["pos_x", "pos_y", "area_um", "deform", "area_um_raw", "deform_raw",
                "inert_ratio_raw", "deform_even", "deform_odd", "volume", "perimeter_um_raw"]
        truth = pd.concat([truth, m[[k for k in keep if k in m]]], axis=1)
    order = np.lexsort((truth["pos_x"].to_numpy() if len(truth) else [],
                        truth["frame"].to_numpy()))
    truth = truth.iloc[order].reset_index(drop=True)
    contours = [contours[k] for k in order]
    if render:
        frames, bg = render_frames(per_frame, optics=optics, channel=channel,
                                   velocities_m_s=per_frame_v, texture_ids=per_frame_id,
                                   seed=rng.integers(1 << 31))
    else:
        frames = np.zeros((0, h, w), np.uint8)
        bg = render_background(channel, optics, seed=0)
    meta = {"channel_width_um": channel_width_um, "velocity_m_s": velocity_m_s,
            "cells_per_frame": cells_per_frame, "missed_fraction": missed_fraction,
            "seed": seed, "n_cells": n_cells}
    return SyntheticStack(frames, bg, truth, contours, pixel_size_um, frame_rate_hz, meta)


def _space_arrivals(arrivals, v_um_s, half_len_um, path_um):
    """Delay arrivals until no cell comes closer than the sum of half-lengths to another.

    Cell i is at x = v_i (t − a_i) (from 0 to ``path_um``); with constant
    velocities the gap to an earlier cell is linear in t, so checking both
    ends of the time window in which both are on the path suffices.
    """
    a = np.array(arrivals, float)
    for i in range(1, len(a)):
        for _ in range(1000):
            t0 = np.maximum(a[:i], a[i])
            t1 = np.minimum(a[:i] + path_um / v_um_s[:i], a[i] + path_um / v_um_s[i])
            both = t1 > t0
            if not both.any():
                break
            need = half_len_um[:i] + half_len_um[i]
            dx0 = v_um_s[:i] * (t0 - a[:i]) - v_um_s[i] * (t0 - a[i])
            dx1 = v_um_s[:i] * (t1 - a[:i]) - v_um_s[i] * (t1 - a[i])
            bad = both & ((np.minimum(dx0, dx1) < need))
            if not bad.any():
                break
            a[i] += (need[bad].max() - np.minimum(dx0, dx1)[bad].min()) / v_um_s[i] + 1e-7
    return a


def demo_stack(seed: int = 0, n_frames: int = 400) -> SyntheticStack:
    """The README example: a deterministic dRT-DC recording of a long channel region.

    80 × 600 px at 0.34 µm/px (204 µm of a 20 µm channel) and 10 kHz, about
    1.5 cells in view, 0.1 m/s, elongations relaxing with 0.1–1 ms time
    constants, a few missed sightings. Same ``seed`` → same frames.
    """
    return flow_scene(n_frames, frame_rate_hz=10_000.0, roi_shape_px=(80, 600),
                      pixel_size_um=0.34, cells_per_frame=1.5, velocity_m_s=0.1,
                      velocity_spread=0.08, radius_um=(5.0, 7.0), y_spread_um=2.0,
                      elongation=(0.1, 0.3), relaxation_time_s=(1e-4, 1e-3),
                      missed_fraction=0.02, seed=seed)
