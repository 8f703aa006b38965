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
