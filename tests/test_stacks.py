"""Image-stack readers: .rtdc, TIFF, AVI — frames, frame numbers, time, corrupt frames."""
from __future__ import annotations

import pickle

import h5py
import hdf5plugin  # noqa: F401
import numpy as np
import pytest

from conftest import real_file
from rtdc_analysis.io.stacks import ArrayStack, open_stack, save_stack


def _frames(n=12, h=20, w=30, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, h, w), dtype=np.uint8)


def test_rtdc_reader_matches_h5py():
    path = real_file("dcnum_thresh_example.rtdc")
    with h5py.File(path) as h5:
        images = h5["events/image"][:]
        bg = h5["events/image_bg"][:]
        frame = h5["events/frame"][:]
        time = h5["events/time"][:]
        bg_off = h5["events/bg_off"][:]
        px = h5.attrs["imaging:pixel size"]
        fr = h5.attrs["imaging:frame rate"]
    with open_stack(path) as st:
        assert st.n_frames == len(images)
        assert st.frame_shape == images.shape[1:]
        assert st.pixel_size_um == pytest.approx(px)
        assert st.frame_rate_hz == pytest.approx(fr)
        np.testing.assert_array_equal(st.frame_number, frame)
        np.testing.assert_array_equal(st.time_s, time)
        chunks = list(st.iter_chunks(5))
        assert [c.start for c in chunks] == [0, 5, 10]
        np.testing.assert_array_equal(np.concatenate([c.frames for c in chunks]), images)
        assert not any(c.bad.any() for c in chunks)
        assert st.has_background
        np.testing.assert_array_equal(st.read_background(2, 7), bg[2:7])
        np.testing.assert_array_equal(st.stored_bg_off(0, 13), bg_off)
        # a pickled stack re-opens its own file (dask workers)
        clone = pickle.loads(pickle.dumps(st))
        np.testing.assert_array_equal(clone.read(3, 4)[0], images[3:4])
        clone.close()


def test_rtdc_without_images_is_a_clear_error(tmp_path):
    p = tmp_path / "features_only.rtdc"
    with h5py.File(p, "w") as h5:
        h5.create_dataset("events/deform", data=np.zeros(3))
    with pytest.raises(ValueError, match="events/image"):
        open_stack(p)


def test_dcnum_internal_background_basin_is_resolved(tmp_path):
    """dcnum stores sparse-median backgrounds as an internal basin with a map."""
    import json

    frames = _frames(6)
    bg_imgs = _frames(2, seed=1)
    mapping = np.array([0, 0, 0, 1, 1, 1])
    p = tmp_path / "basin.rtdc"
    with h5py.File(p, "w") as h5:
        h5["events/image"] = frames
        h5["events/basinmap0"] = mapping
        h5["basin_events/image_bg"] = bg_imgs
        info = {"type": "internal", "features": ["image_bg"], "mapping": "basinmap0",
                "format": "h5dataset", "paths": ["basin_events"]}
        h5["basins/abc"] = np.array([line.encode() for line in
                                     json.dumps(info, indent=2).splitlines()])
    with open_stack(p) as st:
        assert st.has_background
        np.testing.assert_array_equal(st.read_background(1, 5), bg_imgs[mapping[1:5]])


def test_corrupt_hdf5_chunk_is_flagged_not_fatal(tmp_path):
    frames = _frames(8, 40, 60)
    p = tmp_path / "corrupt.rtdc"
    with h5py.File(p, "w") as h5:
        h5.create_dataset("events/image", data=frames, chunks=(1, 40, 60), compression="gzip")
        info = h5["events/image"].id.get_chunk_info(5)
    with open(p, "r+b") as fh:  # overwrite the compressed bytes of frame 5
        fh.seek(info.byte_offset)
        fh.write(b"\x00\xff" * (info.size // 2))
    with open_stack(p) as st:
        got, bad = st.read(0, 8)
        assert bad.tolist() == [i == 5 for i in range(8)]
        np.testing.assert_array_equal(got[~bad], frames[~bad])
        assert np.all(got[5] == 0)
        assert 5 in st.bad_reasons


def test_tiff_roundtrip_with_frame_rate(tmp_path):
    frames = _frames(15)
    p = save_stack(tmp_path / "stack.tif", frames, frame_rate_hz=4000)
    with open_stack(p, pixel_size_um=0.34) as st:
        assert st.n_frames == 15 and st.frame_shape == (20, 30)
        assert st.frame_rate_hz == pytest.approx(4000)
        assert st.pixel_size_um == 0.34
        np.testing.assert_allclose(st.time_s, np.arange(15) / 4000)
        np.testing.assert_array_equal(np.concatenate([c.frames for c in st.iter_chunks(4)]),
                                      frames)


def test_tiff_16bit_and_colour_pages(tmp_path):
    import tifffile

    rng = np.random.default_rng(3)
    data12 = rng.integers(0, 4096, (5, 10, 12), dtype=np.uint16)  # a 12-bit camera
    data12[0, 0, 0] = 4095
    tifffile.imwrite(tmp_path / "s16.tif", data12)
    with open_stack(tmp_path / "s16.tif") as st:
        got, _ = st.read(0, 5)
        # one shift for the whole file, from the bit depth used (12 bits → >> 4)
        np.testing.assert_array_equal(got, (data12 >> 4).astype(np.uint8))
        one, _ = st.read(2, 3)
        np.testing.assert_array_equal(one[0], (data12[2] >> 4).astype(np.uint8))
    rgb = rng.integers(0, 256, (3, 10, 12, 3), dtype=np.uint8)
    tifffile.imwrite(tmp_path / "rgb.tif", rgb, photometric="rgb")
    with open_stack(tmp_path / "rgb.tif") as st:
        got, _ = st.read(0, 3)
        np.testing.assert_allclose(got, rgb.mean(axis=-1), atol=1)


def test_tiff_corrupt_page_is_flagged(tmp_path):
    import tifffile

    frames = _frames(6, 32, 32)
    p = tmp_path / "z.tif"
    tifffile.imwrite(p, frames, compression="zlib")
    with tifffile.TiffFile(p) as tf:
        off = tf.pages[3].dataoffsets[0]
        size = tf.pages[3].databytecounts[0]
    with open(p, "r+b") as fh:
        fh.seek(off)
        fh.write(b"\x13" * size)
    with open_stack(p) as st:
        got, bad = st.read(0, 6)
    assert bad.tolist() == [False, False, False, True, False, False]
    np.testing.assert_array_equal(got[~bad], frames[~bad])


def test_avi_lossless_roundtrip_and_rate(tmp_path):
    frames = _frames(10, 24, 40)
    p = save_stack(tmp_path / "movie.avi", frames)
    with open_stack(p) as st:
        # the container's nominal 25 frames/s is not taken as the camera rate
        assert st.frame_rate_hz is None
        assert st.meta["video:stored fps"] == pytest.approx(25)
        assert np.all(np.isnan(st.time_s))
        got = np.concatenate([c.frames for c in st.iter_chunks(3)])
        np.testing.assert_array_equal(got, frames)
        # random access after sequential reading
        np.testing.assert_array_equal(st.read(6, 8)[0], frames[6:8])
    with open_stack(p, frame_rate_hz=8000) as st:
        np.testing.assert_allclose(st.time_s, np.arange(10) / 8000)


def test_open_stack_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        open_stack(tmp_path / "missing.rtdc")
    (tmp_path / "x.png").write_bytes(b"")
    with pytest.raises(ValueError, match="cannot read image stacks"):
        open_stack(tmp_path / "x.png")
    with pytest.raises(ValueError, match="must be"):
        ArrayStack(np.zeros((2, 3, 4, 5, 6)))
    with pytest.raises(ValueError, match="lie in"):
        ArrayStack(np.full((1, 4, 4), 300.0))


def test_array_stack_bad_frames_and_background():
    frames = _frames(4)
    st = ArrayStack(frames, frame_rate_hz=100, bad=[False, True, False, False],
                    background=frames[0])
    got, bad = st.read(0, 4)
    assert bad.tolist() == [False, True, False, False]
    assert np.all(got[1] == 0)
    assert st.read_background(1, 3).shape == (2, 20, 30)
    np.testing.assert_allclose(st.time_s, np.arange(4) / 100)
