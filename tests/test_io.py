""".rtdc, contour and table I/O: dclab opens what we write; bad files fail clearly."""
from __future__ import annotations

import shutil

import h5py
import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import contour as C
from rtdc_analysis import io

from conftest import REAL_FILES, real_file


def disk_masks(n=6, h=80, w=250, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    masks = np.zeros((n, h, w), bool)
    for i in range(n):
        cx, cy = rng.uniform(60, 190), rng.uniform(30, 50)
        a, b = rng.uniform(10, 20), rng.uniform(8, 14)
        masks[i] = ((xx - cx) / a) ** 2 + ((yy - cy) / b) ** 2 < 1
    return masks


@pytest.mark.parametrize("name", REAL_FILES)
def test_read_real_files(name):
    with io.read_rtdc(real_file(name)) as f:
        assert len(f) > 0
        assert f.pixel_size_um > 0
        assert "deform" in f.features
        df = f.to_dataframe(["deform", "area_um"])
        assert len(df) == len(f)
        chunks = list(f.iter_chunks("mask", chunk_size=3))
        assert sum(len(c) for _, c in chunks) == len(f)
        assert chunks[0][1].shape[1:] == f["mask"].shape[1:]
    if name == "cytoshot-test-data.rtdc":
        with io.read_rtdc(real_file(name)) as f:
            assert f.frame_rate_hz is None  # the data README: no frame rate stored


def test_write_read_roundtrip_and_dclab_accepts(tmp_path):
    import dclab
    from dclab.rtdc_dataset.check import check_dataset

    masks = disk_masks()
    px = 0.34
    df = C.measure_masks(masks, px, columns="all")
    df["frame"] = np.arange(len(df)) * 3 + 1
    df["time"] = df["frame"] / 2000.0
    df["track_id"] = np.array([0, 0, 1, 1, 2, 2])
    images = np.where(masks, 60, 110).astype(np.uint8)
    pts, offs = C.contours_from_masks(masks)
    meta = io.make_meta(pixel_size_um=px, frame_rate_hz=2000, channel_width_um=20,
                        flow_rate_ul_s=0.04, medium="CellCarrierB", roi_shape=masks.shape[1:],
                        temperature_c=23.0)
    path = io.write_rtdc(tmp_path / "out.rtdc", df, meta, images=images, masks=masks,
                         contours=(pts, offs), logs={"note": ["made by a test"]})
    assert not (tmp_path / "out.rtdc.tmp").exists()

    viol, alerts, info = check_dataset(path)
    assert viol == [], viol
    with dclab.new_dataset(path) as ds:
        assert len(ds) == len(df)
        np.testing.assert_allclose(ds["deform"], df["deform"])
        np.testing.assert_allclose(ds["area_um"], df["area_um"])
        np.testing.assert_array_equal(ds["mask"][2], masks[2])
        # dclab's own features on our file agree with ours
        np.testing.assert_allclose(ds["volume"], df["volume"], rtol=1e-6)
        assert ds.config["imaging"]["pixel size"] == pytest.approx(px)

    with io.read_rtdc(path) as f:
        # extra features survive next to the dclab ones
        for col in ["deform_even", "deform_odd", "volume_rot", "track_id", "perimeter_um_raw"]:
            assert col in f.features
            np.testing.assert_allclose(f[col], df[col])
        assert f.frame_rate_hz == 2000
        np.testing.assert_array_equal(f.contour(3), pts[offs[3]:offs[4]])
        assert f.logs["note"] == ["made by a test"]
        back = f.to_dataframe()
    assert set(df.select_dtypes("number").columns) <= set(back.columns)


def test_write_refuses_incomplete_metadata_and_overwrite(tmp_path):
    df = pd.DataFrame({"deform": [0.1, 0.2]})
    with pytest.raises(ValueError, match="imaging:pixel size"):
        io.write_rtdc(tmp_path / "a.rtdc", df, {"setup:medium": "water"})
    meta = io.make_meta(pixel_size_um=0.34, frame_rate_hz=2000, channel_width_um=20,
                        flow_rate_ul_s=0.04, medium="water", roi_shape=(80, 250))
    io.write_rtdc(tmp_path / "a.rtdc", df, meta)
    with pytest.raises(FileExistsError):
        io.write_rtdc(tmp_path / "a.rtdc", df, meta)
    with pytest.raises(ValueError, match="images are"):
        io.write_rtdc(tmp_path / "b.rtdc", df, meta, images=np.zeros((2, 10, 10), np.uint8))
    assert not (tmp_path / "b.rtdc").exists() and not (tmp_path / "b.rtdc.tmp").exists()


def test_truncated_file_is_a_clear_error(tmp_path):
    src = real_file("blood_rbc_leukocytes.rtdc")
    dst = tmp_path / "cut.rtdc"
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) // 2])
    with pytest.raises(io.RTDCFormatError, match="cut.rtdc"):
        io.read_rtdc(dst)


def test_not_hdf5_and_missing_events(tmp_path):
    p = tmp_path / "text.rtdc"
    p.write_text("hello")
    with pytest.raises(io.RTDCFormatError, match="text.rtdc"):
        io.read_rtdc(p)
    q = tmp_path / "empty.rtdc"
    with h5py.File(q, "w") as h5:
        h5.attrs["imaging:pixel size"] = 0.34
    with pytest.raises(io.RTDCFormatError, match="no 'events'"):
        io.read_rtdc(q)
    with pytest.raises(FileNotFoundError):
        io.read_rtdc(tmp_path / "nope.rtdc")


def test_missing_pixel_size_named(tmp_path):
    p = tmp_path / "nopx.rtdc"
    with h5py.File(p, "w") as h5:
        h5.create_dataset("events/deform", data=np.zeros(3))
    with io.read_rtdc(p) as f:
        with pytest.raises(io.RTDCFormatError, match="imaging:pixel size"):
            _ = f.pixel_size_um
        assert f.frame_rate_hz is None


def test_inconsistent_lengths_detected(tmp_path):
    p = tmp_path / "bad.rtdc"
    with h5py.File(p, "w") as h5:
        h5.create_dataset("events/deform", data=np.zeros(5))
        h5.create_dataset("events/area_um", data=np.zeros(3))
    with pytest.raises(io.RTDCFormatError, match="area_um \\(3 of 5\\)"):
        io.read_rtdc(p)


def test_unknown_compression_filter_named(tmp_path, monkeypatch):
    src = real_file("dcnum_thresh_example.rtdc")  # Zstd-compressed by dcnum
    dst = tmp_path / "z.rtdc"
    shutil.copy(src, dst)
    real_avail = h5py.h5z.filter_avail
    monkeypatch.setattr(h5py.h5z, "filter_avail", lambda fid: False if fid == 32015
                        else real_avail(fid))
    with pytest.raises(io.RTDCFormatError, match="filter id 32015"):
        io.read_rtdc(dst)


@pytest.mark.parametrize("suffix", [".csv", ".h5"])
def test_contour_files_roundtrip(tmp_path, suffix):
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    shapes = [np.column_stack([5 * np.cos(t), 3 * np.sin(t)]),
              np.column_stack([4 * np.cos(t) + 10, 4 * np.sin(t)])]
    table = pd.DataFrame({"time_s": [0.0, 1e-3], "pos_x_um": [0.0, 10.0]})
    with pytest.raises(ValueError, match="clash"):
        io.write_contours(tmp_path / f"bad{suffix}", shapes, table=table.rename(
            columns={"pos_x_um": "x_um"}))
    path = io.write_contours(tmp_path / f"c{suffix}", shapes, unit="um", table=table)
    cs = io.read_contours(path)
    assert len(cs) == 2 and cs.unit == "um"
    np.testing.assert_allclose(cs.points, np.concatenate(shapes))
    m = cs.measure()
    assert m.area_um_raw[0] == pytest.approx(np.pi * 15, rel=1e-3)
    np.testing.assert_allclose(m.time_s, table.time_s)


def test_contour_csv_needs_unit(tmp_path):
    p = tmp_path / "c.csv"
    pd.DataFrame({"contour": [0, 0, 0], "x": [0, 1, 0], "y": [0, 0, 1]}).to_csv(p, index=False)
    with pytest.raises(ValueError, match="no unit"):
        io.read_contours(p)
    cs = io.read_contours(p, unit="px", pixel_size_um=0.5)
    assert cs.measure().area_um_raw[0] == pytest.approx(0.5 * 0.25)
    with pytest.raises(ValueError, match="pixel size"):
        io.read_contours(p, unit="px").measure()


def test_tables_roundtrip(tmp_path):
    df = pd.DataFrame({"a": [1.0, 2.0], "b": [3, 4], "s": ["x", "y"]})
    for suffix in (".csv", ".h5"):
        p = io.write_table(tmp_path / f"t{suffix}", df)
        back = io.read_table(p)
        pd.testing.assert_frame_equal(back, df, check_dtype=False)
    real = io.read_table(real_file("blood_rbc_leukocytes.rtdc"), ["deform"])
    assert list(real.columns) == ["deform"] and len(real) == 18
