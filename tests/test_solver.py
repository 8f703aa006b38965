"""The compensator: recovery of a known truth, honest σ, robustness, degeneracies."""

import math

import numpy as np
import pytest

from zenith_astrometry.camera import CameraModel, FrameState
from zenith_astrometry.exceptions import InputError, SolveError
from zenith_astrometry.simstars import cycle_rotations, simulate_star_table
from zenith_astrometry.solver import fit_cycle, fit_frame, rms_px

NOMINAL = CameraModel(lon_deg=108.0, lat_deg=33.0)
TRUTH = CameraModel(lon_deg=108.0 + 0.9 / 3600, lat_deg=33.0 - 1.7 / 3600, theta0_deg=12.0,
                    sense=-1, parity=-1, xc=2049.8, yc=2046.1, focal_mm=600.3)


def pulls(sol, truth):
    st = sol.station()
    cphi = math.cos(math.radians(st["lat_deg"]))
    return ((st["lat_deg"] - truth.lat_deg) * 3600 / st["sigma_lat_arcsec"],
            (st["lon_deg"] - truth.lon_deg) * 3600 * cphi / st["sigma_lon_arcsec"])


def test_rms_px_is_per_axis():
    assert rms_px([3.0], [4.0]) == pytest.approx(math.sqrt(12.5))


def test_one_frame_fixes_pivot_and_says_so():
    t = simulate_star_table(TRUTH.replace(xc=None, yc=None), [30.0], n_per_frame=40,
                            sigma_px=0.1, seed=11)
    sol = fit_frame(t, NOMINAL)
    assert sol.pivot_fixed
    assert sol.model.xc == 2047.5 and sol.model.yc == 2047.5
    assert any("pivot fixed at (2047.500, 2047.500)" in n for n in sol.notes)
    assert sol.sigma["xc"] == 0.0
    assert sol.parameters["parity"] == -1
    p = pulls(sol, TRUTH)
    assert abs(p[0]) < 4 and abs(p[1]) < 4
    assert sol.to_dict()["pivot_fixed"] is True


@pytest.mark.parametrize("parity", [1, -1])
@pytest.mark.parametrize("sense", [1, -1])
def test_parity_and_sense_from_the_data(parity, sense):
    truth = TRUTH.replace(parity=parity, sense=sense, theta0_deg=-70.0)
    t = simulate_star_table(truth, [0.0, 90.0, 180.0, 270.0], n_per_frame=25, sigma_px=0.1,
                            seed=3)
    # the nominal model says +1/+1 and θ₀ = 0: the data must overrule both
    sol = fit_cycle(t, NOMINAL, per_frame=False)
    assert sol.model.parity == parity and sol.model.sense == sense
    assert any("determined from the data" in n for n in sol.notes)
    p = pulls(sol, truth)
    assert abs(p[0]) < 4 and abs(p[1]) < 4
    assert abs(sol.model.xc - truth.xc) < 4 * sol.sigma["xc"]


def _mc(rotations, n_real, frame_sigma, seed0):
    one = len(rotations) == 1
    out = []
    for seed in range(seed0, seed0 + n_real):
        t = simulate_star_table(TRUTH, rotations, n_per_frame=30, sigma_px=0.1,
                                frame_sigma_arcsec=frame_sigma, seed=seed)
        m0 = NOMINAL.replace(xc=TRUTH.xc, yc=TRUTH.yc) if one else NOMINAL
        # one frame: the common error is a station shift, it cannot be estimated there: give it;
        # the pivot is held at the truth, so its prior σ is 0
        sol = fit_cycle(t, m0, frame_sigma_arcsec=frame_sigma if one else None,
                        per_frame=False, budget={"pivot_sigma_px": 0.0} if one else None)
        out.append(pulls(sol, TRUTH))
    return np.array(out)


@pytest.mark.parametrize(("rotations", "n_real", "frame_sigma"), [
    ([0.0], 300, 0.0),
    ([0.0], 300, 0.1),
    (list(cycle_rotations()), 80, 0.0),
    (list(cycle_rotations()), 80, 0.1),
], ids=["frame", "frame+common", "cycle16", "cycle16+common"])
def test_monte_carlo_pulls(rotations, n_real, frame_sigma):
    """Pulls of the fix: |mean| < 3/√N, scatter within 1 ± 3/√(2N) (the 1000-realisation
    version is benchmarks/bench_solver_mc.py)."""
    p = _mc(rotations, n_real, frame_sigma, seed0=1000)
    n = len(p)
    for k in range(2):
        assert abs(p[:, k].mean()) < 3 / math.sqrt(n), p[:, k].mean()
        assert abs(p[:, k].std(ddof=1) - 1) < 3 / math.sqrt(2 * n), p[:, k].std(ddof=1)


def test_frame_component_is_estimated():
    est = []
    for seed in range(20):
        t = simulate_star_table(TRUTH, cycle_rotations(), n_per_frame=30, sigma_px=0.1,
                                frame_sigma_arcsec=0.15, seed=500 + seed)
        sol = fit_cycle(t, NOMINAL, per_frame=False)
        assert sol.frame_sigma_estimated
        est.append(sol.frame_sigma_arcsec)
        assert 0.8 < sol.sigma_scale < 1.2
    # 20 cycles × 28 degrees of freedom: the mean estimate is good to a few per cent
    assert abs(np.mean(est) - 0.15) < 0.015


PAPER_TABLE5 = {"dbeta": 5.04, "dlon": 1.27, "dlat": 2.36, "dfocal": 0.30, "dxc": 2.32,
                "dyc": -1.09}


@pytest.mark.parametrize("mode", ["lm", "paper"])
def test_paper_table5_recovered(mode):
    """The paper's Table 5 errors injected into a simulated 16-frame cycle (8 positions
    CW + CCW; Δβ = +5.04″ clockwise, −5.04″ counter-clockwise) come back within 3σ."""
    nom = CameraModel(lon_deg=108.0, lat_deg=33.0)
    e = PAPER_TABLE5
    truth = nom.replace(lon_deg=108.0 + e["dlon"] / 3600, lat_deg=33.0 + e["dlat"] / 3600,
                        focal_mm=600.0 + e["dfocal"], xc=nom.xc + e["dxc"],
                        yc=nom.yc + e["dyc"])
    dbeta = np.where(np.arange(16) < 8, e["dbeta"], -e["dbeta"])
    t = simulate_star_table(truth, cycle_rotations(), n_per_frame=40, sigma_px=0.1,
                            frame_sigma_arcsec=0.05, dbeta_arcsec=dbeta, seed=2017)
    sol = fit_cycle(t, nom, mode=mode)
    tab = {r["key"]: (r["value"], r["sigma"]) for r in sol.error_table()}
    for key in ("dlon", "dlat", "dfocal", "dxc", "dyc"):
        v, s = tab[key]
        assert abs(v - e[key]) < 3 * s, (key, v, s)
    db = np.array(sol.parameters["dbeta_arcsec"])
    sdb = np.array(sol.sigma["dbeta_arcsec"])
    assert np.all(np.abs(db - dbeta) < 3 * sdb)
    assert abs(tab["dtheta0"][0]) < 3 * tab["dtheta0"][1]
    assert sol.dbeta_constraint == "sum"


def test_dbeta_constraints_agree():
    t = simulate_star_table(TRUTH, cycle_rotations(4), n_per_frame=25, sigma_px=0.1,
                            dbeta_arcsec=[0, 10, -5, 3, 8, -2, 0, 4], seed=8)
    a = fit_cycle(t, NOMINAL, dbeta_constraint="sum", per_frame=False)
    b = fit_cycle(t, NOMINAL, dbeta_constraint="first", per_frame=False)
    assert b.parameters["dbeta_arcsec"][0] == 0.0
    assert abs(sum(a.parameters["dbeta_arcsec"])) < 1e-6
    # the same rotations θ_k either way
    ta = a.model.theta0_deg * 3600 + np.array(a.parameters["dbeta_arcsec"])
    tb = b.model.theta0_deg * 3600 + np.array(b.parameters["dbeta_arcsec"])
    np.testing.assert_allclose(ta, tb, atol=1e-4)
    assert abs(a.model.lat_deg - b.model.lat_deg) * 3600 < 1e-6


def test_outliers_rejected_and_fix_unmoved():
    """5 % of the stars displaced by 5-50 px: rejected, reported, fix within 1σ of clean."""
    kw = dict(n_per_frame=30, sigma_px=0.1, frame_sigma_arcsec=0.05, seed=77)
    clean = simulate_star_table(TRUTH, cycle_rotations(), **kw)
    dirty = simulate_star_table(TRUTH, cycle_rotations(), outlier_fraction=0.05, **kw)
    a = fit_cycle(clean, NOMINAL, per_frame=False)
    b = fit_cycle(dirty, NOMINAL, per_frame=False)
    bad = set(np.nonzero(np.asarray(dirty["outlier"]))[0])
    got = {r["index"] for r in b.rejected}
    assert bad <= got
    assert len(got - bad) <= 2
    assert np.all(np.asarray(b.residuals["rejected"])[list(bad)])
    sa, sb = a.station(), b.station()
    assert abs(sa["lat_deg"] - sb["lat_deg"]) * 3600 < sa["sigma_lat_arcsec"]
    cphi = math.cos(math.radians(33.0))
    assert abs(sa["lon_deg"] - sb["lon_deg"]) * 3600 * cphi < sa["sigma_lon_arcsec"]
    # one frame as well
    d1 = dirty[dirty["frame"] == 3]
    c1 = clean[clean["frame"] == 3]
    m1 = NOMINAL.replace(xc=TRUTH.xc, yc=TRUTH.yc)
    f1, g1 = fit_frame(c1, m1), fit_frame(d1, m1)
    assert set(np.nonzero(np.asarray(d1["outlier"]))[0]) <= {r["index"] for r in g1.rejected}
    assert abs(f1.model.lat_deg - g1.model.lat_deg) * 3600 < f1.station()["sigma_lat_arcsec"]


def test_compensation_gives_the_nominal_camera_image():
    """Noise-free: the corrected coordinates are what the nominal camera at the fitted station
    would record; residuals vanish; tilts carried per frame."""
    nom = CameraModel(lon_deg=108.0, lat_deg=33.0)
    truth = nom.replace(lon_deg=108.0004, focal_mm=600.5, xc=2050.0, yc=2045.0)
    tilt = np.array([[2.0, -1.0]] * 8)
    t = simulate_star_table(truth, cycle_rotations(4), n_per_frame=20, sigma_px=0.05,
                            dbeta_arcsec=[3, -3, 6, 0, 1, -2, -4, -1], tilt_arcsec=tilt,
                            seed=4)
    t["x"], t["y"] = t["x_true"], t["y_true"]
    sol = fit_cycle(t, nom, robust=False)
    assert sol.rms_px < 1e-6
    assert abs(sol.model.lon_deg - truth.lon_deg) * 3600 < 1e-5
    assert sol.frames[0].tilt_x_arcsec == 2.0
    ideal = nom.replace(lon_deg=sol.model.lon_deg, lat_deg=sol.model.lat_deg)
    xi, yi = ideal.project(np.asarray(t["lon"]), np.asarray(t["lat"]),
                           FrameState(rotation_deg=np.asarray(t["rotation"])))
    r = sol.residuals
    assert np.max(np.abs(np.asarray(r["x_corr"]) - xi)) < 1e-6
    assert np.max(np.abs(np.asarray(r["y_corr"]) - yi)) < 1e-6
    # the fitted error effects are real: several px here
    assert np.max(np.hypot(r["x_corr"] - r["x"], r["y_corr"] - r["y"])) > 2.0


def test_per_frame_fixes_and_dov():
    t = simulate_star_table(TRUTH, cycle_rotations(4), n_per_frame=30, sigma_px=0.1,
                            frame_sigma_arcsec=0.1, seed=21)
    sol = fit_cycle(t, NOMINAL, geodetic=(108.0, 33.0),
                    frame_info={0: {"time_utc": "2017-07-15T15:00:00", "file": "a.fits"}})
    d = sol.dov()
    assert d["xi_arcsec"] == pytest.approx((sol.model.lat_deg - 33.0) * 3600)
    assert d["eta_arcsec"] == pytest.approx((sol.model.lon_deg - 108.0) * 3600
                                            * math.cos(math.radians(33.0)))
    assert d["sigma_eta_arcsec"] == pytest.approx(
        sol.station()["sigma_lon_arcsec"] / math.cos(math.radians(sol.model.lat_deg))
        * math.cos(math.radians(33.0)))
    for f in sol.frames:
        # one frame alone carries the frame error in full: σ ≥ σ_f
        assert f.sigma_lat_arcsec >= 0.9 * sol.frame_sigma_arcsec
        assert abs(f.lat_deg - TRUTH.lat_deg) * 3600 < 5 * f.sigma_lat_arcsec
    assert sol.frames[0].time_utc == "2017-07-15T15:00:00" and sol.frames[0].file == "a.fits"
    doc = sol.to_dict()
    assert set(doc["parameters"]) - {"parity"} == set(doc["sigma"])
    b = doc["error_budget"]
    # the per-frame error makes the achieved σ larger than the centroids alone promise
    assert b["achieved"]["sigma_lat_arcsec"] > 1.2 * b["stars"]["sigma_lat_arcsec"]
    assert b["achieved"]["sigma_lat_arcsec"] == pytest.approx(sol.station()["sigma_lat_arcsec"])


def test_bad_input():
    t = simulate_star_table(TRUTH, [0.0], n_per_frame=3, seed=1)
    with pytest.raises(SolveError):
        fit_frame(t, NOMINAL)
    t = simulate_star_table(TRUTH, [0.0], n_per_frame=10, seed=1)
    t.remove_column("lat")
    with pytest.raises(InputError, match="lat"):
        fit_frame(t, NOMINAL)
    t = simulate_star_table(TRUTH, [0.0, 90.0], n_per_frame=10, seed=1)
    with pytest.raises(InputError):
        fit_frame(t, NOMINAL)
    with pytest.raises(InputError, match="width"):
        fit_cycle(simulate_star_table(TRUTH, [0.0], n_per_frame=10, seed=1), None)


def test_error_floor_is_estimated():
    """Centroid σ too optimistic for the bright stars (a 0.08 px floor missing): the floor is
    estimated as a variance component, the bright stars are kept, the σ stay honest."""
    est, n_rej, n_rej0 = [], 0, 0
    for seed in range(12):
        t = simulate_star_table(TRUTH, cycle_rotations(4), n_per_frame=40, sigma_px=0.0,
                                frame_sigma_arcsec=0.05, seed=seed)
        rng = np.random.default_rng(seed + 100)
        sig = rng.choice([0.02, 0.05, 0.2], len(t))
        tot = np.sqrt(sig**2 + 0.08**2)
        t["x"] = t["x_true"] + rng.normal(0, 1, len(t)) * tot
        t["y"] = t["y_true"] + rng.normal(0, 1, len(t)) * tot
        t["sigma"] = sig
        sol = fit_cycle(t, NOMINAL, floor="estimate", per_frame=False)
        est.append(sol.floor_px)
        n_rej += len(sol.rejected)
        n_rej0 += len(fit_cycle(t, NOMINAL, per_frame=False).rejected)
        assert any("error floor estimated" in n for n in sol.notes)
    assert abs(np.mean(est) - 0.08) < 0.01
    assert n_rej <= 2 < 10 * max(n_rej, 1) < n_rej0 + 10


def test_optical_axis_offset_and_distortion_fit():
    """Optional unknowns: the optical-axis offset (a second-order effect, weakly determined)
    and k1, k2 come back within 3σ on a wide-field camera where they matter."""
    wide = CameraModel(lon_deg=108.0, lat_deg=33.0, focal_mm=50.0, pixel_um=9.0,
                       width=2048, height=2048)
    truth = wide.replace(axis_x_arcsec=600.0, axis_y_arcsec=-400.0, k1=0.05,
                         lon_deg=108.0 + 3 / 3600)
    t = simulate_star_table(truth, cycle_rotations(4), n_per_frame=60, sigma_px=0.05, seed=31)
    sol = fit_cycle(t, wide, fit_axis=True, fit_distortion=True, per_frame=False)
    p, s = sol.parameters, sol.sigma
    assert abs(p["axis_x_arcsec"] - 600.0) < 3 * s["axis_x_arcsec"]
    assert abs(p["axis_y_arcsec"] + 400.0) < 3 * s["axis_y_arcsec"]
    assert s["axis_x_arcsec"] < 200.0
    assert abs(p["k1"] - 0.05) < 3 * s["k1"]
    assert abs(p["lon_deg"] - truth.lon_deg) < 3 * s["lon_deg"]
    with pytest.raises(InputError):
        fit_frame(t[t["frame"] == 0], wide, fit_axis=True)


@pytest.mark.parametrize(("lon", "lat"), [(179.99, -33.9), (-179.995, 89.2)])
def test_antimeridian_and_pole(lon, lat):
    """Longitudes wrap (stars on both sides of ±180°) and the model holds near the pole."""
    nom = CameraModel(lon_deg=lon, lat_deg=lat)
    truth = nom.replace(lon_deg=lon + 0.0005, theta0_deg=30.0, parity=-1)
    t = simulate_star_table(truth, cycle_rotations(4), n_per_frame=30, sigma_px=0.1, seed=2)
    assert np.ptp(np.asarray(t["lon"])) > 180.0          # the field straddles ±180°
    sol = fit_cycle(t, nom, per_frame=False)
    st = sol.station()
    assert -180.0 < st["lon_deg"] <= 180.0
    dl = ((st["lon_deg"] - truth.lon_deg + 180.0) % 360.0 - 180.0) * 3600
    assert abs(dl * math.cos(math.radians(lat))) < 4 * st["sigma_lon_arcsec"]
    assert abs(st["lat_deg"] - truth.lat_deg) * 3600 < 4 * st["sigma_lat_arcsec"]
