"""The deliverables through the commands: a simulated two-night campaign of two stations
with a station register (report, exchange table, GeoJSON), and reduce with a GNSS event log
and a tiltmeter series in place of wrong or missing header values."""

import base64
import csv
import glob
import json
import logging
import math
import os
import re

import pytest
from astropy.io import fits

from zenith_astrometry import export, simulate
from zenith_astrometry.cli import main

pytest.importorskip("zenith_astrometry.identify")


def _need_catalogue():
    from zenith_astrometry import catalog
    from zenith_astrometry.exceptions import CatalogError

    try:
        catalog.open_store()
    except CatalogError as exc:
        pytest.skip(f"the catalogue store is not built here ({exc})")


#: two pillars 0.01° (≈ 930 m) apart, with different deflections (ξ, η arcsec)
PILLARS = {"PILLAR-A": (108.0, 33.0, 400.0, 4.0, -3.0), "PILLAR-B": (108.01, 33.0, 405.0,
                                                                    -2.0, 5.0)}
NIGHTS = ["2025-07-15T20:00:00", "2025-07-16T20:30:00"]
#: the header of PILLAR-A's frames puts it 60 m north of its register position
SHIFT_M = 60.0


@pytest.fixture(scope="module")
def two_stations(tmp_path_factory):
    _need_catalogue()
    root = tmp_path_factory.mktemp("twostations")
    frames = root / "frames"
    for si, (name, (lon, lat, h, xi, eta)) in enumerate(PILLARS.items()):
        for ni, start in enumerate(NIGHTS):
            sc = simulate.scenario("two-position", size=256, mag_limit=10.0, start_utc=start,
                                   geodetic_lon_deg=lon, geodetic_lat_deg=lat, height_m=h,
                                   dov_xi_arcsec=xi, dov_eta_arcsec=eta)
            simulate.simulate_cycle(sc, str(frames), seed=20 + 2 * si + ni, workers=1,
                                    progress=False, prefix=f"{name}-n{ni}")
    for f in sorted(glob.glob(str(frames / "*.fits"))):
        with fits.open(f, mode="update") as hdul:
            hdr = hdul[0].header
            if os.path.basename(f).startswith("PILLAR-A"):
                hdr["OBSGEO-B"] = hdr["OBSGEO-B"] + SHIFT_M / 6_371_000 * 180 / math.pi
            else:
                hdr["STATION"] = "PILLAR-B"
    reg = root / "stations.csv"
    with open(reg, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "lat_deg", "lon_deg", "height_m", "xi_arcsec", "eta_arcsec",
                    "sigma_xi_arcsec", "sigma_eta_arcsec"])
        lon, lat, h, xi, eta = PILLARS["PILLAR-A"]
        w.writerow(["PILLAR-A", lat, lon, h, xi, eta, 0.05, 0.05])
        lon, lat, h, *_ = PILLARS["PILLAR-B"]
        w.writerow(["PILLAR-B", lat, lon, h, "", "", "", ""])
    return root, str(frames), str(reg)


def test_campaign_report_and_export_of_two_stations(two_stations, tmp_path, capsys, caplog):
    _root, frames, reg = two_stations
    out = tmp_path / "out"
    with caplog.at_level(logging.WARNING):
        rc = main(["campaign", frames, "--out", str(out), "--workers", "0", "--stations", reg,
                   "--no-progress", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["n_ok"] == 4, [c["reason"] for c in doc["cycles"]]
    # the header of PILLAR-A is 60 m off: warned, and the register's coordinates used
    # (60 m along a sphere of the mean radius: 59.8 m on the ellipsoid at 33°)
    m = re.search(r"header's site is (\d+\.\d) m from station PILLAR-A", caplog.text)
    assert m and abs(float(m.group(1)) - SHIFT_M) < 1.0
    by_station = {}
    for c in doc["cycles"]:
        by_station.setdefault(c["station"], []).append(c)
        lon, lat, h, xi, eta = PILLARS[c["station"]]
        assert c["geodetic_lat_deg"] == pytest.approx(lat, abs=1e-9)
        assert c["geodetic_lon_deg"] == pytest.approx(lon, abs=1e-9)
        assert c["height_m"] == pytest.approx(h, abs=1e-3)
        # the simulated DOV is recovered against the register's φ, λ (the header's φ is
        # 1.9″ off: that would be a 1.9″ error in ξ)
        assert abs(c["xi_arcsec"] - xi) < 4 * c["sigma_xi_arcsec"]
        assert abs(c["eta_arcsec"] - eta) < 4 * c["sigma_eta_arcsec"]
        assert (c["reference_dov"] is not None) == (c["station"] == "PILLAR-A")
        # the cycle's plots, the quality plots against magnitude among them
        for name in ("fix_per_frame.png", "residuals.png", "quality_map.png",
                     "quality_mag.png", "quality_phase.png", "quality_hist.png"):
            assert os.path.isfile(os.path.join(c["out_dir"], name)), name
    assert sorted(by_station) == ["PILLAR-A", "PILLAR-B"]
    assert all(len(v) == 2 for v in by_station.values())
    # the exchange table and the GeoJSON hold the four cycles
    rows = export.read_exchange_csv(doc["exchange"])
    assert sorted((r["station"], r["cycle"]) for r in rows) == sorted(
        (c["station"], c["cycle"]) for c in doc["cycles"])
    for r in rows:
        c = next(c for c in doc["cycles"] if c["cycle"] == r["cycle"])
        assert r["xi_arcsec"] == pytest.approx(c["xi_arcsec"], abs=1e-4)
        assert r["phi_deg"] == pytest.approx(PILLARS[r["station"]][1], abs=1e-9)
        if r["station"] == "PILLAR-A":
            assert r["dxi_arcsec"] == pytest.approx(c["xi_arcsec"] - 4.0, abs=2e-4)
    with open(doc["geojson"]) as fh:
        gj = json.load(fh)
    assert gj["type"] == "FeatureCollection" and len(gj["features"]) == 4
    for f in gj["features"]:
        lon, lat, h, *_ = PILLARS[f["properties"]["station"]]
        assert f["geometry"] == {"type": "Point", "coordinates": pytest.approx([lon, lat, h])}
    try:
        import jsonschema
    except ImportError:
        pass
    else:
        from test_deliverables import GEOJSON_SCHEMA

        jsonschema.validate(gj, GEOJSON_SCHEMA)
    # one report per night, each with both stations and its plots embedded
    assert sorted(doc["reports"]) == ["2025-07-15", "2025-07-16"]
    for night, p in doc["reports"].items():
        with open(p, encoding="utf-8") as fh:
            page = fh.read()
        assert "PILLAR-A" in page and "PILLAR-B" in page
        imgs = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
        assert all(base64.b64decode(b)[:4] == b"\x89PNG" for b in imgs)
        assert len(imgs) >= 1 + 2 * 5          # DOV series + per cycle ≥ 5 plots
        assert "Night means per station" in page and "reference" in page
        for c in doc["cycles"]:
            if c["time_utc"].startswith(night[:8]) and c["cycle"] in page:
                assert f"{c['xi_arcsec']:.3f}" in page


def test_station_keyword_names_no_register_entry(two_stations, tmp_path, capsys):
    _root, frames, _ = two_stations
    reg = tmp_path / "only-a.toml"
    lon, lat, h, *_ = PILLARS["PILLAR-A"]
    reg.write_text(f"[stations.PILLAR-A]\nlat_deg = {lat}\nlon_deg = {lon}\nheight_m = {h}\n")
    out = tmp_path / "out"
    rc = main(["campaign", frames, "--out", str(out), "--workers", "0", "--stations",
               str(reg), "--no-progress", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0
    failed = [c for c in doc["cycles"] if c["status"] != "ok"]
    # PILLAR-B's frames say STATION = 'PILLAR-B', which this register does not list
    assert len(failed) == 2
    for c in failed:
        assert all("STATION = 'PILLAR-B' is not in the register" in s["reason"]
                   for s in c["skipped"])
    assert {c["station"] for c in doc["cycles"] if c["status"] == "ok"} == {"PILLAR-A"}


def test_bad_register_is_one_line_exit_2(two_stations, tmp_path, capsys):
    _, frames, _ = two_stations
    reg = tmp_path / "bad.csv"
    reg.write_text("name,lat_deg,lon_deg,height_m\nX,33,400,0\n")
    rc = main(["reduce", *sorted(glob.glob(os.path.join(frames, "PILLAR-A-n0*.fits"))),
               "--out", str(tmp_path / "o"), "--stations", str(reg)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "lon_deg 400 is outside (-180, 180]" in err and err.count("\n") == 1
    assert not os.path.exists(tmp_path / "o")


@pytest.fixture(scope="module")
def clock_off(tmp_path_factory):
    """Four frames of a small paper-like cycle (3″ axis tilt, tiltmeters) whose headers carry
    a clock 2 s fast and no tiltmeter readings; the true times in a GNSS event log and the
    readings in a tiltmeter series."""
    from astropy.time import Time, TimeDelta

    root = tmp_path_factory.mktemp("clock")
    sc = simulate.scenario("paper", size=400, keep="scale", positions=8, direction="cw")
    cat = simulate.synthetic_star_field(sc, seed=2, density_deg2=1500, mag_min=7)
    simulate.simulate_cycle(sc, str(root / "frames"), seed=4, stars=cat, workers=1,
                            progress=False)
    with open(root / "frames" / "truth.json") as fh:
        truth = json.load(fh)
    files = sorted(glob.glob(str(root / "frames" / "frame_*.fits")))[0:7:2]
    events, tilts = [], []
    for f in files:
        with fits.open(f, mode="update") as hdul:
            h = hdul[0].header
            scale = h["TIMESYS"].lower()
            mid = Time(h["DATE-AVG"], scale=scale)
            events.append((os.path.basename(f), mid.isot))
            tx, ty = float(h.pop("TILTX")), float(h.pop("TILTY"))
            # the tilt changes linearly through the exposure: the value at mid-exposure
            # is only found by interpolating
            for dt, k in ((-1.5, -1.0), (1.5, 1.0)):
                tilts.append(((mid + TimeDelta(dt, format="sec")).isot, tx + 0.2 * k,
                              ty - 0.1 * k))
            for key in ("DATE-AVG", "DATE-OBS"):
                h[key] = (Time(h[key], scale=scale) + TimeDelta(2.0, format="sec")).isot
    ev = root / "events.csv"
    ev.write_text(f"# scale: {scale}\nfile,utc\n" + "".join(f"{n},{t}\n" for n, t in events))
    ts = root / "tilts.csv"
    ts.write_text(f"# scale: {scale}\nutc,tilt_x,tilt_y\n"
                  + "".join(f"{t},{x:.4f},{y:.4f}\n" for t, x, y in tilts))
    cat_path = root / "cat.ecsv"
    cat.write(cat_path)
    return root, files, str(ev), str(ts), str(cat_path), truth


def _errors(doc, truth):
    st, tr = doc["station"], truth["station"]
    cphi = math.cos(math.radians(tr["lat_deg"]))
    return ((st["lat_deg"] - tr["lat_deg"]) * 3600 / st["sigma_lat_arcsec"],
            (st["lon_deg"] - tr["lon_deg"]) * 3600 * cphi / st["sigma_lon_arcsec"])


def test_reduce_with_event_log_and_tilt_series(clock_off, tmp_path, capsys):
    _root, files, ev, ts, cat, truth = clock_off
    base = ["reduce", *files, "--catalog", cat, "--no-progress", "--json"]
    assert main([*base, "--out", str(tmp_path / "good"), "--events", ev, "--tilts", ts]) == 0
    good = json.loads(capsys.readouterr().out)
    assert main([*base, "--out", str(tmp_path / "bad")]) == 0
    bad = json.loads(capsys.readouterr().out)
    zl, zo = _errors(good, truth)
    assert abs(zl) < 4 and abs(zo) < 4
    # the headers alone: 2 s of clock error (30″ of Λ) and no tilt correction
    _zl_bad, zo_bad = _errors(bad, truth)
    assert abs(zo_bad) > 20
    notes = " ".join(n for f in good["frames"] for n in f["notes"])
    assert "time from the GNSS event log (-2.000 s from the header's)" in notes
    assert "tilt from the series tilts.csv at mid-exposure" in notes
