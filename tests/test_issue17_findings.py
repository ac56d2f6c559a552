"""Issue 17: one test per numbered finding of the probe with broken and hostile inputs.

Each test reproduces the finding as reported and checks the fixed behaviour;
on the code before the fix every one of them fails. Expected values come from
the inputs themselves, from dcnum/dclab or from the physics, never from the
code under test. (Finding 5, the simulator's hangs, belongs to the simulator
redesign and is tested there.)
"""
from __future__ import annotations

import shutil
import textwrap
import time
import warnings

import h5py
import hdf5plugin  # noqa: F401  (Zstd)
import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import io
from rtdc_analysis.cli import main

from conftest import real_file, slow_writer

BLOOD = "blood_rbc_leukocytes.rtdc"


def _copy(name, tmp_path):
    dst = tmp_path / name
    shutil.copyfile(real_file(name), dst)
    return dst


# ----------------------------------------------------------------------------
# 1. code execution from a config; services on all interfaces
# ----------------------------------------------------------------------------
def _hostile_config(tmp_path):
    marker = tmp_path / "pwned"
    cfg = tmp_path / "shared.toml"
    cfg.write_text(textwrap.dedent(f"""
        [sweep]
        runner = "subprocess:getoutput"
        [[grid]]
        cmd = ["id > {marker}"]
    """))
    return cfg, marker


def test_1_a_config_cannot_run_a_shell_command(tmp_path, capsys):
    cfg, marker = _hostile_config(tmp_path)
    rc = main(["sweep", str(cfg), "-o", str(tmp_path / "out"), "--scheduler", "sync",
               "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and not marker.exists()
    assert "--allow-runner subprocess:getoutput" in err and len(err.strip().splitlines()) == 1
    # only the person running the sweep can allow it, for exactly that function
    rc = main(["sweep", str(cfg), "-o", str(tmp_path / "out2"), "--scheduler", "sync",
               "--quiet", "--allow-runner", "os:system"])
    assert rc == 2 and not marker.exists()
    rc = main(["sweep", str(cfg), "-o", str(tmp_path / "out3"), "--scheduler", "sync",
               "--quiet", "--allow-runner", "subprocess:getoutput"])
    assert rc == 0 and marker.exists()


def test_1_the_local_cluster_listens_on_loopback_only():
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("distributed")
    from rtdc_analysis import sweep

    me = psutil.Process()

    def listening():
        procs = [me] + me.children(recursive=True)
        out = set()
        for p in procs:
            try:
                conns = p.net_connections(kind="inet")
            except (psutil.Error, AttributeError):
                conns = p.connections(kind="inet")
            out |= {(c.laddr.ip, c.laddr.port) for c in conns if c.status == psutil.CONN_LISTEN}
        return out

    before = listening()
    client, cluster = sweep._start_client(None, 1)
    try:
        dashboard = client.scheduler_info()["services"].get("dashboard")
        opened = listening() - before
    finally:
        client.close()
        cluster.close()
    assert dashboard is not None and any(port == dashboard for _, port in opened)
    assert opened and {ip for ip, _ in opened} <= {"127.0.0.1", "::1"}, opened


# ----------------------------------------------------------------------------
# 2. two writers, no file
# ----------------------------------------------------------------------------
def test_2_two_processes_writing_one_file_one_wins_and_the_file_is_valid(tmp_path):
    """Two ``write_rtdc(..., overwrite=True)`` of one target at once (as two
    ``measure -o same.rtdc --overwrite``): before, both failed and left nothing."""
    target = tmp_path / "same.rtdc"
    slow = slow_writer(tmp_path, target, wait_s=3.0, n=7)  # returns once it is writing
    fast = slow_writer(tmp_path, target, wait_s=0.0, n=4, wait=False)
    _, fast_err = fast.communicate(timeout=120)
    _, slow_err = slow.communicate(timeout=120)
    assert (slow.returncode, fast.returncode != 0) == (0, True), (slow_err, fast_err)
    assert "is writing this file right now" in fast_err and str(target) in fast_err
    with io.read_rtdc(target) as f:
        assert len(f) == 7  # the first writer's complete file
    from dclab.rtdc_dataset.check import check_dataset

    assert check_dataset(target)[0] == []
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".same.rtdc")]


# ----------------------------------------------------------------------------
# 3. silent overwrite and loss
# ----------------------------------------------------------------------------
def test_3_simulate_refuses_to_replace_a_result(tmp_path, capsys):
    out = tmp_path / "run.h5"
    out.write_bytes(b"an earlier result")
    t0 = time.perf_counter()
    rc = main(["simulate", "stationary", "--radius-um", "5", "--emodulus-pa", "1500", "--mesh-level",
               "0", "--quiet", "-o", str(out)])
    assert rc == 2 and out.read_bytes() == b"an earlier result"
    assert "--overwrite" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 5  # refused before simulating


def test_3_fit_refuses_to_replace_results(tmp_path, capsys):
    from test_relax import _track_table

    events = _track_table(np.random.default_rng(3), [4e-4], inlet_x_um=120.0)
    events["area_um"], events["deform"] = 90.0, 0.02
    tracks = tmp_path / "tracks.csv"
    events.to_csv(tracks, index=False)
    out = tmp_path / "results.csv"
    out.write_text("earlier results\n")
    rc = main(["fit", str(tracks), "-o", str(out), "--inlet-x-um", "120", "--no-figure",
               "--channel-width-um", "20", "--flow-rate-ul-s", "0.04", "--buffer-viscosity-mpa-s",
               "6", "--pixel-size-um", "0"])
    assert rc == 2 and out.read_text() == "earlier results\n"
    assert "--overwrite" in capsys.readouterr().err


def test_3_measure_never_writes_over_its_own_input(tmp_path, capsys):
    src = _copy(BLOOD, tmp_path)
    before = src.read_bytes()
    for target in (str(src), str(tmp_path / "." / BLOOD)):
        rc = main(["measure", str(src), "-o", target, "--overwrite"])
        assert rc == 2
    assert src.read_bytes() == before
    assert "is the input" in capsys.readouterr().err


def test_3_rtdc_output_keeps_every_input_feature_and_metadata_item(tmp_path):
    import dclab
    from dclab.rtdc_dataset.check import check_dataset

    src = real_file(BLOOD)
    out = tmp_path / "measured.rtdc"
    assert main(["measure", str(src), "-o", str(out)]) == 0
    assert check_dataset(out)[0] == []
    with h5py.File(src, "r") as a, h5py.File(out, "r") as b:
        lost = sorted(set(a["events"]) - set(b["events"]))
        assert lost == []  # before: aspect, bright_avg, bright_sd, circ were dropped
        for key in ("aspect", "bright_avg", "bright_sd", "circ", "frame", "time", "image",
                    "mask"):
            np.testing.assert_array_equal(b["events"][key][:], a["events"][key][:])
        for key, value in a.attrs.items():
            assert key in b.attrs, key
            if key != "setup:software version":
                assert np.all(b.attrs[key] == value), key
    with dclab.new_dataset(src) as d0, dclab.new_dataset(out) as d1:
        assert set(d0.features_innate) <= set(d1.features_innate)


# ----------------------------------------------------------------------------
# 4. silent wrong results
# ----------------------------------------------------------------------------
def _replace(path, **stacks):
    with h5py.File(path, "a") as h5:
        for name, data in stacks.items():
            del h5["events"][name]
            h5["events"].create_dataset(name, data=data)


@pytest.mark.parametrize("crop,expect", [(("mask",), "differ in size"),
                                         (("mask", "image"), "roi size")],
                         ids=["mask-vs-image", "stacks-vs-roi"])
def test_4_masks_that_do_not_match_the_images_or_roi_are_refused(tmp_path, capsys, crop,
                                                                  expect):
    src = _copy(BLOOD, tmp_path)
    with h5py.File(src, "r") as h5:
        stacks = {name: h5["events"][name][:, :, ::2] for name in crop}  # ROI: 250 px wide
    _replace(src, **stacks)
    rc = main(["measure", str(src), "-o", str(tmp_path / "m.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and not (tmp_path / "m.csv").exists()
    assert str(src) in err and expect in err


def test_4_a_2d_mask_array_is_refused_not_measured_as_one_cell(tmp_path, capsys):
    src = _copy(BLOOD, tmp_path)
    with h5py.File(src, "r") as h5:
        masks = h5["events/mask"][:]
    _replace(src, mask=masks.reshape(len(masks), -1))  # (18, H·W)
    rc = main(["measure", str(src), "-o", str(tmp_path / "m.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and str(src) in err and "mask" in err
    assert "Length of values" not in err


def _scene():
    from rtdc_analysis.synth import flow_scene

    return flow_scene(60, frame_rate_hz=5000, roi_shape_px=(80, 250), cells_per_frame=1.5,
                      velocity_m_s=0.1, seed=4)


def test_4_a_float_tiff_in_0_1_is_scaled_not_silently_empty(tmp_path):
    import tifffile

    frames = _scene().frames
    tifffile.imwrite(tmp_path / "u8.tif", frames)
    tifffile.imwrite(tmp_path / "f32.tif", frames.astype(np.float32) / 255)
    common = ["--pixel-size-um", "0.34", "--frame-rate-hz", "5000", "--quiet"]
    assert main(["segment", str(tmp_path / "u8.tif"), "-o", str(tmp_path / "u8.csv")]
                + common) == 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["segment", str(tmp_path / "f32.tif"), "-o", str(tmp_path / "f32.csv")]
                    + common) == 0
    assert any("[0, 1]" in str(w.message) for w in caught)
    ref, got = pd.read_csv(tmp_path / "u8.csv"), pd.read_csv(tmp_path / "f32.csv")
    assert len(ref) > 20 and len(got) == len(ref)
    np.testing.assert_allclose(got["area_um"], ref["area_um"])


def test_4_a_single_frame_stack_is_refused_with_a_reason(tmp_path, capsys):
    import tifffile

    tifffile.imwrite(tmp_path / "one.tif", _scene().frames[:1])
    rc = main(["segment", str(tmp_path / "one.tif"), "-o", str(tmp_path / "one.csv"),
               "--pixel-size-um", "0.34", "--frame-rate-hz", "5000", "--quiet"])
    err = capsys.readouterr().err
    assert rc != 0 and "1 frame" in err and not (tmp_path / "one.csv").exists()


def test_4_segment_finding_no_cell_warns_and_exits_non_zero(tmp_path, capsys):
    import tifffile

    tifffile.imwrite(tmp_path / "empty.tif", np.full((20, 80, 250), 120, np.uint8))
    rc = main(["segment", str(tmp_path / "empty.tif"), "-o", str(tmp_path / "e.csv"),
               "--pixel-size-um", "0.34", "--frame-rate-hz", "5000", "--quiet"])
    assert rc == 1 and "no cells found" in capsys.readouterr().err


def test_4_a_viscosity_at_500_c_is_refused_unless_extrapolation_is_asked_for():
    from rtdc_analysis import emodulus, medium

    kw = dict(lut="HE-2D-FEM-22", channel_width_um=20.0, flow_rate_ul_s=0.04,
              medium="CellCarrier", pixel_size_um=0.34)
    with pytest.raises(ValueError, match="22–37 °C"):
        emodulus.get_emodulus(np.array([50.0]), np.array([0.02]), temperature_c=500.0, **kw)
    with pytest.warns(medium.TemperatureRangeWarning):
        emodulus.get_emodulus(np.array([50.0]), np.array([0.02]), temperature_c=500.0,
                              extrapolate_temperature=True, **kw)


def test_4_eps2_infinite_is_not_identified():
    from rtdc_analysis import relax

    tau = 5e-4
    t = np.linspace(0.0, 6e-3, 40)
    y = relax.kelvin_voigt(t, 0.01, 0.05, tau)
    assert relax.fit_kelvin_voigt(t, y).identified  # the same curve, clock at the inlet
    fit = relax.fit_kelvin_voigt(t + 1e9, y)
    assert not np.isfinite(fit.eps2) and fit.identified is False and "ε2" in fit.reason
    batch = relax.fit_kelvin_voigt_batch([t + 1e9], [y]).iloc[0]
    assert not np.isfinite(batch["eps2"]) and not batch["identified"]


def test_4_tilt_of_a_tiny_debris_event_is_dcnums():
    from dcnum.feat.feat_contour.moments import moments_based_features

    from rtdc_analysis import contour

    with h5py.File(real_file("dcnum_thresh_example.rtdc"), "r") as h5:
        masks = h5["events/mask"][:]
        stored = h5["events/tilt"][:]
        px = float(h5.attrs["imaging:pixel size"])
    ref = moments_based_features(masks, px)
    ours = contour.measure_masks(masks, px)
    i = int(np.flatnonzero((masks > 0).sum(axis=(1, 2)) == 13)[0])  # the 13-pixel debris
    assert stored[i] == ref["tilt"][i] == pytest.approx(np.pi / 2)
    assert ours["tilt"][i] == ref["tilt"][i]
    both = np.isfinite(ref["tilt"])
    np.testing.assert_allclose(ours["tilt"].to_numpy()[both], ref["tilt"][both], rtol=1e-9,
                               atol=1e-12)


# ----------------------------------------------------------------------------
# 6. unhelpful messages
# ----------------------------------------------------------------------------
def test_6_a_bug_keeps_its_traceback(monkeypatch):
    from rtdc_analysis.cli import measure as measure_cli

    def broken(args):
        raise ValueError("an internal bug")

    monkeypatch.setattr(measure_cli, "run", broken)
    with pytest.raises(ValueError, match="an internal bug"):
        main(["measure", "--example"])


def test_6_an_empty_recording_is_a_warning_not_pandas_internals(tmp_path, capsys):
    meta = io.make_meta(pixel_size_um=0.34, frame_rate_hz=2000, channel_width_um=20,
                        flow_rate_ul_s=0.04, medium="CellCarrier", roi_shape=(80, 250))
    empty = io.write_rtdc(tmp_path / "empty.rtdc", pd.DataFrame({"deform": []}), meta,
                          masks=np.zeros((0, 80, 250), bool))
    rc = main(["measure", str(empty), "-o", str(tmp_path / "m.csv")])
    err = capsys.readouterr().err
    assert rc == 1 and "no events" in err and "No objects to concatenate" not in err


def test_6_a_word_in_a_number_column_names_file_and_column(tmp_path, capsys):
    from test_relax import _track_table

    events = _track_table(np.random.default_rng(3), [4e-4], inlet_x_um=120.0)
    events["deform"] = 0.02
    events["area_um"] = pd.Series([90.0] * len(events), dtype=object)
    events.loc[5, "area_um"] = "abc"
    tracks = tmp_path / "tracks.csv"
    events.to_csv(tracks, index=False)
    rc = main(["fit", str(tracks), "-o", str(tmp_path / "r.csv"), "--inlet-x-um", "120",
               "--channel-width-um", "20", "--flow-rate-ul-s", "0.04", "--buffer-viscosity-mpa-s",
               "6", "--pixel-size-um", "0", "--no-figure"])
    err = capsys.readouterr().err
    assert rc == 2 and str(tracks) in err and "'area_um'" in err and "'abc'" in err
    assert len(err.strip().splitlines()) == 1


def test_6_segment_names_the_damaged_file(tmp_path, capsys):
    src = real_file(BLOOD)
    bad = tmp_path / "truncated.rtdc"
    bad.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    rc = main(["segment", str(bad), "-o", str(tmp_path / "e.csv"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and str(bad) in err and len(err.strip().splitlines()) == 1
