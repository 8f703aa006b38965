"""End to end: a small simulated cycle through the whole chain lands within 3σ of the truth."""

import math
import os

import pytest

from zenith_astrometry.catalog import default_store_path


def _catalog_available():
    path, _ = default_store_path()
    return os.path.isfile(os.path.join(path, "manifest.json"))


needs_catalog = pytest.mark.skipif(not _catalog_available(),
                                   reason="the default catalogue is not built "
                                   "(zenith-astrometry catalog build --default)")


@needs_catalog
def test_demo_small_cycle_within_3_sigma(tmp_path):
    """An 8-position cycle of the paper scenario at 512² (same field) through the whole chain
    (extraction, identification, apparent places, compensator): the fix is within 3σ."""
    from zenith_astrometry.commands import emit_json
    from zenith_astrometry.demo import run_demo

    doc = run_demo(str(tmp_path), seed=3, size=512, progress=False,
                   overrides={"positions": 8, "direction": "cw"})
    for key in ("truth", "fix", "tan_fix", "wall_s"):
        assert key in doc
    emit_json(doc)   # strict JSON
    t, f = doc["truth"], doc["fix"]
    elat = (f["lat_deg"] - t["lat_deg"]) * 3600
    elon = (f["lon_deg"] - t["lon_deg"]) * 3600 * math.cos(math.radians(t["lat_deg"]))
    assert 0 < f["sigma_lat_arcsec"] < 0.5 and 0 < f["sigma_lon_arcsec"] < 0.5
    assert abs(elat) < 3 * f["sigma_lat_arcsec"]
    assert abs(elon) < 3 * f["sigma_lon_arcsec"]
    assert doc["n_frames"] == 8 and not doc["skipped"]
    assert len(doc["annotated"]) == 8
    for name in ("report.md", "residuals_quiver.png", "fix_per_frame.png", "demo.json"):
        assert os.path.isfile(os.path.join(tmp_path, name)), name


@needs_catalog
def test_demo_with_a_users_iers_file(tmp_path, capsys):
    """demo --eop: the cycle is simulated and reduced with the user's UT1−UTC (here the
    bundled values + 0.1 s, 1.5″ of Earth rotation): the reduction's provenance carries the
    file's values, the fix is within 3σ of the truth simulated under them; a missing file is
    one line, exit 2, before anything is simulated."""
    import json

    import astropy_iers_data
    from astropy.time import Time
    from astropy.utils import iers
    from helpers import bumped_finals

    from zenith_astrometry.cli import main
    from zenith_astrometry.demo import run_demo

    eop = bumped_finals(tmp_path / "finals2000A.all", dut=0.1, mjd=(60800, 60950))
    doc = run_demo(str(tmp_path / "d"), seed=3, size=512, progress=False,
                   overrides={"positions": 8, "direction": "cw"}, eop=str(eop))
    assert doc["eop"] == os.path.abspath(str(eop))
    fix = json.loads((tmp_path / "d" / "annotated" / "fix.json").read_text())
    prov = fix["provenance"]
    assert prov["eop_file"] == os.path.abspath(str(eop))
    bundled = iers.IERS_A.open(astropy_iers_data.IERS_A_FILE)
    for e in prov["eop"]:
        t = Time(next(f["time_utc"] for f in fix["frames"] if f["frame"] == e["frame"]))
        assert e["ut1_utc_s"] == pytest.approx(float(bundled.ut1_utc(t).value) + 0.1,
                                               abs=1e-6)
    t, f = doc["truth"], doc["fix"]
    assert abs((f["lat_deg"] - t["lat_deg"]) * 3600) < 3 * f["sigma_lat_arcsec"]
    elon = (f["lon_deg"] - t["lon_deg"]) * 3600 * math.cos(math.radians(t["lat_deg"]))
    assert abs(elon) < 3 * f["sigma_lon_arcsec"]
    out = tmp_path / "bad"
    assert main(["demo", "--out", str(out), "--size", "128", "--eop",
                 str(tmp_path / "missing.all")]) == 2
    err = capsys.readouterr().err
    assert "no such Earth-orientation file" in err and "Traceback" not in err
    assert not (out / "frames").exists()
