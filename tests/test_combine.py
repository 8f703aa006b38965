"""Night means of cycle fixes: weighted means, internal and χ²-scaled external σ, reference."""

import json
import math

import numpy as np
import pytest

from zenith_astrometry.combine import combine_fixes, night_of, station_of, weighted_mean
from zenith_astrometry.exceptions import InputError

LAT, LON, GLAT, GLON = 33.0011, 107.9990, 33.0, 108.0


def _fix(dlat, dlon_sky, s_lat, s_lon, time="2025-07-15T15:00:00", glat=GLAT, glon=GLON):
    lat = LAT + dlat / 3600
    lon = LON + dlon_sky / 3600 / math.cos(math.radians(LAT))
    return {"station": {"lat_deg": lat, "lon_deg": lon, "sigma_lat_arcsec": s_lat,
                        "sigma_lon_arcsec": s_lon,
                        "sigma_lat_total_arcsec": math.hypot(s_lat, 0.05),
                        "sigma_lon_total_arcsec": math.hypot(s_lon, 0.05)},
            "dov": {"geodetic_lat_deg": glat, "geodetic_lon_deg": glon},
            "time_utc": {"mean": time}}


def test_weighted_mean_by_hand():
    m = weighted_mean([1.0, 2.0, 4.0], [1.0, 1.0, 2.0])
    w = np.array([1, 1, 0.25])
    mean = (1 + 2 + 1.0) / w.sum()
    assert m["mean"] == pytest.approx(mean)
    assert m["sigma_internal"] == pytest.approx(1 / math.sqrt(w.sum()))
    chi2 = float(np.sum(w * (np.array([1, 2, 4]) - mean) ** 2))
    assert m["chi2"] == pytest.approx(chi2) and m["dof"] == 2
    assert m["sigma_external"] == pytest.approx(m["sigma_internal"] * math.sqrt(chi2 / 2))
    one = weighted_mean([3.0], [0.5])
    assert one["sigma_external"] is None and one["sigma"] == 0.5
    with pytest.raises(InputError):
        weighted_mean([1.0], [0.0])


def test_external_sigma_sees_what_the_cycles_do_not_state():
    """Cycles that understate their σ by 2 (an error common to each cycle): the internal σ
    gives pulls of ≈ 2, the external one ≈ 1 (300 nights of 8 cycles, fixed seed)."""
    rng = np.random.default_rng(7)
    p_int, p_ext = [], []
    for _ in range(300):
        s_stated = rng.uniform(0.01, 0.03, 8)
        x = rng.normal(0, 2 * s_stated)             # the true errors are twice as large
        m = weighted_mean(x, s_stated)
        p_int.append(m["mean"] / m["sigma_internal"])
        p_ext.append(m["mean"] / m["sigma_external"])
    n = len(p_int)
    assert abs(np.std(p_int) - 2.0) < 3 * 2.0 / math.sqrt(2 * n)
    # the external σ with 7 dof: pulls t-distributed, scatter √(7/5) = 1.18
    assert abs(np.std(p_ext) - math.sqrt(7 / 5)) < 3 * 1.2 / math.sqrt(2 * n) + 0.05


def test_nights_and_stations_are_grouped(tmp_path):
    # 108° E: local evening 21:00 is 13:00 UTC; 01:00 local the next UTC day is still the
    # same night (17:00 UTC)
    fixes = [_fix(0.01, 0.02, 0.02, 0.03, "2025-07-15T13:00:00"),
             _fix(-0.01, 0.0, 0.02, 0.03, "2025-07-15T17:30:00"),
             _fix(0.03, -0.02, 0.04, 0.03, "2025-07-16T13:00:00"),
             _fix(0.0, 0.0, 0.02, 0.02, "2025-07-15T14:00:00", glat=34.0)]
    assert night_of("2025-07-15T13:00:00", 108.0) == night_of("2025-07-15T21:30:00", 108.0)
    assert night_of("2025-07-15T13:00:00", 108.0) != night_of("2025-07-16T05:00:00", 108.0)
    path = tmp_path / "fix.json"
    path.write_text(json.dumps(fixes[0]))
    groups = combine_fixes([str(path), *fixes[1:]])
    assert [(g["station"], g["n_cycles"]) for g in groups] == [
        (station_of(fixes[0]), 2), (station_of(fixes[0]), 1), (station_of(fixes[3]), 1)]
    g = groups[0]
    assert g["night"] == "2025-07-15" and g["cycles"][0]["source"] == str(path)
    # the mean of +0.01″ and −0.01″ (equal σ) is the middle
    assert (g["lat_deg"] - LAT) * 3600 == pytest.approx(0.0, abs=1e-9)
    assert g["lat"]["sigma_internal"] == pytest.approx(0.02 / math.sqrt(2))
    assert g["dov"]["xi_arcsec"] == pytest.approx((LAT - GLAT) * 3600)
    assert combine_fixes(fixes[:3], by="station")[0]["n_cycles"] == 3
    tot = combine_fixes(fixes[:2], sigma="total")[0]
    assert tot["lat"]["sigma_internal"] == pytest.approx(math.hypot(0.02, 0.05) / math.sqrt(2))


def test_reference_comparison():
    fixes = [_fix(0.01, 0.02, 0.02, 0.03), _fix(-0.01, 0.0, 0.02, 0.03)]
    g0 = combine_fixes(fixes)[0]
    xi, eta = g0["dov"]["xi_arcsec"], g0["dov"]["eta_arcsec"]
    ref = {"xi_arcsec": xi - 0.1, "eta_arcsec": eta, "sigma_xi_arcsec": 0.02}
    c = combine_fixes(fixes, reference=ref)[0]["comparison"]
    assert c["dxi_arcsec"] == pytest.approx(0.1) and c["deta_arcsec"] == pytest.approx(0.0)
    s = max(math.hypot(g0["dov"]["sigma_xi_internal_arcsec"], 0.02),
            math.hypot(g0["dov"]["sigma_xi_external_arcsec"], 0.02))
    assert c["significance_xi"] == pytest.approx(0.1 / s)
    by_station = combine_fixes(fixes, reference={station_of(fixes[0]): ref})[0]
    assert by_station["comparison"]["dxi_arcsec"] == pytest.approx(0.1)
    with pytest.raises(InputError, match="no such fix"):
        combine_fixes(["/nonexistent/fix.json"])
