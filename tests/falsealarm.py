"""False-alarm trials of the identification decision (issue 11), shared by
tests/test_false_alarms.py (CI-sized) and benchmarks/bench_false_alarms.py (≥ 10,000).

Every trial is a case where the right answer is "not identified": whatever the pipeline
accepts is a false alarm.

* ``verify_trial``: the decision statistic alone (:func:`identify.verify_match`, with the
  brightness term) on a hypothesis whose 3 stars agree exactly (a coincident triangle)
  while every other detection and reference star is independent and uniform, fluxes and
  magnitudes unrelated: chance exactly, so P(ln Λ ≥ t) ≤ e^(−t) must hold (Ville).
* ``source_list_trial``: the whole pipeline (:func:`identify.identify_frame`) on a
  synthetic detection list (true stars + spurious ones) against a wrong field, at a wrong
  plate scale (outside the searched ±3 %), or against the catalogue "shuffled" (each star
  turned about the field centre by its own random angle: the same radial distribution and
  magnitudes, no pattern).
* ``image_trial``: extraction + identification on small frames: pure noise (with hot
  pixels and cosmic-ray streaks), or a star field against a wrong field.
"""

from __future__ import annotations

import math

import numpy as np
from astropy.table import Table

from zenith_astrometry.exceptions import SolveError
from zenith_astrometry.identify import identify_frame, inverse_gnomonic, verify_match
from zenith_astrometry.matching import Transform

KINDS = ("wrong_field", "wrong_scale", "shuffled")


def verify_trial(rng, shape=(768, 1024)):
    """ln Λ of one chance hypothesis (a coincident triangle) — exact H0."""
    h, w = shape
    n_det = int(rng.integers(8, 80))
    n_ref = int(rng.integers(10, 150))
    det = np.column_stack([rng.uniform(0, w - 1, n_det), rng.uniform(0, h - 1, n_det)])
    a = complex(np.exp(1j * rng.uniform(0, 2 * math.pi)) * rng.uniform(0.97, 1.03))
    b = complex(rng.normal(0, 100), rng.normal(0, 100))
    parity = int(rng.choice([1, -1]))
    T = Transform(a, b, parity)
    # reference stars uniform over (and around) the footprint, unrelated to the detections
    foot = T.apply(np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float))
    lo, hi = foot.min(0) - 100, foot.max(0) + 100
    ref = rng.uniform(lo, hi, (n_ref, 2))
    # three of them agree exactly with three detections (the hypothesis)
    hd = rng.choice(n_det, 3, replace=False)
    hr = rng.choice(n_ref, 3, replace=False)
    ref[hr] = T.apply(det[hd]) + rng.normal(0, 0.2, (3, 2))
    sig = rng.uniform(0.05, 1.0, n_det)
    # fluxes in flux order and catalogue magnitudes in magnitude order (a count law),
    # unrelated to each other but for the hypothesis's three
    flux = np.sort(10 ** rng.uniform(2, 5, n_det))[::-1]
    mag = np.sort(10.5 - np.log10(rng.uniform(0, 1, n_ref) ** -1) / 0.45 * 0.9)
    v = verify_match(det, ref, shape, T, det_sigma=sig, hyp_det=hd, hyp_ref=hr,
                     det_flux=flux, ref_mag=mag)
    return v.log_odds


def _sky_catalog(ra0, dec0, radius, n, rng):
    from test_identify import sky_catalog

    return sky_catalog(ra0, dec0, radius, n, rng)


def _shuffle(cat, ra0, dec0, rng):
    """Each star turned about (ra0, dec0) by its own random angle (position angle only)."""
    from zenith_astrometry.identify import gnomonic

    xi, eta = gnomonic(np.asarray(cat["ra"]), np.asarray(cat["dec"]), ra0, dec0)
    ang = rng.uniform(0, 2 * math.pi, len(cat))
    c, s = np.cos(ang), np.sin(ang)
    ra, dec = inverse_gnomonic(c * xi - s * eta, s * xi + c * eta, ra0, dec0)
    out = cat.copy()
    out["ra"], out["dec"] = ra, dec
    return out


def _det_table(x, y, flux, noise, rng, shape, n_sp):
    h, w = shape
    n = len(x) + n_sp
    return Table({
        "x": np.concatenate([x + rng.normal(0, noise, len(x)), rng.uniform(0, w - 1, n_sp)]),
        "y": np.concatenate([y + rng.normal(0, noise, len(y)), rng.uniform(0, h - 1, n_sp)]),
        "flux": np.concatenate([flux, rng.choice(flux, n_sp) if len(flux) else
                                np.ones(n_sp)]),
        "sigma_x": np.full(n, noise), "sigma_y": np.full(n, noise),
    })


def _field_image(cat, ra0, dec0, scale, shape, rng, n_real):
    """Pixel positions and fluxes of the n_real brightest stars of a field (random
    rotation and parity) centred at (ra0, dec0)."""
    from test_identify import true_wcs

    h, w = shape
    wcs = true_wcs(ra0, dec0, scale, rng.uniform(0, 360), int(rng.choice([1, -1])))
    wcs.wcs.crpix = [(w - 1) / 2 + 1, (h - 1) / 2 + 1]
    wcs.wcs.set()
    x, y = wcs.wcs_world2pix(cat["ra"], cat["dec"], 0)
    on = np.flatnonzero((x > 2) & (x < w - 3) & (y > 2) & (y < h - 3))[:n_real]
    return x[on], y[on], 10 ** (-0.4 * (np.asarray(cat["mag"][on]) - 12.0))


def _run(det, shape, radec, scale, cat, reextract=None):
    """(accepted, ln odds − threshold or None when refused before scoring); with
    ``reextract`` (images) the extraction-depth retry of a refused frame."""
    try:
        res = identify_frame(det, shape, radec=radec, scale_arcsec=scale, catalog=cat,
                             reextract=reextract)
    except SolveError as exc:
        d = getattr(exc, "decision", None)
        return False, None if d is None else d["log_odds"] - d["threshold"]
    return True, res.decision["log_odds"] - res.decision["threshold"]


def source_list_trials(kind, rng, n_trials, shape=(768, 1024), scale=20.0,
                       max_real=40):
    """A group of full-pipeline trials against one catalogue and start; returns a list of
    (accepted, margin = ln odds − threshold, or None when refused before scoring).

    ``wrong_field``: detection lists of other fields (the synthetic sky is uniform, so
    uniform positions with the catalogue's flux law) against this field. ``wrong_scale``:
    this field at a random rotation, searched at a scale 10–40 % off (outside ±3 %).
    ``shuffled``: this field against its catalogue with every star turned about the centre
    by its own random angle.
    """
    h, w = shape
    ra0, dec0 = float(rng.uniform(0, 360)), float(rng.uniform(-70, 70))
    cat = _sky_catalog(ra0, dec0, 6.0, 2222, rng)
    if kind == "wrong_scale":
        f = float(rng.choice([rng.uniform(0.6, 0.9), rng.uniform(1.12, 1.4)]))
        hint_scale, ref_cat = scale * f, cat
    elif kind == "shuffled":
        hint_scale, ref_cat = scale, _shuffle(cat, ra0, dec0, rng)
    elif kind == "wrong_field":
        hint_scale, ref_cat = scale, cat
        mags = np.asarray(cat["mag"])
    else:
        raise ValueError(kind)
    out = []
    for _ in range(n_trials):
        n_real = int(rng.integers(5, max_real + 1))
        spurious = float(rng.uniform(0.0, 0.5))
        n_sp = round(n_real * spurious / (1 - spurious))
        if kind == "wrong_field":
            x = rng.uniform(2, w - 3, n_real)
            y = rng.uniform(2, h - 3, n_real)
            flux = 10 ** (-0.4 * (np.sort(rng.choice(mags, n_real)) - 12.0))
        else:
            x, y, flux = _field_image(cat, ra0, dec0, scale, shape, rng, n_real)
        det = _det_table(x, y, flux, 0.2, rng, shape, n_sp)
        out.append(_run(det, shape, (ra0, dec0), hint_scale, ref_cat))
    return out


def wrong_field(rng):
    """A random field (ra, dec, catalogue) to search against."""
    ra1, dec1 = float(rng.uniform(0, 360)), float(rng.uniform(-70, 70))
    return ra1, dec1, _sky_catalog(ra1, dec1, 6.0, 2222, rng)


def image_trial(kind, rng, shape=(192, 256), scale=80.0, field=None):
    """One extraction + identification trial on a small frame; returns (accepted, margin).

    ``noise``: sky + read noise, hot pixels and a few cosmic-ray streaks, against a random
    field. ``stars_wrong_field``: the 25 brightest stars of a field rendered, against
    another field. ``field`` = (ra, dec, catalogue) searched (default: a new random one).
    """
    from starfield import render

    from zenith_astrometry.extraction import extract

    h, w = shape
    if kind == "noise":
        img = render(shape, [], [], [], sky=100.0, read_noise=5.0, rng=rng)
        hot = rng.integers(0, h * w, int(rng.integers(5, 40)))
        img.flat[hot] += rng.uniform(200, 5000, len(hot))
        for _ in range(int(rng.integers(0, 4))):   # cosmic-ray streaks
            x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
            ang = rng.uniform(0, math.pi)
            for t in range(int(rng.integers(3, 15))):
                xi, yi = int(x0 + t * math.cos(ang)), int(y0 + t * math.sin(ang))
                if 0 <= xi < w and 0 <= yi < h:
                    img[yi, xi] += 800.0
    elif kind == "stars_wrong_field":
        from test_identify import true_wcs

        ra0, dec0 = rng.uniform(0, 360), rng.uniform(-70, 70)
        cat0 = _sky_catalog(ra0, dec0, 6.0, 2222, rng)
        wcs = true_wcs(ra0, dec0, scale, rng.uniform(0, 360), 1)
        wcs.wcs.crpix = [(w - 1) / 2 + 1, (h - 1) / 2 + 1]
        wcs.wcs.set()
        x, y = wcs.wcs_world2pix(cat0["ra"], cat0["dec"], 0)
        on = np.flatnonzero((x > 3) & (x < w - 4) & (y > 3) & (y < h - 4))[:25]
        img = render(shape, x[on], y[on], 10 ** (-0.4 * (np.asarray(cat0["mag"][on]) - 17)),
                     sigma=1.2, rng=rng)
    else:
        raise ValueError(kind)
    ra1, dec1, cat = field if field is not None else wrong_field(rng)
    det = extract(img)
    # as the identify command: a refused frame (also one with too few detections) is
    # re-extracted once, deeper, and decided again with the threshold raised by ln 2
    return _run(det, shape, (ra1, dec1), scale, cat,
                reextract=lambda t: extract(img, threshold=t))
