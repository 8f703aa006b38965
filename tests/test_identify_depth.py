"""The extraction-depth retry of a refused frame (issue 11; docs/frames.md, "Extraction
depth"): a frame refused at the first detection threshold is re-extracted once, deeper (the
depth from the frame's own noise: the noise peaks it may add are bounded by the detections
the first depth found), and decided again by the same odds with the threshold raised by
ln 2 (two depths tried), the hypotheses still those of the first depth's detections. The
retry is in ``identify.identify_frame(reextract=…)``, so the identify command and the chain
(reduce, annotate, campaign, watch, the stage API) share it; its false-alarm side is in
tests/test_false_alarms.py (image trials, pure noise included, go through it)."""

import json
import math

import numpy as np
import pytest
from astropy.io import fits

SHAPE = (384, 512)
SCALE = 30.0
#: seeds of the sparse synthetic field below that the first depth refuses
SPARSE_SEEDS = (4, 7)


def _sparse_field(seed):
    """A faint field: 5-6 stars above 5σ, more between 4σ and 5σ; (image, catalogue,
    centre, true WCS)."""
    from starfield import render
    from test_identify import sky_catalog, true_wcs

    rng = np.random.default_rng(seed)
    ra0, dec0 = float(rng.uniform(0, 360)), float(rng.uniform(-60, 60))
    cat = sky_catalog(ra0, dec0, 4.0, 3000, rng)
    w = true_wcs(ra0, dec0, SCALE, rng.uniform(0, 360), 1)
    w.wcs.crpix = [(SHAPE[1] - 1) / 2 + 1, (SHAPE[0] - 1) / 2 + 1]
    w.wcs.set()
    x, y = w.wcs_world2pix(cat["ra"], cat["dec"], 0)
    on = np.flatnonzero((x > 3) & (x < SHAPE[1] - 4) & (y > 3) & (y < SHAPE[0] - 4))
    img = render(SHAPE, x[on], y[on], 10 ** (-0.4 * (np.asarray(cat["mag"][on]) - 12.5)),
                 sigma=1.3, rng=rng)
    return img, cat, (ra0, dec0), w


def _all_right(stars, cat, w, tol=1.5):
    """Every identified detection lies within ``tol`` px of its catalogue star's true
    pixel; returns the number identified."""
    m = stars[np.asarray(stars["catalog_row"]) >= 0]
    rows = np.asarray(m["catalog_row"], int)
    tx, ty = w.wcs_world2pix(np.asarray(cat["ra"])[rows], np.asarray(cat["dec"])[rows], 0)
    d = np.hypot(np.asarray(m["x"], float) - tx, np.asarray(m["y"], float) - ty)
    assert np.all(d <= tol), d
    return len(m)


def test_noise_peak_bound_against_pure_noise():
    """The expected Euler characteristic of the filtered noise bounds the extraction's
    detections on white Gaussian noise (3 standard errors), and is not vacuous: the
    extraction finds at least a tenth of it."""
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.identify import expected_noise_peaks

    rng = np.random.default_rng(5)
    shape = (512, 768)
    counts = {3.0: 0, 3.5: 0}
    n_frames = 3
    for _ in range(n_frames):
        img = 100.0 + rng.normal(0.0, 5.0, shape)
        for u in counts:
            counts[u] += len(extract(img, threshold=u, fwhm=3.0))
    for u, k in counts.items():
        bound = n_frames * expected_noise_peaks(u, shape, 3.0)
        assert k <= bound + 3.0 * math.sqrt(bound), (u, k, bound)
        assert k >= 0.1 * bound - 3.0 * math.sqrt(0.1 * bound), (u, k, bound)


def test_retry_threshold_from_the_frame_noise():
    from zenith_astrometry.identify import RETRY_FLOOR_SIGMA, expected_noise_peaks, retry_threshold

    meta = {"threshold": 5.0, "fwhm_filter": 3.0}
    big, small = (1040, 1392), (192, 256)
    u10 = retry_threshold(meta, big, 10)
    u60 = retry_threshold(meta, big, 60)
    # the noise bound at the retry's depth equals the first depth's detections
    assert expected_noise_peaks(u10, big, 3.0) == pytest.approx(10, rel=0.01)
    assert RETRY_FLOOR_SIGMA <= u60 < u10 < 5.0          # more found → deeper
    assert retry_threshold(meta, small, 10) < u10        # a smaller frame has less noise
    # a first depth already at the noise, or no extraction facts (a source list): no retry
    assert retry_threshold({"threshold": 3.2, "fwhm_filter": 3.0}, big, 1) is None
    assert retry_threshold({}, big, 10) is None
    assert retry_threshold({"threshold": 5.0, "fwhm_filter": 3.0}, small, 10**6) == \
        RETRY_FLOOR_SIGMA


@pytest.mark.parametrize("seed", SPARSE_SEEDS)
def test_refused_sparse_frame_identified_at_the_deeper_depth(seed):
    from zenith_astrometry.exceptions import SolveError
    from zenith_astrometry.extraction import extract
    from zenith_astrometry.identify import ODDS_TO_ACCEPT, identify_frame

    img, cat, radec, w = _sparse_field(seed)
    det = extract(img)
    with pytest.raises(SolveError):   # one depth: refused
        identify_frame(det, SHAPE, radec=radec, scale_arcsec=SCALE, catalog=cat)
    res = identify_frame(det, SHAPE, radec=radec, scale_arcsec=SCALE, catalog=cat,
                         reextract=lambda t: extract(img, threshold=t))
    d = res.decision
    assert d["accepted"] and d["depth_attempt"] == 2
    assert d["extraction_threshold"] < 5.0
    # the threshold carries the hypothesis sets and the second depth:
    # ln 1e9 + ln trials + ln K + ln 2
    assert d["threshold"] == pytest.approx(math.log(ODDS_TO_ACCEPT) + math.log(d["trials"])
                                           + math.log(d["n_stages"]) + math.log(2.0))
    assert d["log_odds"] >= d["threshold"]
    assert res.n_detected > len(det)
    assert _all_right(res.stars, cat, w) >= 6
    assert any("sigma" in n and "more detection" in n for n in res.notes)


def test_depth_retry_through_the_identify_command(tmp_path, capsys, monkeypatch):
    import zenith_astrometry.identify as ident
    from zenith_astrometry.cli import main

    img, cat, (ra0, dec0), _w = _sparse_field(SPARSE_SEEDS[0])
    frame = tmp_path / "f.fits"
    fits.PrimaryHDU(img.astype(np.float32)).writeto(frame)
    monkeypatch.setattr(ident, "_catalog_cone", lambda *a, **k: cat)
    rc = main(["identify", str(frame), "--radec", f"{ra0},{dec0}", "--scale", str(SCALE),
               "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["decision"]["depth_attempt"] == 2
    assert doc["decision"]["extraction_threshold"] < 5.0
    assert doc["n_matched"] >= 6
    # the threshold option is the first depth: at 3.9σ no retry is deeper than needed
    rc = main(["identify", str(frame), "--radec", f"{ra0},{dec0}", "--scale", str(SCALE),
               "--threshold", "3.9", "--json"])
    assert rc == 0
    assert json.loads(capsys.readouterr().out)["decision"]["depth_attempt"] == 1


def _header():
    h = fits.Header()
    h["DATE-OBS"] = "2024-03-01T22:10:00"
    h["EXPTIME"] = 1.0
    h["OBSGEO-B"] = 52.4
    h["OBSGEO-L"] = 9.7
    h["OBSGEO-H"] = 100.0
    return h


def test_depth_retry_through_the_chain(tmp_path, monkeypatch):
    """reduce_frame on a FITS path (the pixels are dropped after the first extraction and
    re-read for the retry) and the stage API on an in-memory array."""
    import zenith_astrometry.catalog as catmod
    from zenith_astrometry import chain, stage

    seed = SPARSE_SEEDS[1]
    img, cat, radec, w = _sparse_field(seed)
    path = tmp_path / "f.fits"
    fits.PrimaryHDU(img.astype(np.float32), header=_header()).writeto(path)
    opts = chain.ChainOptions(catalog=cat, radec=radec, scale_arcsec=SCALE)
    fs = chain.reduce_frame(str(path), opts)
    dec = fs.report["identification"]["decision"]
    assert dec["accepted"] and dec["depth_attempt"] == 2
    assert fs.report["n_detected"] == len(fs.detections) > 6
    assert _all_right(fs.identified, cat, w) >= 6
    # the stage API on the array (the pixels kept)
    monkeypatch.setattr(catmod, "cone", lambda *a, **k: cat)
    fs2 = stage.prepare_frame(img.astype(np.float32), header=_header(), radec=radec,
                              scale_arcsec=SCALE)
    dec2 = fs2.report["identification"]["decision"]
    assert dec2["depth_attempt"] == 2
    assert dec2["log_odds"] == pytest.approx(dec["log_odds"], abs=1e-6)


def test_first_depth_of_hot_pixels_only_is_refused_cleanly():
    """A frame whose first-depth detections are all single-pixel events (hot pixels,
    cosmic rays: never used for hypotheses) and whose deeper depth adds only fainter
    objects: refused with a SolveError that says why (was a ZeroDivisionError in the
    hypothesis sets: no first-depth detection to make triangles from)."""
    from astropy.table import Table

    from zenith_astrometry.exceptions import SolveError
    from zenith_astrometry.extraction import FLAGS
    from zenith_astrometry.identify import identify_frame

    rng = np.random.default_rng(3)
    _img, cat, radec, _w = _sparse_field(4)

    def table(n, flux, flags, threshold):
        t = Table({"x": rng.uniform(10, SHAPE[1] - 10, n), "y": rng.uniform(10, SHAPE[0] - 10, n),
                   "sigma_x": np.full(n, 0.1), "sigma_y": np.full(n, 0.1),
                   "flux": np.full(n, flux), "snr": np.full(n, 20.0), "fwhm": np.full(n, 3.0),
                   "flags": np.full(n, flags, dtype=np.int32)})
        t.meta.update(threshold=threshold, fwhm_filter=3.0, sharp={"n_sharp": n},
                      background_rms=5.0, noise_correlation=1.0)
        return t

    first = table(8, 5000.0, FLAGS["sharp"], 5.0)
    with pytest.raises(SolveError, match="triangles"):
        identify_frame(first, SHAPE, radec=radec, scale_arcsec=SCALE, catalog=cat,
                       reextract=lambda t: table(12, 500.0, 0, t))
