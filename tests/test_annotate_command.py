"""The generic stage: `zenith-astrometry annotate` with our extraction or other tools' source
lists (SExtractor FITS_LDAC, astrometry.net .axy), and its sidecar files read back."""

import json
import warnings

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table
from astropy.wcs import WCS, FITSFixedWarning

from zenith_astrometry import extraction, frames, simulate
from zenith_astrometry.cli import main
from zenith_astrometry.sidecars import read_scamp_head


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    from zenith_astrometry import catalog
    from zenith_astrometry.exceptions import CatalogError

    try:
        catalog.open_store()
    except CatalogError as exc:
        pytest.skip(f"the catalogue store is not built here ({exc})")
    folder = tmp_path_factory.mktemp("ann")
    sc = simulate.scenario("two-position", size=256, mag_limit=9.0,
                           start_utc="2025-07-15T21:00:00")
    return simulate.simulate_cycle(sc, str(folder), seed=31, workers=1, progress=False)


@pytest.fixture
def fast(tmp_path):
    """An instrument file whose [identify] table asks for a light identification."""
    path = tmp_path / "instrument.toml"
    path.write_text("[identify]\nn_det = 15\n")
    return ["--config", str(path)]


def _wcs(hdr):
    with warnings.catch_warnings():  # datfix/obsfix notes and NAXIS=0 of .wcs files
        warnings.simplefilter("ignore", FITSFixedWarning)
        return WCS(hdr, relax=True)


def _sep_px(a1, b1, a2, b2, scale):
    from astropy.coordinates import SkyCoord

    return SkyCoord(a1, b1, unit="deg").separation(SkyCoord(a2, b2, unit="deg")).arcsec / scale


def test_annotate_per_frame_writes_frames_and_sidecars(cycle, tmp_path, capsys, fast):
    out = tmp_path / "out"
    rc = main(["annotate", *cycle.files, "--out", str(out), "--json", *fast])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["mode"] == "per-frame" and doc["skipped"] == []
    assert not (out / "stars").exists()     # star tables belong to cycles (--cycle)
    assert [f["file"] for f in doc["frames"]] == cycle.files
    for f in doc["frames"]:
        for key in ("out", "head", "wcs", "n_detected", "n_matched", "n_stars", "rms_px",
                    "sip_max_error_px", "tpv_max_error_px", "tpv_rms_error_px", "lat_deg",
                    "lon_deg", "sigma_lat_arcsec", "sigma_lon_arcsec", "time_utc", "source"):
            assert key in f, key
        with fits.open(f["out"]) as hdul:
            hdr = hdul[0].header
            stars = Table(hdul["ZA_STARS"].data)
        assert hdr["CTYPE1"] == "RA---TAN-SIP" and hdr["ZA_NFRM"] == 1
        scale = 3600.0 * np.sqrt(abs(np.linalg.det(_wcs(hdr).pixel_scale_matrix)))
        x, y = np.asarray(stars["x"], float), np.asarray(stars["y"], float)
        ra0, dec0 = _wcs(hdr).all_pix2world(x, y, 0)
        head = read_scamp_head(f["head"])
        assert head["CTYPE1"] == "RA---TPV"
        assert head["ZA_TPVER"] == pytest.approx(f["tpv_max_error_px"])
        ra1, dec1 = _wcs(head).all_pix2world(x, y, 0)
        tol = head["ZA_TPVER"] + hdr["ZA_SIPER"] + 1e-6
        assert _sep_px(ra0, dec0, ra1, dec1, scale).max() <= tol
        with fits.open(f["wcs"]) as hdul:
            whdr = hdul[0].header
        ra2, dec2 = _wcs(whdr).all_pix2world(x, y, 0)
        assert _sep_px(ra0, dec0, ra2, dec2, scale).max() <= 2 * hdr["ZA_SIPER"] + 1e-6
    # every JSON key is documented in docs/cli.md, section annotate
    import os

    here = os.path.dirname(os.path.abspath(__file__))
    with open(os.path.join(here, "..", "docs", "cli.md")) as fh:
        text = fh.read()
    section = text[text.index("## annotate"):text.index("## campaign")]
    for key in list(doc) + list(doc["frames"][0]):
        assert f"`{key}`" in section, key
    # the input frames are untouched
    with fits.open(cycle.files[0]) as hdul:
        assert "ZA_LAT" not in hdul[0].header and len(hdul) == 1


def _write_ldac(path, det, shape):
    """A SExtractor FITS_LDAC catalogue of our detections (1-based XWIN/YWIN)."""
    imhead = fits.Header({"NAXIS1": shape[1], "NAXIS2": shape[0]})
    hcol = fits.Column(name="Field Header Card", format=f"{len(imhead.tostring())}A",
                       array=np.array([imhead.tostring()]))
    cols = [
        fits.Column(name="XWIN_IMAGE", format="D", array=np.asarray(det["x"]) + 1.0),
        fits.Column(name="YWIN_IMAGE", format="D", array=np.asarray(det["y"]) + 1.0),
        fits.Column(name="ERRX2WIN_IMAGE", format="D", array=np.asarray(det["sigma_x"]) ** 2),
        fits.Column(name="ERRY2WIN_IMAGE", format="D", array=np.asarray(det["sigma_y"]) ** 2),
        fits.Column(name="FLUX_AUTO", format="D", array=np.asarray(det["flux"])),
        fits.Column(name="FLUXERR_AUTO", format="D",
                    array=np.asarray(det["flux"]) / np.asarray(det["snr"])),
        fits.Column(name="FLAGS", format="J", array=np.zeros(len(det), np.int32)),
        fits.Column(name="FWHM_IMAGE", format="D", array=np.asarray(det["fwhm"])),
        fits.Column(name="A_IMAGE", format="D", array=np.asarray(det["a"])),
        fits.Column(name="B_IMAGE", format="D", array=np.asarray(det["b"])),
    ]
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns([hcol], name="LDAC_IMHEAD"),
                  fits.BinTableHDU.from_columns(cols, name="LDAC_OBJECTS")]).writeto(path)


def _write_axy(path, det):
    cols = [fits.Column(name="X", format="E", array=np.asarray(det["x"]) + 1.0),
            fits.Column(name="Y", format="E", array=np.asarray(det["y"]) + 1.0),
            fits.Column(name="FLUX", format="E", array=np.asarray(det["flux"]))]
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns(cols)]).writeto(path)


def test_sources_from_sextractor_and_astrometry_net(cycle, tmp_path, capsys, fast):
    """Source lists of other tools (1-based) give the stars on the same pixels and the same
    solution as our own extraction."""
    dets = [extraction.extract(frames.read_frame(f)) for f in cycle.files]
    ldac = [tmp_path / f"f{k}.ldac" for k in range(2)]
    axy = [tmp_path / f"f{k}.axy" for k in range(2)]
    for k, d in enumerate(dets):
        # SExtractor has no "centroid failed" flag: such detections (never paired by
        # identify) are left out of its list, so both runs pair the same stars
        _write_ldac(ldac[k], d[(np.asarray(d["flags"]) & extraction.FLAGS["centroid"]) == 0],
                    (256, 256))
        _write_axy(axy[k], d)
    # .axy files carry no flags: compare with the flagged-star policy off (one instrument
    # file serves both the [identify] and the [reduce] tables)
    cfg = tmp_path / "noflags.toml"
    cfg.write_text("[identify]\nn_det = 15\n[reduce]\nexclude_flags = []\n")
    docs = {}
    for name, src in (("ours", None), ("ldac", ldac), ("axy", axy)):
        args = ["annotate", *cycle.files, "--out", str(tmp_path / name), "--cycle", "--json",
                "--config", str(cfg)]
        if src:
            args += ["--sources", *map(str, src)]
        assert main(args) == 0
        docs[name] = json.loads(capsys.readouterr().out)
        assert docs[name]["mode"] == "cycle"
    fix = {n: json.loads((tmp_path / n / "fix.json").read_text())["station"] for n in docs}
    # identical centroids and uncertainties: the same solution
    for k in ("lat_deg", "lon_deg"):
        assert fix["ldac"][k] == pytest.approx(fix["ours"][k], abs=1e-9)
    # equal weights (no uncertainties in .axy): another estimate from the same stars, the
    # same fix within 3σ of the equal-weight fix (the less precise of the two)
    assert abs(fix["axy"]["lat_deg"] - fix["ours"]["lat_deg"]) * 3600 < 3 * max(
        fix["axy"]["sigma_lat_arcsec"], fix["ours"]["sigma_lat_arcsec"])
    assert abs(fix["axy"]["lon_deg"] - fix["ours"]["lon_deg"]) * 3600 * np.cos(
        np.radians(fix["ours"]["lat_deg"])) < 3 * max(fix["axy"]["sigma_lon_arcsec"],
                                                      fix["ours"]["sigma_lon_arcsec"])
    # a cycle keeps its star tables (0-based, converted): solved again from them (without
    # the source files) the fix is the same, equal weights included
    from zenith_astrometry.starcache import resolve

    for name in ("ours", "axy"):
        again = resolve(tmp_path / name, tmp_path / f"{name}-again", annotate=False)
        for k in ("lat_deg", "lon_deg", "sigma_lat_arcsec"):
            assert again["document"]["station"][k] == fix[name][k], (name, k)
    # 1-based → 0-based: the stars of ZA_STARS sit on our extraction's pixels
    with fits.open(tmp_path / "axy" / "frame_00.fits") as hdul:
        st = Table(hdul["ZA_STARS"].data)
    d = dets[0]
    dist = np.hypot(np.asarray(st["x"])[:, None] - np.asarray(d["x"])[None, :],
                    np.asarray(st["y"])[:, None] - np.asarray(d["y"])[None, :]).min(axis=1)
    assert dist.max() < 1e-4  # float32 in the .axy file


def test_annotate_errors(cycle, tmp_path, capsys):
    rc = main(["annotate", cycle.files[0], "--out", str(tmp_path), "--sources", "a", "b"])
    assert rc == 2
    assert "one per frame" in capsys.readouterr().err
    blank = tmp_path / "blank.fits"
    hdr = fits.getheader(cycle.files[0])
    for k in ("BZERO", "BSCALE"):
        hdr.remove(k, ignore_missing=True)
    noise = np.random.default_rng(2).normal(600.0, 5.0, (256, 256)).astype(np.float32)
    fits.PrimaryHDU(noise, header=hdr).writeto(blank)
    rc = main(["annotate", str(blank), "--out", str(tmp_path / "o"), "--json"])
    cap = capsys.readouterr()
    assert rc == 2
    doc = json.loads(cap.out)
    assert doc["frames"] == [] and doc["skipped"][0]["file"] == str(blank)
    assert "no star" in doc["skipped"][0]["reason"]
