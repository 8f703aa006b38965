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


def test_dimmed_wide_lens_frame_identified_and_right(tmp_path):
    """The wide-lens frame feb16/3 (32-px blobs) dimmed × 0.4: ~3,900 detections, mostly
    noise, and verified pairs down to chance ones thousands of catalogue ranks deep. The
    refinement's brightness ordering keeps the match right: identified, no star inside the
    hull of astrometry.net's stars beyond its bound (one was, 15.0 px against 14.4, when the
    verified pairs were kept as they were)."""
    from zenith_astrometry.exceptions import SolveError

    fr, ref, rms, scale, hull = _real_reference("openstartracker-more", "feb16", "3.png")
    psf_sigma, fmax, xy = degrade.frame_facts(fr)
    arr, sat, extra = degrade.make_variant("dim", fr.data, saturation=fr.saturation,
                                           psf_sigma=psf_sigma, star_flux_max=fmax,
                                           stars_xy=xy)
    h, w = arr.shape
    ra, dec = (float(v) for v in ref.all_pix2world((w - 1) / 2, (h - 1) / 2, 0))
    out = tmp_path / "dim.fits"
    degrade.write_fits(arr, sat, out)
    res, _t = degrade.run_ours(str(out), ra, dec, scale)
    assert not isinstance(res, SolveError), str(res)
    bound = max(3.0, 4.0 * rms)
    wrong, maxdev = degrade.check_ours(res, "dim", ref, fr.shape, hull, bound, extra,
                                       psf_sigma)
    assert wrong == 0, (wrong, maxdev, bound)
    assert res.n_matched >= 0.5 * len(hull)


def test_sparse_corner_of_noisy_8bit_frame_identified_and_right(tmp_path):
    """The top-left quarter of science_cam img7 (0.1 s, 8-bit): 7 catalogue stars among
    28 detections, the rest clumps of the heavy-tailed 8-bit noise; astrometry.net solves
    it from 9 stars. Refused while the hypotheses came from every detection (46,687
    candidates from the noise peaks' triangles: ln Λ 26.2 against 32.2); the nested
    hypothesis sets decide it from the brightest 6 (2 candidates) and the deeper
    extraction's objects scored after the first depth's: identified, no star inside the
    hull of astrometry.net's stars beyond its bound."""
    from zenith_astrometry.exceptions import SolveError

    fr, ref, rms, scale, hull = _real_reference("openstartracker-more",
                                                "science_cam_may8_0.1sec_gain40", "img7.png")
    psf_sigma, fmax, xy = degrade.frame_facts(fr)
    arr, sat, extra = degrade.make_variant("corner", fr.data, saturation=fr.saturation,
                                           psf_sigma=psf_sigma, star_flux_max=fmax,
                                           stars_xy=xy)
    h, w = arr.shape
    fx, fy = degrade.from_variant("corner", (w - 1) / 2, (h - 1) / 2, fr.shape)
    ra, dec = (float(v) for v in ref.all_pix2world(fx, fy, 0))
    out = tmp_path / "corner.fits"
    degrade.write_fits(arr, sat, out)
    res, _t = degrade.run_ours(str(out), ra, dec, scale)
    assert not isinstance(res, SolveError), str(res)
    d = res.decision
    assert d["accepted"] and d["log_odds"] >= d["threshold"]
    bound = max(3.0, 4.0 * rms)
    wrong, maxdev = degrade.check_ours(res, "corner", ref, fr.shape, hull, bound, extra,
                                       psf_sigma)
    assert wrong == 0, (wrong, maxdev, bound)
    assert res.n_matched >= 6
