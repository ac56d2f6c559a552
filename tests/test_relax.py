"""Kelvin–Voigt fits, apparent viscosity and its regression correction (seed §3.5)."""
from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest
from scipy.optimize import least_squares

from rtdc_analysis import relax

# a track through the fit window x ∈ [50, 300] µm at 0.184 m/s, imaged at 28.7 kHz
VELOCITY_M_S = 0.184
X_UM = np.linspace(50.0, 300.0, 40)
T_S = X_UM * 1e-6 / VELOCITY_M_S
WINDOW_S = T_S[-1] - T_S[0]
DT_S = T_S[1] - T_S[0]


def _curve(tau_s, eps1=1.10, eps2=0.30, noise=0.0, rng=None, t=T_S):
    y = relax.kelvin_voigt(t, eps1, eps2, tau_s)
    if noise:
        y = y + rng.normal(0.0, noise, t.size)
    return y


def _independent_fit(t, y):
    """scipy least_squares with an analytic Jacobian: a reference outside our code."""
    t0 = t[0]

    def resid(q):
        return q[0] + q[1] * np.exp(-(t - t0) / q[2]) - y

    def jac(q):
        g = np.exp(-(t - t0) / q[2])
        return np.column_stack([np.ones_like(g), g, q[1] * g * (t - t0) / q[2] ** 2])

    start = [y[-1], y[0] - y[-1], (t[-1] - t0) / 3]
    sol = least_squares(resid, start, jac=jac, xtol=1e-15, ftol=1e-15, gtol=1e-15,
                        x_scale="jac", method="lm")
    return sol.x


@pytest.mark.parametrize("tau_over_window", [0.03, 0.1, 0.3, 0.5, 1.0, 2.0])
def test_noise_free_curves_recover_tau(tau_over_window):
    tau = tau_over_window * WINDOW_S
    y = _curve(tau)
    fit = relax.fit_kelvin_voigt(T_S, y)
    assert fit.tau_s == pytest.approx(tau, rel=1e-6)
    assert fit.eps1 == pytest.approx(1.10, rel=1e-6)
    assert fit.eps2 == pytest.approx(0.30, rel=1e-6)  # amplitude at t = 0 (the inlet)
    np.testing.assert_allclose(fit.predict(T_S), y, rtol=1e-9)
    batch = relax.fit_kelvin_voigt_batch([T_S], [y])
    assert batch["tau_s"].iloc[0] == pytest.approx(tau, rel=1e-6)
    assert batch["eps2"].iloc[0] == pytest.approx(0.30, rel=1e-6)


def test_noisy_batch_equals_lmfit_and_an_independent_solver():
    rng = np.random.default_rng(7)
    taus = rng.uniform(0.1, 0.45, 40) * WINDOW_S
    curves = [_curve(tau, noise=0.004, rng=rng) for tau in taus]
    batch = relax.fit_kelvin_voigt_batch([T_S] * len(curves), curves)
    fits = [relax.fit_kelvin_voigt(T_S, y) for y in curves]
    lm_tau = np.array([f.tau_s for f in fits])
    both = batch["identified"].to_numpy() & np.array([f.identified for f in fits])
    assert both.mean() > 0.9
    np.testing.assert_allclose(batch["tau_s"].to_numpy()[both], lm_tau[both], rtol=1e-6)
    np.testing.assert_allclose(batch["eps1"].to_numpy()[both],
                               [f.eps1 for f, b in zip(fits, both) if b], rtol=1e-6)
    # standard errors from the same covariance (lmfit's is from its own Jacobian)
    np.testing.assert_allclose(batch["tau_stderr_s"].to_numpy()[both],
                               [f.tau_stderr_s for f, b in zip(fits, both) if b], rtol=1e-4)
    np.testing.assert_allclose(batch["eps2_stderr"].to_numpy()[both],
                               [f.eps2_stderr for f, b in zip(fits, both) if b], rtol=1e-4)
    for y, tau in zip(curves[:10], lm_tau[:10]):
        assert _independent_fit(T_S, y)[2] == pytest.approx(tau, rel=1e-6)


def test_uncertainties_are_calibrated():
    """Reported σ_τ matches the Monte-Carlo scatter; the 95 % interval covers ~95 %."""
    rng = np.random.default_rng(11)
    tau, sigma, m = 0.25 * WINDOW_S, 0.005, 400
    curves = [_curve(tau, noise=sigma, rng=rng) for _ in range(m)]
    weights = [np.full(T_S.size, 1 / sigma)] * m
    res = relax.fit_kelvin_voigt_batch([T_S] * m, curves, weights)
    scatter = np.std(res["tau_s"])
    assert np.median(res["tau_stderr_s"]) == pytest.approx(scatter, rel=0.15)
    covered = (res["tau_ci_low_s"] <= tau) & (tau <= res["tau_ci_high_s"])
    assert 0.91 <= covered.mean() <= 0.99
    # unknown σ (no weights): the errors are scaled by the residual scatter instead
    res_u = relax.fit_kelvin_voigt_batch([T_S] * m, curves)
    assert np.median(res_u["tau_stderr_s"]) == pytest.approx(scatter, rel=0.15)
    covered_u = (res_u["tau_ci_low_s"] <= tau) & (tau <= res_u["tau_ci_high_s"])
    assert 0.91 <= covered_u.mean() <= 0.99


def test_bootstrap_interval_close_to_profile():
    rng = np.random.default_rng(3)
    y = _curve(0.25 * WINDOW_S, noise=0.005, rng=rng)
    prof = relax.fit_kelvin_voigt(T_S, y)
    boot = relax.fit_kelvin_voigt(T_S, y, ci="bootstrap", n_bootstrap=300, random_state=1)
    assert boot.tau_s == prof.tau_s
    for a, b in zip(prof.tau_ci_s, boot.tau_ci_s):
        assert b == pytest.approx(a, rel=0.12)
    assert prof.tau_ci_s[0] < prof.tau_s < prof.tau_ci_s[1]


# τ/T grid: τ/Δt = 39·τ/T for 40 samples; the flag's range is 2·Δt ≤ τ ≤ T/2
RATIOS = [0.01, 0.1, 0.2, 0.3, 1.0, 2.0]


@pytest.mark.parametrize("noise", [0.003, 0.03])
def test_identified_flag_agrees_with_where_the_spread_blows_up(noise):
    """Relative spread of τ over noise realisations vs the flag (see bench_relax.py).

    The amplitude is 0.1 at the window start and the noise is given relative to it.
    """
    rng = np.random.default_rng(int(noise * 1e4))
    m = 200
    spread, identified = {}, {}
    for ratio in RATIOS:
        tau = ratio * WINDOW_S
        curves = [_curve(tau, eps2=0.1, noise=noise * 0.1, rng=rng, t=T_S - T_S[0]) for _ in
                  range(m)]
        res = relax.fit_kelvin_voigt_batch([T_S] * m, curves)
        q25, q50, q75 = np.nanpercentile(res["tau_s"] / tau, [25, 50, 75])
        spread[ratio] = (q75 - q25) / 1.349 / q50
        identified[ratio] = res["identified"].mean()
    best = min(spread.values())
    for ratio in RATIOS:
        inside = 2 * DT_S <= ratio * WINDOW_S <= WINDOW_S / 2
        if inside:
            assert identified[ratio] > 0.95, (ratio, identified)
            assert spread[ratio] < 2.0 * best, (ratio, spread)
        else:
            assert identified[ratio] < 0.2, (ratio, identified)
            assert spread[ratio] > 3.0 * best, (ratio, spread)


def test_long_tau_is_collinear_with_eps1():
    rng = np.random.default_rng(5)
    curves = [_curve(2.0 * WINDOW_S, noise=0.003, rng=rng) for _ in range(50)]
    res = relax.fit_kelvin_voigt_batch([T_S] * 50, curves)
    assert np.median(np.abs(res["corr_tau_eps1"])) > 0.95
    assert not res["identified"].any()
    assert res["reason"].str.contains("degenerate").all()


def test_bad_input():
    with pytest.raises(ValueError, match="equal length"):
        relax.fit_kelvin_voigt(T_S, T_S[:-1])
    short = relax.fit_kelvin_voigt(T_S[:4], _curve(1e-4)[:4])
    assert not short.identified and "usable samples" in short.reason
    assert np.isnan(short.tau_s)
    y = _curve(0.2 * WINDOW_S)
    y[[3, 17]] = np.nan
    fit = relax.fit_kelvin_voigt(T_S, y)
    assert fit.n_points == T_S.size - 2
    assert fit.tau_s == pytest.approx(0.2 * WINDOW_S, rel=1e-6)
    with pytest.raises(ValueError, match="ci must be"):
        relax.fit_kelvin_voigt(T_S, y, ci="jackknife")
    batch = relax.fit_kelvin_voigt_batch([T_S, T_S[:3]], [_curve(1e-4), _curve(1e-4)[:3]])
    assert batch["identified"].tolist() == [True, False]


def test_strain_measures_and_time():
    events = pd.DataFrame({"inert_ratio_raw": [1.2, 1.1], "deform": [0.05, 0.04],
                           "deform_even": [0.03, 0.02], "deform_odd": [0.01, 0.01]})
    np.testing.assert_array_equal(relax.strain_measure(events), [1.44, 1.1 ** 2])
    np.testing.assert_array_equal(relax.strain_measure(events, "I2"), [1.44, 1.1 ** 2])
    np.testing.assert_array_equal(relax.strain_measure(events, "deform_odd"), [0.01, 0.01])
    with pytest.warns(relax.StrainMeasureWarning, match="not monotonic"):
        relax.strain_measure(events, "deform")
    with pytest.raises(ValueError, match="unknown strain measure"):
        relax.strain_measure(events, "circ")
    with pytest.raises(ValueError, match="needs the column"):
        relax.strain_measure(events.drop(columns="deform_even"), "deform_even")
    np.testing.assert_allclose(relax.time_from_position([0, 184], 0.184), [0, 1e-3])


def test_fit_window_excludes_the_inlet_transient():
    x = np.linspace(-40.0, 320.0, 200)
    t = relax.time_from_position(x, VELOCITY_M_S)
    tau = 0.25 * WINDOW_S
    y = relax.kelvin_voigt(t, 1.1, 0.3, tau)
    y[x < 40] += 0.5  # an inlet peak the model does not describe
    y[x > 300] -= 0.2  # the outlet
    fit = relax.fit_relaxation_curve(x, y, velocity_m_s=VELOCITY_M_S)
    assert fit.tau_s == pytest.approx(tau, rel=1e-6)
    assert fit.eps2 == pytest.approx(0.3, rel=1e-6)
    by_time = relax.fit_relaxation_curve(x, y, t_s=t)
    assert by_time.tau_s == pytest.approx(tau, rel=1e-6)


def test_apparent_viscosity_propagation():
    eta, se = relax.apparent_viscosity(1500.0, 1e-4, 100.0, 1e-5)
    assert eta == pytest.approx(0.15)
    # Monte Carlo of independent E and τ
    rng = np.random.default_rng(0)
    sample = rng.normal(1500, 100, 200000) * rng.normal(1e-4, 1e-5, 200000)
    assert se == pytest.approx(sample.std(), rel=0.02)
    fit = relax.fit_kelvin_voigt(T_S, _curve(0.2 * WINDOW_S, noise=0.003,
                                             rng=np.random.default_rng(1)))
    eta2, se2 = fit.apparent_viscosity(2000.0)
    assert eta2 == pytest.approx(2000.0 * fit.tau_s)
    assert se2 == pytest.approx(2000.0 * fit.tau_stderr_s)


def test_corrected_viscosity_is_the_papers_formula():
    rng = np.random.default_rng(2)
    r = rng.uniform(3, 7, 100)
    e = rng.uniform(1000, 1500, 100)
    eta_a = rng.uniform(0.1, 1.0, 100)
    expected = -5.49e-3 * r - 1.82e-5 * e + 1.12 * eta_a - 0.01
    np.testing.assert_allclose(relax.corrected_viscosity(eta_a, r, e), expected,
                               rtol=1e-15, atol=1e-16)
    assert relax.corrected_viscosity(0.125, 5.0, 1500.0) == pytest.approx(
        -5.49e-3 * 5 - 1.82e-5 * 1500 + 1.12 * 0.125 - 0.01, rel=1e-15)
    # stiff cells with a small apparent viscosity come out negative (seed: E = 3 kPa)
    with pytest.warns(relax.NegativeViscosityWarning, match="1 corrected"):
        value = relax.corrected_viscosity([0.05, 0.5], [5.0, 5.0], [3000.0, 3000.0])
    assert value[0] < 0 < value[1]


def test_fit_correction_recovers_known_coefficients():
    rng = np.random.default_rng(4)
    n = 300
    table = pd.DataFrame({"radius_um": rng.uniform(3, 7, n),
                          "emodulus_pa": rng.uniform(1000, 3000, n),
                          "eta_a_pa_s": rng.uniform(0.03, 1.0, n)})
    true = relax.ViscosityCorrection(-4e-3, -2e-5, 1.05, 0.02)
    table["eta_true_pa_s"] = true(table.eta_a_pa_s, table.radius_um, table.emodulus_pa)
    fitted = relax.fit_correction(table)
    for name in ("coef_radius_per_um", "coef_emodulus_per_pa", "coef_eta_a", "intercept_pa_s"):
        assert getattr(fitted, name) == pytest.approx(getattr(true, name), rel=1e-9, abs=1e-12)
    assert fitted.r2 == pytest.approx(1.0) and fitted.n_samples == n
    # with scatter: coefficients within their sampling error, R² below 1, short names work
    noisy = table.rename(columns={"radius_um": "r", "emodulus_pa": "E", "eta_a_pa_s": "eta_a",
                                  "eta_true_pa_s": "eta_true"})
    noisy["eta_true"] += rng.normal(0, 0.01, n)
    fitted = relax.fit_correction(noisy)
    assert fitted.coef_eta_a == pytest.approx(1.05, abs=0.01)
    assert fitted.coef_radius_per_um == pytest.approx(-4e-3, abs=2e-3)
    assert 0.9 < fitted.r2 < 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", relax.NegativeViscosityWarning)
        corrected = relax.corrected_viscosity(noisy.eta_a, noisy.r, noisy.E, correction=fitted)
    np.testing.assert_allclose(corrected, fitted(noisy.eta_a, noisy.r, noisy.E))
    with pytest.raises(ValueError, match="radius_um"):
        relax.fit_correction(table.drop(columns="radius_um"))


def _track_table(rng, taus, inlet_x_um=120.0, frame_rate_hz=4000.0, velocity=0.05):
    rows = []
    for track_id, tau in enumerate(taus):
        t_inlet = rng.uniform(0, 1)
        n = int(400e-6 / velocity * frame_rate_hz) + 4
        frames = np.arange(-3, n)
        time = t_inlet + frames / frame_rate_hz + rng.uniform(0, 1 / frame_rate_hz)
        x_rel = (time - t_inlet) * velocity * 1e6
        i2 = relax.kelvin_voigt(time - t_inlet, 1.05, 0.2, tau) + rng.normal(0, 0.002, time.size)
        rows.append(pd.DataFrame({"track_id": track_id, "time": time, "frame": frames,
                                  "pos_x": x_rel + inlet_x_um, "inert_ratio_raw": np.sqrt(i2)}))
    return pd.concat(rows, ignore_index=True)


def test_fit_tracks_lmfit_and_batch_agree():
    rng = np.random.default_rng(9)
    taus = [4e-4, 8e-4, 1.2e-3]
    events = _track_table(rng, taus)
    lm = relax.fit_tracks(events, inlet_x_um=120.0)
    fast = relax.fit_tracks(events, inlet_x_um=120.0, method="batch")
    assert list(lm.index) == [0, 1, 2]
    np.testing.assert_allclose(lm["velocity_m_s"], 0.05, rtol=1e-9)
    assert lm["identified"].all()
    np.testing.assert_allclose(lm["tau_s"], fast["tau_s"], rtol=1e-6)
    for tau, est, se in zip(taus, lm["tau_s"], lm["tau_stderr_s"]):
        assert abs(est - tau) < 4 * se
    np.testing.assert_allclose(lm["eps2"], 0.2, atol=5 * lm["eps2_stderr"].max())
    with pytest.raises(ValueError, match="lacks the column"):
        relax.fit_tracks(events.drop(columns="time"))


def _run_fit_cli(argv):
    import argparse

    from rtdc_analysis.cli import fit as fit_cli

    parser = argparse.ArgumentParser()
    fit_cli.add_arguments(parser)
    return fit_cli.run(parser.parse_args(argv))


def test_fit_cli_end_to_end(tmp_path):
    """CSV tracks -> results with τ, E_a (checked against dclab), η_a, η_corr, figure."""
    dclab_em = pytest.importorskip("dclab.features.emodulus")
    rng = np.random.default_rng(21)
    events = _track_table(rng, [4e-4, 8e-4], inlet_x_um=120.0)
    events["area_um"] = rng.normal(90.0, 1.0, len(events))
    events["deform"] = rng.normal(0.02, 0.001, len(events))
    events["volume"] = 4 / 3 * np.pi * 5.0 ** 3
    tracks = tmp_path / "tracks.csv"
    events.to_csv(tracks, index=False)
    out = tmp_path / "results.csv"
    code = _run_fit_cli([str(tracks), "-o", str(out), "--inlet-x-um", "120",
                         "--channel-width-um", "20", "--flow-rate-ul-s", "0.04",
                         "--medium", "CellCarrier", "--temperature-c", "24",
                         "--pixel-size-um", "0.34"])
    assert code == 0
    res = pd.read_csv(out, keep_default_na=False, na_values=[""])
    assert list(res["track_id"]) == [0, 1]
    for track_id, tau in [(0, 4e-4), (1, 8e-4)]:
        row = res.set_index("track_id").loc[track_id]
        assert abs(row["tau_s"] - tau) < 4 * row["tau_stderr_s"]
        sel = (events.track_id == track_id) & (events.pos_x - 120.0).between(250, 300)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            e_ref = dclab_em.get_emodulus(
                deform=events.deform[sel].to_numpy(), area_um=events.area_um[sel].to_numpy(),
                medium="CellCarrier", channel_width=20.0, flow_rate=0.04, px_um=0.34,
                temperature=24.0, lut_data="HE-2D-FEM-22",
                visc_model="buyukurganci-2022") * 1e3
        assert row["n_stationary"] == sel.sum()
        assert row["emodulus_pa"] == pytest.approx(np.mean(e_ref), rel=1e-6)
        assert row["emodulus_stderr_pa"] == pytest.approx(
            np.std(e_ref, ddof=1) / np.sqrt(e_ref.size), rel=1e-6)
        assert row["radius_um"] == pytest.approx(5.0, rel=1e-9)
        assert row["eta_a_pa_s"] == pytest.approx(row["emodulus_pa"] * row["tau_s"], rel=1e-9)
        assert row["eta_corr_pa_s"] == pytest.approx(
            -5.49e-3 * 5.0 - 1.82e-5 * row["emodulus_pa"] + 1.12 * row["eta_a_pa_s"] - 0.01,
            rel=1e-9)
    figure = tmp_path / "results_fits.png"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the removed --fast is accepted, ignored with a warning: the same (default) fit
    out_fast = tmp_path / "fast.csv"
    _run_fit_cli([str(tracks), "-o", str(out_fast), "--inlet-x-um", "120", "--fast",
                  "--channel-width-um", "20", "--flow-rate-ul-s", "0.04",
                  "--viscosity-mpa-s", "6.0", "--pixel-size-um", "0", "--no-figure", "--quiet"])
    fast = pd.read_csv(out_fast)
    np.testing.assert_allclose(fast["tau_s"], res["tau_s"], rtol=1e-12)


def test_fit_cli_reports_missing_settings(tmp_path):
    from rtdc_analysis.cli import CLIError

    rng = np.random.default_rng(1)
    events = _track_table(rng, [4e-4])
    events["area_um"], events["deform"] = 90.0, 0.02
    tracks = tmp_path / "tracks.csv"
    events.to_csv(tracks, index=False)
    base = [str(tracks), "-o", str(tmp_path / "r.csv"), "--inlet-x-um", "120",
            "--pixel-size-um", "0.34"]
    with pytest.raises(CLIError, match="channel width"):
        _run_fit_cli(base)
    with pytest.raises(CLIError, match="medium"):
        _run_fit_cli(base + ["--channel-width-um", "20", "--flow-rate-ul-s", "0.04"])
    events.drop(columns="track_id").to_csv(tracks, index=False)
    with pytest.raises(CLIError, match="track_id"):
        _run_fit_cli(base)


def test_fit_cli_reads_settings_from_rtdc_metadata(tmp_path):
    """An .rtdc events file: W, Q, medium, temperature and pixel size from its metadata."""
    from rtdc_analysis.io import make_meta, write_rtdc

    rng = np.random.default_rng(8)
    events = _track_table(rng, [8e-4], inlet_x_um=30.0)
    events["area_um"] = rng.normal(90.0, 1.0, len(events))
    events["deform"] = rng.normal(0.02, 0.001, len(events))
    meta = make_meta(pixel_size_um=0.34, frame_rate_hz=4000.0, channel_width_um=20.0,
                     flow_rate_ul_s=0.04, medium="CellCarrier", roi_shape=(80, 1200),
                     temperature_c=24.0)
    path = write_rtdc(tmp_path / "tracks.rtdc", events, meta)
    out = tmp_path / "res.csv"
    assert _run_fit_cli([str(path), "-o", str(out), "--inlet-x-px", str(30.0 / 0.34),
                         "--no-figure"]) == 0
    from_file = pd.read_csv(out)
    csv = tmp_path / "tracks.csv"
    events.to_csv(csv, index=False)
    out2 = tmp_path / "res2.csv"
    _run_fit_cli([str(csv), "-o", str(out2), "--inlet-x-um", "30", "--no-figure",
                  "--channel-width-um", "20", "--flow-rate-ul-s", "0.04", "--medium",
                  "CellCarrier", "--temperature-c", "24", "--pixel-size-um", "0.34"])
    explicit = pd.read_csv(out2)
    np.testing.assert_allclose(from_file["tau_s"], explicit["tau_s"], rtol=1e-9)
    np.testing.assert_allclose(from_file["emodulus_pa"], explicit["emodulus_pa"], rtol=1e-9)


def test_unlinked_events_and_time_from_frames(tmp_path):
    rng = np.random.default_rng(12)
    events = _track_table(rng, [8e-4], inlet_x_um=30.0, frame_rate_hz=4000.0)
    events["area_um"] = rng.normal(90.0, 1.0, len(events))
    events["deform"] = rng.normal(0.02, 0.001, len(events))
    stray = events.iloc[:7].assign(track_id=-1, inert_ratio_raw=3.0)
    with_stray = pd.concat([events, stray], ignore_index=True)
    fits = relax.fit_tracks(with_stray, inlet_x_um=30.0)
    assert list(fits.index) == [0]
    np.testing.assert_allclose(fits["tau_s"], relax.fit_tracks(events, inlet_x_um=30.0)["tau_s"])
    # a table with frames only: time = frame / frame rate
    frames_only = events.assign(frame=np.round(events["time"] * 4000.0)).drop(columns="time")
    csv = tmp_path / "frames.csv"
    frames_only.to_csv(csv, index=False)
    base = [str(csv), "-o", str(tmp_path / "r.csv"), "--inlet-x-um", "30", "--no-figure",
            "--channel-width-um", "20", "--flow-rate-ul-s", "0.04",
            "--buffer-viscosity-mpa-s", "6", "--pixel-size-um", "0.34"]
    from rtdc_analysis.cli import CLIError

    with pytest.raises(CLIError, match="frame-rate"):
        _run_fit_cli(base)
    assert _run_fit_cli(base + ["--frame-rate-hz", "4000"]) == 0
    res = pd.read_csv(tmp_path / "r.csv")
    assert abs(res["tau_s"].iloc[0] - 8e-4) < 4 * res["tau_stderr_s"].iloc[0]
