"""Exchange table, GeoJSON and the per-night report of a simulated two-night campaign of two
stations (solver star tables: CI-sized); the end-to-end campaign with frames is in
test_campaign_deliverables.py."""

import base64
import json
import math
import re

import numpy as np
import pytest

from zenith_astrometry import export, plots, report
from zenith_astrometry.annotate import cycle_summary
from zenith_astrometry.camera import CameraModel
from zenith_astrometry.simstars import cycle_rotations, simulate_star_table
from zenith_astrometry.solver import fit_cycle

#: RFC 7946 FeatureCollection of Points (§3.1.2, §3.2, §3.3): what a GeoJSON reader needs
GEOJSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "required": ["type", "features"],
    "not": {"required": ["crs"]},
    "properties": {
        "type": {"const": "FeatureCollection"},
        "features": {"type": "array", "items": {
            "type": "object",
            "required": ["type", "geometry", "properties"],
            "properties": {
                "type": {"const": "Feature"},
                "id": {"type": ["string", "number"]},
                "geometry": {
                    "type": "object", "required": ["type", "coordinates"],
                    "properties": {
                        "type": {"const": "Point"},
                        "coordinates": {
                            "type": "array", "minItems": 2, "maxItems": 3,
                            "prefixItems": [{"type": "number", "minimum": -180, "maximum": 180},
                                            {"type": "number", "minimum": -90, "maximum": 90},
                                            {"type": "number"}]}}},
                "properties": {"type": ["object", "null"]}}}},
    },
}

#: (name, geodetic lon, lat, h, true ξ, η) of the two stations
STATIONS = [("PILLAR-A", 108.9, 34.2, 420.0, 3.5, -2.0),
            ("PILLAR-B", 9.7124, 52.3866, 100.0, -1.2, 4.4)]
#: two nights; the second station observes an hour later each night
NIGHTS = ["2025-07-15T20:30:00", "2025-07-16T21:00:00"]


def _time(start, k, station_index):
    from astropy.time import Time, TimeDelta

    return (Time(start, scale="utc") + TimeDelta(3600.0 * station_index + 20.0 * k,
                                                 format="sec")).isot


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """Four cycles (2 stations × 2 nights) solved from star tables; their fix.json docs
    and plots, as reduce and campaign make them."""
    root = tmp_path_factory.mktemp("deliv")
    out = []
    for si, (name, lon, lat, h, xi, eta) in enumerate(STATIONS):
        nominal = CameraModel(lon_deg=lon, lat_deg=lat, width=512, height=512)
        truth = nominal.replace(lat_deg=lat + xi / 3600.0,
                                lon_deg=lon + eta / 3600.0 / math.cos(math.radians(lat)),
                                theta0_deg=3.0)
        for ni, start in enumerate(NIGHTS):
            rot = cycle_rotations(4)
            t = simulate_star_table(truth, rot, n_per_frame=30, sigma_px=0.1,
                                    frame_sigma_arcsec=0.03, seed=100 + 10 * si + ni)
            t["mag"] = np.random.default_rng(si + ni).uniform(6, 10, len(t))
            info = {i: {"time_utc": _time(start, i, si), "file": f"f{i}.fits"}
                    for i in range(len(rot))}
            sol = fit_cycle(t, nominal, geodetic=(lon, lat), frame_info=info)
            doc = json.loads(json.dumps(cycle_summary(sol)))
            cname = f"{name}-n{ni}"
            pdir = root / cname
            plots.plot_cycle(sol, str(pdir))
            out.append({"name": cname, "station": name, "doc": doc, "plot_dir": str(pdir),
                        "height": h, "truth": (xi, eta),
                        "reference": {"xi_arcsec": xi + 0.1, "eta_arcsec": eta,
                                      "sigma_xi_arcsec": 0.05, "sigma_eta_arcsec": 0.05}
                        if si == 0 else None})
    return root, out


def _rows(cycles):
    return [export.cycle_row(c["doc"], station=c["station"], cycle=c["name"],
                             height_m=c["height"], reference=c["reference"]) for c in cycles]


def test_exchange_table_round_trip_and_units(campaign, tmp_path):
    _, cycles = campaign
    rows = _rows(cycles)
    p = export.write_exchange_csv(rows, str(tmp_path / "dov.csv"))
    with open(p, encoding="utf-8") as fh:
        text = fh.read()
    header = [ln for ln in text.splitlines() if ln.startswith("# ")]
    # one unit line per column, in the order of the CSV header
    names = [c for c, _, _ in export.EXCHANGE_COLUMNS]
    unit_lines = [ln for ln in header if re.match(r"# \w+ \[", ln)]
    assert [ln.split()[1] for ln in unit_lines] == names
    assert "# xi_arcsec [arcsec]: ξ = Φ − φ (north–south DOV)" in header
    assert "# Phi_deg [deg]: astronomical latitude Φ" in header
    back = export.read_exchange_csv(p)
    assert len(back) == 4
    for r, c, b in zip(rows, cycles, back, strict=True):
        d = c["doc"]["dov"]
        assert b["station"] == c["station"] and b["cycle"] == c["name"]
        assert b["xi_arcsec"] == pytest.approx(d["xi_arcsec"], abs=1e-4)
        assert b["eta_arcsec"] == pytest.approx(d["eta_arcsec"], abs=1e-4)
        assert b["Phi_deg"] == pytest.approx(c["doc"]["station"]["lat_deg"], abs=1e-9)
        assert b["n_frames"] == 8 and b["n_stars"] == c["doc"]["n_stars"]
        assert b["h_m"] == c["height"]
        assert b["epoch_utc"] == c["doc"]["time_utc"]["mean"]
        # the DOV is the simulation's truth within 4σ
        xi, eta = c["truth"]
        assert abs(b["xi_arcsec"] - xi) < 4 * b["sigma_xi_arcsec"]
        assert abs(b["eta_arcsec"] - eta) < 4 * b["sigma_eta_arcsec"]
        if c["reference"]:
            assert b["dxi_arcsec"] == pytest.approx(b["xi_arcsec"] - xi - 0.1, abs=2e-4)
        else:
            assert b["ref_xi_arcsec"] is None and b["dxi_arcsec"] is None
        # ξ = Φ − φ, η = (Λ − λ)·cos φ from the table's own columns
        assert b["xi_arcsec"] == pytest.approx((b["Phi_deg"] - b["phi_deg"]) * 3600, abs=2e-4)
        assert b["eta_arcsec"] == pytest.approx(
            (b["Lambda_deg"] - b["lambda_deg"]) * 3600 * math.cos(math.radians(b["phi_deg"])),
            abs=2e-4)
        # the total σ: statistical and systematic in quadrature
        assert r["sigma_total_xi_arcsec"] == pytest.approx(math.hypot(
            d["sigma_xi_stat_arcsec"], d["sigma_xi_sys_arcsec"]), rel=1e-6)
        assert b["sigma_total_eta_arcsec"] == pytest.approx(d["sigma_eta_total_arcsec"],
                                                            abs=1e-4)
        assert r["sigma_total_eta_arcsec"] > r["sigma_eta_arcsec"]


def test_geojson_is_rfc7946(campaign, tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    _, cycles = campaign
    p = export.write_geojson(_rows(cycles), str(tmp_path / "dov.geojson"))
    with open(p) as fh:
        doc = json.load(fh)              # strict JSON: parses with json
    jsonschema.validate(doc, GEOJSON_SCHEMA)
    assert len(doc["features"]) == 4
    for f, c in zip(doc["features"], cycles, strict=True):
        name, lon, lat, h, *_ = next(s for s in STATIONS if s[0] == c["station"])
        # [lon, lat, h]: longitude first
        assert f["geometry"]["coordinates"] == pytest.approx([lon, lat, h])
        pr = f["properties"]
        assert pr["station"] == name
        assert pr["xi_arcsec"] == pytest.approx(c["doc"]["dov"]["xi_arcsec"], abs=1e-9)
        assert pr["sigma_eta_arcsec"] == pytest.approx(c["doc"]["dov"]["sigma_eta_arcsec"])
    # a schema check that can fail: lat/lon swapped is caught
    bad = json.loads(json.dumps(doc))
    bad["features"][1]["geometry"]["coordinates"][:2] = [52.3866, 108.9]
    bad["features"][1]["geometry"]["coordinates"][1] = 108.9
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, GEOJSON_SCHEMA)


def test_night_of():
    from zenith_astrometry.combine import night_of

    # 20:30 UTC at λ = 108.9° is 03:46 local the next morning: the night began on the 15th
    assert night_of("2025-07-15T20:30:00", 108.9) == "2025-07-15"
    assert night_of("2025-07-16T02:00:00", 9.7) == "2025-07-15"
    assert night_of("2025-07-16T12:30:00", 9.7) == "2025-07-16"


def test_night_reports_of_two_stations(campaign, tmp_path):
    _, cycles = campaign
    entries = [report.CycleEntry(c["name"], c["station"], c["doc"], plot_dir=c["plot_dir"],
                                 reference=c["reference"]) for c in cycles]
    paths = report.write_night_reports(str(tmp_path), entries)
    assert sorted(paths) == ["2025-07-15", "2025-07-16"]
    for ni, (night, p) in enumerate(sorted(paths.items())):
        assert p.endswith(f"report_{night}.html")
        with open(p, encoding="utf-8") as fh:
            page = fh.read()
        assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
        assert "PILLAR-A" in page and "PILLAR-B" in page
        # self-contained: every image is embedded PNG, nothing refers to a file
        imgs = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
        assert all(base64.b64decode(b)[:8] == b"\x89PNG\r\n\x1a\n" for b in imgs)
        assert not re.search(r'src="(?!data:)', page)
        # the DOV time series + per cycle: per-frame fix, quiver, 4 quality plots (no colour)
        assert len(imgs) == 1 + 2 * 6
        assert page.count("residuals against colour: unavailable") == 2
        # the cycles of this night, with their ξ to 3 decimals
        mine = [c for c in cycles if c["name"].endswith(f"n{ni}")]
        for c in mine:
            assert c["name"] in page
            assert f"{c['doc']['dov']['xi_arcsec']:.3f}" in page
        # the reference comparison of station A: mean − reference and its significance
        a = next(c for c in mine if c["station"] == "PILLAR-A")
        m = report.night_means([e for e in entries if e.name == a["name"]])[0]
        assert m["dxi_arcsec"] == pytest.approx(a["doc"]["dov"]["xi_arcsec"]
                                                - a["reference"]["xi_arcsec"])
        sd = math.sqrt(a["doc"]["dov"]["sigma_xi_arcsec"] ** 2
                       + a["doc"]["dov"]["sigma_xi_sys_arcsec"] ** 2 + 0.05**2)
        assert m["sigma_dxi_arcsec"] == pytest.approx(sd)
        assert f"{m['dxi_arcsec']:.3f}" in page and f"{m['z_xi']:+.2f}" in page
        # the σ budget: the systematic terms and the total of each cycle
        assert "σ budget" in page and page.count("<b>total</b>") == 2
        for c in mine:
            st = c["doc"]["station"]
            assert f"{st['sigma_lat_total_arcsec']:.4f}" in page
            terms = c["doc"]["systematic_budget"]["terms"]
            assert all(f">{t['term']}<" in page for t in terms)


def _fix_doc(xi, eta, s, t="2025-07-15T20:00:00", sys_=None, glat=33.0, glon=108.0):
    """A minimal fix.json of a cycle at a station (geodetic glat, glon) with DOV ξ, η."""
    lat = glat + xi / 3600.0
    lon = glon + eta / 3600.0 / math.cos(math.radians(glat))
    k = math.cos(math.radians(glat)) / math.cos(math.radians(lat))
    dov = {"xi_arcsec": xi, "eta_arcsec": (lon - glon) * 3600.0 * math.cos(math.radians(glat)),
           "sigma_xi_arcsec": s, "sigma_eta_arcsec": s * k, "geodetic_lat_deg": glat,
           "geodetic_lon_deg": glon}
    if sys_ is not None:
        dov["sigma_xi_sys_arcsec"] = dov["sigma_eta_sys_arcsec"] = sys_
    return {"station": {"lat_deg": lat, "lon_deg": lon, "sigma_lat_arcsec": s,
                        "sigma_lon_arcsec": s}, "time_utc": {"mean": t}, "dov": dov}


def test_night_means_internal_and_external():
    docs = [_fix_doc(xi, -xi, s) for xi, s in ((1.0, 0.1), (1.4, 0.1), (0.9, 0.2))]
    docs[0]["dov"]["sigma_xi_sys_arcsec"] = 0.04          # not all carry a budget
    m = report.night_means([report.CycleEntry(i, "S", d) for i, d in enumerate(docs)])[0]
    assert m["sigma_xi_sys_arcsec"] is None
    w = np.array([100.0, 100.0, 25.0])
    v = np.array([1.0, 1.4, 0.9])
    mean = np.sum(w * v) / w.sum()
    assert m["xi_arcsec"] == pytest.approx(mean)
    assert m["sigma_xi_internal_arcsec"] == pytest.approx(1 / math.sqrt(w.sum()))
    chi2r = np.sum(w * (v - mean) ** 2) / 2
    assert m["sigma_xi_external_arcsec"] == pytest.approx(math.sqrt(chi2r / w.sum()))
    assert m["chi2r_xi"] == pytest.approx(chi2r)
    assert m["eta_arcsec"] == pytest.approx(-mean, abs=1e-9)


def test_report_and_combine_give_the_same_night_means():
    """One convention: the report's night means are combine.combine_fixes' numbers (mean,
    internal and external σ, the reference difference and its σ), the report adding the
    systematic σ common to the night in quadrature to the difference's σ."""
    from zenith_astrometry.combine import combine_fixes

    rng = np.random.default_rng(7)
    docs = [_fix_doc(4.0 + rng.normal(0, 0.05), -3.0 + rng.normal(0, 0.08), s,
                     t=f"2025-07-15T{20 + i}:00:00", sys_=0.06)
            for i, s in enumerate((0.04, 0.05, 0.06, 0.05))]
    ref = {"xi_arcsec": 3.9, "eta_arcsec": -2.95, "sigma_xi_arcsec": 0.05,
           "sigma_eta_arcsec": 0.05}
    m = report.night_means([report.CycleEntry(i, "PILLAR", d, reference=ref)
                            for i, d in enumerate(docs)])[0]
    (g,) = combine_fixes(docs, reference=ref)
    assert g["n_cycles"] == m["n_cycles"] == 4
    for c in ("xi", "eta"):
        assert m[f"{c}_arcsec"] == pytest.approx(g["dov"][f"{c}_arcsec"], abs=1e-12)
        for kind in ("internal", "external"):
            assert m[f"sigma_{c}_{kind}_arcsec"] == pytest.approx(
                g["dov"][f"sigma_{c}_{kind}_arcsec"], rel=1e-12)
        cmp_ = g["comparison"]
        assert m[f"d{c}_arcsec"] == pytest.approx(cmp_[f"d{c}_arcsec"], abs=1e-12)
        s_c = max(cmp_[f"sigma_d{c}_internal_arcsec"], cmp_[f"sigma_d{c}_external_arcsec"])
        assert m[f"sigma_d{c}_arcsec"] == pytest.approx(math.hypot(s_c, 0.06), rel=1e-12)
    # the ξ mean by hand: weights 1/σ²
    w = 1 / np.array([0.04, 0.05, 0.06, 0.05]) ** 2
    xi = np.array([d["dov"]["xi_arcsec"] for d in docs])
    assert m["xi_arcsec"] == pytest.approx(np.sum(w * xi) / w.sum(), abs=1e-9)
