"""The σ budget on rendered frames reduced through the one chain (issue 13).

The cycle-common errors the simulator injects (clock offset, a rotation of the sky as a UT1
or pole error makes it, anomalous refraction common to the cycle, tiltmeter scale and
orientation errors) must move the chain's fix by what spherical astronomy says and by the
size the budget states. The pulls of rendered cycles are benchmarks/bench_budget_pulls.py
(≥ 400 cycles, docs/solver.md); tests/test_budget.py checks pulls on star tables with
bounds of three standard errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import need_catalogue

from zenith_astrometry import chain, simulate
from zenith_astrometry.budget import EARTH_ROTATION_ARCSEC_S
from zenith_astrometry.camera import ARCSEC, unit_vector, vector_to_lonlat

SIZE = 384


def _scenario(**kw):
    base = dict(positions=8, direction="cw", mag_limit=9.5, anomalous_refraction_arcsec=0.0,
                time_jitter_ms=0.0, tiltmeter_noise_arcsec=0.0, axis_tilt_arcsec=3.0,
                axis_tilt_azimuth_deg=40.0)
    base.update(kw)
    return simulate.scenario("paper", size=SIZE, **base)


def _fix(sc, folder, seed=11, budget=None):
    cyc = simulate.simulate_cycle(sc, str(folder), seed=seed, workers=1, progress=False)
    opts = chain.ChainOptions(instrument={"budget": budget or {}}, workers=1, tan=False,
                              plots=False)
    frames, skipped = chain.reduce_frames(cyc.files, opts)
    assert not skipped
    res = chain.solve_cycle(frames, opts)
    return res.solution


def _shift(sol, ref):
    """(ΔΦ, ΔΛ·cos Φ) between two solutions, arcsec."""
    a, b = sol.station(), ref.station()
    c = math.cos(math.radians(b["lat_deg"]))
    return np.array([(a["lat_deg"] - b["lat_deg"]) * 3600.0,
                     ((a["lon_deg"] - b["lon_deg"] + 180.0) % 360.0 - 180.0) * 3600.0 * c])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    need_catalogue()
    root = tmp_path_factory.mktemp("budget-rendered")
    sc = _scenario()
    return {"root": root, "sc": sc, "sol": _fix(sc, root / "ref")}


def test_clock_offset_moves_longitude_only(reference):
    """A clock offset δt common to the cycle: ΔΛ = −15.041″/s·δt, Φ unchanged (the pixels
    are the same, only the time tags differ)."""
    dt_ms = 20.0
    sol = _fix(_scenario(clock_offset_ms=dt_ms), reference["root"] / "clock")
    d = _shift(sol, reference["sol"])
    phi = math.radians(reference["sc"].lat_deg)
    expect = -EARTH_ROTATION_ARCSEC_S * dt_ms / 1000.0 * math.cos(phi)
    assert d[1] == pytest.approx(expect, abs=0.002)
    assert abs(d[0]) < 0.002
    # the budget's time row is this response per millisecond of its σ
    row = next(r for r in sol.systematic["terms"] if r["term"] == "time")
    assert row["sigma_lon_arcsec"] == pytest.approx(abs(expect) / dt_ms * row["value"],
                                                    rel=1e-3)


def test_sky_rotation_and_common_refraction_move_the_fix(reference):
    """A rotation R of every star's true direction against the computed one (a pole, UT1 or
    catalogue frame error) puts the fitted plumb line at R⁻¹·n; anomalous refraction common
    to the cycle (every star shifted east/north) moves it by the opposite shift. The pixels
    differ (a star may be rejected in one fit and not the other): within three statistical σ
    of shifts of 2–3″."""
    sc0 = reference["sc"]
    st0 = reference["sol"].station()
    tol = 3.0 * np.array([st0["sigma_lat_arcsec"], st0["sigma_lon_arcsec"]])
    assert np.all(tol < 0.2)
    rot = (2.0, -1.5, 2.5)
    sol = _fix(_scenario(sky_rotation_arcsec=rot), reference["root"] / "rot")
    from scipy.spatial.transform import Rotation

    n = unit_vector(sc0.lon_deg, sc0.lat_deg)
    lon, lat = vector_to_lonlat(Rotation.from_rotvec(np.array(rot) * ARCSEC).inv().apply(n))
    c = math.cos(math.radians(sc0.lat_deg))
    expect = np.array([(float(lat) - sc0.lat_deg) * 3600.0,
                       (float(lon) - sc0.lon_deg) * 3600.0 * c])
    assert np.hypot(*expect) > 2.0
    d = _shift(sol, reference["sol"])
    assert np.all(np.abs(d - expect) < tol), (d, expect, tol)
    sol = _fix(_scenario(common_refraction_east_arcsec=1.5,
                         common_refraction_north_arcsec=-1.0), reference["root"] / "refr")
    d = _shift(sol, reference["sol"])
    assert np.all(np.abs(d - np.array([1.0, -1.5])) < tol), (d, tol)


def test_tiltmeter_errors_move_the_fix_by_the_budget_rows(reference):
    """Readings 1 % high or turned by 1° on a 3″ axis tilt: the fix moves by the budget's
    tilt_scale / tilt_rotation rows (their defaults are 1 % and 1°)."""
    rows = {r["term"]: r for r in reference["sol"].systematic["terms"]}
    for key, kw in (("tilt_scale", {"tiltmeter_scale_error": 0.01}),
                    ("tilt_rotation", {"tiltmeter_rotation_error_deg": 1.0})):
        sol = _fix(_scenario(**kw), reference["root"] / key)
        d = _shift(sol, reference["sol"])
        assert abs(d[0]) == pytest.approx(rows[key]["sigma_lat_arcsec"], rel=0.05, abs=0.001)
        assert abs(d[1]) == pytest.approx(rows[key]["sigma_lon_arcsec"], rel=0.05, abs=0.001)
        assert math.hypot(*d) == pytest.approx(3.0 * (0.01 if key == "tilt_scale"
                                                      else math.radians(1.0)), rel=0.05)
