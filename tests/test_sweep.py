"""Sweeps: grid parsing, failures recorded, resume after a real kill, results intact.

The runs are real computations — developed power-law and Newtonian flow
(:func:`rtdc_analysis.sim.flow.developed_flow`, about a second each) — so the
stored values are checked against the analytic pipe flow and against direct
calls of the solver made in the test.
"""
from __future__ import annotations

import hashlib
import math
import subprocess

import numpy as np
import pytest

from rtdc_analysis import store, sweep
from tests.conftest import start_and_kill_sweep

pytest.importorskip("distributed")


# ----------------------------------------------------------------------------
# configuration
# ----------------------------------------------------------------------------
def test_expand_grid_products_unions_and_list_values():
    runs = sweep.expand_grid({"a": 1, "w": [[50, 300]]},
                             [{"b": [1, 2, 3], "c": ["x", "y"]}, {"b": 1, "c": "x"},
                              {"a": [1, 2], "b": 9}])
    # 3 × 2 products, the duplicate (b=1, c=x) once, then two more
    assert len(runs) == 6 + 2
    assert all(r["w"] == [50, 300] for r in runs)
    assert {(r["a"], r["b"]) for r in runs[-2:]} == {(1, 9), (2, 9)}
    with pytest.raises(ValueError, match="empty list"):
        sweep.expand_grid({}, [{"b": []}])


def test_run_ids_are_stable_and_distinct():
    a = sweep.run_id_for("simulate", {"radius_um": 5, "emodulus_pa": 1500.0})
    assert a == sweep.run_id_for("simulate", {"emodulus_pa": 1500, "radius_um": 5.0})
    assert a != sweep.run_id_for("simulate", {"radius_um": 5, "emodulus_pa": 1500.1})
    assert a != sweep.run_id_for("closedloop", {"radius_um": 5, "emodulus_pa": 1500.0})
    assert len(a) == 16 and int(a, 16) >= 0


def test_seed_grid_config_is_the_papers_grid():
    cfg = sweep.load_config(sweep.pathlib.Path(sweep.__file__).parent / "configs"
                            / "seed_grid.toml")
    t = cfg.table()
    inflow, outflow = t[t["scene"] == "inflow"], t[t["scene"] == "outflow"]
    etas = [0.03125, 0.0625, 0.125, 0.25, 0.5, 1.0]
    assert len(inflow) == 3 * 3 * 6 and len(outflow) == 3 * 3 * 6 + 2
    assert sorted(inflow["radius_um"].unique()) == [3, 5, 7]
    assert sorted(inflow["emodulus_pa"].unique()) == [1000, 1500, 3000]
    assert sorted(inflow["viscosity_pa_s"].unique()) == etas
    assert sorted(outflow["viscosity_pa_s"].unique()) == etas + [2.0, 4.0]
    high = outflow[outflow["viscosity_pa_s"] > 1]
    assert set(high["radius_um"]) == {5} and set(high["emodulus_pa"]) == {1000}
    assert t["run_id"].is_unique


def test_config_errors_are_clear(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sweep\nname=1")
    with pytest.raises(ValueError, match="not valid TOML"):
        sweep.load_config(bad)
    bad.write_text("[sweep]\nrunner='developed_flow'\n[grids]\na=1\n")
    with pytest.raises(ValueError, match="unknown table"):
        sweep.load_config(bad)
    with pytest.raises(FileNotFoundError):
        sweep.load_config(tmp_path / "missing.toml")
    bad.write_text("[sweep]\nrunner='no_such_runner'\n[[grid]]\na=[1,2]\n")
    with pytest.raises(ValueError, match="not one of the package's runners"):
        sweep.load_config(bad)


# ----------------------------------------------------------------------------
# in-process runs: values, failures, skipping
# ----------------------------------------------------------------------------
PIPE_CONFIG = """
[sweep]
name = "pipe"
runner = "developed_flow"
[defaults]
shape = "circle"
radius_um = 10.0
flow_index = 1.0
consistency_pa_sn = 0.001
cells = 24
[[grid]]
flow_rate_ul_s = [0.01, 0.04, 0.16]
[[grid]]
flow_rate_ul_s = -0.04
"""


def test_sync_sweep_stores_true_values_and_records_failures(tmp_path):
    (tmp_path / "pipe.toml").write_text(PIPE_CONFIG)
    cfg = sweep.load_config(tmp_path / "pipe.toml")
    out = tmp_path / "out"
    rep = sweep.run_sweep(cfg, out, scheduler="sync", progress=False)
    assert (rep.n_runs, rep.n_done, rep.n_failed, rep.n_skipped) == (4, 3, 1, 0)
    s = store.ReferenceStore(rep.store_path)
    runs = s.runs().set_index("flow_rate_ul_s")
    # Newtonian pipe (Hagen-Poiseuille): u_max = 2 Q / (π R²)
    for q in (0.01, 0.04, 0.16):
        u_max = 2 * q * 1e-9 / (math.pi * (10e-6) ** 2)
        assert runs.loc[q, "u_max_m_s"] == pytest.approx(u_max, rel=1e-6)
        prof = s.measures(runs.loc[q, "run_id"])
        r = prof["y_um"].to_numpy() * 1e-6
        np.testing.assert_allclose(prof["u_m_s"], u_max * (1 - (r / 10e-6) ** 2),
                                   atol=1e-6 * u_max)
    failed = runs.loc[-0.04]
    assert failed["status"] == "failed"
    assert "flow_rate_ul_s must be positive" in failed["reason"]
    log = (out / "logs" / f"{failed['run_id']}.log").read_text()
    assert "Traceback" in log and "status failed" in log
    # the same command again: nothing is redone, failures are kept
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    rep2 = sweep.run_sweep(cfg, out, scheduler="sync", progress=False)
    assert (rep2.n_skipped, rep2.n_done, rep2.n_failed) == (4, 0, 0)
    assert stamps == {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    # --retry-failed redoes only the failed run (it fails again, with a second attempt)
    rep3 = sweep.run_sweep(cfg, out, scheduler="sync", progress=False, retry_failed=True)
    assert (rep3.n_skipped, rep3.n_failed) == (3, 1)
    assert rep3.status.set_index("run_id").loc[failed["run_id"], "attempts"] == 2


def test_damaged_result_is_redone(tmp_path):
    (tmp_path / "pipe.toml").write_text(PIPE_CONFIG)
    cfg = sweep.load_config(tmp_path / "pipe.toml")
    out = tmp_path / "out"
    sweep.run_sweep(cfg, out, scheduler="sync", progress=False)
    victim = out / "runs" / f"{cfg.runs[1].run_id}.h5"
    victim.write_bytes(victim.read_bytes()[:2000])  # truncated by a disk problem
    (out / "runs" / f".{cfg.runs[0].run_id}.h5.123.tmp").write_bytes(b"half a write")
    rep = sweep.run_sweep(cfg, out, scheduler="sync", progress=False)
    assert (rep.n_skipped, rep.n_done) == (3, 1)
    assert store.verify_run_file(victim, cfg.runs[1].run_id) == ""
    assert list((out / "runs").glob("*.damaged-*"))
    assert not list((out / "runs").glob(".*.tmp"))


# ----------------------------------------------------------------------------
# the real thing: a local dask cluster, killed mid-way, resumed
# ----------------------------------------------------------------------------
DUCT_CONFIG = """
[sweep]
name = "duct"
runner = "developed_flow"
[defaults]
width_um = 20.0
cells = 40
[[grid]]
flow_rate_ul_s = [0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08]
"""


def _digest(path):
    return hashlib.blake2b(path.read_bytes(), digest_size=16).hexdigest()


def test_killed_sweep_resumes_without_redoing_finished_runs(tmp_path):
    (tmp_path / "duct.toml").write_text(DUCT_CONFIG)
    out = tmp_path / "out"
    cmd, env = start_and_kill_sweep(tmp_path / "duct.toml", out)
    runs_dir = out / "runs"
    first = {p.name: (_digest(p), p.stat().st_mtime_ns) for p in runs_dir.glob("*.h5")}
    assert 2 <= len(first) < 8, f"the kill came too late or too early: {sorted(first)}"
    assert (out / ".sweep.lock").exists()  # the killed driver never cleaned up

    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"{len(first)} already finished (skipped)" in res.stdout
    assert "in total 8 done, 0 failed, 0 pending" in res.stdout
    cfg = sweep.load_config(tmp_path / "duct.toml")
    # finished runs are untouched: same bytes, same time stamp, one attempt in their log
    for name, (digest, mtime) in first.items():
        path = runs_dir / name
        assert (_digest(path), path.stat().st_mtime_ns) == (digest, mtime)
        log = (out / "logs" / name.replace(".h5", ".log")).read_text()
        # started + finished lines of attempt 1; the kill may fall between the (atomic) result
        # file and its log's last line, which leaves the started line only — never a second attempt
        assert log.count("=== attempt 1") in (1, 2) and log.count("=== attempt ") == log.count("=== attempt 1")
        assert "=== attempt 2" not in log
    # every run complete and intact, none done twice after it had finished
    s = store.ReferenceStore(out / "store.h5")
    assert len(s) == 8 and set(s.runs()["status"]) == {"done"}
    for spec in cfg.runs:
        assert store.verify_run_file(runs_dir / f"{spec.run_id}.h5", spec.run_id) == ""
        log = (out / "logs" / f"{spec.run_id}.log").read_text()
        assert log.count("status done") == 1
    assert not list(runs_dir.glob(".*.tmp")) and not (out / ".sweep.lock").exists()
    # the stored numbers are the solver's: compare two runs with direct calls
    from rtdc_analysis.sim.flow import developed_flow

    runs = s.runs().set_index("flow_rate_ul_s")
    for q in (0.01, 0.08):
        direct = developed_flow(width_um=20.0, cells=40, flow_rate_ul_s=q)
        assert runs.loc[q, "u_max_m_s"] == direct.u_max_m_s
        assert runs.loc[q, "dp_dx_pa_m"] == direct.dp_dx_pa_m
    # the seed's centre velocity at 0.04 µl/s (0.184 m/s), within 0.1 %
    assert runs.loc[0.04, "u_max_m_s"] == pytest.approx(0.184, rel=1e-3)


def test_cli_dry_run_lists_runs(tmp_path, capsys):
    from rtdc_analysis.cli import main

    (tmp_path / "pipe.toml").write_text(PIPE_CONFIG)
    assert main(["sweep", str(tmp_path / "pipe.toml"), "-o", str(tmp_path / "o"),
                 "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "4 runs" in text and "4 pending" in text
    assert main(["sweep", "no_such_grid", "-o", str(tmp_path / "o")]) == 2


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_simulate_runner_stores_the_stationary_scene(tmp_path):
    """The production runner on the simulator's cheapest scene (coarsest mesh, ~10 s)."""
    cfg = sweep.parse_config({
        "sweep": {"runner": "simulate", "name": "stationary"},
        "defaults": {"scene": "stationary", "emodulus_pa": 1500.0, "mesh_level": 0},
        "grid": [{"radius_um": [5.0, 12.0]}]})  # 12 µm does not fit the channel
    rep = sweep.run_sweep(cfg, tmp_path / "out", scheduler="sync", progress=False)
    assert (rep.n_done, rep.n_failed) == (1, 1)
    s = store.ReferenceStore(rep.store_path)
    runs = s.runs().set_index("radius_um")
    assert "does not fit" in runs.loc[12.0, "reason"]
    rec = s.record(runs.loc[5.0, "run_id"], check=True)
    m = rec.measures
    assert len(m) == 1 and len(rec.contours) == 1 and "surface" in rec.tables
    assert {"time_s", "x_um", "velocity_m_s", "volume_um3", "deform",
            "inert_ratio_raw"} <= set(m.columns)
    assert rec.summary["wall_time_s"] > 0 and rec.summary["n_elements"] > 0
    # the stored shape against dclab's HE-2D-FEM-22 (the seed authors' COMSOL table)
    dclab_emod = pytest.importorskip("dclab.features.emodulus")
    e_kpa = dclab_emod.get_emodulus(area_um=m["area_um"].to_numpy(),
                                    deform=m["deform"].to_numpy(), medium=6.0,
                                    channel_width=20.0, flow_rate=0.04, px_um=0,
                                    temperature=None, lut_data="HE-2D-FEM-22")
    assert e_kpa[0] * 1e3 == pytest.approx(1500.0, rel=0.05)


def test_a_crashing_worker_is_recorded_and_the_sweep_goes_on(tmp_path):
    """A run that kills its worker process (as a segfault would) is a failed run."""
    specs = [sweep.RunSpec(sweep.run_id_for("os:abort", {}), "os:abort", {}, "crash"),
             sweep.RunSpec(sweep.run_id_for("developed_flow", {"cells": 8}), "developed_flow",
                           {"cells": 8}, "ok")]
    cfg = sweep.SweepConfig("crash", "mixed", specs)
    rep = sweep.run_sweep(cfg, tmp_path / "out", workers=2, progress=False,
                          allowed_runners=["os:abort"])  # module:function needs the opt-in
    st = rep.status.set_index("label")
    assert st.loc["ok", "status"] == "done"
    assert st.loc["crash", "status"] == "failed"
    assert "worker lost" in st.loc["crash", "reason"]
    # one retry on another worker, then recorded: two attempts in the run's log
    assert st.loc["crash", "attempts"] == 1 + sweep.ALLOWED_WORKER_DEATHS
    log = (tmp_path / "out" / "logs" / f"{specs[0].run_id}.log").read_text()
    assert "=== driver" in log


def test_a_stopped_passage_keeps_its_states_before_the_stop(tmp_path):
    """Nothing lost: a failed passage's record holds the rows it computed, and stays failed."""
    runner = "tests.conftest:stopped_passage_runner"
    specs = [sweep.RunSpec(sweep.run_id_for(runner, {"x_stop_um": 40.0}), runner, {"x_stop_um": 40.0}, "stop")]
    rep = sweep.run_sweep(sweep.SweepConfig("stop", "stopped", specs), tmp_path / "out", scheduler="sync",
                          progress=False, allowed_runners=[runner])
    assert rep.n_failed == 1
    rec = next(store.ReferenceStore(rep.store_path).records(status="failed"))
    assert "folded" in rec.reason and rec.summary["failure_kind"] == "inverted fluid element"
    assert rec.measures["x_um"].max() == 40.0 and len(rec.measures) == 13
    assert rec.summary["complete"] is False and rec.summary["steps"] == 13
    # done-only readers do not see it
    assert list(store.ReferenceStore(rep.store_path).records()) == []


def test_reduced_grids_are_parts_of_the_papers_grid():
    """The reduced seed grid, the bundled set and the closed-loop grid are consistent subsets."""
    here = sweep.pathlib.Path(sweep.__file__).parent / "configs"
    keys = ["scene", "radius_um", "emodulus_pa", "viscosity_pa_s"]
    full = sweep.load_config(here / "seed_grid.toml").table()
    reduced = sweep.load_config(here / "seed_grid_reduced.toml").table()
    bundled = sweep.load_config(here / "reference_curves.toml").table()
    loop = sweep.load_config(here / "seed_grid_closedloop.toml").table()
    in_full = {tuple(r) for r in full[keys].itertuples(index=False)}
    assert {tuple(r) for r in reduced[keys].itertuples(index=False)} <= in_full
    assert reduced["run_id"].is_unique and len(reduced) == 23
    # the bundled runs are the reduced sweep's runs (same ids), so its store can be bundled
    assert set(bundled["run_id"]) <= set(reduced["run_id"])
    from rtdc_analysis.refcurves import REFERENCE_SET

    assert {tuple(r) for r in bundled[keys].itertuples(index=False)} == set(REFERENCE_SET)
    # the closed loop covers every inflow run of the reduced grid, three noise realisations
    inflow = reduced[reduced["scene"] == "inflow"]
    cells = {tuple(r) for r in inflow[keys[1:]].itertuples(index=False)}
    assert {tuple(r) for r in loop[keys[1:]].itertuples(index=False)} == cells
    assert (loop.groupby(keys[1:]).size() == 3).all()
    assert set(loop["source"]) == {"store"} and set(loop["lut"]) == {"ours"}
