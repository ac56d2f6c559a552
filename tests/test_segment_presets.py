"""Presets against the masks Shape-In, dcnum and dcevent stored; granular and touching cells.

Per real file: the event count (where the file tells how many events the tool
found) and, for every stored mask, the IoU with the best of our masks of the
same frame. Synthetic frames: a granular cell whose thin dark rim has gaps and
whose interior is as bright as the background, with dark and bright speckles
(one event, its area), and touching discs (one event by default, two with
``split_touching``).
"""
from __future__ import annotations

import h5py
import hdf5plugin  # noqa: F401
import numpy as np
import pytest

from conftest import real_file
from rtdc_analysis.io.stacks import ArrayStack
from rtdc_analysis.segment import PRESETS, SegmentParams, segment_stack

PX = 0.34
H, W = 80, 250


def _stored(path):
    with h5py.File(path) as h5:
        ev = h5["events"]
        return {"masks": ev["mask"][:] > 0, "frame": ev["frame"][:].astype(np.int64),
                "area_um": ev["area_um"][:].astype(float),
                "nevents": ev["nevents"][:] if "nevents" in ev else None,
                "has_bg": "image_bg" in ev}


def _iou(result, st):
    ours = result.events["frame"].to_numpy()
    iou = np.zeros(len(st["masks"]))
    for i, m in enumerate(st["masks"]):
        for j in np.flatnonzero(ours == st["frame"][i]):
            o = result.masks[j]
            iou[i] = max(iou[i], (o & m).sum() / (o | m).sum())
    return iou


def _segment(name, params):
    path = real_file(name)
    st = _stored(path)
    res = segment_stack(path, background="stored" if st["has_bg"] else "auto", params=params,
                        keep_masks=True)
    return st, res, _iou(res, st)


def test_dcevent_preset_reproduces_cytoshot_watershed_masks_and_counts():
    """cytoshot-test-data: dcevent's watershed segmenter; ``nevents`` gives its count per frame."""
    st, res, iou = _segment("cytoshot-test-data.rtdc", "dcevent")
    frames, first = np.unique(st["frame"], return_index=True)
    ours = np.array([(res.events["frame"].to_numpy() == f).sum() for f in frames])
    np.testing.assert_array_equal(ours, st["nevents"][first])
    assert len(res.events) == st["nevents"][first].sum() == 78
    assert (iou >= 0.95).mean() >= 0.95
    assert (iou == 1.0).sum() >= 38
    # the faint debris grown by the watershed (a threshold misses most of them)
    small = st["area_um"] < 2
    assert (iou[small] >= 0.95).mean() >= 0.9


def test_shapein_preset_on_the_shapein_file_with_stored_background():
    """2020-10_image_bg is complete (index_online 0…4): event count and masks exact."""
    st, res, iou = _segment("2020-10_image_bg.rtdc", "shapein")
    assert len(res.events) == len(st["masks"]) == 5
    assert np.all(iou == 1.0)


@pytest.mark.parametrize("name,min_good", [("mask_contour_reference.rtdc", 8),
                                           ("wide_channel_issue_212.rtdc", 10),
                                           ("blood_rbc_leukocytes.rtdc", 17)])
def test_shapein_preset_on_shapein_excerpts_without_background(name, min_good):
    """Excerpts of Shape-In recordings without image_bg: the background is a median of the
    few stored images with the cells left out. In the blood file one cell touches a
    neighbour that Shape-In's own background kept apart from it (IoU 0.69): 17 of 18."""
    st, res, iou = _segment(name, "shapein")
    assert (iou >= 0.95).sum() >= min_good
    assert np.median(iou) >= 0.98


def test_dcnum_preset_is_exact_and_default_repairs_dcnums_cut_cells():
    st, res, iou = _segment("dcnum_thresh_example.rtdc", "dcnum")
    assert np.all(iou == 1.0) and len(res.events) == 13
    # the default fills two cells whose bright part dcnum's opening cut off (+12, +54 %)
    st, res, iou = _segment("dcnum_thresh_example.rtdc", "default")
    assert res.report["outlines_filled"] == 2
    assert (iou == 1.0).sum() == 10
    ours = res.events.set_index("frame")["area_um"]
    for ev in (4, 8):
        assert ours.loc[st["frame"][ev]].max() > 1.1 * st["area_um"][ev]


def test_default_keeps_granular_and_cut_cells_of_issue_16_whole():
    """wide_channel event 9 (granular, fragmented into 236.5 + 55.7 + 6.0 µm² before) and
    cytoshot frame 104 (its top cut off: 54.5 instead of 62.9 µm²)."""
    st, res, iou = _segment("wide_channel_issue_212.rtdc", "default")
    assert iou[9] >= 0.98
    on9 = res.events[res.events["frame"] == st["frame"][9]]
    overlapping = [j for j in on9.index if (res.masks[j] & st["masks"][9]).any()]
    assert len(overlapping) == 1
    assert res.events.loc[overlapping[0], "area_um"] == pytest.approx(st["area_um"][9], rel=0.02)
    assert res.report["fragments_merged"] >= 1
    st, res, iou = _segment("cytoshot-test-data.rtdc", "default")
    assert iou[2] >= 0.95
    on = res.events[res.events["frame"] == st["frame"][2]]["area_um"].to_numpy()
    assert np.min(np.abs(on - st["area_um"][2])) < 0.05 * st["area_um"][2]


# ----------------------------------------------------------------------------
# synthetic frames
# ----------------------------------------------------------------------------
SS = 4  # supersampling per pixel side


def _grid():
    y, x = np.mgrid[:H * SS, :W * SS]
    return (x + 0.5) / SS - 0.5, (y + 0.5) / SS - 0.5  # pixel-centre coordinates [px]


def _disc_mask(cx, cy, r):
    y, x = np.mgrid[:H, :W]
    return (x - cx) ** 2 + (y - cy) ** 2 <= r * r


def _granular(rng, cx, cy, r):
    """A thin dark rim with three gaps around a background-bright interior with speckles."""
    x, y = _grid()
    rho = np.hypot(x - cx, y - cy)
    phi = np.arctan2(y - cy, x - cx)
    dark = np.zeros_like(rho)
    rim = (rho <= r) & (rho > r - 2.5)
    gaps = np.zeros_like(rim)
    for a in rng.uniform(-np.pi, np.pi) + np.array([0, 2.1, 4.2]):  # three separate gaps
        gaps |= np.abs(np.angle(np.exp(1j * (phi - a)))) < 1.5 / r  # ~3 px wide
    dark[rim & ~gaps] = 35.0
    dark[rim & gaps] = 3.0
    img_dark = dark.reshape(H, SS, W, SS).mean(axis=(1, 3))
    # speckles: 1–2 px dark and bright granules inside, some well below the threshold
    inside = _disc_mask(cx, cy, r - 4)
    yy, xx = np.nonzero(inside)
    pick = rng.choice(len(yy), size=40, replace=False)
    for k, (py, px_) in enumerate(zip(yy[pick], xx[pick])):
        img_dark[py:py + 1 + k % 2, px_:px_ + 1 + (k // 2) % 2] = 25.0 if k % 2 else -25.0
    return img_dark


def _stack(darks, rng, noise=2.0):
    frames, bgs = [], []
    for d in darks:
        bg = 120 + 6 * np.sin(np.linspace(0, 3, W))[None, :] + np.zeros((H, 1))
        frames.append(np.clip(np.rint(bg - d + rng.normal(0, noise, (H, W))), 0, 255))
        bgs.append(np.clip(np.rint(bg), 0, 255))
    return ArrayStack(np.array(frames).astype(np.uint8), frame_rate_hz=2000, pixel_size_um=PX,
                      background=np.array(bgs).astype(np.uint8))


def test_granular_cell_with_gaps_in_its_rim_is_one_event_of_the_right_area():
    rng = np.random.default_rng(16)
    cells = [(rng.uniform(60, 190), rng.uniform(36, 44), rng.uniform(18, 23)) for _ in range(8)]
    darks = [_granular(rng, *c) for c in cells]
    st = _stack(darks, rng)
    truth = np.pi * (np.array([c[2] for c in cells]) * PX) ** 2  # the disc [µm²]
    res = segment_stack(st, background="stored")
    assert len(res.events) == len(cells)
    np.testing.assert_array_equal(res.events["frame_index"].to_numpy(), np.arange(len(cells)))
    np.testing.assert_allclose(res.events["area_um"].to_numpy(), truth, rtol=0.03)
    assert res.report["outlines_filled"] == len(cells)
    # dcnum's pipeline loses these cells or keeps fragments of them
    plain = segment_stack(st, background="stored", params="dcnum")
    per_frame = np.bincount(plain.events["frame_index"], weights=plain.events["area_um"],
                            minlength=len(cells))
    assert np.all(per_frame < 0.8 * truth)
    # splitting touching cells leaves a granular cell whole
    split = segment_stack(st, background="stored", params=PRESETS["default"].replace(
        split_touching=True))
    assert len(split.events) == len(cells)


def _discs(rng, spec):
    """Frames of solid dark discs: spec = list of [(cx, cy, r), …] per frame [px]."""
    x, y = _grid()
    darks = []
    for frame in spec:
        fine = np.zeros_like(x)
        for cx, cy, r in frame:
            fine[np.hypot(x - cx, y - cy) <= r] = 30.0
        darks.append(fine.reshape(H, SS, W, SS).mean(axis=(1, 3)))
    return darks


def test_touching_discs_split_only_on_request_and_single_cells_never():
    rng = np.random.default_rng(7)
    r = 5.0 / PX  # 14.7 px
    pairs = []
    for _ in range(6):
        cx, cy = rng.uniform(60, 150), rng.uniform(30, 50)
        a = rng.uniform(-0.4, 0.4)
        d = rng.uniform(1.6, 1.8) * r
        pairs.append([(cx, cy, r * rng.uniform(0.95, 1.05)),
                      (cx + d * np.cos(a), cy + d * np.sin(a), r * rng.uniform(0.95, 1.05))])
    singles = [[(rng.uniform(60, 190), rng.uniform(35, 45), r * rng.uniform(0.8, 1.3))]
               for _ in range(3)]
    apart = [[(80.3, 40.2, r), (80.3 + 2 * r + 3.4, 39.6, r)]]  # a 3 px gap
    st = _stack(_discs(rng, pairs + singles + apart), rng, noise=2.5)
    kinds = ["pair"] * len(pairs) + ["single"] * len(singles) + ["apart"]

    default = segment_stack(st, background="stored")
    n_default = np.bincount(default.events["frame_index"], minlength=len(kinds))
    expected_default = [1 if k in ("pair", "single") else 2 for k in kinds]
    np.testing.assert_array_equal(n_default, expected_default)

    split = segment_stack(st, background="stored",
                          params=SegmentParams(fill_outlines=True, split_touching=True))
    n_split = np.bincount(split.events["frame_index"], minlength=len(kinds))
    np.testing.assert_array_equal(n_split, [1 if k == "single" else 2 for k in kinds])
    assert split.report["touching_split"] == len(pairs)
    # the two halves of a pair share its pixels (less the one-pixel cut line)
    ev = split.events
    for i in range(len(pairs)):
        a = ev.loc[ev["frame_index"] == i, "area_um_raw"].to_numpy()
        whole = default.events.loc[default.events["frame_index"] == i, "area_um_raw"].iloc[0]
        assert a.sum() == pytest.approx(whole, rel=0.06)
        assert a.min() > 0.7 * a.max()


def test_elongated_cells_are_not_split():
    """Deformed cells (ellipses up to 2:1, slightly bullet-shaped) keep one event."""
    rng = np.random.default_rng(3)
    x, y = _grid()
    darks = []
    for _ in range(6):
        cx, cy = rng.uniform(60, 190), rng.uniform(35, 45)
        a, b = rng.uniform(14, 22), rng.uniform(9, 12)
        u = (x - cx) / a
        # bullet: the rear half wider than the front
        v = (y - cy) / (b * (1 + 0.15 * np.clip(-u, -1, 1)))
        fine = np.where(u * u + v * v <= 1, 30.0, 0.0)
        darks.append(fine.reshape(H, SS, W, SS).mean(axis=(1, 3)))
    st = _stack(darks, rng, noise=2.5)
    res = segment_stack(st, background="stored",
                        params=PRESETS["default"].replace(split_touching=True))
    np.testing.assert_array_equal(np.bincount(res.events["frame_index"], minlength=6), 1)
    assert res.report["touching_split"] == 0


def test_new_parameters_validate():
    from rtdc_analysis.errors import InputError

    with pytest.raises(InputError):
        SegmentParams(segmenter="otsu")
    with pytest.raises(InputError):
        SegmentParams(split_neck_ratio=1.5)
    with pytest.raises(InputError):
        SegmentParams(outline_loss=0)
    with pytest.raises(InputError):
        SegmentParams(watershed_bg_level=7)


def test_cli_split_touching_flag(tmp_path):
    import argparse

    from rtdc_analysis.cli import segment as cli_segment

    parser = argparse.ArgumentParser()
    cli_segment.add_arguments(parser)
    args = parser.parse_args(["in.tif", "-o", str(tmp_path / "o.csv"), "--split-touching",
                              "--no-fill-outlines", "--preset", "dcevent"])
    p = cli_segment._params(args)
    assert p.split_touching and not p.fill_outlines and p.segmenter == "watershed"
