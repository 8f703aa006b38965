"""Identification on every real frame (issue 11, must show): from ``--radec`` at the
reference centre and ``--scale`` only, each frame is identified; every star we identify
inside the convex hull of astrometry.net's matched stars lies within max(3 px, 4 × the
reference's rms) of the reference WCS at our catalogue star; we match at least half as many
stars as the reference; the TAN-SIP fit of our stars is within max(the reference's rms,
0.7 px), both rms on equal terms (each made unbiased for its fit's parameters,
tests/realcheck.py); on the tetra3 frames the centre is within 5″ and the roll within 0.05° of
cedar-solve's, and no residual exceeds 1 px. The frames are found by globbing the folder
(tests/realcheck.py), so frames added later are checked too."""

import pytest
import realcheck
from conftest import SHARED_REAL


def _store_or_skip():
    from zenith_astrometry.exceptions import CatalogError

    try:
        from zenith_astrometry.catalog import cone

        cone(0.0, 0.0, 0.1)
    except (CatalogError, ImportError) as exc:
        pytest.skip(f"catalogue store not available: {exc}")


def _rel(p):
    return p[len(SHARED_REAL) + 1:] if SHARED_REAL else p


ANET = realcheck.astrometry_net_frames(SHARED_REAL) if SHARED_REAL else []
#: frames where sep's windowed centroids do not meet the must-show (strict: a pass turns
#: into a failure, so the list cannot go stale); test_real_frame_with_psf_fit_centroids
#: tries photutils' PSF-fit centroids there. Empty: feb16/2.png (wide lens, 32-px blobs)
#: was listed while our in-sample rms (82 stars, 8 parameters: 2.639 px) was compared with
#: astrometry.net's in-sample rms of a 12-parameter fit to its 20 stars (2.422 px, 16 %
#: below its stars' scatter by the parameters alone); on equal terms (each divided by
#: √(1 − p/2n), tests/realcheck.py) 2.706 against 2.895 px, and held out (leave-one-out)
#: 2.77 against 3.00–3.53 px (docs/frames.md)
KNOWN_FAILING: dict = {}
TETRA3 = realcheck.tetra3_frames(SHARED_REAL) if SHARED_REAL else []


def test_the_real_frames_are_there(real_data):
    """The glob finds the frames of the real-data folder (a sample: 10 + 4 today)."""
    assert len(realcheck.astrometry_net_frames(real_data)) >= 1
    assert len(realcheck.tetra3_frames(real_data)) >= 1


@pytest.mark.parametrize("path", [
    pytest.param(p, marks=pytest.mark.xfail(reason=KNOWN_FAILING[_rel(p)], strict=True))
    if _rel(p) in KNOWN_FAILING else p for p in ANET], ids=[_rel(p) for p in ANET])
def test_real_frame_against_astrometry_net(path, real_data):
    _store_or_skip()
    row = realcheck.check_astrometry_net(path)
    assert realcheck.failures(row) == [], row
    # the decision is reported and consistent
    assert row["log_odds"] >= row["threshold"]
    assert row["second_log_odds"] is None or row["second_log_odds"] < row["threshold"]


@pytest.mark.parametrize("item", TETRA3, ids=[_rel(p) for p, _r in TETRA3])
def test_real_frame_against_cedar_solve(item, real_data):
    _store_or_skip()
    path, ref = item
    row = realcheck.check_tetra3(path, ref)
    assert realcheck.failures(row) == [], row
    assert row["parity"] == -1
    assert row["log_odds"] >= row["threshold"]


#: frames where photutils' PSF-fit centroids do not meet the must-show either (strict)
KNOWN_FAILING_PSF: dict = {}
#: the frames the photutils engine is checked on as well: the wide lens (32-px blobs on a
#: sky clipped to 0), where its FWHM pilot once cost 24 s and its shapes were wrong
PSF_FRAMES = ("openstartracker-more/feb16/2.png",)


@pytest.mark.parametrize("path", [
    pytest.param(p, marks=pytest.mark.xfail(reason=KNOWN_FAILING_PSF[_rel(p)], strict=True))
    if _rel(p) in KNOWN_FAILING_PSF else p for p in ANET
    if _rel(p) in KNOWN_FAILING or _rel(p) in PSF_FRAMES],
    ids=[_rel(p) for p in ANET if _rel(p) in KNOWN_FAILING or _rel(p) in PSF_FRAMES])
def test_real_frame_with_psf_fit_centroids(path, real_data):
    """The photutils engine (PSF-fit centroids) on the wide lens, and wherever sep's
    windowed centroids fall short: the same identification, other centroids."""
    _store_or_skip()
    row = realcheck.check_astrometry_net(path, method="photutils")
    assert realcheck.failures(row) == [], row
