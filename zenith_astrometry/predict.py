"""Identification by prediction: the zenith-camera case (site, time and nominal optics known).

With the station, the mid-exposure time and the nominal camera (focal length, pixel size,
θ₀, parity, sense, turntable angle), the catalogue stars' pixels are *predicted*
(:func:`zenith_astrometry.apparent.apparent_places` then
:meth:`zenith_astrometry.camera.CameraModel.project`), and the detections are matched to them
by nearest neighbour with a growing tolerance — no asterism search. Each tolerance is one
hypothesis: "the nominal prediction, good to σ = tolerance", scored by the same odds against
chance as the pattern-matching hypotheses (:func:`zenith_astrometry.identify.verify_match`:
the prediction is the identity map from frame pixels to the predicted-pixel plane, with
``prior_sigma`` = the tolerance until three pairs are fitted) and accepted by the same rule
(ln Λ − ln trials ≥ ln odds, trials = the tolerances tried, and at least
``identify.MIN_VERIFIED`` stars matched; a tolerance whose verified model's plate scale left
the searched range, ``scale_range`` about the nominal camera's, is not accepted, and an
accepted match whose refined model left it is refused, as in pattern matching:
:func:`zenith_astrometry.identify.scale_in_range`);
the accepted match is grown by the same refinement
(:func:`zenith_astrometry.identify.refine_match`). When no tolerance is accepted (a wrong
nominal θ₀ or parity, a wrong clock), :class:`~zenith_astrometry.exceptions.SolveError` is
raised and the caller falls back to pattern matching.

Pixels are 0-based, x the column.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from zenith_astrometry.exceptions import SolveError

log = logging.getLogger(__name__)

__all__ = ["TOLERANCES_PX", "match_predicted"]

#: the growing tolerances (px, 1σ of the nominal prediction) tried in turn
TOLERANCES_PX = (3.0, 10.0, 30.0, 80.0)


def match_predicted(det_xy, ref_xy, shape, *, det_sigma=None, det_flux=None, ref_mag=None,
                    transform=None, tolerances=TOLERANCES_PX, odds_to_accept=None,
                    max_order=4, scale_range=(1.0 / 1.03, 1.03), attempt=1):
    """Match detections to predicted catalogue pixels (see the module docstring).

    Parameters
    ----------
    det_xy : (N, 2) detections, brightest first (0-based px).
    ref_xy : (M, 2) predicted catalogue positions in the reference plane, brightest first.
    shape : (height, width) of the frame.
    det_sigma : per-axis centroid σ per detection (px).
    det_flux, ref_mag : the detections' fluxes and the predicted stars' magnitudes (the
        brightness term of the odds, as for pattern matching).
    transform : frame pixels → reference plane for the nominal prediction (default the
        identity: ``ref_xy`` are predicted frame pixels); e.g. a shift by minus the frame
        centre when ``ref_xy`` are centred.
    tolerances : the prediction σ (px) tried in turn.
    scale_range : (lo, hi) factors on the nominal plate scale searched (default ±3 %, the
        identification's ``scale_tolerance``): the verified and the refined model must keep
        their scale inside (widened by ``identify.SCALE_SLACK``).
    attempt : which extraction depth of the frame this is: ln ``attempt`` is added to the
        threshold (:func:`zenith_astrometry.identify.attempt_penalty`).

    Returns
    -------
    identify.MatchResult, with ``decision`` as :func:`identify.match_reference` gives it
    plus ``method`` = ``"prediction"`` and ``tolerance_px`` (the prediction σ accepted).

    Raises
    ------
    SolveError
        No tolerance reaches the odds; ``decision`` attached as in ``match_reference``.
    """
    from zenith_astrometry.identify import (
        MIN_VERIFIED,
        ODDS_TO_ACCEPT,
        _model_scale,
        attempt_penalty,
        refine_match,
        scale_in_range,
        verify_match,
    )
    from zenith_astrometry.matching import Transform

    det_xy = np.asarray(det_xy, float)
    ref_xy = np.asarray(ref_xy, float)
    if odds_to_accept is None:
        odds_to_accept = ODDS_TO_ACCEPT
    if transform is None:
        transform = Transform(1.0 + 0j, 0j, 1)
    if len(det_xy) < 3 or len(ref_xy) < 3:
        raise SolveError(f"prediction: {len(det_xy)} detections, {len(ref_xy)} predicted "
                         "stars: too few to match")
    trials = len(tolerances)
    threshold = math.log(odds_to_accept) + math.log(trials) + attempt_penalty(attempt)
    best = None
    n_off = 0
    for k, tol in enumerate(tolerances):  # noqa: B007  (k is read after the loop)
        v = verify_match(det_xy, ref_xy, shape, transform, det_sigma=det_sigma,
                         prior_sigma=float(tol), det_flux=det_flux, ref_mag=ref_mag)
        ok_scale = not v.n_matched or scale_in_range(v.mapping, scale_range)
        log.debug("prediction σ %.0f px: ln odds %.1f, %d matched%s", tol, v.log_odds,
                  v.n_matched, "" if ok_scale else ", scale off the searched range")
        if not ok_scale:
            n_off += 1
        # the best in-range tolerance is the one reported (an off-scale one only if all are)
        key = (ok_scale, v.log_odds)
        if best is None or key > best[2]:
            best = (tol, v, key)
        if ok_scale and v.log_odds >= threshold and v.n_matched >= MIN_VERIFIED:
            break
    else:
        k = None
    tol, v, _key = best
    decision = {
        "method": "prediction",
        "accepted": k is not None,
        "log_odds": float(v.log_odds),
        "threshold": float(threshold),
        "log_odds_to_accept": float(math.log(odds_to_accept)),
        "trials": int(trials),
        "n_hypotheses_scored": int((k + 1) if k is not None else trials),
        "second_log_odds": None,
        "n_verified": int(v.n_matched),
        "n_scored": int(v.n_scored),
        "q": float(v.q),
        "n_reference": int(v.n_reference),
        "votes": 0,
        "tolerance_px": float(tol),
        "n_planes": 1,
        "n_off_scale": int(n_off),
        "depth_attempt": int(attempt),
    }
    if k is None:
        why = ("; every tolerance's verified model left the searched scale range (a wrong "
               "nominal focal length or pixel size?)" if n_off == trials else
               f"; {n_off} tolerance(s) whose verified model left the searched scale range "
               "not counted" if n_off else "")
        err = SolveError(f"no identification by prediction: the best tolerance ({tol:g} px) "
                         f"has ln odds {v.log_odds:.1f} against chance, {threshold:.1f} "
                         f"needed{why}")
        err.decision = decision
        raise err
    res = refine_match(det_xy, ref_xy, shape, v.det_index, v.ref_index, det_sigma=det_sigma,
                       parity=transform.parity, max_order=max_order, q=max(v.q, 0.05),
                       transform=transform,
                       anchor=(0.5 * (shape[1] - 1), 0.5 * (shape[0] - 1)),
                       det_flux=det_flux, ref_mag=ref_mag)
    if not scale_in_range(res.mapping, scale_range):
        decision["accepted"] = False
        err = SolveError(f"no identification by prediction: the refined match has a plate "
                         f"scale {_model_scale(res.mapping):.3f} × the nominal one, outside "
                         f"the searched {scale_range[0]:.3f}–{scale_range[1]:.3f} (a wrong "
                         "nominal focal length or pixel size?)")
        err.decision = decision
        raise err
    res.votes = 0
    res.n_verify = v.n_scored
    res.verification = v
    res.decision = decision
    res.plane = 0
    return res
