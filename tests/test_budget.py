"""The error budget: statistical σ by direction, the systematic terms, the one-frame pivot prior.

Monte Carlo bounds are 3 standard errors for the n used: the mean of n unit pulls has
SE 1/√n, their sample scatter SE 1/√(2(n − 1)) (normal pulls). The 400-cycle version is
benchmarks/bench_budget_pulls.py.
"""

import math

import numpy as np
import pytest

from zenith_astrometry.budget import budget_config, eop_sigmas, shift_terms
from zenith_astrometry.camera import CameraModel
from zenith_astrometry.exceptions import InputError
from zenith_astrometry.frames import load_instrument
from zenith_astrometry.simstars import (
    cycle_rotations,
    ground_tilt_readings,
    simulate_budget_cycle,
    simulate_star_table,
)
from zenith_astrometry.solver import fit_cycle, fit_frame

NOMINAL = CameraModel(lon_deg=108.0, lat_deg=33.0)
TRUTH = CameraModel(lon_deg=108.0 + 0.9 / 3600, lat_deg=33.0 - 1.7 / 3600, theta0_deg=12.0,
                    sense=-1, parity=-1, xc=2049.8, yc=2046.1, focal_mm=600.3)


def _errors(sol, truth):
    st = sol.station()
    cphi = math.cos(math.radians(st["lat_deg"]))
    return st, ((st["lat_deg"] - truth.lat_deg) * 3600,
                (st["lon_deg"] - truth.lon_deg) * 3600 * cphi)


def _check_pulls(p, what):
    n = len(p)
    se_mean, se_scatter = 1 / math.sqrt(n), 1 / math.sqrt(2 * (n - 1))
    for k, name in enumerate(("Φ", "Λ")):
        m, s = p[:, k].mean(), p[:, k].std(ddof=1)
        assert abs(m) < 3 * se_mean, (what, name, m)
        assert abs(s - 1) < 3 * se_scatter, (what, name, s)


def test_budget_config_defaults_and_errors():
    cfg = budget_config(None)
    assert cfg["time_offset_ms"] == 2.0 and cfg["pivot_sigma_px"] == 2.5
    assert cfg["ut1_sigma_ms"] is None and cfg["_given"] == set()
    assert budget_config({"tilt_scale": 0.001})["tilt_scale"] == 0.001
    for bad in ({"tilt_scal": 0.01}, {"time_offset_ms": -1}, {"catalog_arcsec": "x"},
                {"refraction_arcsec": True}):
        with pytest.raises(InputError):
            budget_config(bad)
    # the instrument file accepts the table and checks it
    assert load_instrument({"budget": {"time_offset_ms": 0.5}})["budget"]["time_offset_ms"] == 0.5
    with pytest.raises(InputError, match="budget"):
        load_instrument({"budget": {"nonsense": 1}})


@pytest.mark.parametrize(("days", "pole_mas", "ut1_ms"), [(10, 4, 1.4), (20, 7, 2.4),
                                                           (40, 13, 4.0)])
def test_eop_sigmas_reproduce_bulletin_a_rows(days, pole_mas, ut1_ms):
    """The rows Bulletin A prints (error-budget.md §3), to their printed digits."""
    ut1, pole, how = eop_sigmas(budget_config({"eop_age_days": days}))
    assert abs(pole - pole_mas) <= 0.5 and abs(ut1 - ut1_ms) <= 0.05
    assert "prediction" in how
    # a UT1 error is a time error: 15.041″/s in Λ (on the sky × cos Φ), Φ untouched
    rows = {r["term"]: r for r in shift_terms(budget_config({"eop_age_days": days}), 45.0)}
    assert rows["ut1"]["sigma_lat_arcsec"] == 0.0
    assert rows["ut1"]["sigma_lon_arcsec"] == pytest.approx(
        15.041e-3 * ut1 * math.cos(math.radians(45.0)), rel=1e-4)
    assert rows["pole"]["sigma_lat_arcsec"] == pytest.approx(pole * 1e-3)
    assert rows["pole"]["sigma_lon_arcsec"] == pytest.approx(pole * 1e-3 * math.sqrt(0.5))


def test_eop_age_from_the_iers_table():
    from astropy.time import Time

    from zenith_astrometry.apparent import iers_version

    info = iers_version()
    cfg = budget_config(None)
    ut1, pole, how = eop_sigmas(cfg, [Time("2020-01-01", scale="utc").mjd])
    assert (ut1, pole) == (0.019, 0.10) and "observed" in how
    if "predictions_from" in info:
        t = Time(info["predictions_from"], scale="utc").mjd + 10.0
        ut1, pole, how = eop_sigmas(cfg, [t])
        assert ut1 == pytest.approx(0.25 * 10**0.75, rel=1e-6) and "10.0 d" in how
    # explicit values win
    ut1, pole, _ = eop_sigmas(budget_config({"ut1_sigma_ms": 0.5, "pole_sigma_mas": 2.0}), [0])
    assert (ut1, pole) == (0.5, 2.0)


def test_tiltmeter_rows_are_the_bias_a_calibration_error_causes():
    """The budget's tiltmeter rows equal the station shift that a 1 % scale error and a 1°
    orientation error of the readings of a 3″ axis tilt really cause (noise-free stars)."""
    rot = cycle_rotations()
    tilt = ground_tilt_readings(TRUTH, rot, 1.5, -2.6)      # a 3.0″ tilt, azimuth 150°
    base = dict(n_per_frame=25, sigma_px=1e-4, tilt_arcsec=tilt, seed=5)
    ref = fit_cycle(simulate_star_table(TRUTH, rot, **base), NOMINAL, per_frame=False,
                    frame_sigma_arcsec=0.0)
    _, e0 = _errors(ref, TRUTH)
    rows = {r["term"]: r for r in ref.systematic["terms"]}
    for key, kw in (("tilt_scale", {"tilt_scale_error": 0.01}),
                    ("tilt_rotation", {"tilt_rotation_error_deg": 1.0})):
        sol = fit_cycle(simulate_star_table(TRUTH, rot, **base, **kw), NOMINAL,
                        per_frame=False, frame_sigma_arcsec=0.0)
        _, e = _errors(sol, TRUTH)
        shift = np.subtract(e, e0)
        assert abs(rows[key]["axis_tilt_arcsec"] - 3.0) < 0.01
        assert abs(shift[0]) == pytest.approx(rows[key]["sigma_lat_arcsec"], rel=0.03, abs=2e-4)
        assert abs(shift[1]) == pytest.approx(rows[key]["sigma_lon_arcsec"], rel=0.03, abs=2e-4)
    # 1 % of 3″ is 0.030″, 1° of 3″ is 0.052″ (issue 13)
    assert math.hypot(rows["tilt_scale"]["sigma_lat_arcsec"],
                      rows["tilt_scale"]["sigma_lon_arcsec"]) == pytest.approx(0.030, rel=0.01)
    assert math.hypot(rows["tilt_rotation"]["sigma_lat_arcsec"],
                      rows["tilt_rotation"]["sigma_lon_arcsec"]) == pytest.approx(0.0524,
                                                                                 rel=0.01)


def test_one_frame_sigma_carries_the_pivot_prior():
    """Pivots drawn at the prior σ: the one-frame fix's σ covers the error (pulls ≈ 1)."""
    rng = np.random.default_rng(314)
    sig_p = 1.0
    p = []
    for _ in range(120):
        truth = TRUTH.replace(xc=2047.5 + rng.normal(0, sig_p), yc=2047.5 + rng.normal(0, sig_p))
        t = simulate_star_table(truth, [30.0], n_per_frame=30, sigma_px=0.1, rng=rng)
        sol = fit_frame(t, NOMINAL, budget={"pivot_sigma_px": sig_p},
                        frame_sigma_arcsec=0.0)
        st, e = _errors(sol, truth)
        p.append((e[0] / st["sigma_lat_arcsec"], e[1] / st["sigma_lon_arcsec"]))
    _check_pulls(np.array(p), "one frame")
    assert any("prior uncertainty (1 px per axis" in n for n in sol.notes)
    # the pivot dominates: σ ≈ σ_p × plate scale
    assert st["sigma_lat_arcsec"] == pytest.approx(sig_p * NOMINAL.scale_arcsec, rel=0.05)
    assert sol.systematic["pivot_prior_px"] == sig_p
    # held at the truth with no prior σ, σ is the centroids' alone
    t = simulate_star_table(TRUTH, [30.0], n_per_frame=30, sigma_px=0.1, seed=1)
    sol0 = fit_frame(t, NOMINAL.replace(xc=TRUTH.xc, yc=TRUTH.yc),
                     budget={"pivot_sigma_px": 0.0}, frame_sigma_arcsec=0.0)
    assert sol0.station()["sigma_lat_arcsec"] < 0.05


def test_fewer_than_four_frames_use_the_budget_frame_error():
    t = simulate_star_table(TRUTH, [0.0, 180.0], n_per_frame=30, sigma_px=0.1, seed=2)
    sol = fit_cycle(t, NOMINAL, per_frame=False, budget={"frame_sigma_arcsec": 0.2})
    assert sol.frame_components == "budget" and sol.frame_sigma_arcsec == pytest.approx(0.2)
    assert any("not estimable from 2 frame(s): 0.2 arcsec" in n for n in sol.notes)
    # two frames share the error: σ ≥ σ_f / √2
    assert sol.station()["sigma_lat_arcsec"] > 0.2 / math.sqrt(2) * 0.95


def test_directional_frame_errors_make_both_sigmas_right():
    """Issue 13's case: a per-frame error of 0.15 px east–west only, 0.05 px per star; a
    shared component makes σ_Φ ≈ 10× too large. Statistical pulls, no cycle-common error."""
    east = 0.15 * TRUTH.scale_arcsec
    p = []
    for seed in range(40):
        t = simulate_star_table(TRUTH, cycle_rotations(), n_per_frame=30, sigma_px=0.05,
                                frame_sigma_arcsec=(east, 0.0), seed=9000 + seed)
        sol = fit_cycle(t, NOMINAL, per_frame=False)
        st, e = _errors(sol, TRUTH)
        p.append((e[0] / st["sigma_lat_arcsec"], e[1] / st["sigma_lon_arcsec"]))
        assert sol.frame_components == "directional"
        assert sol.frame_sigma_north_arcsec < 0.3 * sol.frame_sigma_east_arcsec
    _check_pulls(np.array(p), "directional")
    assert sol.to_dict()["frame_components"] == "directional"


def test_total_sigma_covers_cycle_common_errors():
    """Cycle-common errors drawn at the budget (time, UT1 and pole of a 5-day prediction,
    common anomalous refraction, tiltmeter scale and orientation on a 3″ tilt, catalogue
    frame) plus an anisotropic per-frame error: the total σ is honest, the statistical σ
    alone is not."""
    budget = {"eop_age_days": 5}
    p, q = [], []
    for seed in range(40):
        t = simulate_budget_cycle(TRUTH, cycle_rotations(), budget=budget, n_per_frame=30,
                                  sigma_px=0.05, frame_sigma_arcsec=(0.10, 0.03),
                                  seed=7000 + seed)
        sol = fit_cycle(t, NOMINAL, per_frame=False, budget=budget)
        st, e = _errors(sol, TRUTH)
        p.append((e[0] / st["sigma_lat_total_arcsec"], e[1] / st["sigma_lon_total_arcsec"]))
        q.append((e[0] / st["sigma_lat_arcsec"], e[1] / st["sigma_lon_arcsec"]))
    _check_pulls(np.array(p), "total")
    assert np.std(np.array(q)[:, 0]) > 2.0      # the statistical σ of Φ alone is far too small
    st = sol.station()
    assert st["sigma_lat_total_arcsec"] == pytest.approx(
        math.hypot(st["sigma_lat_stat_arcsec"], st["sigma_lat_sys_arcsec"]))
    tab = sol.budget_table()
    assert list(tab["term"][-3:]) == ["systematic", "statistical", "total"]
    d = sol.to_dict()["systematic_budget"]
    assert {r["term"] for r in d["terms"]} == {"time", "ut1", "pole", "refraction", "catalog",
                                               "tilt_scale", "tilt_rotation"}
    assert all(r["source"] for r in d["terms"])


def test_excluded_counts_are_reported():
    t = simulate_star_table(TRUTH, cycle_rotations(2), n_per_frame=20, sigma_px=0.1, seed=4)
    info = {0: {"excluded": {"blended": 2, "saturated": 1}}, 1: {"excluded": {"blended": 1}}}
    sol = fit_cycle(t, NOMINAL, per_frame=False, frame_info=info)
    assert sol.excluded == {"blended": 3, "saturated": 1}
    assert sol.frames[0].excluded == {"blended": 2, "saturated": 1}
    assert sol.to_dict()["excluded"] == {"blended": 3, "saturated": 1}
    with pytest.raises(InputError):
        fit_cycle(t, NOMINAL, per_frame=False, frame_info={0: {"excluded": {"blended": -1}}})


def test_tan_fix_with_and_without_the_tiltmeter_correction():
    """A 3″ axis tilt: the plain TAN-based fix is off by the tilt, the tilt-corrected one
    agrees with the model fix within their σ, and the explanation says so."""
    from zenith_astrometry.tanfit import explain_tan_fix, tan_comparison

    rot = cycle_rotations()
    tilt = ground_tilt_readings(TRUTH, rot, 1.9, 2.3)
    t = simulate_star_table(TRUTH, rot, n_per_frame=40, sigma_px=0.05, tilt_arcsec=tilt,
                            seed=3)
    sol = fit_cycle(t, NOMINAL, per_frame=False)
    tan = tan_comparison(t, (108.0, 33.0), width=4096, height=4096)
    ex = explain_tan_fix(tan.fix, sol)
    d0, d1, tp = (ex["difference_arcsec"], ex["difference_tilt_corrected_arcsec"],
                  ex["tilt_part_arcsec"])
    # the axis leans 2.3″ north and 1.9″ east: the plain TAN fix is the axis direction
    assert d0["lat"] == pytest.approx(2.3, abs=0.03) and d0["lon_sky"] == pytest.approx(1.9,
                                                                                      abs=0.03)
    assert tp["lat"] == pytest.approx(2.3, abs=0.01) and tp["lon_sky"] == pytest.approx(1.9,
                                                                                      abs=0.01)
    st = sol.station()
    for k, s_model in (("lat", st["sigma_lat_arcsec"]), ("lon_sky", st["sigma_lon_arcsec"])):
        s_tan = ex["tan_sigma_arcsec"][k]
        assert abs(d1[k]) < 4 * math.hypot(s_tan, s_model)
    assert ex["axis_tilt_arcsec"] == pytest.approx(math.hypot(1.9, 2.3), rel=1e-6)
    assert "rotation-axis tilt the tiltmeters read" in ex["summary"]
    # without readings there is nothing to correct and the text says so
    t0 = simulate_star_table(TRUTH, rot, n_per_frame=40, sigma_px=0.05, seed=3)
    sol0 = fit_cycle(t0, NOMINAL, per_frame=False)
    tan0 = tan_comparison(t0, (108.0, 33.0), width=4096, height=4096)
    assert tan0.fix["tilt_corrected"] is None
    assert "no tiltmeter readings" in explain_tan_fix(tan0.fix, sol0)["summary"]


def test_composite_pixel_size_error_is_a_focal_length_error():
    """The composite case's 0.01 µm pixel-size error: the compensator sees Δf ≈ +0.67 mm."""
    from zenith_astrometry.simulate import scenario

    sc = scenario("composite")
    cam = sc.camera()
    assert cam.pixel_um == pytest.approx(8.99)
    # F = f / pixel: (600 + 1) mm / 8.99 µm read with the header's 9 µm
    assert cam.focal_px * 9.0 / 1000.0 - 600.0 == pytest.approx(601.0 * 9.0 / 8.99 - 600.0)
    truth = TRUTH.replace(pixel_um=8.99, focal_mm=600.0)
    t = simulate_star_table(truth, cycle_rotations(), n_per_frame=30, sigma_px=0.05, seed=8)
    sol = fit_cycle(t, NOMINAL, per_frame=False)
    row = {r["key"]: (r["value"], r["sigma"]) for r in sol.error_table()}["dfocal"]
    assert abs(row[0] - 600.0 * 0.01 / 8.99) < 4 * row[1] + 1e-3


def test_report_lines_show_the_three_sigmas_and_the_pivot_prior():
    from zenith_astrometry.budget import report_lines

    t = simulate_star_table(TRUTH, [30.0], n_per_frame=30, sigma_px=0.1, seed=12)
    sol = fit_frame(t, NOMINAL)
    text = "\n".join(report_lines(sol))
    st = sol.station()
    assert f"| **total** | | {st['sigma_lat_total_arcsec']:.4f} |" in text
    assert "prior uncertainty of 2.5 px per axis" in text
    assert text.count("\n| ") == 2 + 7 + 3 - 1   # header, rule, 7 terms, 3 sums


def test_frame_sigma_pair_given_and_bad_values():
    t = simulate_star_table(TRUTH, cycle_rotations(2), n_per_frame=20, sigma_px=0.1, seed=6)
    sol = fit_cycle(t, NOMINAL, per_frame=False, frame_sigma_arcsec=(0.2, 0.05))
    assert (sol.frame_sigma_east_arcsec, sol.frame_sigma_north_arcsec) == (0.2, 0.05)
    assert sol.frame_components == "given"
    for bad in ((0.1, 0.2, 0.3), -0.1, "x", (0.1, float("nan"))):
        with pytest.raises(InputError):
            fit_cycle(t, NOMINAL, per_frame=False, frame_sigma_arcsec=bad)
    with pytest.raises(InputError):
        fit_cycle(t, NOMINAL, per_frame=False, frame_components="both")
