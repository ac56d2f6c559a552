"""Segmentation: stored masks and features of real recordings, dcnum on the same frames,
pixelation bias on synthetic cells, and the awkward frames of real life."""
from __future__ import annotations

import argparse

import h5py
import hdf5plugin  # noqa: F401
import numpy as np
import pytest

from conftest import real_file
from rtdc_analysis.io.stacks import ArrayStack, save_stack
from rtdc_analysis.segment import PRESETS, SegmentParams, segment_stack
from rtdc_analysis.synth import Channel, Optics, cell_contour, flow_scene, render_frames

PX = 0.34


def _stored(path, names):
    with h5py.File(path) as h5:
        ev = h5["events"]
        masks = ev["mask"][:] > 0
        feats = {k: ev[k][:].astype(float) for k in names if k in ev}
        frame = ev["frame"][:].astype(np.int64)
    return masks, feats, frame


def _best_match(result, masks, frame):
    """For every stored mask: IoU with the best of our masks of the same camera frame."""
    ours_frame = result.events["frame"].to_numpy()
    iou = np.zeros(len(masks))
    which = np.full(len(masks), -1)
    for i, m in enumerate(masks):
        for j in np.flatnonzero(ours_frame == frame[i]):
            o = result.masks[j]
            v = (o & m).sum() / (o | m).sum()
            if v > iou[i]:
                iou[i], which[i] = v, j
    return iou, which


FEATURES = ("area_um", "deform", "pos_x", "pos_y", "area_msd", "area_ratio", "inert_ratio_cvx",
            "inert_ratio_raw", "inert_ratio_prnc", "tilt", "size_x", "size_y", "volume",
            "deform_raw", "area_um_raw", "per_um_raw", "per_ratio", "eccentr_prnc")


def test_dcnum_recording_masks_and_features_are_reproduced():
    """dcnum_thresh_example was segmented by dcnum (thresh −6, disk 2, bg_off)."""
    path = real_file("dcnum_thresh_example.rtdc")
    masks, feats, frame = _stored(path, FEATURES)
    res = segment_stack(path, background="stored", params="dcnum", keep_masks=True)
    iou, which = _best_match(res, masks, frame)
    assert np.all(iou == 1.0)
    # two stored events share one camera frame each: the repeated image is skipped
    assert res.report["frames_duplicate"] == 2
    assert len(set(which.tolist())) == len(masks)
    ev = res.events.iloc[which]
    # an isotropic object (equal principal moments, here a 13-px debris) has no defined
    # tilt, and dcnum's eccentricity there is the square root of a rounding error
    defined = feats["inert_ratio_prnc"] > 1 + 1e-6
    assert (~defined).sum() == 1
    for k, ref in feats.items():
        got = ev[k].to_numpy()
        if k == "eccentr_prnc":
            np.testing.assert_allclose(got[~defined], 0, atol=1e-5)
        if k in ("tilt", "eccentr_prnc"):
            got, ref = got[defined], ref[defined]
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12, err_msg=k)


def test_shapein_recording_masks_are_reproduced():
    """Shape-In's online segmentation: threshold −6, closing with a 5 × 5 ellipse."""
    path = real_file("2020-10_image_bg.rtdc")
    masks, feats, frame = _stored(path, ("area_um", "deform", "pos_x", "pos_y",
                                         "inert_ratio_cvx", "inert_ratio_raw", "area_msd"))
    res = segment_stack(path, background="stored", params="shapein", keep_masks=True)
    iou, which = _best_match(res, masks, frame)
    assert (iou >= 0.99).mean() >= 0.95 and iou.min() == 1.0
    ev = res.events.iloc[which]
    for k, ref in feats.items():  # Shape-In stores float32
        np.testing.assert_allclose(ev[k].to_numpy(), ref, rtol=2e-6, atol=1e-5, err_msg=k)


def test_dcevent_recording_agrees_with_closing_preset():
    """cytoshot-test-data was made by dcevent's *watershed* segmenter (closing disk 5),
    which this package does not reproduce exactly; the masks of real cells (≥ 2 µm²) still
    agree to a median IoU of 0.99 with the closing-5 preset."""
    path = real_file("cytoshot-test-data.rtdc")
    masks, feats, frame = _stored(path, ("area_um",))
    res = segment_stack(path, background="stored", params="dcevent", keep_masks=True)
    iou, _ = _best_match(res, masks, frame)
    cells = feats["area_um"] >= 2
    assert np.median(iou[cells]) >= 0.99
    assert (iou[cells] >= 0.95).mean() >= 0.8


def test_masks_equal_dcnum_segmenter_on_synthetic_frames():
    """dcnum's SegmentThresh (threshold, clear border, fill holes, disk-2 opening, > 10 px)
    on the same background-corrected frames, touching and border-cut cells included."""
    from dcnum.segm.segm_thresh import SegmentThresh

    from rtdc_analysis.background import SparseMedianBackground

    s = flow_scene(80, frame_rate_hz=2000, roi_shape_px=(80, 250), cells_per_frame=2.5,
                   velocity_m_s=0.05, avoid_overlap=False, seed=7)
    st = s.as_stack()
    bg = SparseMedianBackground.compute(st, kernel_size=80)
    res = segment_stack(st, background=bg, params="dcnum", keep_masks=True)
    seg = SegmentThresh(thresh=-6, kwargs_mask={"clear_border": True, "fill_holes": True,
                                                "closing_disk": 2})
    c = bg.get(0, len(s.frames), s.frames)
    ref = []
    for i, f in enumerate(s.frames):
        corr = f.astype(np.int16) - c.images[c.which[i]]
        lab = seg.segment_single_with_labeling(corr, bg_off=c.bg_off[i])
        ref += [(i, lab == j) for j in range(1, lab.max() + 1) if (lab == j).sum() > 10]
    assert len(ref) == len(res.events) > 100
    fi = res.events["frame_index"].to_numpy()
    same = [any(np.array_equal(res.masks[j], m) for j in np.flatnonzero(fi == i))
            for i, m in ref]
    assert all(same)


@pytest.mark.parametrize("radius_um,elongation", [(4.0, 0.1), (5.0, 0.2), (7.0, 0.3)])
def test_synthetic_area_and_deformation_within_pixelation_bias(radius_um, elongation):
    """Against the truth: D is biased by what dclab's pixelation correction predicts, and
    the area equals that of the ideal pixel-centre mask of the true contour."""
    from dclab.features.emodulus.pxcorr import corr_deform_with_area_um
    from matplotlib.path import Path

    from rtdc_analysis.contour import measure_masks
    from rtdc_analysis.synth import truth_measures

    rng = np.random.default_rng(int(radius_um * 10))
    conts = [[cell_contour(radius_um, elongation=elongation,
                           centre_um=(rng.uniform(30, 50), 13.5 + rng.uniform(-1, 1)))]
             for _ in range(30)]
    frames, bg = render_frames(conts, optics=Optics(texture_amplitude=0), channel=Channel(),
                               seed=1)
    st = ArrayStack(frames, frame_rate_hz=2000, pixel_size_um=PX,
                    background=np.clip(np.rint(bg), 0, 255))
    res = segment_stack(st, background="stored", params="dcnum")
    assert len(res.events) == 30
    truth = truth_measures([c[0] for c in conts])
    ev = res.events
    bias = ev["deform"].to_numpy() - truth["deform"].to_numpy()
    predicted = corr_deform_with_area_um(ev["area_um"].to_numpy(), px_um=PX)
    assert abs(np.mean(bias - predicted)) < 0.0015
    yy, xx = np.mgrid[:80, :250]
    pts = np.column_stack([xx.ravel(), yy.ravel()])
    ideal = np.array([Path(c[0] / PX).contains_points(pts).reshape(80, 250) for c in conts])
    ref = measure_masks(ideal, PX)
    ratio = ev["area_um"].to_numpy() / ref["area_um"].to_numpy()
    assert abs(np.mean(ratio) - 1) < 0.01
    np.testing.assert_allclose(ev["pos_x"], truth["pos_x"], atol=0.1)
    np.testing.assert_allclose(ev["pos_y"], truth["pos_y"], atol=0.1)


def _awkward_stack():
    """Frames 0 … 12: empty, cell, repeat of 1, touching pair, border-cut cell, debris,
    saturated, dark, unreadable, garbage, three cells, empty, shadow over 60 % of it."""
    R = 5.0
    y = 13.5
    scenes = [
        [],
        [cell_contour(R, centre_um=(40, y))],
        [cell_contour(R, centre_um=(40, y))],
        [cell_contour(R, centre_um=(30, y)), cell_contour(R, centre_um=(30 + 2 * R, y))],
        [cell_contour(R, centre_um=(1.0, y))],
        [cell_contour(0.95, centre_um=(40, y))],  # ~1–1.7 µm² after pixelation
        [], [], [], [],
        [cell_contour(4.0, centre_um=(x, y + dy)) for x, dy in ((15, 0), (42, 2), (70, -2))],
        [], [],
    ]
    frames, bg = render_frames(scenes, optics=Optics(texture_amplitude=0), channel=Channel(),
                               seed=11)
    frames[2] = frames[1]
    frames[6] = 255
    frames[6, :5] = 200
    frames[7] = (frames[7] * 0.1).astype(np.uint8)
    frames[9] = np.random.default_rng(0).integers(0, 256, frames[9].shape)
    frames[12, 32:] -= 20  # a shadow below the top rows that set the brightness offset
    bad = np.zeros(len(frames), bool)
    bad[8] = True
    number = np.arange(len(frames))
    number[2] = 1  # the same camera frame stored twice
    return ArrayStack(frames, frame_rate_hz=2000, pixel_size_um=PX, bad=bad,
                      frame_number=number, background=np.clip(np.rint(bg), 0, 255))


def test_awkward_frames_are_counted_not_fatal():
    res = segment_stack(_awkward_stack(), background="stored")
    r = res.report
    assert r["frames"] == 13
    assert r["frames_unreadable"] == 1
    assert r["frames_duplicate"] == 1
    assert r["frames_saturated"] == 1
    assert r["frames_dark"] == 1
    assert r["frames_corrupt"] == 1
    assert r["frames_too_much_foreground"] == 1
    assert r["frames_segmented"] == 7
    assert r["debris_dropped"] == 1
    assert r["frames_with_border_cut"] == 1
    assert r["suspect_merged"] == 1
    per_frame = res.events.groupby("frame_index").size().to_dict()
    assert per_frame == {1: 1, 3: 1, 10: 3}  # the touching pair is one (flagged) blob
    assert r["frames_empty"] == 4  # frames 0, 4 (cut cell), 5 (debris), 11
    assert sorted(res.frame_flags["dark"]) == [7]
    assert sorted(res.frame_flags["saturated"]) == [6]
    assert sorted(res.frame_flags["corrupt"]) == [9]
    assert sorted(res.frame_flags["too_much_foreground"]) == [12]
    assert "unreadable" in res.summary() or "skipped" in res.summary()
    # with chunks of one frame the counts are the same (duplicates across chunks too)
    res1 = segment_stack(_awkward_stack(), background="stored", chunk_size=1)
    assert {k: v for k, v in res1.report.items() if k not in ("seconds", "frames_per_s")} == \
        {k: v for k, v in r.items() if k not in ("seconds", "frames_per_s")}


def test_chunks_workers_and_tiff_give_the_same_events(tmp_path):
    s = flow_scene(120, frame_rate_hz=5000, roi_shape_px=(80, 300), cells_per_frame=2,
                   velocity_m_s=0.1, seed=3)
    ref = segment_stack(s, background="sparsemed")
    cols = ["frame", "time", "pos_x", "pos_y", "area_um", "deform", "deform_even"]
    for kw in ({"chunk_size": 17}, {"chunk_size": 25, "workers": 2}):
        got = segment_stack(s, background="sparsemed", **kw)
        np.testing.assert_allclose(got.events[cols].to_numpy(), ref.events[cols].to_numpy())
        np.testing.assert_array_equal(got.contours[0], ref.contours[0])
    p = save_stack(tmp_path / "s.tif", s.frames, frame_rate_hz=5000)
    got = segment_stack(p, background="sparsemed", pixel_size_um=PX)
    np.testing.assert_allclose(got.events[cols].to_numpy(), ref.events[cols].to_numpy())
    assert len(ref.events) > 150


def test_rtdc_output_opens_in_dclab_with_parameters(tmp_path):
    import dclab
    from dclab.rtdc_dataset.check import check_dataset

    s = flow_scene(60, frame_rate_hz=5000, roi_shape_px=(80, 250), cells_per_frame=1.5,
                   velocity_m_s=0.1, seed=4)
    params = PRESETS["default"].replace(threshold=-7.0)
    res = segment_stack(s, background="sparsemed", params=params, keep_masks=True)
    out = res.to_rtdc(tmp_path / "ev.rtdc", channel_width_um=20, flow_rate_ul_s=0.04,
                      medium="CellCarrierB")
    violations, _, _ = check_dataset(out)
    assert violations == []
    with dclab.new_dataset(out) as ds:
        assert len(ds) == len(res.events)
        np.testing.assert_allclose(ds["deform"], res.events["deform"])
        np.testing.assert_allclose(ds["area_um"], res.events["area_um"])
        assert ds.config["imaging"]["pixel size"] == pytest.approx(PX)
        # dclab recomputes the area from the stored contours: it agrees with ours
        np.testing.assert_allclose(ds["area_msd"], res.events["area_msd"])
    with h5py.File(out) as h5:
        assert h5.attrs["user:segment threshold"] == -7.0
        assert "rtdc-analysis-segment" in h5["logs"]
        assert h5["events/mask"].shape[0] == len(res.events)
    with pytest.raises(ValueError, match="channel width"):
        res.to_rtdc(tmp_path / "x.rtdc")


def test_params_validate():
    with pytest.raises(ValueError, match="negative"):
        SegmentParams(threshold=3)
    with pytest.raises(ValueError, match="morphology"):
        SegmentParams(morphology="blur")
    with pytest.raises(ValueError, match="pixel size"):
        segment_stack(np.zeros((3, 20, 20), np.uint8), background="stored")


def test_cli_segment(tmp_path, capsys):
    from rtdc_analysis.cli import segment as cli

    s = flow_scene(80, frame_rate_hz=5000, roi_shape_px=(80, 250), cells_per_frame=1.5,
                   velocity_m_s=0.1, seed=6)
    raw = s.to_rtdc(tmp_path / "raw.rtdc")
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    out = tmp_path / "events.csv"
    assert cli.run(parser.parse_args([str(raw), "-o", str(out)])) == 0
    text = capsys.readouterr().out
    assert "frames" in text and "events" in text
    # --quiet: nothing but warnings and errors
    assert cli.run(parser.parse_args([str(raw), "-o", str(out), "--quiet", "--overwrite"])) == 0
    assert capsys.readouterr().out == ""
    import pandas as pd

    tab = pd.read_csv(out)
    ref = segment_stack(raw)
    np.testing.assert_allclose(tab["deform"], ref.events["deform"])
    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.errors import InputError

    with pytest.raises(InputError, match="exists"):
        cli.run(parser.parse_args([str(raw), "-o", str(out), "--quiet"]))
    # the registered sub-command of the rtdc-analysis program
    from rtdc_analysis.cli import main

    assert main(["segment", str(raw), "-o", str(tmp_path / "e.rtdc"), "--quiet"]) == 0
    assert main(["track", str(tmp_path / "e.rtdc"), "--quiet"]) == 0
    assert (tmp_path / "e_tracked.rtdc").exists() and (tmp_path / "e_tracks.csv").exists()
    tif = save_stack(tmp_path / "s.tif", s.frames)  # no frame rate stored
    with pytest.raises(CLIError, match="frame rate"):
        cli.run(parser.parse_args([str(tif), "-o", str(tmp_path / "t.csv"), "--quiet",
                                   "--pixel-size-um", "0.34"]))


def test_long_chunks_beyond_the_flood_fill_row_limit():
    """One chunk of 900 frames of 80 rows is > 65536 rows of tall image (OpenCV's limit)."""
    c = [[]] * 899 + [[cell_contour(5.0, centre_um=(20, 13.5))]]
    frames, bg = render_frames(c[-2:], optics=Optics(texture_amplitude=0),
                               channel=Channel(roi_shape_px=(80, 120)), seed=2)
    frames = np.concatenate([np.repeat(frames[:1], 899, axis=0), frames[1:]])
    st = ArrayStack(frames, frame_rate_hz=1000, pixel_size_um=PX,
                    background=np.clip(np.rint(bg), 0, 255))
    res = segment_stack(st, background="stored", chunk_size=900, params="dcnum")
    small = segment_stack(st, background="stored", chunk_size=50, params="dcnum")
    assert res.events["frame_index"].tolist() == [899]
    np.testing.assert_allclose(res.events["area_um"], small.events["area_um"])
    assert res.report["frames_empty"] == small.report["frames_empty"] == 899


def test_corrupt_chunk_in_an_rtdc_recording_is_skipped_and_counted(tmp_path):
    """A damaged HDF5 chunk mid-recording: its frames are reported, the rest is segmented.

    gzip detects the damage (h5py raises: "unreadable"). hdf5plugin's Zstd filter
    is not tested here: on garbage input it may return garbage frames (which the
    frame checks catch as dark/corrupt) or crash the interpreter outright."""
    compression = "gzip"
    from rtdc_analysis.io import write_rtdc

    s = flow_scene(150, frame_rate_hz=5000, roi_shape_px=(80, 250), cells_per_frame=1.5,
                   velocity_m_s=0.1, seed=8)
    feats = {"frame": np.arange(150), "time": np.arange(150) / 5000}
    good = write_rtdc(tmp_path / "good.rtdc", feats, s.rtdc_meta(), images=s.frames)
    bad = write_rtdc(tmp_path / "bad.rtdc", feats, s.rtdc_meta(), images=s.frames,
                     compression=compression)
    with h5py.File(bad) as h5:
        ds = h5["events/image"]
        assert ds.chunks[0] < 150  # several chunks: damage the second one
        info = ds.id.get_chunk_info(1)
        first, n_bad = ds.chunks[0], min(ds.chunks[0], 150 - ds.chunks[0])
    with open(bad, "r+b") as fh:  # garbage in place of the compressed frames
        fh.seek(info.byte_offset)
        fh.write(bytes(np.random.default_rng(0).integers(0, 256, info.size, dtype=np.uint8)))
    ref = segment_stack(good, background="sparsemed")
    res = segment_stack(bad, background="sparsemed")
    r = res.report
    kinds = ("unreadable", "dark", "saturated", "corrupt", "too_much_foreground")
    assert sum(r[f"frames_{k}"] for k in kinds) == n_bad
    flagged = sorted(i for k in kinds for i in res.frame_flags.get(k, []))
    assert flagged == list(range(first, first + n_bad))
    assert r["frames_unreadable"] == n_bad
    assert len(res.frame_flags["unreadable_reasons"]) == n_bad
    keep = ~ref.events["frame_index"].between(first, first + n_bad - 1)
    assert keep.sum() == len(res.events) > 30
