"""The passage library and the library inversion, on small libraries built here from cheap models.

The model curves are Kelvin–Voigt relaxations along the channel (seed §3.5)
whose stationary strain grows as r²/E, so (r, E, η) all shape them; the
libraries are built in the test from these functions (and, for the sweep, from
the analytic passage), and the truth of every fitted track is known.
"""
from __future__ import annotations

import subprocess

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import library_fit as lf
from rtdc_analysis.passage_library import (PassageLibrary, interpolation_weights, library_from_model,
                                           library_from_store)
from tests.conftest import start_and_kill_sweep

RADII = [3.0, 4.5, 6.0, 7.5]
MODULI = list(np.geomspace(600.0, 6000.0, 5))
VISCOSITIES = list(np.geomspace(0.02, 4.0, 7))
TRUE_CONTOURS = lf.CameraModel(pixel_size_um=0.0)


def kv_model(r, e, eta, x):
    """Curves along x [µm]: D relaxes from 3·D_s at the inlet to D_s ∝ r²/E with τ = η/E."""
    v_um_s = (0.12 + 0.01 * r) * 1e6
    t = np.maximum(x, 0.0) / v_um_s
    d_s = 0.009 * (r / 5.0) ** 2 * 1500.0 / e
    d = d_s * (1.0 + 2.0 * np.exp(-t / (eta / e))) * np.where(x < 0, np.exp(x / 10.0), 1.0)
    return {"deform": d, "inert_ratio_sq": 1.0 + 8.0 * d, "area_um": np.pi * r**2 * (1.0 + 0.5 * d),
            "time_s": t}


@pytest.fixture(scope="module")
def library():
    return library_from_model(kv_model, RADII, MODULI, VISCOSITIES)


def _track(r, e, eta, x, *, tid=0, noise=0.0, rng=None):
    m = kv_model(r, e, eta, np.asarray(x, float))
    n = len(x)
    rng = rng or np.random.default_rng(0)
    return pd.DataFrame({"track_id": tid, "pos_x": x,
                         "area_um": m["area_um"] + noise * 0.5 * rng.normal(size=n),
                         "deform": m["deform"] + noise * 0.001 * rng.normal(size=n),
                         "inert_ratio_sq": m["inert_ratio_sq"] + noise * 0.01 * rng.normal(size=n)})


def test_spline_weights_are_exact_at_nodes_and_for_cubics():
    nodes = np.array([0.0, 1.0, 2.5, 4.0])
    u = np.linspace(0.0, 4.0, 17)
    w, dw = interpolation_weights(nodes, u, derivative=True)
    assert np.allclose(w.sum(axis=1), 1.0) and np.allclose(dw.sum(axis=1), 0.0)
    assert np.allclose(w @ (3 * nodes + 1), 3 * u + 1) and np.allclose(dw @ (3 * nodes + 1), 3.0)
    cubic = nodes**3 - 2 * nodes**2
    assert np.allclose(w @ cubic, u**3 - 2 * u**2) and np.allclose(dw @ cubic, 3 * u**2 - 4 * u)
    assert np.allclose(interpolation_weights(nodes, nodes), np.eye(4))
    h = 1e-6
    y = np.sin(nodes)
    num = (interpolation_weights(nodes, u[1:-1] + h) - interpolation_weights(nodes, u[1:-1] - h)) @ y / (2 * h)
    assert np.allclose(num, dw[1:-1] @ y, atol=1e-6)


def test_recovers_a_library_point_exactly(library):
    r, e, eta = RADII[1], MODULI[2], VISCOSITIES[3]
    x = library.x_um[(library.x_um >= 20) & (library.x_um <= 280)][::13]   # sightings on the x grid
    out = lf.fit_library_tracks(_track(r, e, eta, x), library, camera=TRUE_CONTOURS)
    row = out.iloc[0]
    assert row["identified"], row["reason"]
    assert row["radius_um"] == pytest.approx(r, rel=1e-5)
    assert row["emodulus_pa"] == pytest.approx(e, rel=1e-5)
    assert row["viscosity_pa_s"] == pytest.approx(eta, rel=1e-4)


def test_off_grid_point_within_the_interpolation_error(library):
    r, e, eta = 5.1, 1700.0, 0.31
    x = np.linspace(20, 280, 30)
    # the interpolation error of the curves at the truth, in units of the curve's relaxation
    true = kv_model(r, e, eta, library.x_um)
    interp = library.curve(r, e, eta, "deform")
    inside = (library.x_um >= 20) & (library.x_um <= 280)
    curve_err = np.max(np.abs(interp - true["deform"])[inside]) / np.ptp(true["deform"][inside])
    assert curve_err < 0.05
    row = lf.fit_library_tracks(_track(r, e, eta, x), library, camera=TRUE_CONTOURS).iloc[0]
    assert row["identified"], row["reason"]
    assert row["emodulus_pa"] == pytest.approx(e, rel=0.02)
    assert row["radius_um"] == pytest.approx(r, rel=0.01)
    # an η error of a few times the curve error (the relaxation's share of the curve)
    assert row["viscosity_pa_s"] == pytest.approx(eta, rel=max(4 * curve_err, 0.02))


def test_stiff_fast_cell_is_flagged_and_a_slow_one_is_not(library):
    x = np.linspace(20, 280, 8)    # 4 kHz at ~0.17 m/s: a sighting every ~40 µm
    rng = np.random.default_rng(3)
    ev = pd.concat([_track(6.0, 4000.0, 0.03, x, tid=1, noise=1, rng=rng),      # τ = 7.5 µs
                    _track(5.0, 900.0, 0.25, x, tid=2, noise=1, rng=rng)])      # τ = 280 µs
    out = lf.fit_library_tracks(ev, library, camera=TRUE_CONTOURS).set_index("track_id")
    assert not out.loc[1, "identified"]
    assert "η" in out.loc[1, "reason"]
    assert out.loc[1, "emodulus_identified"]       # E still comes from the stationary shape
    assert out.loc[1, "emodulus_pa"] == pytest.approx(4000.0, rel=0.1)
    # the slow cell's τ is resolved; with 8 noisy sightings on this coarse library its stated
    # uncertainty (noise and interpolation) sits near the 25 % limit, so only that may flag it
    assert "not resolved" not in out.loc[2, "reason"] and "smallest" not in out.loc[2, "reason"]
    assert out.loc[2, "identified"] or out.loc[2, "reason"].startswith("η uncertain")
    assert out.loc[2, "viscosity_pa_s"] == pytest.approx(0.25, rel=0.25)
    quiet = lf.fit_library_tracks(_track(5.0, 900.0, 0.25, x, tid=2, noise=0.3, rng=rng), library,
                                  camera=TRUE_CONTOURS).iloc[0]
    assert quiet["identified"], quiet["reason"]


def test_interpolation_error_estimate_against_the_true_error(library):
    """Leave-one-out estimate of the library's error against the model's truth at random off-grid points."""
    est = library.interpolation_error()
    rng = np.random.default_rng(11)
    inside = (library.x_um > 20) & (library.x_um < 280)
    curve_ratio, eta_ratio = [], []
    for _ in range(30):
        r = rng.uniform(RADII[0], RADII[-1])
        e, eta = np.exp(rng.uniform(np.log(MODULI[0]), np.log(MODULI[-1]))), np.exp(
            rng.uniform(np.log(VISCOSITIES[1]), np.log(VISCOSITIES[-2])))
        wr, we, wh = (w[0] for w in library.weights(r, e, eta))
        guess = np.abs(np.einsum("a,b,c,abcx->x", wr, we, wh, est["deform"].astype(float)))
        true = np.abs(np.log(library.curve(r, e, eta, "deform")) - np.log(kv_model(r, e, eta, library.x_um)["deform"]))
        curve_ratio.append(true[inside].max() / guess[inside].max())
        row = lf.fit_library_tracks(_track(r, e, eta, np.linspace(20, 280, 14)), library,
                                    camera=TRUE_CONTOURS).iloc[0]
        if row["identified"]:
            eta_ratio.append(abs(row["viscosity_pa_s"] / eta - 1) / (row["viscosity_interp_error_pa_s"]
                                                                      / row["viscosity_pa_s"]))
    # the estimate is of the right size (neither hides the error nor cries wolf) and rarely exceeded
    assert 0.25 < np.median(curve_ratio) < 1.5 and np.quantile(curve_ratio, 0.9) < 1.5
    assert len(eta_ratio) >= 15
    assert 0.2 < np.median(eta_ratio) < 2.0 and np.quantile(eta_ratio, 0.9) < 4.0


def test_batch_equals_one_by_one_and_uncertainty_covers_the_truth(library):
    rng = np.random.default_rng(7)
    r, e, eta = 5.4, 2100.0, 0.45
    x = np.linspace(20, 280, 12)
    tracks = [_track(r, e, eta, x + rng.uniform(-10, 10), tid=k, noise=1, rng=rng) for k in range(60)]
    batch = lf.fit_library_tracks(pd.concat(tracks), library, camera=TRUE_CONTOURS,
                                  chunk_samples=200).set_index("track_id")
    for k in (0, 17, 59):
        single = lf.fit_library_tracks(tracks[k], library, camera=TRUE_CONTOURS).iloc[0]
        for col in ("radius_um", "emodulus_pa", "viscosity_pa_s", "viscosity_stderr_pa_s"):
            assert batch.loc[k, col] == pytest.approx(single[col], rel=1e-6)
    ok = batch[batch["identified"]]
    assert len(ok) >= 40
    z = np.abs(ok["viscosity_pa_s"] - eta) / ok["viscosity_stderr_pa_s"]
    assert np.mean(z < 2.0) >= 0.8        # the curvature error is honest
    assert np.median(np.abs(ok["viscosity_pa_s"] / eta - 1)) < 0.1


def test_camera_model_removes_the_pixelation_bias(library):
    cam = lf.CameraModel(pixel_size_um=0.34)
    seen = lf.camera_view(library, cam)
    r, e, eta = RADII[2], MODULI[1], VISCOSITIES[4]
    x = library.x_um[(library.x_um >= 20) & (library.x_um <= 280)][::11]
    i = (np.searchsorted(library.x_um, x),)
    ev = pd.DataFrame({"track_id": 0, "pos_x": x,
                       "area_um": seen["area_um"][2, 1, 4][i], "deform": seen["deform"][2, 1, 4][i],
                       "inert_ratio_sq": seen["inert_ratio_sq"][2, 1, 4][i]})
    assert np.all(ev["area_um"] < kv_model(r, e, eta, x)["area_um"])   # the camera reads small
    with_model = lf.fit_library_tracks(ev, library, camera=cam).iloc[0]
    without = lf.fit_library_tracks(ev, library, camera=TRUE_CONTOURS).iloc[0]
    assert with_model["emodulus_pa"] == pytest.approx(e, rel=1e-4)
    assert with_model["radius_um"] == pytest.approx(r, rel=1e-5)
    # the same sightings read as true contours: the cell looks smaller and (here) stiffer
    assert without["radius_um"] < r * 0.99
    assert abs(without["emodulus_pa"] / e - 1) > 0.02


def test_library_round_trip_and_store(tmp_path, library):
    path = library.save(tmp_path / "lib.npz")
    back = PassageLibrary.load(path)
    assert back.shape == library.shape and back.measures == library.measures
    assert np.array_equal(back.curves["deform"], library.curves["deform"])
    assert back.meta["source"] == "model"
    with pytest.raises(FileExistsError):
        library.save(path)


# ----------------------------------------------------------------------------
# building a library with the sweep, killed and resumed
# ----------------------------------------------------------------------------
LIBRARY_CONFIG = """
[sweep]
name = "tiny-library"
runner = "analytic_passage"
[defaults]
n_states = 800
[[grid]]
radius_um = [4.0, 6.0]
emodulus_pa = [1000.0, 3000.0]
viscosity_pa_s = [0.1, 0.3, 0.9, 2.7]
[[grid]]   # held out
radius_um = 5.0
emodulus_pa = 1700.0
viscosity_pa_s = 0.5
"""


def test_library_sweep_resumes_after_a_kill_and_builds_the_library(tmp_path):
    pytest.importorskip("distributed")
    (tmp_path / "lib.toml").write_text(LIBRARY_CONFIG)
    out = tmp_path / "out"
    cmd, env = start_and_kill_sweep(tmp_path / "lib.toml", out)
    runs_dir = out / "runs"
    first = {p.name: p.stat().st_mtime_ns for p in runs_dir.glob("*.h5")}
    assert 2 <= len(first) < 17, f"the kill came too late or too early: {sorted(first)}"
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"{len(first)} already finished (skipped)" in res.stdout
    assert "in total 17 done, 0 failed, 0 pending" in res.stdout
    for name, mtime in first.items():
        assert (runs_dir / name).stat().st_mtime_ns == mtime     # finished runs not redone

    lib = library_from_store(out / "store.h5")
    assert lib.shape == (2, 2, 4) and lib.valid_nodes(x_range_um=(20, 280)).all()
    assert lib.meta["off_grid_runs"] == [[5.0, 1700.0, 0.5]]
    # a node of the library, read back from its own store run through a "camera" of true contours
    from rtdc_analysis.store import ReferenceStore

    rec = next(r for r in ReferenceStore(out / "store.h5").records()
               if (r.parameters["radius_um"], r.parameters["emodulus_pa"],
                   r.parameters["viscosity_pa_s"]) == (6.0, 1000.0, 0.3))
    m = rec.measures
    sel = (m["x_um"] >= 20) & (m["x_um"] <= 280)
    ev = pd.DataFrame({"track_id": 0, "pos_x": m["x_um"][sel], "area_um": m["area_um"][sel],
                       "deform": m["deform"][sel], "inert_ratio_sq": m["inert_ratio_raw"][sel] ** 2})
    row = lf.fit_library_tracks(ev, lib, camera=TRUE_CONTOURS).iloc[0]
    assert row["emodulus_pa"] == pytest.approx(1000.0, rel=1e-3)
    assert row["viscosity_pa_s"] == pytest.approx(0.3, rel=1e-2)


def test_resampling_a_stopped_run_skips_the_measures_its_last_state_lacks():
    from rtdc_analysis.passage_library import resample_measures

    x = np.linspace(-50.0, 200.0, 60)
    m = pd.DataFrame({"x_um": x, "time_s": (x + 50) * 1e-5, "velocity_m_s": 0.1, "deform": 0.01 + 1e-5 * x,
                      "volume_rot": 500.0 + 0 * x})
    m.loc[59, "volume_rot"] = np.nan
    out = resample_measures(m, np.arange(-40.0, 250.0, 1.0))
    grid = np.arange(-40.0, 250.0, 1.0)
    assert np.allclose(out["deform"][grid <= 200], 0.01 + 1e-5 * grid[grid <= 200])
    assert np.isnan(out["deform"][grid > 200]).all()
    last = x[58]
    assert np.allclose(out["volume_rot"][grid <= last], 500.0) and np.isnan(out["volume_rot"][grid > last]).all()


def test_camera_error_is_the_shift_a_common_offset_causes(library):
    """The stated camera error of a track = how far its estimate moves when every sighting's D
    carries the same offset of that size (the fit is linear for a small offset)."""
    r, e, eta = 5.1, 1700.0, 0.31
    x = np.linspace(20, 280, 12)
    offset = 2e-4
    cam = lf.CameraModel(pixel_size_um=0.0, systematic={"deform": offset}, sigma={"area_um": 0.2,
                         "deform": 5e-4, "inert_ratio_sq": 0.005})
    track = _track(r, e, eta, x)
    base = lf.fit_library_tracks(track, library, camera=cam, sigma_from_residuals=False).iloc[0]
    moved = lf.fit_library_tracks(track.assign(deform=track["deform"] + offset), library, camera=cam,
                                  sigma_from_residuals=False).iloc[0]
    for col, err in (("viscosity_pa_s", "viscosity_camera_error_pa_s"), ("emodulus_pa", "emodulus_camera_error_pa")):
        moved_by = abs(np.log(moved[col] / base[col]))
        assert base[err] / base[col] == pytest.approx(moved_by, rel=0.15), col
    # without a camera model's systematic term, none
    none = lf.fit_library_tracks(track, library, camera=TRUE_CONTOURS).iloc[0]
    assert none["viscosity_camera_error_pa_s"] == 0.0


def test_library_from_store_takes_the_finest_mesh_level_and_lists_unresolved_nodes(tmp_path):
    from rtdc_analysis.analytic_passage import run_analytic_passage
    from rtdc_analysis.store import RunRecord, write_store

    records = []
    for r in (4.0, 6.0):
        for eta in (0.1, 0.3, 0.9):
            for level, scale in ((0, 0.06), (1, 0.03)) if r == 6.0 and eta == 0.3 else ((0, 0.03),):
                params = {"radius_um": r, "emodulus_pa": 1500.0, "viscosity_pa_s": eta, "mesh_level": level}
                out = run_analytic_passage(r, 1500.0, eta, strain_scale=scale, n_states=300)
                summary = {"surface_resolved": level > 0 or r < 6.0, "surface_turn_max_deg": 3.0 if r < 6.0 else 41.0}
                records.append(RunRecord(f"r{r}-eta{eta}-l{level}", params, measures=out["measures"],
                                         summary=summary))
    # the coarse run of (6, 0.3) comes first in the store: the order must not decide
    records.sort(key=lambda rec: rec.parameters["mesh_level"])
    lib = library_from_store(write_store(tmp_path / "store.h5", records))
    assert lib.shape == (2, 1, 3)
    fine = run_analytic_passage(6.0, 1500.0, 0.3, strain_scale=0.03, n_states=300)["measures"]
    sel = (fine["x_um"] > 20) & (fine["x_um"] < 280)
    node = np.interp(fine["x_um"][sel], lib.x_um, lib.curves["deform"][1, 0, 1])
    assert np.allclose(node, fine["deform"][sel], rtol=2e-3)
    assert sorted(n[:4] for n in lib.meta["unresolved_nodes"]) == [[6.0, 1500.0, 0.1, 0], [6.0, 1500.0, 0.9, 0]]


def test_a_stopped_node_keeps_its_curve_and_is_continued_from_its_neighbours(tmp_path):
    from rtdc_analysis.analytic_passage import run_analytic_passage
    from rtdc_analysis.store import RunRecord, write_store

    viscosities = (0.1, 0.2, 0.4, 0.8)
    truth = {eta: run_analytic_passage(5.0, 1500.0, eta, n_states=400)["measures"] for eta in viscosities}

    def build(kept_until_um):
        records = []
        for eta, m in truth.items():
            params = {"radius_um": 5.0, "emodulus_pa": 1500.0, "viscosity_pa_s": eta}
            if eta == 0.4:     # stopped at x = 150 µm, with (or without) its states up to there
                records.append(RunRecord("stopped", {**params, "mesh_level": 1}, status="failed",
                                         reason="PassageError: folded", measures=m[m["x_um"] <= kept_until_um]))
                # a coarser run of the node that came further, but wrong (it is not taken)
                wrong = run_analytic_passage(5.0, 1500.0, eta, strain_scale=0.06, n_states=400)["measures"]
                records.insert(0, RunRecord("coarse", {**params, "mesh_level": 0}, status="failed",
                                            reason="PassageError: folded", measures=wrong[wrong["x_um"] <= 250.0]))
            else:
                records.append(RunRecord(f"eta{eta}", params, measures=m))
        return library_from_store(write_store(tmp_path / f"store{kept_until_um}.h5", records))

    lib, lost = build(150.0), build(-1e9)
    assert lib.filled[0, 0, 2] and lib.meta["failed_nodes"][0][:3] == [5.0, 1500.0, 0.4]
    assert lib.meta["failed_nodes"][0][4] == pytest.approx(150.0, abs=2.0)
    x = lib.x_um
    true_d = np.interp(x, truth[0.4]["x_um"], truth[0.4]["deform"])
    node, lost_node = (v.curves["deform"][0, 0, 2].astype(float) for v in (lib, lost))
    before, after = (x >= 20) & (x <= 148), (x > 152) & (x <= 280)
    np.testing.assert_allclose(node[before], true_d[before], rtol=2e-3)      # its own curve, kept
    # beyond the stop: the neighbours' spline, shifted to meet it (no jump), and closer to the
    # truth than the node filled without its states (η spacing ×4 here)
    i = np.searchsorted(x, 150.0)
    assert np.all(np.isfinite(node[x >= -35]))
    assert abs(node[i + 2] / node[i - 2] - true_d[i + 2] / true_d[i - 2]) < 0.005
    err, lost_err = (np.max(np.abs(v[after] / true_d[after] - 1)) for v in (node, lost_node))
    assert err < 0.1 and err < 0.85 * lost_err


def test_cli_fit_method_library(tmp_path, library, capsys):
    from rtdc_analysis.cli import main

    lib = library.save(tmp_path / "lib.npz")
    x = np.linspace(20, 280, 14)
    rng = np.random.default_rng(11)
    ev = pd.concat([_track(5.2, 1500.0, 0.3, x, tid=k, noise=0.3, rng=rng) for k in range(4)])
    ev["inert_ratio_raw"] = np.sqrt(ev.pop("inert_ratio_sq"))
    ev["pos_x"] += 100.0        # image coordinates: the inlet at 100 µm
    ev["time"] = ev["pos_x"] / 0.17e6
    tracks = tmp_path / "tracks.csv"
    ev.to_csv(tracks, index=False)
    out = tmp_path / "res.csv"
    rc = main(["fit", str(tracks), "-o", str(out), "--method", "library", "--library", str(lib),
               "--inlet-x-um", "100", "--pixel-size-um", "0"])
    assert rc == 0
    assert "4 tracks, identified 4" in capsys.readouterr().out
    res = pd.read_csv(out)
    assert set(res["method"]) == {"library"} and len(res) == 4
    assert np.allclose(res["emodulus_pa"], 1500.0, rtol=0.05)
    assert np.allclose(res["viscosity_pa_s"], 0.3, rtol=0.2)
    # a missing library is an error that names it
    rc = main(["fit", str(tracks), "-o", str(out), "--method", "library", "--library",
               str(tmp_path / "missing.npz"), "--inlet-x-um", "100", "--pixel-size-um", "0", "--overwrite"])
    assert rc != 0 and "missing.npz" in capsys.readouterr().err


def test_bundled_library_is_versioned_small_and_self_consistent():
    from rtdc_analysis.passage_library import BUNDLED_LIBRARY_PATH, bundled_library

    if not BUNDLED_LIBRARY_PATH.exists():
        pytest.skip("no bundled passage library")
    assert BUNDLED_LIBRARY_PATH.stat().st_size <= 20e6
    lib = bundled_library()
    assert lib.meta["source"] == "simulation" and lib.meta["code_versions"]
    runs = lib.meta["parameters"]
    # one run per node, but for the nodes whose simulation failed (extrapolated, listed)
    assert len(runs) + int(lib.filled.sum()) == int(np.prod(lib.shape))
    assert len(lib.meta["failed_nodes"]) == int(lib.filled.sum())
    assert lib.valid_nodes(x_range_um=(20, 280)).all()
    # soft cells on the finer mesh (level 0 kinks their rim): every E = 0.6 kPa node at level 1
    assert {p["mesh_level"] for p in runs.values()} <= {0, 1}
    assert all(p["mesh_level"] == 1 for p in runs.values() if p["emodulus_pa"] < 1000.0)
    # every node's own curves, read as true contours at camera-like positions, give the node back
    x = np.arange(20.0, 281.0, 40.0)
    i = np.searchsorted(lib.x_um, x)
    rows = []
    for a, b, c in [(0, 0, 1), (1, 1, 2), (lib.shape[0] - 1, lib.shape[1] - 1, 1)]:
        rows.append(pd.DataFrame({"track_id": len(rows), "pos_x": x,
                                  **{m: lib.curves[m][a, b, c][i] for m in lf.FIT_MEASURES}}))
    out = lf.fit_library_tracks(pd.concat(rows), lib, camera=TRUE_CONTOURS)
    for k, (a, b, c) in enumerate([(0, 0, 1), (1, 1, 2), (lib.shape[0] - 1, lib.shape[1] - 1, 1)]):
        assert out.loc[k, "emodulus_pa"] == pytest.approx(lib.emodulus_pa[b], rel=1e-3)
        assert out.loc[k, "viscosity_pa_s"] == pytest.approx(lib.viscosity_pa_s[c], rel=1e-2)


def test_a_failed_node_is_filled_and_estimates_next_to_it_are_flagged(library):
    from rtdc_analysis.passage_library import fill_failed_nodes

    holed = PassageLibrary(library.radius_um, library.emodulus_pa, library.viscosity_pa_s, library.x_um,
                           {k: v.copy() for k, v in library.curves.items()})
    for v in holed.curves.values():
        v[1, 1, 1] = np.nan
    filled = fill_failed_nodes(holed, [(1, 1, 1)])
    assert filled.filled[1, 1, 1] and filled.filled.sum() == 1
    assert np.all(np.isfinite(filled.curves["deform"][1, 1, 1]))
    x = np.linspace(20, 280, 20)
    near = _track(RADII[1], MODULI[1] * 1.1, VISCOSITIES[1] * 1.2, x, tid=0)
    far = _track(RADII[2], MODULI[3] * 1.1, VISCOSITIES[4] * 1.2, x, tid=1)
    out = lf.fit_library_tracks(pd.concat([near, far]), filled, camera=TRUE_CONTOURS).set_index("track_id")
    assert not out.loc[0, "identified"] and "failed" in out.loc[0, "reason"]
    assert out.loc[1, "identified"], out.loc[1, "reason"]
