"""The reference-curve store: round trips, atomic writes, damage detection, pandas views."""
from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import store
from rtdc_analysis.contour import measure
from rtdc_analysis.synth import cell_contour


def _record(run_id="r1", radius=5.0, n=7, status="done", **kw):
    t = np.linspace(0, 1e-3, n)
    x = 170e3 * t
    conts = [cell_contour(radius, elongation=0.1 * np.exp(-ti / 3e-4), centre_um=(xi, 0.0))
             for ti, xi in zip(t, x)]
    m = measure(conts, 1.0).reset_index(drop=True)
    m.insert(0, "time_s", t)
    m.insert(1, "x_um", x)
    return store.RunRecord(run_id=run_id, parameters={"radius_um": radius, "scene": "inflow",
                                                      "window": [50, 300]},
                           runner="test", status=status, measures=m, contours=conts,
                           tables={"extra": pd.DataFrame({"a": [1, 2], "b": ["x", "y"]})},
                           summary={"tau_s": 3e-4, "note": "ok", "nan": float("nan")},
                           started=store.utc_now(), finished=store.utc_now(), wall_time_s=1.5,
                           code_version=store.code_version(), **kw)


def test_run_file_round_trip_keeps_every_value(tmp_path):
    rec = _record()
    path = store.write_run_file(tmp_path / "r1.h5", rec)
    back = store.read_run_file(path)
    assert back.run_id == "r1" and back.status == "done" and back.runner == "test"
    assert back.parameters == {"radius_um": 5.0, "scene": "inflow", "window": [50, 300]}
    assert back.summary["tau_s"] == 3e-4 and np.isnan(back.summary["nan"])
    pd.testing.assert_frame_equal(back.measures, rec.measures, check_dtype=False)
    assert back.measures["error"].tolist() == rec.measures["error"].tolist()
    assert len(back.contours) == len(rec.contours)
    for a, b in zip(back.contours, rec.contours):
        np.testing.assert_array_equal(a, b)
    pd.testing.assert_frame_equal(back.tables["extra"], rec.tables["extra"], check_dtype=False)
    assert back.wall_time_s == 1.5
    assert back.code_version.startswith("rtdc-analysis ")


def test_failed_run_keeps_parameters_and_reason(tmp_path):
    rec = store.RunRecord(run_id="bad", parameters={"radius_um": 7.0}, status="failed",
                          reason="ConvergenceError: Newton did not converge",
                          traceback="Traceback ...")
    back = store.read_run_file(store.write_run_file(tmp_path / "bad.h5", rec))
    assert back.status == "failed" and back.reason.startswith("ConvergenceError")
    assert back.measures.empty and back.contours is None


def test_damaged_file_is_detected(tmp_path):
    path = store.write_run_file(tmp_path / "r1.h5", _record())
    assert store.verify_run_file(path, "r1") == ""
    assert "expected" in store.verify_run_file(path, "other")
    with h5py.File(path, "r+") as h5:  # flip one stored number
        ds = h5["runs/r1/measures/deform"]
        v = ds[()]
        v[3] += 1e-3
        ds[...] = v
    assert "checksum" in store.verify_run_file(path)
    with pytest.raises(store.StoreFormatError, match="checksum"):
        store.read_run_file(path)
    # a truncated file (a write killed half-way, had it not been atomic)
    data = (tmp_path / "r1.h5").read_bytes()
    (tmp_path / "cut.h5").write_bytes(data[: len(data) // 2])
    assert store.verify_run_file(tmp_path / "cut.h5") != ""
    (tmp_path / "foreign.h5").write_bytes(b"not hdf5 at all")
    assert "not a readable HDF5" in store.verify_run_file(tmp_path / "foreign.h5")


def test_write_is_atomic_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "r1.h5"
    store.write_run_file(target, _record())
    before = target.read_bytes()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    # a failure while writing must leave the old file untouched and no temporary behind
    monkeypatch.setattr(store, "_write_run", boom)
    with pytest.raises(RuntimeError):
        store.write_run_file(target, _record())
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["r1.h5"]


def test_collect_and_pandas_views(tmp_path):
    files = [store.write_run_file(tmp_path / f"{i}.h5", _record(f"run{i}", radius=r))
             for i, r in enumerate((3.0, 5.0, 7.0))]
    files.append(store.write_run_file(tmp_path / "f.h5", store.RunRecord(
        run_id="runf", parameters={"radius_um": 9.0, "scene": "inflow"}, status="failed",
        reason="ValueError: too big")))
    path = store.collect(files, tmp_path / "store.h5")
    s = store.ReferenceStore(path)
    assert len(s) == 4 and s.run_ids == ["run0", "run1", "run2", "runf"]
    runs = s.runs()
    assert set(runs["status"]) == {"done", "failed"}
    assert runs.set_index("run_id").loc["runf", "reason"] == "ValueError: too big"
    assert json.loads(runs.set_index("run_id").loc["run0", "window"]) == [50, 300]
    curves = s.curves()
    assert len(curves) == 3 * 7  # failed runs have no curves
    assert set(curves["radius_um"]) == {3.0, 5.0, 7.0}
    sub = s.curves(["time_s", "deform"], radius_um=5.0)
    assert list(sub.columns) == ["run_id", "time_s", "deform"]
    # the stored deformation is the one of the contour (measured independently here)
    np.testing.assert_allclose(sub["deform"], measure(s.contours("run1"), 1.0)["deform"])
    with pytest.raises(KeyError):
        s.curves(colour="red")
    with pytest.raises(KeyError):
        s.record("nope")
    # a damaged member stops collect with the file named
    with h5py.File(files[0], "r+") as h5:
        h5["runs/run0"].attrs["status"] = "failed"
    with pytest.raises(store.StoreFormatError, match="0.h5"):
        store.collect(files, tmp_path / "store2.h5")
    assert not (tmp_path / "store2.h5").exists()


def test_bad_records_are_refused():
    with pytest.raises(ValueError, match="status"):
        store.RunRecord(run_id="a", parameters={}, status="maybe")
    with pytest.raises(ValueError, match="run_id"):
        store.RunRecord(run_id="a/b", parameters={})
    with pytest.raises(ValueError, match="contours"):
        store.RunRecord(run_id="a", parameters={}, measures=pd.DataFrame({"x": [1, 2]}),
                        contours=[np.zeros((3, 2))])


def test_not_a_store(tmp_path):
    with pytest.raises(FileNotFoundError):
        store.ReferenceStore(tmp_path / "missing.h5")
    with h5py.File(tmp_path / "other.h5", "w") as h5:
        h5.attrs["format"] = "something else"
    with pytest.raises(store.StoreFormatError, match="not an rtdc-analysis"):
        store.ReferenceStore(tmp_path / "other.h5")
    assert os.path.exists(tmp_path / "other.h5")
