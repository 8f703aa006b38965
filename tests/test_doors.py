"""One chain, every door: the same simulated cycle through ``reduce``, ``annotate --cycle``,
``campaign``, ``watch`` (the frames already in its folder), ``resolve`` (re-solved from
``reduce``'s star tables) and the stage API gives the same station fix, and every sky WCS any door
writes (annotated FITS, ``.wcs``, ``.head``, the API's WCS objects) puts the simulator's true
star pixels where they are — the normal refraction of the header undone exactly. The
per-frame doors (``annotate`` without ``--cycle``, ``stage.solve_frame``, the BANZAI stage)
give one and the same per-frame WCS.

The cycle: the paper scenario at 512² (same field), 8 positions, refraction from the
header's PRESSURE/AMBTEMP/RELHUM, no anomalous refraction, time-tag jitter or tiltmeter
noise — so that a correct WCS reproduces the truth to the fit's own noise (≈ 0.002 px).
"""

import json
import math
import os
import sys

import numpy as np
import pytest
from astropy.io import fits
from astropy.time import Time
from astropy.wcs import WCS
from helpers import need_catalogue

from zenith_astrometry import apparent, catalog, frames, simulate, stage
from zenith_astrometry.cli import main

#: bound of the true-pixel rms of every written WCS (px), over all frames of a door
RMS_BOUND = 0.005
#: bound of the station fixes' differences between doors (arcsec)
FIX_BOUND = 0.001


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    need_catalogue()
    root = tmp_path_factory.mktemp("doors")
    sc = simulate.scenario("paper", size=512, positions=8, direction="cw",
                           anomalous_refraction_arcsec=0.0, time_jitter_ms=0.0,
                           tiltmeter_noise_arcsec=0.0)
    cyc = simulate.simulate_cycle(sc, str(root / "frames"), seed=5, workers=1, progress=False)
    truth = []
    for k, path in enumerate(cyc.files):
        fd = frames.read_frame(path)
        assert fd.pressure_hpa == pytest.approx(950.0)   # refraction in the header
        t = cyc.stars[(cyc.stars["frame"] == k) & cyc.stars["catalogued"]]
        ra0, dec0 = apparent.zenith_icrs(fd.site, fd.time)
        cat = catalog.cone(ra0, dec0, 3.0)
        idx = {str(i): j for j, i in enumerate(cat["id"])}
        rows = cat[[idx[str(i)] for i in t["id"]]]
        app = apparent.apparent_places(rows, fd.site, fd.time)   # ICRS at the instant
        x, y = np.asarray(t["x_mid"], float), np.asarray(t["y_mid"], float)
        on = (x > 2) & (x < sc.width - 3) & (y > 2) & (y < sc.height - 3)
        truth.append({"x": x[on], "y": y[on], "ra": np.asarray(app["ra"])[on],
                      "dec": np.asarray(app["dec"])[on]})
    return {"root": root, "files": cyc.files, "truth": truth, "sc": sc}


def _rms(values):
    v = np.concatenate(values)
    return float(np.sqrt(np.mean(v**2)))


def _true_pixel_errors(world_to_pixel, truth):
    """|pixel of the true ICRS position − true pixel| (px) of one frame's stars."""
    x, y = world_to_pixel(truth["ra"], truth["dec"])
    return np.hypot(np.asarray(x) - truth["x"], np.asarray(y) - truth["y"])


def _fits_wcs_errors(header, truth):
    w = WCS(header)   # pytest turns a FITSFixedWarning into an error: none may be needed
    return _true_pixel_errors(lambda a, b: w.all_world2pix(a, b, 0), truth)


def _written_errors(folder, files, truth, annotated_name=None):
    """True-pixel errors of the annotated FITS, the .wcs and the .head of every frame."""
    from zenith_astrometry.sidecars import read_scamp_head

    errs = {"fits": [], "wcs": [], "head": []}
    for k, f in enumerate(files):
        stem = os.path.basename(f)[:-5]
        with fits.open(os.path.join(folder, stem + ".fits")) as hdul:
            hdr = hdul[0].header
            assert hdr["ZA_REFP"] == pytest.approx(950.0)
            assert hdr["ZA_REFS"] == "header"
            assert hdr["MJD-AVG"] == pytest.approx(Time(hdr["DATE-AVG"], scale="utc").mjd,
                                                   abs=1e-9)
            assert hdr["MJD-OBS"] == pytest.approx(Time(hdr["DATE-OBS"], scale="utc").mjd,
                                                   abs=1e-9)
            assert {"ra", "dec", "ra_cat", "dec_cat", "mag"} <= set(hdul["ZA_STARS"].columns.names)
            _check_decision_keywords(hdr)
            errs["fits"].append(_fits_wcs_errors(hdr, truth[k]))
        with fits.open(os.path.join(folder, stem + ".wcs")) as hdul:
            h = hdul[0].header
            h["NAXIS"], h["NAXIS1"], h["NAXIS2"] = 2, h["IMAGEW"], h["IMAGEH"]
            errs["wcs"].append(_fits_wcs_errors(h, truth[k]))
        errs["head"].append(_fits_wcs_errors(read_scamp_head(os.path.join(folder,
                                                                          stem + ".head")),
                                             truth[k]))
    return errs


def _check_decision_keywords(hdr):
    """The identification's decision in a header (docs/fits-output.md, ``ZA_ID*``)."""
    assert hdr["ZA_IDMET"] in ("pattern", "prediction")
    assert hdr["ZA_IDLO"] >= hdr["ZA_IDTHR"] > 20.7
    assert hdr["ZA_IDTRI"] >= 1 and hdr["ZA_IDDEP"] in (1, 2)


def _check_decision(decision):
    """A frame's decision as every JSON output reports it (docs/cli.md, ``decision``)."""
    from zenith_astrometry.identify import DECISION_KEYS

    assert set(decision) == set(DECISION_KEYS)
    assert decision["accepted"] is True and decision["log_odds"] >= decision["threshold"]
    assert decision["method"] in ("pattern", "prediction")
    if decision["method"] == "prediction":
        assert decision["tolerance_px"] > 0
    else:
        assert decision["n_stages"] >= 1 and decision["tolerance_px"] is None


def _station(doc):
    return doc["station"]["lat_deg"], doc["station"]["lon_deg"]


def _arcsec_apart(a, b):
    return max(abs(a[0] - b[0]) * 3600.0,
               abs(a[1] - b[1]) * 3600.0 * math.cos(math.radians(a[0])))


@pytest.fixture(scope="module")
def doors(cycle, tmp_path_factory):
    """The cycle through the four cycle doors."""
    out = tmp_path_factory.mktemp("doors-out")
    files = cycle["files"]
    got = {}
    # reduce
    assert main(["reduce", *files, "--out", str(out / "reduce"), "--no-progress", "-q"]) == 0
    with open(out / "reduce" / "fix.json") as fh:
        got["reduce"] = (json.load(fh), str(out / "reduce"))
    # annotate --cycle
    assert main(["annotate", *files, "--out", str(out / "annotate"), "--cycle",
                 "--no-progress", "-q"]) == 0
    with open(out / "annotate" / "fix.json") as fh:
        got["annotate"] = (json.load(fh), str(out / "annotate"))
    # campaign (serial: the same tasks a Dask worker runs), grouping the folder into cycles
    assert main(["campaign", os.path.dirname(files[0]), "--out", str(out / "campaign"),
                 "--workers", "0", "--no-progress", "-q"]) == 0
    with open(out / "campaign" / "campaign.json") as fh:
        camp = json.load(fh)
    assert camp["n_cycles"] == 1 and camp["n_ok"] == 1
    cdir = camp["cycles"][0]["out_dir"]
    with open(os.path.join(cdir, "fix.json")) as fh:
        got["campaign"] = (json.load(fh), cdir)
    # watch: the frames already in the folder it watches, taken in order
    import shutil

    inbox = out / "inbox"
    inbox.mkdir()
    for f in files:
        shutil.copy(f, inbox)
    assert main(["watch", str(inbox), "--out", str(out / "watch"), "--max-frames",
                 str(len(files)), "--stable", "0", "--poll", "0.05", "-q"]) == 0
    with open(out / "watch" / "fix.json") as fh:
        got["watch"] = (json.load(fh), str(out / "watch"))
    # resolve: reduce's star tables solved again, annotated frames written again
    assert main(["resolve", str(out / "reduce"), "--out", str(out / "resolve"), "--annotate",
                 "--no-progress", "-q"]) == 0
    with open(out / "resolve" / "fix.json") as fh:
        got["resolve"] = (json.load(fh), str(out / "resolve"))
    # the stage API
    got["stage"] = (stage.solve_cycle(files), None)
    return got


def test_every_cycle_door_gives_the_same_fix(doors):
    ref = _station(doors["reduce"][0])
    for name in ("annotate", "campaign", "watch", "resolve"):
        assert _arcsec_apart(_station(doors[name][0]), ref) <= FIX_BOUND, name
    st = doors["stage"][0].solution.station()
    assert _arcsec_apart((st["lat_deg"], st["lon_deg"]), ref) <= FIX_BOUND


@pytest.mark.parametrize("door", ["reduce", "annotate", "campaign", "watch", "resolve"])
def test_every_written_wcs_undoes_refraction(doors, cycle, door):
    doc, folder = doors[door]
    errs = _written_errors(folder, cycle["files"], cycle["truth"])
    for kind, e in errs.items():
        assert _rms(e) <= RMS_BOUND, (door, kind, _rms(e))
    assert {f["refraction_source"] for f in doc["frames"]} == {"header"}
    for f in doc["frames"]:   # the decision of every frame reaches fix.json
        _check_decision(f["identification"]["decision"])


def test_the_api_wcs_objects_undo_refraction(doors, cycle):
    res = doors["stage"][0]
    exact, sip = [], []
    for k, fr in enumerate(res.frames):
        exact.append(_true_pixel_errors(fr.wcs.world_to_pixel_values, cycle["truth"][k]))
        w = fr.fits_wcs
        sip.append(_true_pixel_errors(lambda a, b, w=w: w.all_world2pix(a, b, 0),
                                      cycle["truth"][k]))
        assert fr.header["ZA_REFP"] == pytest.approx(950.0)
        _fits_wcs_errors(fr.header, cycle["truth"][k])     # frame_keywords read silently
    assert _rms(exact) <= RMS_BOUND
    assert _rms(sip) <= RMS_BOUND


def test_the_api_fits_wcs_works_with_astropy_tools(doors, cycle):
    """Cutout2D, CCDData, SkyCoord.to_pixel and proj_plane_pixel_scales take the API's WCS."""
    from astropy.coordinates import SkyCoord
    from astropy.nddata import CCDData, Cutout2D
    from astropy.wcs.utils import proj_plane_pixel_scales

    fr = doors["stage"][0].frames[0]
    w = fr.fits_wcs
    data = fits.getdata(cycle["files"][0]).astype(float)
    t = cycle["truth"][0]
    c = SkyCoord(t["ra"][0], t["dec"][0], unit="deg")
    x, y = c.to_pixel(w, origin=0)
    assert math.hypot(float(x) - t["x"][0], float(y) - t["y"][0]) < 0.02
    cut = Cutout2D(data, c, 21, wcs=w)
    assert cut.wcs.world_to_pixel(c)[0] == pytest.approx(10 + (float(x) - round(float(x))),
                                                         abs=0.02)
    ccd = CCDData(data, wcs=w, unit="adu")
    assert ccd.wcs is not None
    scale = proj_plane_pixel_scales(w) * 3600.0
    assert scale == pytest.approx(cycle["sc"].plate_scale_arcsec, rel=0.01)


def test_per_frame_doors_give_the_same_wcs(cycle, tmp_path):
    """annotate without --cycle, stage.solve_frame and the BANZAI stage on frame 0."""
    f0 = cycle["files"][0]
    t = cycle["truth"][0]
    got = {}
    assert main(["annotate", f0, "--out", str(tmp_path / "ann"), "--no-progress", "-q"]) == 0
    with fits.open(tmp_path / "ann" / os.path.basename(f0)) as hdul:
        w = WCS(hdul[0].header)
    got["annotate"] = w.all_world2pix(t["ra"], t["dec"], 0)
    fr = stage.solve_frame(f0)
    got["solve_frame"] = fr.wcs.world_to_pixel_values(t["ra"], t["dec"])
    # the decision reaches the stage report and its header
    _check_decision(fr.report["identification"]["decision"])
    _check_decision_keywords(fr.header)
    with fits.open(tmp_path / "ann" / os.path.basename(f0)) as hdul:
        _check_decision_keywords(hdul[0].header)
    banzai = _banzai_wcs(f0, cycle["sc"], tmp_path)
    if banzai is not None:
        got["banzai"] = banzai.all_world2pix(t["ra"], t["dec"], 0)
    ref = np.asarray(got["solve_frame"])
    for name, xy in got.items():
        d = np.hypot(*(np.asarray(xy) - ref))
        assert float(np.sqrt(np.mean(d**2))) <= RMS_BOUND, name


def _banzai_wcs(path, sc, tmp_path):
    """The frame through the BANZAI stage (its header layout, a pointing hint); its WCS."""
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, os.path.join(here, "..", "plugins", "banzai"))
    try:
        import zenith_astrometry_banzai as zb
        from zenith_astrometry_banzai import offline
    except ImportError:
        return None
    db = f"sqlite:///{tmp_path}/banzai.db"
    offline.register_instrument(db, site="zen", camera="dzc01", nx=sc.width, ny=sc.height)
    hdr = fits.getheader(path)
    data = fits.getdata(path).astype(np.float32)
    fd = frames.read_frame(path)
    ra, dec = apparent.zenith_icrs(fd.site, fd.time)
    h = fits.Header()
    for key, value in (("EXTNAME", "SCI"), ("OBSTYPE", "EXPOSE"), ("SITEID", "zen"),
                       ("INSTRUME", "dzc01"), ("TELESCOP", "dzc01"), ("DAY-OBS", "20250715"),
                       ("PROPID", "calibrate"), ("OBJECT", "zenith"), ("RLEVEL", 0),
                       ("CCDSUM", "1 1"), ("MAXLIN", 65535.0)):
        h[key] = value
    for key in ("DATASEC", "DETSEC"):
        h[key] = f"[1:{sc.width},1:{sc.height}]"
    from astropy.coordinates import Angle

    h["RA"] = Angle(ra + 0.05, "deg").to_string(unit="hourangle", sep=":", precision=2)
    h["DEC"] = Angle(dec, "deg").to_string(unit="deg", sep=":", precision=1)
    h["PIXSCALE"] = round(sc.plate_scale_arcsec, 3)
    for key in ("DATE-OBS", "EXPTIME", "GAIN", "SATURATE", "OBSGEO-B", "OBSGEO-L", "OBSGEO-H",
                "PRESSURE", "AMBTEMP", "RELHUM", "TILTX", "TILTY", "ROTANGLE", "FOCALLEN",
                "XPIXSZ", "YPIXSZ"):
        if key in hdr:
            h[key] = hdr[key]
    h["RDNOISE"] = hdr.get("RDNOISE", 8.0) / hdr.get("GAIN", 1.0)
    data = data - float(hdr.get("PEDESTAL", 0.0))
    image = offline.frame_from_hdus(data, h, db_address=db,
                                    file_path="zen-dzc01-20250715-0001-e00.fits")
    ctx = offline.runtime_context(str(tmp_path / "bz"), db)
    out = zb.ZenithWCSSolver(ctx).run([image])
    assert out[0].meta["WCSERR"] == 0
    _check_decision_keywords(out[0].meta)   # the decision reaches the BANZAI frame
    return WCS(fits.Header(out[0].meta), relax=True)


def test_the_same_priors_give_the_same_fix_through_every_door(doors, cycle, tmp_path):
    """The instrument's calibration carried as priors: a TOML prior file (values off the
    8-frame fix by 2σ) through ``reduce --priors``, ``annotate --cycle --priors``,
    ``campaign`` with the instrument file's ``[reduce] priors`` (relative to it) and the
    stage API's ``priors=`` gives one fix and one ``priors`` block (4 frames, 90° apart: the
    priors carry weight)."""
    import shutil

    ref, _ = doors["reduce"]
    p, s = ref["parameters"], ref["sigma"]
    pri = tmp_path / "calib" / "priors.toml"
    pri.parent.mkdir()
    pri.write_text(
        "[priors]\n"
        f"focal_px = {{ value = {p['focal_px'] + 2 * s['focal_px']!r}, "
        f"sigma = {s['focal_px']!r} }}\n"
        f"theta0_deg = {{ value = {p['theta_deg'] - 2 * s['theta_deg']!r}, "
        f"sigma = {s['theta_deg']!r} }}\n"
        f"xc = {{ value = {p['xc'] + 1.0!r}, sigma = 0.5 }}\n"
        f"yc = {{ value = {p['yc'] - 1.0!r}, sigma = 0.5 }}\n")
    cfg = tmp_path / "calib" / "instrument.toml"
    quick = "plots = false\nsidecars = false\n"          # the fix is what is compared
    cfg.write_text(f'[reduce]\n{quick}priors = "priors.toml"\nprior_scale = 2.0\n')
    plain = tmp_path / "plain.toml"
    plain.write_text(f"[reduce]\n{quick}")
    folder = tmp_path / "four"
    folder.mkdir()
    files = []
    for f in cycle["files"][::2]:
        files.append(str(folder / os.path.basename(f)))
        shutil.copy(f, files[-1])
    got = {}
    assert main(["reduce", *files, "--out", str(tmp_path / "r"), "--priors", str(pri),
                 "--prior-scale", "2", "--config", str(plain), "--no-progress", "-q"]) == 0
    with open(tmp_path / "r" / "fix.json") as fh:
        got["reduce"] = json.load(fh)
    assert main(["annotate", *files, "--out", str(tmp_path / "a"), "--cycle", "--priors",
                 str(pri), "--prior-scale", "2", "--config", str(plain), "--no-progress",
                 "-q"]) == 0
    with open(tmp_path / "a" / "fix.json") as fh:
        got["annotate"] = json.load(fh)
    assert main(["campaign", str(folder), "--out", str(tmp_path / "c"), "--config", str(cfg),
                 "--workers", "0", "--no-progress", "-q"]) == 0
    with open(tmp_path / "c" / "campaign.json") as fh:
        camp = json.load(fh)
    assert camp["n_ok"] == 1
    with open(os.path.join(camp["cycles"][0]["out_dir"], "fix.json")) as fh:
        got["campaign"] = json.load(fh)
    res = stage.solve_cycle(files, priors=str(pri), prior_scale=2.0, compare_tan=False)
    got["stage"] = res.document()
    base = got["reduce"]
    block = base["priors"]
    assert block["source"] == str(pri) and block["scale"] == 2.0 and block["n"] == 4
    assert {q["parameter"] for q in block["parameters"]} == {"focal_px", "theta0", "xc", "yc"}
    for q in block["parameters"]:
        assert q["sigma_fitted"] < q["sigma_prior"] and q["moved"] != 0
    assert block["chi2"] == pytest.approx(sum(q["moved_sigma"] ** 2
                                              for q in block["parameters"]))
    for name in ("annotate", "campaign", "stage"):
        doc = got[name]
        assert _arcsec_apart(_station(doc), _station(base)) <= FIX_BOUND, name
        for k in ("focal_px", "theta_deg", "xc", "yc"):
            assert doc["parameters"][k] == pytest.approx(base["parameters"][k], rel=1e-7,
                                                         abs=1e-6), (name, k)
        b = doc["priors"]
        assert os.path.samefile(b["source"], block["source"]) and b["scale"] == 2.0
        for q, r in zip(b["parameters"], block["parameters"]):
            assert q["parameter"] == r["parameter"]
            assert q["moved_sigma"] == pytest.approx(r["moved_sigma"], abs=1e-4), name
    # the report shows the block
    with open(tmp_path / "r" / "report.html", encoding="utf-8") as fh:
        html = fh.read()
    assert "priors from" in html and "moved/σ" in html
