"""Tracking against known identities: synthetic flows with missed detections and crossings."""
from __future__ import annotations

import argparse

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis.track import (TrackParams, estimate_velocity_um_s, link, link_scores,
                                 tracks_table)
from rtdc_analysis.synth import flow_scene


def _noisy_events(scene, seed=0):
    """Detected sightings of a truth table with measurement noise, as segment() gives them."""
    tr = scene.truth[scene.truth["visible"] & ~scene.truth["cut_by_border"]].reset_index(
        drop=True)
    rng = np.random.default_rng(seed)
    ev = tr[["frame", "time", "pos_x", "pos_y", "area_um", "deform"]].copy()
    ev["pos_x"] += rng.normal(0, 0.1, len(ev))
    ev["pos_y"] += rng.normal(0, 0.1, len(ev))
    ev["area_um"] *= 1 + rng.normal(0, 0.02, len(ev))
    ev["deform"] += rng.normal(0, 0.003, len(ev))
    return ev, tr


def _crossings(tr):
    """Pairs of cells that overtake each other while both are in view (straight x(t) lines)."""
    g = tr.groupby("track_id")
    t0, t1 = g["time"].min().to_numpy(), g["time"].max().to_numpy()
    first = g.apply(lambda d: d.loc[d["time"].idxmin(), "pos_x"], include_groups=False)
    x0 = first.to_numpy()
    v = g["velocity_m_s"].first().to_numpy() * 1e6
    lo = np.maximum(t0[:, None], t0[None, :])
    hi = np.minimum(t1[:, None], t1[None, :])

    def gap(t):
        return (x0[:, None] + v[:, None] * (t - t0[:, None])) - (
            x0[None, :] + v[None, :] * (t - t0[None, :]))

    swap = (hi > lo) & (np.sign(gap(lo)) * np.sign(gap(hi)) < 0)
    return int(np.triu(swap, 1).sum())


GRID = [(fps, v, dens) for fps in (5_000, 20_000) for v in (0.05, 0.1, 0.2) for dens in (1, 3)]


@pytest.mark.parametrize("fps,velocity,density", GRID)
def test_links_are_correct_with_missed_detections_and_crossings(fps, velocity, density):
    scene = flow_scene(1500, frame_rate_hz=fps, roi_shape_px=(80, 1000),
                       cells_per_frame=density, velocity_m_s=velocity, velocity_spread=0.1,
                       missed_fraction=0.05, avoid_overlap=False, render=False, seed=1)
    ev, tr = _noisy_events(scene)
    out = link(ev)
    sc = link_scores(out["track_id"].to_numpy(), tr["track_id"].to_numpy(),
                     tr["frame"].to_numpy())
    assert sc["precision"] >= 0.99, sc
    assert sc["recall"] >= 0.99, sc
    assert out["track_id"].min() >= 0
    np.testing.assert_array_equal(out.index, ev.index)  # row order is kept


def test_the_grid_contains_crossings_and_gaps():
    scene = flow_scene(1500, frame_rate_hz=5_000, roi_shape_px=(80, 1000), cells_per_frame=3,
                       velocity_m_s=0.1, velocity_spread=0.1, missed_fraction=0.05,
                       avoid_overlap=False, render=False, seed=1)
    tr = scene.truth[~scene.truth["cut_by_border"]]
    assert _crossings(tr) >= 5
    assert (~tr["visible"]).sum() >= 50


def test_rendered_flow_segmented_and_linked():
    from rtdc_analysis.segment import segment_stack

    scene = flow_scene(400, frame_rate_hz=10_000, roi_shape_px=(80, 800), cells_per_frame=2,
                       velocity_m_s=0.1, velocity_spread=0.05, missed_fraction=0.03, seed=2)
    res = segment_stack(scene, background="sparsemed")
    ev = res.events
    match = scene.match(ev)
    assert (match >= 0).mean() >= 0.99
    true_id = np.where(match >= 0, scene.truth["track_id"].to_numpy()[np.maximum(match, 0)],
                       -1)
    out = link(ev)
    sc = link_scores(out["track_id"].to_numpy(), true_id, ev["frame"].to_numpy())
    assert sc["precision"] >= 0.99 and sc["recall"] >= 0.99, sc
    tab = tracks_table(out)
    truth_v = scene.truth.groupby("track_id")["velocity_m_s"].first()
    # per-track velocity from the fit of x(t) against the true velocity of that cell
    majority = pd.Series(true_id).groupby(out["track_id"].to_numpy()).agg(
        lambda s: s.mode().iloc[0])
    long = tab[tab["n_events"] >= 5]
    rel = long["velocity_m_s"].to_numpy() / truth_v.reindex(
        majority.reindex(long["track_id"]).to_numpy()).to_numpy() - 1
    assert np.median(np.abs(rel)) < 0.005


def test_velocity_estimate_and_tracks_table():
    scene = flow_scene(1000, frame_rate_hz=10_000, roi_shape_px=(80, 1000), cells_per_frame=2,
                       velocity_m_s=0.15, velocity_spread=0.05, render=False, seed=3)
    ev, tr = _noisy_events(scene)
    v = estimate_velocity_um_s(ev["frame"].to_numpy(), ev["time"].to_numpy(),
                               ev["pos_x"].to_numpy(), ev["pos_y"].to_numpy(),
                               ev["area_um"].to_numpy())
    assert v * 1e-6 == pytest.approx(np.median(tr.groupby("track_id")["velocity_m_s"].first()),
                                     rel=0.03)
    out = link(ev)
    tab = tracks_table(out)
    assert tab["n_events"].sum() == len(ev)
    assert (tab["first_frame"] <= tab["last_frame"]).all()
    assert {"velocity_m_s", "area_um_mean", "deform_mean", "n_missed"} <= set(tab.columns)
    # per-sighting velocity from neighbours equals the cell's velocity
    true_v = tr["velocity_m_s"].to_numpy()
    ok = np.isfinite(out["velocity_um_s"])
    np.testing.assert_allclose(np.median(out["velocity_um_s"][ok] * 1e-6 / true_v[ok]), 1,
                               atol=0.003)


def _line(frames, x0=10.0, v_um_per_frame=8.0, y=10.0, fps=1000.0):
    f = np.asarray(frames)
    return pd.DataFrame({"frame": f, "time": f / fps, "pos_x": x0 + v_um_per_frame * f,
                         "pos_y": np.full(len(f), y), "area_um": 50.0, "deform": 0.02})


def test_missed_frame_gap_and_track_ends():
    ev = _line([0, 1, 2, 4, 5, 6])  # frame 3 missed
    assert link(ev)["track_id"].nunique() == 1
    assert tracks_table(link(ev))["n_missed"].tolist() == [1]
    split = link(ev, params=TrackParams(max_gap_frames=0, max_close_gap_frames=0))
    assert split["track_id"].nunique() == 2
    # the frame-by-frame step alone splits it; gap closing joins the two pieces again
    joined = link(ev, params=TrackParams(max_gap_frames=0))
    assert joined["track_id"].nunique() == 1 and joined.attrs["gaps_closed"] == 1
    assert joined["track_index"].tolist() == list(range(6))
    # two cells at different heights in the same frames stay apart
    two = pd.concat([_line(range(8)), _line(range(8), x0=14, y=16)], ignore_index=True)
    out = link(two)
    assert out.groupby("track_id")["pos_y"].nunique().max() == 1
    assert out["track_id"].nunique() == 2
    assert (out.groupby("track_id")["track_index"].max() == 7).all()


def test_bad_rows_and_missing_columns():
    ev = _line(range(5))
    ev.loc[2, "pos_x"] = np.nan
    out = link(ev)
    assert out.loc[2, "track_id"] == -1
    assert out.loc[[0, 1, 3, 4], "track_id"].nunique() == 1
    with pytest.raises(ValueError, match="pos_y"):
        link(ev.drop(columns="pos_y"))
    with pytest.raises(ValueError, match="frame_rate_hz"):
        link(ev.drop(columns="time"))
    assert len(link(ev.iloc[:0])) == 0


def test_link_scores_counts():
    s = link_scores([0, 0, 1, 1], [5, 5, 5, 5], [0, 1, 2, 3])
    assert s["links_made"] == 2 and s["links_true"] == 3 and s["links_correct"] == 2
    assert s["precision"] == 1 and s["recall"] == pytest.approx(2 / 3)


def test_cli_track(tmp_path, capsys):
    from rtdc_analysis.cli import track as cli

    scene = flow_scene(300, frame_rate_hz=10_000, roi_shape_px=(80, 600), cells_per_frame=2,
                       velocity_m_s=0.1, render=False, seed=4)
    ev, tr = _noisy_events(scene)
    src = tmp_path / "ev.csv"
    ev.to_csv(src, index=False)
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    assert cli.run(parser.parse_args([str(src)])) == 0
    assert "tracks" in capsys.readouterr().out
    assert cli.run(parser.parse_args([str(src), "--quiet", "--overwrite"])) == 0
    assert capsys.readouterr().out == ""  # --quiet: only warnings and errors
    tracked = pd.read_csv(tmp_path / "ev_tracked.csv")
    tab = pd.read_csv(tmp_path / "ev_tracks.csv")
    sc = link_scores(tracked["track_id"].to_numpy(), tr["track_id"].to_numpy(),
                     tr["frame"].to_numpy())
    assert sc["precision"] >= 0.99 and sc["recall"] >= 0.99
    assert len(tab) == tracked["track_id"].nunique()
