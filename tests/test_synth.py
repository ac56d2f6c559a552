"""The synthetic camera: looks like the real recordings, keeps an exact ground truth."""
from __future__ import annotations

import h5py
import hdf5plugin  # noqa: F401
import numpy as np
import pytest
from scipy import ndimage

from conftest import real_file
from rtdc_analysis.synth import (Channel, Optics, cell_contour, demo_stack, flow_scene,
                                 render_background, render_frames, truth_measures)


def _edge_profile(images, backgrounds, masks, distances=range(-4, 7)):
    """Mean background-corrected grey value at signed distances [px] from the mask edge."""
    out = {d: [] for d in distances}
    for img, bg, m in zip(images, backgrounds, masks):
        corr = img.astype(float) - bg
        inside = ndimage.distance_transform_edt(m)
        outside = ndimage.distance_transform_edt(~m)
        sd = np.where(m, 0.5 - inside, outside - 0.5)
        for d in distances:
            sel = (sd >= d - 0.5) & (sd < d + 0.5)
            out[d].extend(corr[sel].tolist())
    return {d: float(np.mean(v)) for d, v in out.items()}


def test_rendered_cells_look_like_the_real_recording():
    """Edge profile, interior contrast, halo and noise against dcnum_thresh_example."""
    from rtdc_analysis.segment import segment_stack

    path = real_file("dcnum_thresh_example.rtdc")
    with h5py.File(path) as h5:
        img = h5["events/image"][:]
        bg = h5["events/image_bg"][:]
        mask = h5["events/mask"][:] > 0
    big = mask.sum(axis=(1, 2)) > 300
    real = _edge_profile(img[big], bg[big], mask[big])
    real_noise = np.std(img[:, 30:50, :20].astype(float) - bg[:, 30:50, :20])

    s = flow_scene(40, frame_rate_hz=3000, roi_shape_px=(80, 320), pixel_size_um=0.2645,
                   cells_per_frame=1.5, velocity_m_s=0.05, seed=1)
    res = segment_stack(s, background="sparsemed", keep_masks=True)
    fi = res.events["frame_index"].to_numpy()
    synth = _edge_profile(s.frames[fi], [s.background] * len(fi), res.masks)
    for d in real:
        assert abs(synth[d] - real[d]) < 8, (d, synth[d], real[d])
    # dark inside, bright halo peaking 1–3 px outside, back to the background further out
    assert synth[-3] < -25 and max(synth[1], synth[2], synth[3]) > 10 and abs(synth[6]) < 6
    empty = np.setdiff1d(np.arange(len(s.frames)), s.truth["frame"])
    noise = np.std(s.frames[empty].astype(float) - s.background)
    assert noise == pytest.approx(real_noise, rel=0.25)


def test_background_has_walls_where_the_channel_ends():
    ch = Channel(roi_shape_px=(80, 250), channel_width_um=20)
    bg = render_background(ch, Optics(pixel_size_um=0.34))
    rows = bg.mean(axis=1)
    centre = (80 - 1) / 2
    half = 20 / 0.34 / 2
    walls = [int(round(centre - half)), int(round(centre + half))]
    assert all(rows[w] < rows[40] - 30 for w in walls)  # dark walls
    assert rows[30:50].std() < 1  # flat channel interior


def test_truth_is_the_measured_true_contour():
    c = cell_contour(6.0, elongation=0.2, centre_um=(30, 14), n_points=512)
    t = truth_measures([c])
    assert t["area_um"][0] == pytest.approx(np.pi * 36, rel=1e-3)  # area-preserving
    assert t["pos_x"][0] == pytest.approx(30) and t["pos_y"][0] == pytest.approx(14)
    a, b = 6 * 1.2, 6 / 1.2
    assert t["inert_ratio_raw"][0] == pytest.approx(a / b, rel=1e-3)  # √(Iyy/Ixx) = a/b
    h = ((a - b) / (a + b)) ** 2  # Ramanujan's ellipse perimeter
    per = np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h)))
    assert t["deform"][0] == pytest.approx(1 - 2 * np.sqrt(np.pi * np.pi * 36) / per, abs=1e-4)


def test_segmented_masks_are_the_pixels_inside_the_truth():
    """A pixel belongs to the mask when its centre lies inside the true contour."""
    from matplotlib.path import Path

    from rtdc_analysis.segment import segment_stack

    s = flow_scene(60, frame_rate_hz=5000, roi_shape_px=(80, 300), cells_per_frame=1.5,
                   velocity_m_s=0.1, seed=2)
    res = segment_stack(s, background="sparsemed", keep_masks=True, params="dcnum")
    match = s.match(res.events)
    assert (match >= 0).all() and len(match) > 40
    yy, xx = np.mgrid[:80, :300]
    pts = np.column_stack([xx.ravel(), yy.ravel()]) * s.pixel_size_um
    iou = []
    for m, k in zip(res.masks, match):
        ideal = Path(s.contours[k]).contains_points(pts).reshape(80, 300)
        iou.append((m & ideal).sum() / (m | ideal).sum())
    assert np.mean(iou) > 0.98 and np.min(iou) > 0.95
    ev = res.events
    np.testing.assert_allclose(ev["pos_x"], s.truth["pos_x"].to_numpy()[match], atol=0.15)
    np.testing.assert_allclose(ev["pos_y"], s.truth["pos_y"].to_numpy()[match], atol=0.15)


def test_scene_truth_and_no_overlap():
    s = flow_scene(300, frame_rate_hz=10_000, roi_shape_px=(80, 600), cells_per_frame=2,
                   velocity_m_s=0.1, missed_fraction=0.1, render=False, seed=3)
    tr = s.truth
    assert 0.05 < (~tr["visible"]).mean() < 0.15
    # cells move at their own constant velocity
    for _, g in tr.groupby("track_id"):
        if len(g) > 2:
            v = np.diff(g["pos_x"]) / np.diff(g["time"]) * 1e-6
            assert np.allclose(v, g["velocity_m_s"].iloc[0], rtol=0.05)
    # no two cells closer than touching in any frame (avoid_overlap)
    for _, g in tr.groupby("frame"):
        x = np.sort(g["pos_x"].to_numpy())
        assert np.all(np.diff(x) > 2 * 5.0)
    per = tr.groupby("frame").size().reindex(range(300), fill_value=0)
    assert 1.0 < per.mean() < 3.5


def test_demo_stack_is_deterministic(tmp_path):
    a = demo_stack(seed=0, n_frames=40)
    b = demo_stack(seed=0, n_frames=40)
    c = demo_stack(seed=1, n_frames=40)
    np.testing.assert_array_equal(a.frames, b.frames)
    assert not np.array_equal(a.frames, c.frames)
    assert a.frames.shape == (40, 80, 600) and a.frames.dtype == np.uint8
    import dclab
    from dclab.rtdc_dataset.check import check_dataset

    p = a.to_rtdc(tmp_path / "demo.rtdc")
    assert check_dataset(p)[0] == []
    with dclab.new_dataset(p) as ds:
        assert len(ds) == 40
        np.testing.assert_array_equal(ds["image"][3], a.frames[3])
    with h5py.File(p) as h5:
        assert len(h5["tables/truth"]) == len(a.truth)


def test_motion_blur_and_flicker_options():
    c = [[cell_contour(5.0, centre_um=(40, 13.5))]]
    sharp, _ = render_frames(c, optics=Optics(texture_amplitude=0, flash_duration_us=0,
                                              electrons_per_level=1e9, read_noise=0), seed=0)
    blurred, _ = render_frames(c, velocities_m_s=[[1.0]],
                               optics=Optics(texture_amplitude=0, flash_duration_us=2,
                                             electrons_per_level=1e9, read_noise=0), seed=0)
    # 2 µs at 1 m/s = 2 µm ≈ 6 px of smear along x, none along y
    row = 40
    edge_sharp = np.abs(np.diff(sharp[0, row].astype(float))).max()
    edge_blur = np.abs(np.diff(blurred[0, row].astype(float))).max()
    assert edge_blur < 0.6 * edge_sharp
    col = 117
    np.testing.assert_allclose(blurred[0, :, col].astype(float), sharp[0, :, col], atol=12)
    flick, _ = render_frames([[]] * 50, optics=Optics(flicker=0.02), seed=1)
    means = flick.reshape(50, -1).mean(axis=1)
    assert 1.0 < means.std() < 6.0
