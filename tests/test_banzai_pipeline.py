"""BANZAI for real: its own ordered stages (less the torch stage), ours in place of WCSSolver,
on a raw frame in the layout BANZAI expects, through BANZAI's own command; offline (SQLite,
no master calibrations: BANZAI's override_missing).

Needs lco-banzai 1.40 without its dependencies plus the `banzai` extra and the plug-in
(./setup.sh installs them; docs/plugins.md); skipped with the reason otherwise.
"""

import logging
import os
import sys
import warnings

import numpy as np
import pytest
from astropy.coordinates import Angle, SkyCoord
from astropy.io import fits

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "plugins", "banzai"))

pytest.importorskip(
    "banzai.lco", reason="lco-banzai is not installed (pip install --no-deps lco-banzai; "
    "pip install -e '.[banzai]', docs/plugins.md)")

import zenith_astrometry_banzai as zb  # noqa: E402
from banzai import settings  # noqa: E402
from zenith_astrometry_banzai import offline  # noqa: E402

# BANZAI 1.40's SourceDetector still uses names that photutils 3.0 deprecated: BANZAI's code.
pytestmark = pytest.mark.filterwarnings(
    "ignore::astropy.utils.exceptions.AstropyDeprecationWarning")

SITE, CAMERA, DAY = "zen", "dzc01", "20250715"
N = 256


def test_every_ordered_stage_imports_and_ours_replaces_wcssolver():
    """With the `banzai` extra every stage of BANZAI's list imports, except the torch one,
    which is left out exactly where cosmic_conn is missing."""
    import importlib

    stages = zb.ordered_stages()
    full = settings.ORDERED_STAGES
    assert "banzai.astrometry.WCSSolver" not in stages and zb.STAGE_NAME in stages
    kept = [s for s in full if s not in zb.TORCH_STAGES or zb.torch_stages_available()]
    assert stages == [zb.STAGE_NAME if s == "banzai.astrometry.WCSSolver" else s for s in kept]
    if not zb.torch_stages_available():
        assert "banzai.cosmic.CosmicRayDetector" not in stages
        assert len(stages) == len(full) - 1
    for name in stages:
        module, cls = name.rsplit(".", 1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            assert isinstance(getattr(importlib.import_module(module), cls), type), name
    assert zb.ordered_stages(exclude=()) == [
        zb.STAGE_NAME if s == "banzai.astrometry.WCSSolver" else s for s in full]


def _need_catalogue():
    from zenith_astrometry import catalog
    from zenith_astrometry.exceptions import CatalogError

    try:
        catalog.open_store()
    except CatalogError as exc:
        pytest.skip(f"the catalogue store is not built here ({exc})")


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    """A simulated zenith frame written as an LCO raw frame (its header keywords: SITEID,
    INSTRUME, OBSTYPE, DAY-OBS, RA/DEC and CAT-/OFST-/TPT- pointing, an initial TAN WCS
    from the pointing, PIXSCALE, GAIN, RDNOISE, SATURATE, DATASEC/TRIMSEC/BIASSEC, FILTER),
    with the truth to compare against."""
    _need_catalogue()
    from zenith_astrometry import apparent, frames, simulate

    folder = tmp_path_factory.mktemp("bzraw")
    sc = simulate.scenario("two-position", size=N, mag_limit=9.0,
                           start_utc="2025-07-15T20:00:00")
    cyc = simulate.simulate_cycle(sc, str(folder / "sim"), seed=21, workers=1, progress=False)
    src = cyc.files[1]
    fd = frames.read_frame(src)
    sim = fits.getheader(src)
    zra, zdec = apparent.zenith_icrs(fd.site, fd.time)
    # the telescope's header pointing is only approximate: 0.2° off in RA, scale 2 % off
    pra, pdec = zra + 0.2, zdec
    ra_s = Angle(pra, "deg").to_string(unit="hourangle", sep=":", precision=2)
    dec_s = Angle(pdec, "deg").to_string(unit="deg", sep=":", precision=1, alwayssign=True)
    scale = round(sc.plate_scale_arcsec * 1.02, 3)
    h = fits.Header()
    h.update({
        "OBSTYPE": "EXPOSE", "SITEID": SITE, "INSTRUME": CAMERA, "TELESCOP": CAMERA,
        "DAY-OBS": DAY, "DATE-OBS": sim["DATE-OBS"], "EXPTIME": sim["EXPTIME"],
        "FILTER": "air", "OBJECT": "zenith", "PROPID": "calibrate", "RLEVEL": 0,
        "RA": ra_s, "DEC": dec_s, "CAT-RA": ra_s, "CAT-DEC": dec_s, "OFST-RA": ra_s,
        "OFST-DEC": dec_s, "TPT-RA": ra_s, "TPT-DEC": dec_s,
        "CTYPE1": "RA---TAN", "CTYPE2": "DEC--TAN", "CRPIX1": (N + 1) / 2,
        "CRPIX2": (N + 1) / 2, "CRVAL1": pra, "CRVAL2": pdec, "CD1_1": -scale / 3600,
        "CD1_2": 0.0, "CD2_1": 0.0, "CD2_2": scale / 3600, "PIXSCALE": scale,
        "GAIN": sim["GAIN"], "RDNOISE": sim["RDNOISE"] / sim["GAIN"],
        "SATURATE": float(sim["SATURATE"]), "MAXLIN": float(sim["SATURATE"]),
        "DATASEC": f"[1:{N},1:{N}]", "DETSEC": f"[1:{N},1:{N}]", "TRIMSEC": f"[1:{N},1:{N}]",
        "BIASSEC": "N/A", "CCDSUM": "1 1",
    })
    for key in ("OBSGEO-B", "OBSGEO-L", "OBSGEO-H", "PRESSURE", "AMBTEMP", "RELHUM"):
        h[key] = sim[key]
    data = fits.getdata(src).astype(np.float32) - float(sim.get("PEDESTAL", 0.0))
    path = folder / f"{SITE}-{CAMERA}-{DAY}-0003-e00.fits"
    fits.PrimaryHDU(data, header=h).writeto(path)
    return {"path": path, "cyc": cyc, "k": 1, "frame": fd, "scale": sc.plate_scale_arcsec,
            "folder": folder, "pointing": (pra, pdec)}


def _truth(raw):
    """Catalogue stars on the frame: true 0-based pixel and apparent ICRS place (the
    simulator's truth, independent of any WCS)."""
    from zenith_astrometry import apparent, catalog

    cyc, fd = raw["cyc"], raw["frame"]
    t = cyc.stars[(cyc.stars["frame"] == raw["k"]) & cyc.stars["catalogued"]]
    ra0, dec0 = apparent.zenith_icrs(fd.site, fd.time)
    cat = catalog.cone(ra0, dec0, 5.0)
    idx = {str(i): j for j, i in enumerate(cat["id"])}
    app = apparent.apparent_places(cat[[idx[str(i)] for i in t["id"]]], fd.site, fd.time)
    return np.asarray(t["x_mid"]), np.asarray(t["y_mid"]), np.asarray(app["ra"]), \
        np.asarray(app["dec"])


def test_banzai_reduces_a_raw_frame_with_our_stage(raw, tmp_path, monkeypatch, caplog):
    from astropy.wcs import WCS, FITSFixedWarning

    db = f"sqlite:///{tmp_path}/banzai.db"
    offline.register_instrument(db, site=SITE, camera=CAMERA, nx=N, ny=N)
    # BANZAI's own command, banzai_reduce_individual_frame, with its own arguments; the
    # settings module is restored after the test
    monkeypatch.setattr(settings, "ORDERED_STAGES", list(settings.ORDERED_STAGES))
    monkeypatch.setattr(settings, "ZENITH_IDENTIFY_OPTIONS", {"n_det": 15}, raising=False)
    out = tmp_path / "processed"
    monkeypatch.setattr(sys, "argv", [
        "zenith-banzai-reduce-individual-frame", "--filepath", str(raw["path"]),
        "--db-address", db, "--processed-path", str(out), "--override-missing-calibrations",
        "--no-bpm", "--log-level", "info"])
    from zenith_astrometry_banzai import main as zb_main

    with caplog.at_level(logging.INFO):
        zb_main.reduce_single_frame()
    ran = [r.getMessage().removeprefix("Running ") for r in caplog.records
           if r.getMessage().startswith("Running banzai.stages.")]
    expected = [s.rsplit(".", 1)[1] for s in zb.ordered_stages()]
    assert [r.rsplit(".", 1)[1] for r in ran] == expected     # every stage, in BANZAI's order
    msgs = [r.getMessage() for r in caplog.records]
    for cal in ("BIAS", "DARK", "SKYFLAT"):                  # no masters: override_missing
        assert f"Master {cal} does not exist" in msgs
    assert "Reduction stopped" not in msgs

    written = out / SITE / CAMERA / DAY / "processed" / f"{SITE}-{CAMERA}-{DAY}-0003-e91.fits"
    with fits.open(written) as hdul:
        hdr = hdul["SCI"].header
        cat = hdul["CAT"].data
    assert hdr["WCSERR"] == 0
    assert hdr["CTYPE1"] == "RA---TAN-SIP"
    assert "PNTOFST" in hdr                        # BANZAI's PointingTest ran on our WCS
    assert "fluxrad50" in cat.columns.names        # BANZAI's own SourceDetector catalogue

    # the WCS against the catalogue: CAT sources (1-based) matched to the simulator's stars
    tx, ty, tra, tdec = _truth(raw)
    cx, cy = np.asarray(cat["x"], float) - 1.0, np.asarray(cat["y"], float) - 1.0
    d = np.hypot(cx[:, None] - tx[None, :], cy[:, None] - ty[None, :])
    j = np.argmin(d, axis=1)
    near = (d[np.arange(len(cx)), j] < 1.0) & np.asarray(cat["za_used"], bool)
    assert near.sum() >= 15
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FITSFixedWarning)
        wcs = WCS(hdr, relax=True)
    ra, dec = wcs.all_pix2world(np.asarray(cat["x"], float)[near],
                                np.asarray(cat["y"], float)[near], 1)
    sep_px = SkyCoord(ra, dec, unit="deg").separation(
        SkyCoord(tra[j[near]], tdec[j[near]], unit="deg")).arcsec / raw["scale"]
    rms = hdr["ZA_RMS"]
    # per-axis rms → 2-D √2·rms; 5σ for 95 % of the stars, the rms within 2× (centroid noise)
    assert np.quantile(sep_px, 0.95) < 5 * np.sqrt(2) * rms + hdr["ZA_SIPER"]
    assert np.sqrt(np.mean(sep_px**2)) < 2 * np.sqrt(2) * rms
    # and the header's initial (pointing) WCS was wrong by the 0.2° we put in: ours fixed it
    pra, pdec = raw["pointing"]
    centre = SkyCoord(*wcs.all_pix2world([[(N + 1) / 2, (N + 1) / 2]], 1)[0], unit="deg")
    off = centre.separation(SkyCoord(pra, pdec, unit="deg")).deg
    assert off == pytest.approx(0.2 * np.cos(np.radians(pdec)), abs=0.01)


def test_use_in_banzai_settings_reads_the_environment(monkeypatch):
    from types import SimpleNamespace

    fake = SimpleNamespace(ORDERED_STAGES=list(settings.ORDERED_STAGES))
    monkeypatch.setenv("ZENITH_INSTRUMENT", "/data/dzc.toml")
    monkeypatch.setenv("ZENITH_SIP_ORDER", "4")
    stages = zb.use_in_banzai_settings(fake)
    assert fake.ORDERED_STAGES == stages == zb.ordered_stages(settings.ORDERED_STAGES)
    assert fake.ZENITH_INSTRUMENT == "/data/dzc.toml" and fake.ZENITH_SIP_ORDER == 4
