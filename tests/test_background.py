"""Background models against brute-force medians and against dcnum run on the same frames."""
from __future__ import annotations

import h5py
import hdf5plugin  # noqa: F401
import numpy as np
import pytest

from conftest import real_file
from rtdc_analysis.background import (RollingMedianBackground, SparseMedianBackground,
                                      StoredBackground, _rolling_median, brightness_offset,
                                      make_background, median_image)
from rtdc_analysis.io.stacks import ArrayStack, open_stack
from rtdc_analysis.synth import flow_scene


@pytest.fixture(scope="module")
def scene():
    # slow cells at 1 kHz: a 0.7 s recording, several sparse-median images
    return flow_scene(700, frame_rate_hz=1000, roi_shape_px=(80, 250), cells_per_frame=1.5,
                      velocity_m_s=0.02, seed=5)


@pytest.fixture(scope="module")
def scene_file(scene, tmp_path_factory):
    path = tmp_path_factory.mktemp("bg") / "scene.rtdc"
    scene.to_rtdc(path)
    return path


def _write_raw(path, frames):
    from rtdc_analysis.io import make_meta, write_rtdc

    n = len(frames)
    meta = make_meta(pixel_size_um=0.34, frame_rate_hz=1000, channel_width_um=20,
                     flow_rate_ul_s=0.04, medium="CellCarrierB", roi_shape=frames.shape[1:])
    write_rtdc(path, {"frame": np.arange(n), "time": np.arange(n) / 1000}, meta, images=frames)


def test_median_image_is_the_median_for_odd_kernels():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (101, 9, 11), dtype=np.uint8)
    np.testing.assert_array_equal(median_image(frames), np.median(frames, axis=0))


def test_rolling_median_equals_brute_force():
    rng = np.random.default_rng(1)
    frames = np.clip(rng.normal(150, 4, (160, 12, 17)), 0, 255).astype(np.uint8)
    frames[::9, 3:8, 4:10] = 40  # passing cells
    frames[50:55] = 0  # a dark burst moves the medians by many levels
    for k in (31, 101, 1):
        got = _rolling_median(frames, k, len(frames) - k + 1)
        want = np.array([np.median(frames[j:j + k], axis=0)
                         for j in range(len(frames) - k + 1)])
        np.testing.assert_array_equal(got, want)


def test_rolling_background_windows_and_chunks():
    rng = np.random.default_rng(2)
    frames = rng.integers(100, 200, (50, 6, 7), dtype=np.uint8)
    st = ArrayStack(frames, frame_rate_hz=100)
    bg = RollingMedianBackground(st, kernel_size=11)
    for lo, hi in ((0, 20), (20, 50), (35, 50)):
        c = bg.get(lo, hi, frames[lo:hi])
        per = c.per_frame()
        for i in range(lo, hi):
            s = min(i, 50 - 11)
            np.testing.assert_array_equal(per[i - lo], np.median(frames[s:s + 11], axis=0))


def test_sparse_median_equals_dcnum(scene_file):
    """dcnum's sparsemed (kernel, split time, cleansing, bg_off) on the same file."""
    from dcnum.feat.feat_background.bg_sparse_median import BackgroundSparseMed

    out = scene_file.with_name("dcnum_bg.rtdc")
    with BackgroundSparseMed(input_data=scene_file, output_path=out, kernel_size=100,
                             split_time=0.2, num_cpus=1) as b:
        b.process()
    with h5py.File(out) as h5:
        ref_images = h5["basin_events/image_bg"][:]
        ref_map = h5["events/basinmap0"][:]
        ref_off = h5["events/bg_off"][:]
    with open_stack(scene_file) as st:
        bg = SparseMedianBackground.compute(st, kernel_size=100, split_time_s=0.2)
        frames, _ = st.read(0, st.n_frames)
    assert bg.params["n_images_cleansed"] >= 1  # the cleansing step was exercised
    np.testing.assert_array_equal(bg.images, ref_images)
    np.testing.assert_array_equal(bg.frame_to_image, ref_map)
    chunk = bg.get(0, len(frames), frames)
    np.testing.assert_allclose(chunk.bg_off, ref_off, atol=1e-9)


def test_rolling_median_equals_dcnum(scene_file):
    from dcnum.feat.feat_background.bg_roll_median import BackgroundRollMed

    # dcnum's rolling median is slow: a short piece of the scene suffices
    small = scene_file.with_name("small.rtdc")
    with open_stack(scene_file) as st:
        frames = st.read(0, 160)[0]
    _write_raw(small, frames)
    out = scene_file.with_name("dcnum_roll.rtdc")
    k = 20
    with BackgroundRollMed(input_data=small, output_path=out, kernel_size=k,
                           batch_size=100, num_cpus=1) as b:
        b.process()
    with h5py.File(out) as h5:
        ref = h5["events/image_bg"][:]
    with open_stack(small) as st:
        bg = RollingMedianBackground(st, kernel_size=k)
        frames, _ = st.read(0, st.n_frames)
        got = bg.get(0, st.n_frames, frames).per_frame()
    n = len(frames)
    # dcnum: frame i uses frames [i, i + k) for i < n − k (the rest repeat the last image);
    # its kernel is even, so both take the upper median (order statistic k // 2)
    np.testing.assert_array_equal(got[:n - k], ref[:n - k])


def test_stored_background_and_offset():
    path = real_file("dcnum_thresh_example.rtdc")
    with h5py.File(path) as h5:
        ref_bg = h5["events/image_bg"][:]
        ref_off = h5["events/bg_off"][:]
    with open_stack(path) as st:
        frames, _ = st.read(0, st.n_frames)
        c = StoredBackground(st).get(0, st.n_frames, frames)
        np.testing.assert_array_equal(c.per_frame(), ref_bg)
        np.testing.assert_array_equal(c.bg_off, ref_off)
        # recomputing the offset from the frames gives dcnum's definition again
        c2 = StoredBackground(st, offset_correction=True).get(0, st.n_frames, frames)
        np.testing.assert_allclose(c2.bg_off, ref_off, atol=1e-9)
        assert make_background(st).method == "stored"


def test_brightness_offset_follows_flicker():
    rng = np.random.default_rng(4)
    base = np.clip(rng.normal(150, 2, (40, 30)), 0, 255)
    shifts = np.array([0, 5, -3, 12])
    frames = np.clip(base[None] + shifts[:, None, None], 0, 255).astype(np.uint8)
    bg = base.astype(np.uint8)[None]
    off = brightness_offset(frames, bg, np.zeros(4, int))
    np.testing.assert_allclose(off, shifts, atol=0.6)  # rounding of the base image


def test_errors_are_clear():
    st = ArrayStack(np.zeros((5, 4, 4), np.uint8))  # no frame rate, no time
    with pytest.raises(ValueError, match="frame_rate_hz"):
        SparseMedianBackground.compute(st)
    with pytest.raises(ValueError, match="stores no background"):
        StoredBackground(st)
    with pytest.raises(ValueError, match="unknown background"):
        make_background(st, "mean")
