"""The BANZAI stage (plugins/banzai): BANZAI frame objects, WCSERR, CAT, BANZAI's own stages.

Needs lco-banzai 1.40 installed without its dependencies plus the `banzai` extra
(docs/plugins.md); skipped with the reason otherwise.
"""

import logging
import os
import sys

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "plugins", "banzai"))

banzai = pytest.importorskip(
    "banzai.lco", reason="lco-banzai is not installed (pip install --no-deps lco-banzai; "
    "pip install -e '.[banzai]', docs/plugins.md)")

import zenith_astrometry_banzai as zb  # noqa: E402
from banzai.astrometry import FAILED_WCS  # noqa: E402
from zenith_astrometry_banzai import offline  # noqa: E402

from zenith_astrometry import stage  # noqa: E402


@pytest.fixture
def db(tmp_path):
    address = f"sqlite:///{tmp_path}/banzai.db"
    offline.register_instrument(address, site="zen", camera="dzc01", nx=256, ny=256)
    return address


def _blank_header():
    h = fits.Header()
    h["EXTNAME"] = "SCI"
    h["OBSTYPE"] = "EXPOSE"
    h["SITEID"] = "zen"
    h["INSTRUME"] = "dzc01"
    h["TELESCOP"] = "dzc01"
    h["DAY-OBS"] = "20261213"
    h["DATE-OBS"] = "2026-12-13T20:00:00.000"
    h["EXPTIME"] = 1.0
    h["GAIN"] = 1.0
    h["RDNOISE"] = 3.0
    h["SATURATE"] = 65535.0
    h["MAXLIN"] = 65535.0
    h["PIXSCALE"] = 3.0
    h["RA"] = "10:00:00"
    h["DEC"] = "50:00:00"
    h["PROPID"] = "calibrate"
    h["OBJECT"] = "zenith"
    h["RLEVEL"] = 0
    h["DATASEC"] = "[1:256,1:256]"
    h["DETSEC"] = "[1:256,1:256]"
    h["CCDSUM"] = "1 1"
    h["LATITUDE"] = 50.0
    h["LONGITUD"] = 10.0
    h["HEIGHT"] = 100.0
    return h


def test_ordered_stages_replaces_wcssolver():
    from banzai import settings

    stages = zb.ordered_stages()
    i = settings.ORDERED_STAGES.index("banzai.astrometry.WCSSolver")
    assert stages[i] == zb.STAGE_NAME
    assert stages[:i] == settings.ORDERED_STAGES[:i]
    with pytest.raises(ValueError):
        zb.ordered_stages(["banzai.photometry.SourceDetector"])


def test_cat_pixels_are_converted_from_one_based():
    """A CAT row at FITS (x, y) is our 0-based (x − 1, y − 1): the same pixel both ways."""
    rng = np.random.default_rng(4)
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from starfield import render

    from zenith_astrometry import extraction

    img = render((96, 96), [30.25], [61.75], [30000.0], rng=rng)
    ours = extraction.extract(img)
    cat = Table({"x": [ours["x"][0] + 1.0], "y": [ours["y"][0] + 1.0], "flux": [1.0],
                 "fluxerr": [0.01], "x2": [1.7], "y2": [1.7], "flag": [0]})
    det = stage.detections_from_table(cat, one_based=True)
    assert det["x"][0] == pytest.approx(ours["x"][0], abs=1e-12)
    assert det["y"][0] == pytest.approx(ours["y"][0], abs=1e-12)
    # and the star is at its true 0-based pixel
    assert det["x"][0] == pytest.approx(30.25, abs=0.05)
    assert det["y"][0] == pytest.approx(61.75, abs=0.05)
    # BANZAI flag bits map onto ours: 4 (saturated) → saturated, 8 (edge) → edge
    cat["flag"] = [4 | 8]
    det = stage.detections_from_table(cat, one_based=True)
    assert det["flags"][0] == extraction.FLAGS["saturated"] | extraction.FLAGS["edge"]


def test_frame_without_stars_is_marked_failed_and_handed_on(db, tmp_path, caplog):
    ctx = offline.runtime_context(str(tmp_path / "out"), db)
    rng = np.random.default_rng(0)
    blank = 100.0 + rng.normal(0.0, 3.0, (256, 256))
    frame = offline.frame_from_hdus(blank, _blank_header(), db_address=db,
                                    file_path="zen-dzc01-20261213-0001-e00.fits")
    solver = zb.ZenithWCSSolver(ctx)
    with caplog.at_level(logging.ERROR):
        out = solver.run([frame])
    assert len(out) == 1  # the frame goes on down the pipeline
    assert out[0].meta["WCSERR"] == FAILED_WCS[0]
    assert any("WCS solution failed" in r.getMessage() for r in caplog.records)


def test_frame_without_pointing_is_marked_failed(db, tmp_path):
    ctx = offline.runtime_context(str(tmp_path / "out"), db)
    h = _blank_header()
    del h["RA"], h["DEC"]
    frame = offline.frame_from_hdus(np.zeros((256, 256)), h, db_address=db)
    out = zb.ZenithWCSSolver(ctx).run([frame])
    assert out[0].meta["WCSERR"] == FAILED_WCS[0]


# BANZAI 1.40's SourceDetector still uses names that photutils 3.0 deprecated (npixels,
# nlevels, xcentroid, …): BANZAI's code, not ours.
BANZAI_PHOTUTILS = pytest.mark.filterwarnings(
    "ignore::astropy.utils.exceptions.AstropyDeprecationWarning")


@BANZAI_PHOTUTILS
def test_banzai_stage_sequence_runs_offline_with_sqlite(db, tmp_path):
    """BANZAI's own run_pipeline_stages with our stage in ORDERED_STAGES, SQLite only."""
    ctx = offline.runtime_context(
        str(tmp_path / "out"), db,
        ordered_stages=["banzai.uncertainty.PoissonInitializer",
                        "banzai.photometry.SourceDetector", zb.STAGE_NAME])
    rng = np.random.default_rng(0)
    blank = (100.0 + rng.normal(0.0, 3.0, (256, 256))).astype(np.float32)
    path = tmp_path / "zen-dzc01-20261213-0001-e00.fits"
    fits.PrimaryHDU(blank, header=_blank_header()).writeto(path)
    images = offline.run_stages([path], ctx)
    assert len(images) == 1
    assert images[0].meta["WCSERR"] == FAILED_WCS[0]
    written = tmp_path / "out" / "zen" / "dzc01" / "20261213" / "processed"
    files = os.listdir(written)
    assert files == ["zen-dzc01-20261213-0001-e91.fits"]
    with fits.open(written / files[0]) as hdul:
        assert hdul["SCI"].header["WCSERR"] == 4
