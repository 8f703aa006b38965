"""The BANZAI stage (plugins/banzai): BANZAI frame objects, WCSERR, CAT, BANZAI's own stages.

Needs lco-banzai 1.40 installed without its dependencies plus the `banzai` extra
(docs/plugins.md); skipped with the reason otherwise.
"""

import logging
import os
import sys
import warnings

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table
from helpers import need_catalogue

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

    stages = zb.ordered_stages(exclude=())  # every stage (CosmicRayDetector: docs/plugins.md)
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


# --- solving simulated zenith-camera frames -----------------------------------------------


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    need_catalogue()
    from zenith_astrometry import simulate

    folder = tmp_path_factory.mktemp("bzsim")
    sc = simulate.scenario("two-position", size=256, mag_limit=9.0,
                           start_utc="2025-07-15T20:00:00")
    cyc = simulate.simulate_cycle(sc, str(folder), seed=21, workers=1, progress=False)
    return cyc, sc


def _banzai_header(path, sc, pointing_offset_deg=0.2):
    """A simulated frame's header with the keywords BANZAI's LCO frames carry."""
    from astropy.coordinates import Angle

    from zenith_astrometry import apparent, frames

    fd = frames.read_frame(path)
    hdr = fits.getheader(path)
    for k in ("BZERO", "BSCALE"):
        hdr.remove(k, ignore_missing=True)
    ra, dec = apparent.zenith_icrs(fd.site, fd.time)
    ra += pointing_offset_deg  # a telescope's header pointing is only approximate
    h = _blank_header()
    for key in ("DATASEC", "DETSEC"):
        h[key] = f"[1:{sc.width},1:{sc.height}]"
    h["RA"] = Angle(ra, "deg").to_string(unit="hourangle", sep=":", precision=2)
    h["DEC"] = Angle(dec, "deg").to_string(unit="deg", sep=":", precision=1)
    h["PIXSCALE"] = round(sc.plate_scale_arcsec * 1.02, 3)  # nominal scale, 2 % off
    h["DATE-OBS"] = hdr["DATE-OBS"]
    h["EXPTIME"] = hdr["EXPTIME"]
    h["GAIN"] = hdr["GAIN"]
    h["RDNOISE"] = hdr["RDNOISE"] / hdr["GAIN"]
    h["SATURATE"] = float(hdr["SATURATE"])
    for key in ("OBSGEO-B", "OBSGEO-L", "OBSGEO-H", "PRESSURE", "AMBTEMP", "RELHUM"):
        h[key] = hdr[key]
    for key in ("LATITUDE", "LONGITUD", "HEIGHT"):
        del h[key]
    data = fits.getdata(path).astype(np.float32) - float(hdr.get("PEDESTAL", 0.0))
    return data, h


def _catalogue_truth(cyc, k, time, site):
    """Catalogue stars on frame k: true 0-based pixel and ICRS position at the instant."""
    from zenith_astrometry import apparent, catalog

    t = cyc.stars[(cyc.stars["frame"] == k) & cyc.stars["catalogued"]]
    ra0, dec0 = apparent.zenith_icrs(site, time)
    cat = catalog.cone(ra0, dec0, 5.0)
    idx = {str(i): j for j, i in enumerate(cat["id"])}
    rows = cat[[idx[str(i)] for i in t["id"]]]
    app = apparent.apparent_places(rows, site, time)
    return np.asarray(t["x_mid"]), np.asarray(t["y_mid"]), np.asarray(app["ra"]), \
        np.asarray(app["dec"])


def _sep_arcsec(ra1, dec1, ra2, dec2):
    from astropy.coordinates import SkyCoord

    return SkyCoord(ra1, dec1, unit="deg").separation(SkyCoord(ra2, dec2, unit="deg")).arcsec


def _check_wcs_against_catalogue(image, cyc, k, scale_arcsec):
    """CAT sources through the header WCS land on their catalogue stars within the error."""
    from astropy.wcs import WCS, FITSFixedWarning

    from zenith_astrometry import frames

    fd = frames.read_frame(cyc.files[k])
    tx, ty, tra, tdec = _catalogue_truth(cyc, k, fd.time, fd.site)
    cat = image["CAT"].data
    cx, cy = np.asarray(cat["x"], float) - 1.0, np.asarray(cat["y"], float) - 1.0  # 1-based
    d = np.hypot(cx[:, None] - tx[None, :], cy[:, None] - ty[None, :])
    j = np.argmin(d, axis=1)
    near = (d[np.arange(len(cx)), j] < 1.0) & np.asarray(cat["za_used"], bool)
    # (deblended CAT sources and unresolved catalogue doubles are identified or flagged but
    # left out of the fit: the flagged-star policy)
    assert near.sum() >= 10
    assert all(cat["za_id"][near] != "")
    with warnings.catch_warnings():  # astropy's datfix/obsfix notes on the full header
        warnings.simplefilter("ignore", FITSFixedWarning)
        wcs = WCS(fits.Header(image.meta), relax=True)
    ra, dec = wcs.all_pix2world(np.asarray(cat["x"], float)[near],
                                np.asarray(cat["y"], float)[near], 1)
    sep_px = _sep_arcsec(ra, dec, tra[j[near]], tdec[j[near]]) / scale_arcsec
    rms = image.meta["ZA_RMS"]
    # per-axis rms rms_px → 2-D rms √2·rms_px; allow 5 σ per star (robust: 95 %) and the rms
    # of all within a factor 2 (centroid noise dominates both)
    assert np.quantile(sep_px, 0.95) < 5 * np.sqrt(2) * rms + image.meta["ZA_SIPER"]
    assert np.sqrt(np.mean(sep_px**2)) < 2 * np.sqrt(2) * rms
    # the per-source RA/Dec written into CAT agree with the header WCS
    sep_cat = _sep_arcsec(np.asarray(cat["ra"])[near], np.asarray(cat["dec"])[near], ra, dec)
    assert sep_cat.max() / scale_arcsec < 10 * image.meta["ZA_SIPER"] + 1e-6
    return sep_px


IDENTIFY_FAST = {"ZENITH_IDENTIFY_OPTIONS": {"n_det": 15}}


def test_stage_solves_simulated_frame_and_next_after_failure(db, sim, tmp_path, caplog):
    cyc, sc = sim
    ctx = offline.runtime_context(str(tmp_path / "out"), db, **IDENTIFY_FAST)
    rng = np.random.default_rng(0)
    blank = offline.frame_from_hdus(100.0 + rng.normal(0.0, 3.0, (256, 256)), _blank_header(),
                                    db_address=db, file_path="zen-dzc01-20261213-0001-e00.fits")
    data, hdr = _banzai_header(cyc.files[0], sc)
    good = offline.frame_from_hdus(data, hdr, db_address=db,
                                   file_path="zen-dzc01-20261213-0002-e00.fits")
    assert good["CAT"] is None  # no BANZAI source detector ran: the stage extracts itself
    with caplog.at_level(logging.INFO):
        out = zb.ZenithWCSSolver(ctx).run([blank, good])
    assert [im.meta["WCSERR"] for im in out] == [4, 0]
    assert any("WCS solution failed" in r.getMessage() and "no star" in r.getMessage()
               for r in caplog.records)
    im = out[1]
    assert im.meta["CTYPE1"] == "RA---TAN-SIP"
    assert im.meta["ZA_NSTAR"] >= 15
    for key in ("ZA_LAT", "ZA_LON", "ZA_ELAT", "ZA_ELON", "ZA_XI", "ZA_ETA", "ZA_RMS"):
        assert key in im.meta
    assert im["CAT"] is not None and "ra" in im["CAT"].data.colnames
    _check_wcs_against_catalogue(im, cyc, 0, sc.plate_scale_arcsec)


@BANZAI_PHOTUTILS
def test_stage_inside_banzai_sequence_uses_cat(db, sim, tmp_path):
    """BANZAI's SourceDetector makes CAT (1-based x, y); our stage solves from it."""
    cyc, sc = sim
    ctx = offline.runtime_context(
        str(tmp_path / "out"), db,
        ordered_stages=["banzai.uncertainty.PoissonInitializer",
                        "banzai.photometry.SourceDetector", zb.STAGE_NAME],
        **IDENTIFY_FAST)
    data, hdr = _banzai_header(cyc.files[1], sc)
    path = tmp_path / "zen-dzc01-20261213-0003-e00.fits"
    fits.PrimaryHDU(data, header=hdr).writeto(path)
    images = offline.run_stages([path], ctx)
    assert len(images) == 1
    im = images[0]
    assert im.meta["WCSERR"] == 0
    cat = im["CAT"].data
    assert "fluxrad50" in cat.colnames  # BANZAI's own catalogue, not ours
    _check_wcs_against_catalogue(im, cyc, 1, sc.plate_scale_arcsec)
    written = tmp_path / "out" / "zen" / "dzc01" / "20261213" / "processed"
    with fits.open(written / "zen-dzc01-20261213-0003-e91.fits") as hdul:
        assert hdul["SCI"].header["WCSERR"] == 0
        assert hdul["SCI"].header["CTYPE1"] == "RA---TAN-SIP"
        assert "RA" in [c.upper() for c in hdul["CAT"].columns.names]


def test_stage_solves_a_telescope_frame_off_the_zenith(db, tmp_path):
    """BANZAI's frames come from telescopes pointing anywhere: a field 20° from the header
    site's zenith still gets a WCS within the stated error (the model's 'station' is then the
    pointing direction, and there is no deflection of the vertical to report)."""
    need_catalogue()
    from zenith_astrometry import simulate

    # no refraction on either side, so that the comparison is about geometry only
    sc = simulate.scenario("two-position", size=256, mag_limit=9.0,
                           start_utc="2025-07-15T20:30:00", pressure_hpa=0.0)
    cyc = simulate.simulate_cycle(sc, str(tmp_path / "sim"), seed=5, workers=1, progress=False)
    ctx = offline.runtime_context(str(tmp_path / "out"), db, **IDENTIFY_FAST)
    data, hdr = _banzai_header(cyc.files[0], sc)
    # the telescope stands 20° further north: the field is 20° south of its zenith
    hdr["OBSGEO-B"] = hdr["OBSGEO-B"] + 20.0
    frame = offline.frame_from_hdus(data, hdr, db_address=db,
                                    file_path="zen-dzc01-20261213-0009-e00.fits")
    im = zb.ZenithWCSSolver(ctx).run([frame])[0]
    assert im.meta["WCSERR"] == 0
    assert "ZA_XI" not in im.meta  # no deflection of the vertical off the zenith
    _check_wcs_against_catalogue(im, cyc, 0, sc.plate_scale_arcsec)
