"""Tiltmeter calibration from simulated runs (star tables, fixed seeds).

The run: a levelled cycle and deliberate axis tilts at evenly spaced azimuths, read by
tiltmeters whose true scale factors and axis orientations differ from the instrument file.
Checks: the estimated [tiltmeter] values agree with the truth within 3σ and σ is small enough
for 0.1 % in scale and 0.05° in orientation; the fix bias of a 1 % scale error with the
paper's 3″ axis tilt (≈ 0.03″) is there with the readings as they are and gone (< 3σ) with
the calibrated table; the command writes a valid instrument-file fragment.
"""

import dataclasses
import json
import math

import numpy as np
import pytest

from zenith_astrometry import simulate as S
from zenith_astrometry.cli import main
from zenith_astrometry.exceptions import InputError, SolveError
from zenith_astrometry.frames import Tiltmeter, load_instrument
from zenith_astrometry.simulate_calibration import calibration_star_tables, calibration_tilts
from zenith_astrometry.solver import fit_cycle
from zenith_astrometry.tiltcal import _gmat, _offset, calibrate, compose, cycle_axes, cycle_axis

KEYS = ("scale_x", "scale_y", "rotation_x_deg", "rotation_y_deg")
ROT = np.arange(8) * 45.0          # 8 positions (fast); the calibration works per frame
TRUE = Tiltmeter(scale_x=1.01, scale_y=1.004, rotation_x_deg=0.4, rotation_y_deg=-0.25)


@pytest.fixture(scope="module")
def camera():
    sc = S.scenario("paper")
    cam = sc.camera()
    return cam, cam.replace(focal_mm=sc.focal_mm, xc=None, yc=None)


@pytest.fixture(scope="module")
def run(camera):
    cam, model0 = camera
    tabs = calibration_star_tables(cam, calibration_tilts(8, 60.0), TRUE, rotations=ROT,
                                   n_per_frame=25, seed=11)
    axes = cycle_axes([(f"c{i}", t, model0) for i, t in enumerate(tabs)])
    return tabs, axes, calibrate(axes)


def test_recovers_scale_and_orientation(run):
    _, _, cal = run
    for k in KEYS:
        err = getattr(cal.tiltmeter, k) - getattr(TRUE, k)
        sig = cal.tiltmeter_sigma[k]
        assert abs(err) < 3 * sig, (k, err, sig)
        # the run resolves 0.1 % of scale and 0.05° of orientation at 3σ
        assert 3 * sig < (1e-3 if k.startswith("scale") else 0.05), (k, sig)
    # signs and the common rotation are the current (default) file's
    assert (cal.tiltmeter.sign_x, cal.tiltmeter.sign_y, cal.tiltmeter.rotation_deg) == (1, 1, 0)
    # the tiltmeter noise (0.05″ per reading) is estimated
    assert cal.reading_sigma_arcsec == pytest.approx(0.05, rel=0.2)
    # each cycle's tilt: the levelled one near zero, the others 60″
    mags = [c["tilt_arcsec"] for c in cal.cycles]
    assert mags[0] < 0.1 and all(abs(m - 60.0) < 0.5 for m in mags[1:])


def test_plumb_line_of_the_run(run, camera):
    cam, _ = camera
    _, _, cal = run
    st = cal.station
    de = (st["lon_deg"] - cam.lon_deg) * 3600 * math.cos(math.radians(cam.lat_deg))
    dn = (st["lat_deg"] - cam.lat_deg) * 3600
    assert abs(de) < 3 * st["sigma_lon_arcsec"] and abs(dn) < 3 * st["sigma_lat_arcsec"]


def test_bias_of_a_scale_error_disappears(camera):
    """A 1 % scale error with a 3″ axis tilt biases the fix by ≈ 0.03″; after calibration
    the bias is below 3σ (σ of the fix and of the calibration propagated)."""
    cam, model0 = camera
    one_pct = Tiltmeter(scale_x=1.01, scale_y=1.01)
    az = math.radians(40.0)
    tau = 3.0 * np.array([math.sin(az), math.cos(az)])
    (tab,) = calibration_star_tables(cam, [tau], one_pct, n_per_frame=40, sigma_px=0.01,
                                     frame_sigma_arcsec=0.0, reading_noise_arcsec=0.0,
                                     seed=5)
    # calibrate the same tiltmeters (the run above with their truth swapped in)
    tabs = calibration_star_tables(cam, calibration_tilts(8, 60.0), one_pct, rotations=ROT,
                                   n_per_frame=25, seed=12)
    cal1 = calibrate([cycle_axis(t, model0, name=str(i)) for i, t in enumerate(tabs)])
    raw = np.asarray(tab.meta["raw_readings_arcsec"])
    k = np.array([int(f[-2:]) for f in tab["frame"]])
    cphi = math.cos(math.radians(cam.lat_deg))
    errs = {}
    for label, tm in (("raw", Tiltmeter()), ("calibrated", cal1.tiltmeter)):
        t = tab.copy()
        rx, ry = tm.correct(raw[:, 0], raw[:, 1])
        t["tilt_x"], t["tilt_y"] = rx[k], ry[k]
        sol = fit_cycle(t, model0, per_frame=False)
        s = sol.station()
        errs[label] = (np.array([(sol.model.lon_deg - cam.lon_deg) * 3600 * cphi,
                                 (sol.model.lat_deg - cam.lat_deg) * 3600]),
                       np.array([s["sigma_lon_arcsec"], s["sigma_lat_arcsec"]]))
    sig_cal = 3.0 * (max(cal1.tiltmeter_sigma["scale_x"], cal1.tiltmeter_sigma["scale_y"])
                     + math.radians(max(cal1.tiltmeter_sigma["rotation_x_deg"],
                                        cal1.tiltmeter_sigma["rotation_y_deg"])))
    e_raw, s_raw = errs["raw"]
    e_cal, s_cal = errs["calibrated"]
    # readings 1 % low: the fitted plumb line is the axis minus 0.99 τ, i.e. n + 0.0099 τ
    want = tau * (1 - 1 / 1.01)
    assert np.hypot(*want) == pytest.approx(0.0297, abs=1e-4)
    np.testing.assert_array_less(np.abs(e_raw - want), 3 * np.hypot(s_raw, sig_cal))
    assert np.all(np.abs(e_raw) > 10 * s_raw)
    np.testing.assert_array_less(np.abs(e_cal), 3 * np.hypot(s_cal, sig_cal))


def test_composes_with_the_current_table(camera):
    """Readings already corrected for signs and a 90° mounting: the calibration composes."""
    cam, model0 = camera
    current = Tiltmeter(sign_y=-1, rotation_deg=90.0)
    true = Tiltmeter(sign_y=-1, rotation_deg=90.0, scale_x=0.992, rotation_x_deg=-0.3,
                     rotation_y_deg=0.2, zero_x_arcsec=1.5)
    tabs = calibration_star_tables(cam, calibration_tilts(4, 60.0, level=False), true,
                                   current=current, rotations=ROT, n_per_frame=20, seed=3)
    cal = calibrate([cycle_axis(t, model0, name=str(i)) for i, t in enumerate(tabs)], current)
    got = cal.tiltmeter
    assert (got.sign_x, got.sign_y, got.rotation_deg) == (1, -1, 90.0)
    for k in (*KEYS, "zero_x_arcsec", "zero_y_arcsec"):
        assert abs(getattr(got, k) - getattr(true, k)) < 3 * cal.tiltmeter_sigma[k], k


def test_compose_is_exact():
    """compose() of the exact sensitivities gives back the true table."""
    current = Tiltmeter(sign_x=-1, rotation_deg=30.0, scale_y=1.02)
    true = Tiltmeter(sign_x=-1, rotation_deg=30.0, scale_x=1.013, scale_y=1.02 * 0.997,
                     rotation_x_deg=0.5, rotation_y_deg=-0.7, zero_y_arcsec=-2.0)
    # readings through the current table: m = M_cur (raw − zero_cur), raw from the truth
    rng = np.random.default_rng(0)
    t = rng.normal(0, 30, (2, 50))
    m = np.stack(current.correct(*true.readings(*t)))
    # fit m = G t + z exactly (linear least squares)
    a = np.vstack([t, np.ones(50)]).T
    coef, *_ = np.linalg.lstsq(a, m.T, rcond=None)
    g, z = coef[:2].T, coef[2]
    p = [np.hypot(*g[0]), math.atan2(g[0, 1], g[0, 0]), np.hypot(*g[1]),
         math.atan2(-g[1, 0], g[1, 1]), z[0], z[1]]
    got = compose(current, p)
    for k, v in true.to_table().items():
        assert getattr(got, k) == pytest.approx(v, abs=1e-9), k


def test_degenerate_runs_are_refused(run, camera):
    _, axes, _ = run
    with pytest.raises(InputError, match="at least two cycles"):
        calibrate(axes[:1])
    cam, model0 = camera
    same = calibration_star_tables(cam, [[10.0, 0.0], [10.0, 0.0]], TRUE, rotations=ROT,
                                   n_per_frame=15, seed=1, reading_noise_arcsec=0.0)
    with pytest.raises(SolveError, match="different axis tilts"):
        calibrate([cycle_axis(t, model0, name=str(i)) for i, t in enumerate(same)])


def test_command_writes_a_fragment(run, tmp_path, capsys):
    tabs, _, _ = run
    paths = []
    for i, t in enumerate(tabs[:5]):
        p = tmp_path / f"cycle{i}.ecsv"
        t.write(p, format="ascii.ecsv")
        paths.append(str(p))
    frag = tmp_path / "tilt.toml"
    rc = main(["calibrate-tilt", *paths, "--width", "4096", "--height", "4096",
               "--out", str(frag), "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    doc = json.loads(out)
    assert doc["n_cycles"] == 5 and doc["fragment_file"] == str(frag)
    for k in ("parameters", "sigma", "tiltmeter", "tiltmeter_sigma", "station", "cycles",
              "reading_sigma_arcsec", "covariance", "fragment", "notes"):
        assert k in doc
    tm = Tiltmeter.from_instrument(str(frag))
    assert tm == Tiltmeter.from_table(doc["tiltmeter"])
    for k in KEYS:
        assert abs(getattr(tm, k) - getattr(TRUE, k)) < 3 * doc["tiltmeter_sigma"][k]
    assert load_instrument(str(frag))["tiltmeter"]["scale_x"] == tm.scale_x
    # bad input: one line, exit 2, nothing written
    rc = main(["calibrate-tilt", paths[0], "--width", "4096", "--height", "4096",
               "--out", str(tmp_path / "no.toml")])
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ": error:" in ln]
    assert rc == 2 and len(err) == 1 and "two cycles" in err[0]
    assert not (tmp_path / "no.toml").exists()


def test_simulated_frames_carry_the_true_tiltmeters_readings(tmp_path):
    from zenith_astrometry.frames import read_frame
    from zenith_astrometry.simulate_calibration import simulate_calibration_run

    sc = S.scenario("paper", size=128, positions=8, direction="cw")
    true = Tiltmeter(scale_x=1.01, rotation_y_deg=0.5, zero_y_arcsec=0.3)
    cycles = simulate_calibration_run(sc, tmp_path, [[0.0, 0.0], [30.0, 0.0]], true, seed=2,
                                      stars=S.synthetic_star_field(sc, seed=1), workers=1)
    assert len(cycles) == 2
    toml = tmp_path / "true.toml"
    toml.write_text("[tiltmeter]\n" + "".join(f"{k} = {v}\n"
                                             for k, v in true.to_table().items()))
    noise = sc.tiltmeter_noise_arcsec
    for cyc in cycles:
        with open(cyc.truth_path) as fh:
            truth = json.load(fh)
        assert truth["true_tiltmeter"] == true.to_table()
        for path, fr in zip(cyc.files, truth["frames"]):
            t = (fr["tilt_x_arcsec"], fr["tilt_y_arcsec"])
            good = read_frame(path, toml)           # the true table gives the true tilt
            assert abs(good.tilt_x_arcsec - t[0]) < 5 * noise * 1.01
            assert abs(good.tilt_y_arcsec - t[1]) < 5 * noise * 1.01
            raw = read_frame(path)
            assert raw.tilt_x_arcsec == pytest.approx(fr["tiltx_reading_arcsec"])
    # re-levelling takes time: the cycles follow each other and group as two cycles
    from zenith_astrometry import campaign

    t0 = [c.truth["frames"][-1]["time_utc_mid"] for c in cycles]
    t1 = [c.truth["frames"][0]["time_utc_mid"] for c in cycles]
    assert t1[1] > t0[0]
    files = [f for c in cycles for f in c.files]
    groups = campaign.group_cycles([campaign.header_info(f) for f in files])
    assert [sorted(g.files) for g in groups] == [sorted(c.files) for c in cycles]
    # the 30″ tilt read 1 % low by X shows in the raw readings (up to 0.3″ ≫ the noise)
    fr = cycles[1].truth["frames"]
    dx = [abs(f["tiltx_reading_arcsec"] * 1.01 - f["tilt_x_arcsec"]) for f in fr]
    raw_err = [abs(f["tiltx_reading_arcsec"] - f["tilt_x_arcsec"]) for f in fr]
    assert max(dx) < 5 * noise * 1.01 and max(raw_err) > 0.2


def test_only_the_mean_scale_and_orientation_move_the_station(camera):
    """Opposite scale (or orientation) errors of the two tiltmeters average out over a
    symmetric cycle; equal ones shift the station by |τ|·δ (design note §4)."""
    cam, model0 = camera
    az = math.radians(40.0)
    tau = 3.0 * np.array([math.sin(az), math.cos(az)])
    cphi = math.cos(math.radians(cam.lat_deg))
    shifts = {}
    for label, tm in (("same", Tiltmeter(scale_x=1.01, scale_y=1.01)),
                      ("opposite", Tiltmeter(scale_x=1.01, scale_y=1 / 1.01)),
                      ("rot_same", Tiltmeter(rotation_x_deg=1.0, rotation_y_deg=1.0)),
                      ("rot_opposite", Tiltmeter(rotation_x_deg=1.0, rotation_y_deg=-1.0))):
        (tab,) = calibration_star_tables(cam, [tau], tm, n_per_frame=40, sigma_px=0.01,
                                         frame_sigma_arcsec=0.0, reading_noise_arcsec=0.0,
                                         seed=8)
        sol = fit_cycle(tab, model0, per_frame=False)
        s = sol.station()
        shifts[label] = (np.hypot((sol.model.lon_deg - cam.lon_deg) * 3600 * cphi,
                                  (sol.model.lat_deg - cam.lat_deg) * 3600),
                         np.hypot(s["sigma_lon_arcsec"], s["sigma_lat_arcsec"]))
    for label, want in (("same", 3.0 * (1 - 1 / 1.01)),
                        ("rot_same", 3.0 * 2 * math.sin(math.radians(0.5))),
                        ("opposite", 0.0), ("rot_opposite", 0.0)):
        got, sig = shifts[label]
        assert abs(got - want) < 3 * sig + 0.002 * want, (label, got, want, sig)
    assert shifts["same"][0] > 10 * shifts["same"][1]
    # the stated calibration σ turns into station σ as |τ|·σ
    tm = Tiltmeter(sigma_scale=3e-4, sigma_rotation_deg=0.02)
    along, across = tm.station_sigma_arcsec(3.0)
    assert along == pytest.approx(9e-4) and across == pytest.approx(3 * math.radians(0.02))
    assert Tiltmeter().station_sigma_arcsec(3.0) is None


def test_calibration_states_the_sigma_that_moves_a_station(run):
    _, _, cal = run
    tm = cal.tiltmeter
    c = cal.covariance
    # σ of the mean relative scale and the mean orientation, from the covariance
    w = np.array([0.5 / cal.parameters["g_x"], 0, 0.5 / cal.parameters["g_y"], 0])
    assert tm.sigma_scale == pytest.approx(math.sqrt(w @ c[:4, :4] @ w), rel=1e-9)
    assert tm.sigma_scale < min(cal.tiltmeter_sigma["scale_x"], cal.tiltmeter_sigma["scale_y"])
    assert 0 < tm.sigma_rotation_deg < max(cal.tiltmeter_sigma["rotation_x_deg"],
                                           cal.tiltmeter_sigma["rotation_y_deg"])


def test_calibrated_sigma_feeds_the_systematic_budget(camera):
    from zenith_astrometry.tiltcal import budget_table

    cam, model0 = camera
    inst = {"tiltmeter": {"scale_x": 1.01, "sigma_scale": 3e-4, "sigma_rotation_deg": 0.02}}
    assert budget_table(inst) == {"tilt_scale": 3e-4, "tilt_rotation_deg": 0.02}
    # an explicit [budget] value wins
    assert budget_table({**inst, "budget": {"tilt_scale": 0.002}})["tilt_scale"] == 0.002
    assert budget_table({}) == {}
    (tab,) = calibration_star_tables(cam, [[0.0, 3.0]], Tiltmeter(), n_per_frame=20,
                                     rotations=ROT, seed=4)
    sol = fit_cycle(tab, model0, per_frame=False, budget=budget_table(inst))
    terms = {r["term"]: r for r in sol.systematic["terms"]}
    # 3″ north tilt: the scale term moves Φ by 3″·3e-4, the orientation term Λ·cos Φ by
    # 3″·0.02° (rad)
    assert terms["tilt_scale"]["value"] == 3e-4
    assert terms["tilt_scale"]["sigma_lat_arcsec"] == pytest.approx(9e-4, rel=0.05)
    assert terms["tilt_rotation"]["sigma_lon_arcsec"] == pytest.approx(
        3 * math.radians(0.02), rel=0.05)


def test_per_frame_components_pooled_over_the_run(run):
    """Every cycle of the run is fitted with the same (pooled) per-frame components."""
    _, axes, _ = run
    e = {round(a.frame_sigma_east_arcsec, 12) for a in axes}
    n = {round(a.frame_sigma_north_arcsec, 12) for a in axes}
    assert len(e) == 1 and len(n) == 1
    # the run's per-frame error is 0.08″ per axis; 9 cycles of 8 frames leave ≈ 5 degrees
    # of freedom per cycle and direction: σ to ≈ 1/√(2·45) ≈ 11 %, ±32 % at 3 se
    assert e.pop() == pytest.approx(0.08, rel=0.32) and n.pop() == pytest.approx(0.08, rel=0.32)
    assert all(any("pooled over the run" in x for x in a.notes) for a in axes)


def _synthetic_run(axes, p_true, tilts, rng, cycle_sigma, reading_sigma=0.05):
    """The run's geometry with axis directions and readings drawn from the model itself:
    axis = truth + N(0, image-fit covariance) + N(0, cycle_sigma²·I), m = G·T·τ + z + noise."""
    from zenith_astrometry.camera import enu_matrix

    n_ll = (axes[0].lon_deg, axes[0].lat_deg)
    enu = enu_matrix(*n_ll)
    g = _gmat(p_true)
    out = []
    for ax, tau in zip(axes, tilts):
        tk = np.einsum("kai,bi->kab", ax.sensor_axes, enu[:2])
        m = tk @ tau @ g.T + p_true[4:6] + rng.normal(0, reading_sigma, (ax.n_frames, 2))
        d = rng.multivariate_normal([0, 0], ax.cov_arcsec2) + rng.normal(0, cycle_sigma, 2)
        lon, lat = _offset(n_ll, tau[0] + d[0], tau[1] + d[1])
        out.append(dataclasses.replace(ax, lon_deg=lon, lat_deg=lat, readings=m))
    return out


def _pulls(cal, p_true):
    est = [cal.parameters["g_x"], math.radians(cal.parameters["phi_x_deg"]),
           cal.parameters["g_y"], math.radians(cal.parameters["phi_y_deg"])]
    sig = [cal.sigma["g_x"], math.radians(cal.sigma["phi_x_deg"]), cal.sigma["g_y"],
           math.radians(cal.sigma["phi_y_deg"])]
    return (np.array(est) - p_true[:4]) / np.array(sig)


P_TRUE = np.array([1.01, math.radians(0.4), 0.996, math.radians(-0.25), 0.3, -0.2])


@pytest.mark.parametrize("cycle_sigma", [0.0, 0.06])
def test_error_common_to_a_cycle_is_in_sigma(run, cycle_sigma):
    """An error common to each cycle (independent between cycles) is invisible to the cycle
    fits. The calibration tests the run for it (the axis directions' χ² against its 84 %
    quantile), estimates it when shown and widens σ for that estimate (Satterthwaite):
    pull scatter 1 within 3 standard errors (+0.1 for the test's conservative side: a run
    without the error keeps ≈ 0.92, docs/tilt-calibration.md) with and without the error;
    held at zero with the error there, σ is far too small."""
    _, axes, _ = run
    tilts = np.array([[0.0, 0.0], *calibration_tilts(8, 60.0)[1:]])
    rng = np.random.default_rng(7)
    n = 120
    pulls, held, shown, got_sigma = [], [], [], []
    for _ in range(n):
        syn = _synthetic_run(axes, P_TRUE, tilts, rng, cycle_sigma=cycle_sigma)
        cal = calibrate(syn)
        pulls.append(_pulls(cal, P_TRUE))
        shown.append(cal.cycle_test["significant"])
        got_sigma.append(cal.cycle_sigma_arcsec)
        if cycle_sigma > 0:
            held.append(_pulls(calibrate(syn, cycle_sigma_arcsec=0.0), P_TRUE))
    se = 1 / math.sqrt(2 * (n - 1))
    p = np.array(pulls)
    assert np.all(p.std(axis=0, ddof=1) < 1 + 3 * se)
    assert np.all(p.std(axis=0, ddof=1) > 1 - 3 * se - 0.1)
    np.testing.assert_array_less(np.abs(p.mean(axis=0)), 3 / math.sqrt(n))
    frac = float(np.mean(shown))
    if cycle_sigma == 0:
        # the test's level: 16 % of the runs show an error that is not there
        assert frac < 0.16 + 3 * math.sqrt(0.16 * 0.84 / n)
    else:
        assert frac > 0.9
        # the component itself: its mean over the runs near the injected 0.06″
        assert np.sqrt(np.mean(np.square(got_sigma))) == pytest.approx(0.06, rel=0.15)
        # held at zero the scatter is that of σ² + 0.06² against σ² alone: far above 1
        q = np.array(held)
        assert np.all(q.std(axis=0, ddof=1) > 1 + 5 * se)


def test_cycle_common_error_from_star_tables(camera):
    """Star tables with 0.05″ common to each cycle: the estimate lies in the χ² interval
    of its ≈ 2·(cycles) − 6 degrees of freedom, and the values stay within 3σ."""
    cam, model0 = camera
    tabs = calibration_star_tables(cam, calibration_tilts(8, 60.0), TRUE, rotations=ROT,
                                   n_per_frame=25, cycle_sigma_arcsec=0.05, seed=21)
    assert all(np.hypot(*t.meta["cycle_shift_arcsec"]) > 0 for t in tabs)
    cal = calibrate(cycle_axes([(str(i), t, model0) for i, t in enumerate(tabs)]))
    # ν ≈ 12: the 99.7 % interval of χ²_12/12 is [0.24, 2.5]; the cycle fits' own σ adds
    assert 0.05 * math.sqrt(0.24) < cal.cycle_sigma_arcsec < 0.05 * math.sqrt(2.5) + 0.01
    doc = cal.to_dict()
    assert doc["cycle_sigma_estimated"] is True and doc["cycle_sigma_test"]["significant"]
    # σ widened for the estimate's uncertainty: ν of the tiltmeter terms ≈ a run's cycles
    assert all(3 < doc["sigma_dof"][k] < 100 for k in ("g_x", "phi_x", "g_y", "phi_y"))
    for k in KEYS:
        assert abs(getattr(cal.tiltmeter, k) - getattr(TRUE, k)) < 3 * cal.tiltmeter_sigma[k]
    held = calibrate(cycle_axes([(str(i), t, model0) for i, t in enumerate(tabs)]),
                     cycle_sigma_arcsec=0.05)
    assert held.cycle_sigma_arcsec == pytest.approx(0.05)
    assert not held.cycle_sigma_estimated
    with pytest.raises(InputError, match="non-negative"):
        calibrate(cal_axes_stub := cycle_axes([(str(i), t, model0)
                                               for i, t in enumerate(tabs[:2])]),
                  cycle_sigma_arcsec=-1.0)
    del cal_axes_stub


def test_design_rule_predicts_the_run_and_says_whether_the_goal_is_met(run):
    """tiltcal.design_sigma for the run's design, with the run's own axis σ, error common
    to a cycle and tiltmeter noise, predicts the calibration's σ of every scale factor and
    orientation (within 35 %: the rule ignores the anisotropic part and the levelled
    cycle); the goal report says whether three σ are within 0.1 % and 0.05°."""
    from zenith_astrometry.tiltcal import GOAL_ROTATION_DEG, GOAL_SCALE, design_sigma

    _, _, cal = run
    g = cal.goal()
    d = g["design"]
    assert d["n_tilted"] == 8 and d["tilt_arcsec"] == pytest.approx(60.0, rel=0.01)
    assert d["frames_per_cycle"] == len(ROT)
    for k in ("scale_x", "scale_y"):
        assert cal.tiltmeter_sigma[k] == pytest.approx(d["sigma_scale"], rel=0.35)
    for k in ("rotation_x_deg", "rotation_y_deg"):
        assert cal.tiltmeter_sigma[k] == pytest.approx(d["sigma_rotation_deg"], rel=0.35)
    three = max(g["three_sigma"][k] for k in ("scale_x", "scale_y"))
    three_r = max(g["three_sigma"][k] for k in ("rotation_x_deg", "rotation_y_deg"))
    assert g["met"] == (three <= GOAL_SCALE and three_r <= GOAL_ROTATION_DEG)
    assert cal.to_dict()["goal"]["met"] == g["met"]
    # the rule: σ ∝ 1/(T·√C); the smallest tilt for C cycles meets the goal exactly
    a = design_sigma(6, 40.0, axis_sigma_arcsec=0.025, cycle_sigma_arcsec=0.04)
    b = design_sigma(24, 80.0, axis_sigma_arcsec=0.025, cycle_sigma_arcsec=0.04)
    assert b["sigma_scale"] == pytest.approx(a["sigma_scale"] / 4.0, rel=1e-9)
    assert not a["meets_goal"] and b["meets_goal"]
    edge = design_sigma(6, a["required_tilt_arcsec"], axis_sigma_arcsec=0.025,
                        cycle_sigma_arcsec=0.04)
    assert 3.0 * edge["sigma_rotation_deg"] == pytest.approx(GOAL_ROTATION_DEG, rel=1e-9)
    assert design_sigma(a["required_cycles"], 40.0, axis_sigma_arcsec=0.025,
                        cycle_sigma_arcsec=0.04)["meets_goal"]
    assert not design_sigma(a["required_cycles"] - 1, 40.0, axis_sigma_arcsec=0.025,
                            cycle_sigma_arcsec=0.04)["meets_goal"]
    with pytest.raises(InputError):
        design_sigma(1, 60.0)


def test_default_calibration_design_meets_the_goal():
    """The simulator's default run (calibration_tilts()) meets the goal by the design rule
    under the budget's default error common to a cycle, for 16-frame cycles with an axis σ
    up to 0.035″; 6 × 40″ (the default before) does not."""
    from zenith_astrometry.tiltcal import design_sigma

    tilts = calibration_tilts()
    mags = np.hypot(tilts[:, 0], tilts[:, 1])
    assert mags[0] == 0.0 and np.allclose(mags[1:], mags[1])
    for sa in (0.025, 0.035):
        assert design_sigma(len(mags) - 1, float(mags[1]), axis_sigma_arcsec=sa)["meets_goal"]
    assert not design_sigma(6, 40.0, axis_sigma_arcsec=0.025)["meets_goal"]


def test_command_plans_a_run(capsys):
    assert main(["calibrate-tilt", "--plan", "10", "80", "--axis-sigma", "0.025",
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    p = doc["plan"]
    assert p["meets_goal"] and p["n_tilted"] == 10 and p["frames_per_cycle"] == 16
    assert p["cycle_sigma_arcsec"] == pytest.approx(0.04)        # the [budget] default
    assert main(["calibrate-tilt", "--plan", "6", "40"]) == 0
    out = capsys.readouterr().out
    assert "does NOT reach the goal" in out and "the tilt must be ≥" in out
    for bad in (["--plan", "1", "60"], ["--plan", "x", "60"], ["--plan", "6", "-4"], []):
        assert main(["calibrate-tilt", *bad]) == 2
        assert "Traceback" not in capsys.readouterr().err
