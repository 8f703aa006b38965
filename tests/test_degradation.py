"""Identification on new frames made from a real one (issue 11, "unseen data decides"; the
CI-sized part of benchmarks/degradation.py, which also runs astrometry.net on every
variant): a mirrored copy (the other parity), a planet-like blob where no catalogue star
is, a hot column and added noise at 2× the frame's own noise. Every variant is identified,
no identified star inside the hull of astrometry.net's matched stars is off its reference
solution (mapped onto the variant) by more than max(3 px, 4 × its rms), the planet is never
paired, and the parity follows the mirror; also a 37° roll (resampled pixels), thin patchy
cloud with a sky gradient, and a satellite trail."""

import math
import os

import degrade
import numpy as np
import pytest
from conftest import SHARED_REAL

FRAME = os.path.join(SHARED_REAL, "openstartracker", "img3.png") if SHARED_REAL else ""


@pytest.fixture(scope="module")
def original():
    if not SHARED_REAL:
        pytest.skip("real frames (../shared/data/real) are not available on this machine")
    if not os.path.exists(FRAME[:-4] + ".wcs"):
        pytest.skip(f"{FRAME} and its astrometry.net solution are not there")
    from zenith_astrometry.exceptions import CatalogError

    try:
        from zenith_astrometry.catalog import cone

        cone(0.0, 0.0, 0.1)
    except (CatalogError, ImportError) as exc:
        pytest.skip(f"catalogue store not available: {exc}")
    fr, ref, rms, scale, hull = degrade.reference(FRAME)
    return fr, ref, rms, scale, hull, degrade.frame_facts(fr)


@pytest.mark.parametrize("name", ["mirror", "planet", "hot_column", "noise2", "rot37", "cloud",
                                  "trail"])
def test_variant_identified_and_right(original, name, tmp_path):
    from zenith_astrometry.exceptions import SolveError
    from zenith_astrometry.identify import wcs_summary

    fr, ref, rms, scale, hull, (psf_sigma, fmax, xy) = original
    arr, sat, extra = degrade.make_variant(name, fr.data, saturation=fr.saturation,
                                           psf_sigma=psf_sigma, star_flux_max=fmax,
                                           stars_xy=xy, seed=3)
    h, w = arr.shape
    fx, fy = degrade.from_variant(name, (w - 1) / 2, (h - 1) / 2, fr.shape)
    ra, dec = (float(v) for v in ref.all_pix2world(fx, fy, 0))
    path = tmp_path / "variant.fits"
    degrade.write_fits(arr, sat, path)
    res, _t = degrade.run_ours(str(path), ra, dec, scale * degrade.scale_factor(name))
    assert not isinstance(res, SolveError), str(res)
    bound = max(3.0, 4.0 * rms) / degrade.scale_factor(name)
    wrong, maxdev = degrade.check_ours(res, name, ref, fr.shape, hull, bound, extra,
                                       psf_sigma)
    assert wrong == 0, (wrong, maxdev, bound)
    assert res.n_matched >= 6
    # the parity of the solution is that of the reference, flipped by the mirror
    ref_parity = 1 if np.linalg.det(ref.pixel_scale_matrix) < 0 else -1
    want = -ref_parity if name == "mirror" else ref_parity
    assert wcs_summary(res.wcs)["parity"] == want
    assert math.isfinite(res.rms_px) and res.rms_px < bound


def _real_reference(*parts):
    """A real frame of ../shared/data/real/ with its astrometry.net solution
    (:func:`degrade.reference`), or the test skipped where the frame, its solution or the
    catalogue store is not there."""
    from zenith_astrometry.exceptions import CatalogError

    path = os.path.join(SHARED_REAL, *parts) if SHARED_REAL else ""
    if not path or not os.path.exists(path[:-4] + ".wcs"):
        pytest.skip(f"{'/'.join(parts)} and its astrometry.net solution are not there")
    try:
        from zenith_astrometry.catalog import cone

        cone(0.0, 0.0, 0.1)
    except (CatalogError, ImportError) as exc:
        pytest.skip(f"catalogue store not available: {exc}")
    return degrade.reference(path)


def _variant_of_real_frame(tmp_path, name, *parts):
    """Variant ``name`` of the real frame ``parts`` identified from the reference's sky
    position of its centre and its scale: (result, wrong pairs, max deviation, bound,
    hull of the reference's stars); refused is a failure."""
    from zenith_astrometry.exceptions import SolveError

    fr, ref, rms, scale, hull = _real_reference(*parts)
    psf_sigma, fmax, xy = degrade.frame_facts(fr)
    arr, sat, extra = degrade.make_variant(name, fr.data, saturation=fr.saturation,
                                           psf_sigma=psf_sigma, star_flux_max=fmax,
                                           stars_xy=xy)
    h, w = arr.shape
    fx, fy = degrade.from_variant(name, (w - 1) / 2, (h - 1) / 2, fr.shape)
    ra, dec = (float(v) for v in ref.all_pix2world(fx, fy, 0))
    out = tmp_path / f"{name}.fits"
    degrade.write_fits(arr, sat, out)
    res, _t = degrade.run_ours(str(out), ra, dec, scale)
    assert not isinstance(res, SolveError), str(res)
    bound = max(3.0, 4.0 * rms)
    wrong, maxdev = degrade.check_ours(res, name, ref, fr.shape, hull, bound, extra,
                                       psf_sigma)
    return res, wrong, maxdev, bound, hull


def test_dimmed_wide_lens_frame_identified_and_right(tmp_path):
    """The wide-lens frame feb16/3 (32-px blobs) dimmed × 0.4: ~3,900 detections, mostly
    noise, and verified pairs down to chance ones thousands of catalogue ranks deep. The
    refinement's brightness ordering keeps the match right: identified, no star inside the
    hull of astrometry.net's stars beyond its bound (one was, 15.0 px against 14.4, when the
    verified pairs were kept as they were)."""
    res, wrong, maxdev, bound, hull = _variant_of_real_frame(
        tmp_path, "dim", "openstartracker-more", "feb16", "3.png")
    assert wrong == 0, (wrong, maxdev, bound)
    assert res.n_matched >= 0.5 * len(hull)


def test_clipped_8bit_sky_under_thin_cloud_identified_and_right(tmp_path):
    """``openstartracker/img0.png`` (an 8-bit star tracker, its sky clipped at 0) under thin
    cloud: every aperture collects the clipped sky's pedestal, so 3–9-px noise clumps get
    the fluxes of the faint stars (astrometry.net's stars at flux ranks 0, 1, 12, 31) and the
    flux-ordered hypothesis sets saw noise first (refused, ln odds 1.0 against 23.2). In the
    order of significance (identify.significance_rank: the better of the flux and the peak
    rank) identified, no star inside the hull of astrometry.net's beyond its bound."""
    res, wrong, maxdev, bound, hull = _variant_of_real_frame(
        tmp_path, "thin_cloud", "openstartracker", "img0.png")
    assert wrong == 0, (wrong, maxdev, bound)
    assert res.n_matched >= 0.5 * len(hull)


def test_significance_rank_orders_by_the_better_of_flux_and_peak():
    """A noise clump with a pedestal flux (large flux, low peak) no longer outranks a faint
    star (a peak many times the clump's): each detection ranks by the better of its flux and
    peak ranks; without a peak column the flux order; saturated ties (equal peaks) by flux."""
    from astropy.table import Table

    from zenith_astrometry.identify import significance_rank

    # rows: bright star, clump, clump, clump, faint star (peak 2nd), saturated pair
    flux = np.array([5000.0, 1300.0, 1250.0, 1200.0, 1100.0, 9000.0, 8000.0])
    peak = np.array([300.0, 15.0, 12.0, 10.0, 60.0, 250.0, 250.0])
    r = significance_rank(Table({"flux": flux, "peak": peak}))
    assert sorted(r) == list(range(len(flux)))
    # the faint star (peak rank 3) ahead of every clump but the brightest-flux one
    assert r[4] < r[2] and r[4] < r[3]
    assert r[5] < r[6]  # saturated: equal peaks, by flux
    assert list(np.argsort(significance_rank(Table({"flux": flux})))) == \
        list(np.argsort(-flux, kind="stable"))


def test_sparse_corner_of_noisy_8bit_frame_identified_and_right(tmp_path):
    """The top-left quarter of science_cam img7 (0.1 s, 8-bit): 7 catalogue stars among
    28 detections, the rest clumps of the heavy-tailed 8-bit noise; astrometry.net solves
    it from 9 stars. Refused while the hypotheses came from every detection (46,687
    candidates from the noise peaks' triangles: ln Λ 26.2 against 32.2); the nested
    hypothesis sets decide it from the brightest 6 (2 candidates) and the deeper
    extraction's objects scored after the first depth's: identified, no star inside the
    hull of astrometry.net's stars beyond its bound."""
    res, wrong, maxdev, bound, _hull = _variant_of_real_frame(
        tmp_path, "corner", "openstartracker-more", "science_cam_may8_0.1sec_gain40", "img7.png")
    d = res.decision
    assert d["accepted"] and d["log_odds"] >= d["threshold"]
    assert wrong == 0, (wrong, maxdev, bound)
    assert res.n_matched >= 6


@pytest.mark.parametrize("name", ["exp25", "gain4", "thin_cloud", "distort", "planet_star",
                                  "hint_half", "scale8"])
def test_unseen_kind_identified_and_right(original, name, tmp_path):
    """The kinds of the judges' unseen frames, made from img3: a 4× shorter exposure (the
    noise re-drawn to the frame's own sky noise), a 4× higher gain (bright stars clipped at
    the frame's maximum), thin cloud over part of the frame, stronger barrel distortion (its
    known mapping carries the reference), a planet that is a copy of one of the frame's own
    stars, the centre hint half the field off (``--radius``), the scale hint 8 % off
    (``--scale-tolerance 0.1``): identified, no star off the reference beyond its bound, the
    planet unpaired."""
    from zenith_astrometry.exceptions import SolveError

    fr, ref, rms, scale, hull, (psf_sigma, fmax, xy) = original
    det0 = None
    if name == "planet_star":
        psf_sigma, fmax, xy, det0 = degrade.frame_facts(fr, with_detections=True)
    arr, sat, extra = degrade.make_variant(name, fr.data, saturation=fr.saturation,
                                           psf_sigma=psf_sigma, star_flux_max=fmax,
                                           stars_xy=xy, seed=3, det=det0)
    h, w = arr.shape
    fx, fy = degrade.from_variant(name, (w - 1) / 2, (h - 1) / 2, fr.shape)
    ra, dec = (float(v) for v in ref.all_pix2world(fx, fy, 0))
    hra, hdec, hscale, radius, tol = degrade.hint(name, ra, dec, scale, (h, w))
    if name in degrade.HINT_VARIANTS:  # the hint is off, the pixels are the original's
        assert (hra, hdec, hscale) != (ra, dec, scale)
        assert np.array_equal(arr, np.asarray(fr.data, float))
    path = tmp_path / "variant.fits"
    degrade.write_fits(arr, sat, path)
    res, _t = degrade.run_ours(str(path), hra, hdec, hscale, radius=radius,
                               scale_tolerance=tol)
    assert not isinstance(res, SolveError), str(res)
    bound = max(3.0, 4.0 * rms)
    wrong, maxdev = degrade.check_ours(res, name, ref, fr.shape, hull, bound, extra,
                                       psf_sigma)
    assert wrong == 0, (wrong, maxdev, bound)
    assert res.n_matched >= 6
    if name == "planet_star":  # the copy is as bright as the frame's median bright star
        px, py = extra["planet_xy"]
        near = np.hypot(np.asarray(res.stars["x"]) - px, np.asarray(res.stars["y"]) - py)
        assert near.min() < 3 * psf_sigma  # it was detected …
        assert np.all(np.asarray(res.stars["catalog_row"])[near < 3 * psf_sigma] < 0)  # … unpaired


def test_variant_mappings_and_noise_model():
    """The degradation helpers themselves: the distortion's mapping and its inverse agree,
    its corners move by k1·R; a shorter exposure keeps the frame's sky noise (the noise is
    re-drawn, not scaled) and scales the signal; a higher gain clips at the frame's
    maximum."""
    shape = (480, 640)
    rng = np.random.default_rng(1)
    x, y = rng.uniform(0, 639, 200), rng.uniform(0, 479, 200)
    vx, vy = degrade.to_variant("distort", x, y, shape)
    bx, by = degrade.from_variant("distort", vx, vy, shape)
    assert np.abs(bx - x).max() < 1e-9 and np.abs(by - y).max() < 1e-9
    k_px, _r_max = degrade.distortion_k(shape)
    ox, oy = degrade.from_variant("distort", 0.0, 0.0, shape)
    assert math.hypot(ox - 0.0, oy - 0.0) == pytest.approx(k_px, rel=1e-9)
    # a sky of Gaussian noise (σ = 4) and one star
    sky = 100.0 + rng.normal(0.0, 4.0, (256, 256))
    yy, xx = np.mgrid[0:256, 0:256]
    star = 2000.0 * np.exp(-0.5 * ((xx - 128) ** 2 + (yy - 128) ** 2) / 2.0**2)
    out = degrade.rescale_signal(sky + star, 0.25, rng)
    sig = degrade.frame_noise(out)
    # σ of the robust estimate over ~65,000 pixel pairs: ≈ 4 · 1.1/√65000 ≈ 0.02
    assert sig == pytest.approx(4.0, abs=0.1)
    peak = out[126:131, 126:131].max() - np.median(out)
    assert peak == pytest.approx(0.25 * 2000.0, abs=5 * 4.0)
    g = degrade.make_variant("gain4", sky + star, saturation=None, psf_sigma=2.0,
                             star_flux_max=1.0, stars_xy=np.zeros((0, 2)))[0]
    assert g.max() == pytest.approx((sky + star).max())
    assert (g == g.max()).sum() > 1  # the star clipped
