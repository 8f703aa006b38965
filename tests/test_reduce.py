"""The whole chain on a small simulated cycle: skipping, the fix, the outputs."""

import glob
import json
import math
import os
import warnings

import numpy as np
import pytest
from astropy.io import fits
from astropy.wcs import WCS, FITSFixedWarning

from zenith_astrometry.simulate import scenario, simulate_cycle, synthetic_star_field


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """Four frames (0°, 90°, 180°, 270°) of a small paper-like cycle (400 px, 3.1″/px) with a dense
    synthetic catalogue, plus an unreadable file."""
    root = tmp_path_factory.mktemp("sim")
    sc = scenario("paper", size=400, keep="scale", positions=8, direction="cw")
    cat = synthetic_star_field(sc, seed=1, density_deg2=1500, mag_min=7)
    simulate_cycle(sc, str(root / "frames"), seed=3, stars=cat, workers=1, progress=False)
    frames = sorted(glob.glob(str(root / "frames" / "frame_*.fits")))[0:7:2]
    bad = root / "frames" / "broken.fits"
    bad.write_bytes(b"this is not FITS")
    cat_path = str(root / "cat.ecsv")
    cat.write(cat_path)
    with open(root / "frames" / "truth.json") as fh:
        truth = json.load(fh)
    return {"root": root, "frames": frames, "bad": str(bad), "catalog": cat_path,
            "truth": truth}


def test_reduce_cycle_end_to_end(sim, capsys, caplog):
    from zenith_astrometry.cli import main

    out = sim["root"] / "out"
    cfg = sim["root"] / "instrument.toml"
    cfg.write_text("[reduce]\ntan = true\n[solver]\nclip = 4.0\n")
    args = ["reduce", *sim["frames"], sim["bad"], "--out", str(out), "--config", str(cfg),
            "--catalog", sim["catalog"], "--no-progress", "--json"]
    assert main(args) == 0
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert "broken.fits skipped" in caplog.text            # the warning
    with open(out / "fix.json") as fh:
        assert json.load(fh)["station"] == doc["station"]
    assert [os.path.basename(s["file"]) for s in doc["skipped"]] == ["broken.fits"]
    frames_out = [f"frame_{k:02d}.{ext}" for k in (0, 2, 4, 6) for ext in ("fits", "head", "wcs")]
    quality = [f"quality_{k}.png" for k in ("hist", "mag", "map", "phase")]
    deliverables = ["dov.csv", "dov.geojson", "report.html"]    # docs/deliverables.md
    assert sorted(os.listdir(out)) == sorted([".zenith-run.json", "fix.json", "fix_per_frame.png",
                                              "residuals.png", *quality, *frames_out,
                                              *deliverables, "stars"])
    # one stored star table per fitted frame (zenith_astrometry.starcache, `resolve`)
    assert sorted(os.listdir(out / "stars")) == [f"frame_{k:02d}.ecsv" for k in (0, 2, 4, 6)]
    st, tr = doc["station"], sim["truth"]["station"]
    assert abs(st["lat_deg"] - tr["lat_deg"]) * 3600 < 4 * st["sigma_lat_arcsec"]
    cphi = math.cos(math.radians(tr["lat_deg"]))
    assert abs(st["lon_deg"] - tr["lon_deg"]) * 3600 * cphi < 4 * st["sigma_lon_arcsec"]
    assert st["sigma_lat_arcsec"] < 0.2
    assert doc["frame_sigma_estimated"]
    assert abs(doc["dov"]["xi_arcsec"] - tr["xi_arcsec"]) < 4 * doc["dov"]["sigma_xi_arcsec"]
    assert doc["time_utc"]["mean"] and len(doc["time_utc"]["frames"]) == 4
    assert doc["provenance"]["software_version"] and doc["provenance"]["iers_table_version"]
    assert doc["tan_fix"] is not None
    assert all(f["n_stars"] >= 6 and f["rms_px"] < 1.0 for f in doc["frames"])
    assert doc["rotation_sense"] == 1 and doc["parameters"]["parity"] == 1
    # the annotated frame: ICRS TAN-SIP WCS, keywords, tables; the input is untouched
    with fits.open(out / "frame_02.fits") as h:
        p = h[0].header
        assert p["CTYPE1"] == "RA---TAN-SIP"
        assert p["ZA_LAT"] == pytest.approx(st["lat_deg"])
        assert p["ZA_XI"] == pytest.approx(doc["dov"]["xi_arcsec"])
        stars = h["ZA_STARS"].data
        assert p["ZA_NSTAR"] == (~stars["rejected"]).sum()
        with warnings.catch_warnings():
            # astropy reports that it derived MJD-OBS and OBSGEO-X/Y/Z from the header
            warnings.simplefilter("ignore", FITSFixedWarning)
            w = WCS(p)
        ra, dec = w.all_pix2world(stars["x_model"], stars["y_model"], 0)
        sep = np.hypot((ra - stars["ra"]) * math.cos(math.radians(33.0)), dec - stars["dec"])
        # ICRS at the instant against the model through the apparent-place chain: within the
        # approximation error (plus the aberration/refraction differences it absorbs)
        assert np.max(sep) * 3600 / 3.09 < p["ZA_SIPER"] + 0.005
        assert "ZA_TAN" in h
    with fits.open(sim["frames"][1]) as h:
        assert "ZA_LAT" not in h[0].header


def test_reduce_nothing_solvable(sim, capsys):
    from zenith_astrometry.cli import main

    out = sim["root"] / "none"
    assert main(["reduce", sim["bad"], "--out", str(out), "--catalog", sim["catalog"],
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "error" in err
    assert not out.exists()
