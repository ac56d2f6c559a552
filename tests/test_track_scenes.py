"""Tracking that survives real scenes: overtaking, merged blobs, missed frames; no false links.

The truth is the synthetic scene's (rendered, segmented by our segmenter):
an event is a sighting of a cell when it lies on the cell and the cell touches
no other one in that frame (:meth:`SyntheticStack.identities`).
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import io, segment, synth, track
from rtdc_analysis.cli import main

from conftest import REAL_FILES, real_file


@pytest.fixture(scope="module")
def crowded():
    """Wide field of view at 10 kHz, 2.5 cells in view, speeds 0.1–0.2 m/s (up to 2×)."""
    scene = synth.flow_scene(700, frame_rate_hz=10_000, roi_shape_px=(80, 1000),
                             pixel_size_um=0.34, cells_per_frame=2.5, velocity_m_s=0.15,
                             velocity_range_m_s=(0.1, 0.2), y_spread_um=3.0, avoid_overlap=False,
                             missed_fraction=0.02, seed=11)
    result = segment.segment_stack(scene)
    return scene, result, scene.identities(result.events)


def test_scene_has_overtaking_and_merges(crowded):
    scene, result, true_id = crowded
    touching = scene.touching()
    assert touching[scene.truth["visible"].to_numpy()].mean() > 0.05  # cells do merge
    # fast cells pass slow ones: the order along x of some pair of cells changes
    truth = scene.truth
    v = truth.groupby("track_id")["velocity_m_s"].first()
    assert v.max() / v.min() > 1.6
    assert (true_id < 0).sum() > 0.03 * len(true_id)  # merged blobs are in the events


def test_split_and_merge_rates_within_goal(crowded):
    scene, result, true_id = crowded
    linked = track.link(result)  # a SegmentResult, as segment_stack returns it
    s = track.identity_scores(linked["track_id"], true_id)
    assert s["cells"] >= 60
    assert s["split_rate"] <= 0.02, s
    assert s["merge_rate"] <= 0.02, s
    assert linked.attrs["linked"] and linked.attrs["gaps_closed"] > 0
    # without gap closing the same events split many cells (the goal is not met by
    # the frame-by-frame step alone): the test can fail
    off = track.link(result, params=track.TrackParams(max_close_gap_frames=0))
    assert track.identity_scores(off["track_id"], true_id)["split_rate"] > 0.05
    # detection recall of the isolated, uncut sightings
    tr = scene.truth
    isolated = (tr["visible"] & ~tr["cut_by_border"]).to_numpy() & ~scene.touching()
    row = scene.match(result.events)
    found = np.zeros(len(tr), bool)
    found[row[row >= 0]] = True
    assert found[isolated].mean() > 0.99


def test_link_accepts_segment_result_or_its_table(crowded):
    _, result, _ = crowded
    a = track.link(result)
    b = track.link(result.events, frame_rate_hz=result.meta.get("imaging:frame rate"))
    np.testing.assert_array_equal(a["track_id"], b["track_id"])
    with pytest.raises(Exception, match="DataFrame"):
        track.link([1, 2, 3])


def test_identity_kept_when_a_fast_cell_overtakes_through_a_merge():
    """Two cells, one twice as fast, at nearly the same height: the blob frames are bridged."""
    fps = 10_000.0
    f = np.arange(60)
    t = f / fps
    slow = pd.DataFrame({"frame": f, "time": t, "pos_x": 100.0 + 1e5 * t, "pos_y": 12.0,
                         "area_um": 80.0, "deform": 0.02, "cell": 0})
    fast = pd.DataFrame({"frame": f, "time": t, "pos_x": 20.0 + 2e5 * t, "pos_y": 13.5,
                         "area_um": 110.0, "deform": 0.03, "cell": 1})
    ev = pd.concat([slow, fast], ignore_index=True)
    gap = (ev["pos_x"].where(ev["cell"] == 0).groupby(ev["frame"]).transform("max")
           - ev["pos_x"].where(ev["cell"] == 1).groupby(ev["frame"]).transform("max")).abs()
    merged = gap < 12.0  # outlines touch: one blob instead of two cells
    assert merged.sum() >= 4
    blob = ev[merged].groupby("frame").agg(time=("time", "first"), pos_x=("pos_x", "mean"),
                                           pos_y=("pos_y", "mean"), area_um=("area_um", "sum"),
                                           deform=("deform", "mean")).reset_index()
    blob["cell"] = -1
    scene = pd.concat([ev[~merged], blob], ignore_index=True).sort_values("frame")
    linked = track.link(scene)
    s = track.identity_scores(linked["track_id"], scene["cell"])
    assert s["split_cells"] == 0 and s["merged_tracks"] == 0, s
    tab = track.tracks_table(linked)
    two = tab[tab["n_events"] > 5].sort_values("velocity_m_s")
    np.testing.assert_allclose(two["velocity_m_s"].to_numpy(), [0.1, 0.2], rtol=1e-9)


@pytest.mark.parametrize("name", REAL_FILES)
def test_recordings_without_multi_frame_sightings_link_nothing(name, tmp_path, capsys):
    path = real_file(name)
    with io.read_rtdc(path) as f:
        events = f.to_dataframe(["frame", "pos_x", "pos_y", "area_um", "deform"])
        rate = f.frame_rate_hz
    events["time"] = events["frame"] / (rate or 1000.0)
    linked = track.link(events)
    assert linked.attrs["linked"] is False
    assert "no multi-frame sightings" in linked.attrs["not_linked_reason"]
    assert linked["track_id"].nunique() == len(events)  # every event on its own
    assert (linked["track_index"] == 0).all()
    out = tmp_path / "t.csv"
    code = main(["track", str(path), "-o", str(out), "--tracks", str(tmp_path / "tt.csv"),
                 "--frame-rate-hz", str(rate or 1000.0)])
    assert code == 1 and not out.exists()
    assert "no multi-frame sightings" in capsys.readouterr().err


def test_backward_and_implausible_velocities_flagged_not_averaged():
    fps = 10_000.0
    rows = []
    for cell, (x0, v_um_s, y) in enumerate([(10, 1e5, 10), (15, 1.1e5, 14), (20, 0.9e5, 18),
                                            (300, -1e5, 22), (5, 3.5e5, 26)]):
        f = np.arange(8) + 30 * cell
        rows.append(pd.DataFrame({"frame": f, "time": f / fps, "pos_x": x0 + v_um_s * (f - f[0]) / fps,
                                  "pos_y": float(y), "area_um": 80.0, "track_id": cell}))
    tab = track.tracks_table(pd.concat(rows, ignore_index=True))
    assert tab["flags"].tolist() == ["", "", "", "backward;backward step", "implausible velocity"]
    # the typical velocity is the median of the three plausible tracks, not of all five
    assert track.typical_velocity_m_s(tab) == pytest.approx(0.1, rel=1e-9)
