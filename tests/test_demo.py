"""End to end: a small simulated cycle through the whole chain lands within 3σ of the truth."""

import argparse
import json
import math
import os

import pytest

from zenith_astrometry.catalog import default_store_path

pytest.importorskip("zenith_astrometry.identify", reason="identification not built yet")


def _catalog_available():
    path, _ = default_store_path()
    return os.path.isfile(os.path.join(path, "manifest.json"))


needs_catalog = pytest.mark.skipif(not _catalog_available(),
                                   reason="the default catalogue is not built "
                                   "(zenith-astrometry catalog build --default)")


@needs_catalog
def test_demo_small_cycle_within_3_sigma(tmp_path, capsys):
    """16 frames of the paper scenario at 512² (same field): the fix is within 3σ."""
    from zenith_astrometry.commands import demo as cmd

    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    args = p.parse_args(["--out", str(tmp_path), "--size", "512", "--json"])
    assert cmd.run(args) == 0
    doc = json.loads(capsys.readouterr().out)
    for key in ("truth", "fix", "tan_fix", "wall_s"):
        assert key in doc
    t, f = doc["truth"], doc["fix"]
    elat = (f["lat_deg"] - t["lat_deg"]) * 3600
    elon = (f["lon_deg"] - t["lon_deg"]) * 3600 * math.cos(math.radians(t["lat_deg"]))
    assert 0 < f["sigma_lat_arcsec"] < 0.5 and 0 < f["sigma_lon_arcsec"] < 0.5
    assert abs(elat) < 3 * f["sigma_lat_arcsec"]
    assert abs(elon) < 3 * f["sigma_lon_arcsec"]
    assert doc["n_frames"] == 16
    assert os.path.isfile(os.path.join(tmp_path, "report.md"))
    assert os.path.isfile(os.path.join(tmp_path, "residuals_quiver.png"))
    assert os.path.isfile(os.path.join(tmp_path, "fix_per_frame.png"))
