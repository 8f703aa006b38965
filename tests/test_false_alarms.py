"""False alarms of the identification decision (issue 11): nothing that is not the field
is ever accepted. CI-sized; benchmarks/bench_false_alarms.py runs ≥ 10,000 trials.

The decision accepts iff ln Λ − ln(trials) ≥ ln 1e9 (docs/frames.md, "The decision"), so
the stated false-accept rate is ≤ 1e-9 per frame: in a few thousand trials none may be
accepted: 2,250 full-pipeline source lists (2,070 of them cheap: sparse lists on a small
frame, the full decision each) and 100 images. The statistic itself is checked where its
bound can be seen: on an exact chance hypothesis P(ln Λ ≥ t) ≤ e^(−t) (Ville's
inequality), tested at t = 1, 2, 3 with 3 standard errors of margin."""

import math

import falsealarm
import numpy as np
import pytest


def test_the_odds_statistic_is_bounded_under_chance():
    """2000 chance hypotheses (a coincident triangle, everything else unrelated):
    P(ln Λ ≥ t) ≤ e^(−t)."""
    rng = np.random.default_rng(20261215)
    n = 2000
    L = np.array([falsealarm.verify_trial(rng) for _ in range(n)])
    assert np.all(np.isfinite(L)) and np.all(L >= 0.0)  # the empty prefix scores 0
    for t in (1.0, 2.0, 3.0):
        p = math.exp(-t)
        frac = float(np.mean(L >= t))
        assert frac <= p + 3.0 * math.sqrt(p * (1 - p) / n), (t, frac)
    assert L.max() < math.log(1e9)


@pytest.mark.parametrize("kind", falsealarm.KINDS)
def test_no_false_identification_on_source_lists(kind):
    """Wrong field, wrong plate scale (10–40 % off), shuffled catalogue: 2 fields × 30
    detection lists of 5–20 stars (+ up to as many spurious) each, none accepted."""
    rng = np.random.default_rng({"wrong_field": 1, "wrong_scale": 2, "shuffled": 3}[kind])
    out = []
    for _ in range(2):
        out += falsealarm.source_list_trials(kind, rng, 30, max_real=20)
    assert sum(a for a, _m in out) == 0
    margins = [m for _a, m in out if m is not None]
    # the best chance hypothesis stays far below the threshold (nats)
    assert not margins or max(margins) < 0.0


#: the cheap source-list trials: sparse lists on a small frame (where a chance match is
#: likeliest: few stars to verify), groups of 30 per catalogue
SMALL_GROUPS = 23


@pytest.mark.parametrize("kind", falsealarm.KINDS)
def test_no_false_identification_on_many_sparse_source_lists(kind):
    """The cheap trials (3 kinds × 23 groups × 30 = 2,070): lists of 5–10 stars (+ up to
    as many spurious) on a 512 × 384 frame at 40″/px, each through the full decision
    (``identify_frame``: triangle hypotheses, odds, trials factor, scale-range check,
    refinement of an accepted one), none accepted."""
    rng = np.random.default_rng({"wrong_field": 21, "wrong_scale": 22, "shuffled": 23}[kind])
    out = []
    for _ in range(SMALL_GROUPS):
        out += falsealarm.source_list_trials(kind, rng, 30, shape=(384, 512), scale=40.0,
                                             max_real=10)
    assert len(out) == 30 * SMALL_GROUPS
    assert sum(a for a, _m in out) == 0
    margins = [m for _a, m in out if m is not None]
    # most trials reach the decision (a few have too few triangles to hypothesise)
    assert len(margins) >= 0.8 * len(out)
    assert max(margins) < 0.0


@pytest.mark.parametrize("kind", ["noise", "stars_wrong_field"])
def test_no_false_identification_on_images(kind):
    """50 small frames each: pure noise with hot pixels and cosmic-ray streaks, or a star
    field against another field: none accepted."""
    rng = np.random.default_rng({"noise": 11, "stars_wrong_field": 12}[kind])
    out = []
    for _ in range(5):
        field = falsealarm.wrong_field(rng)
        out += [falsealarm.image_trial(kind, rng, field=field) for _ in range(10)]
    assert sum(a for a, _m in out) == 0


def test_wrong_scale_accepts_of_the_benchmark_are_refused(monkeypatch):
    """The two false accepts of the 10,000-trial benchmark (seed 3, scale hint 13 % and
    11 % off: the verification's refits freed the scale and drifted to a distorted, partly
    wrong solution): replayed from the same random sequence, both are refused now (a
    verified or refined model whose scale leaves the searched range is not accepted)."""
    import falsealarm

    from zenith_astrometry.exceptions import SolveError
    from zenith_astrometry.identify import identify_frame

    want = {(3, 20), (20, 15)}   # (group, trial) of the wrong-scale kind, 1-based trial
    state = {"kind": None, "g": 0, "t": 0}
    got = []

    def capture(det, shape, radec, scale, cat):
        state["t"] += 1
        if state["kind"] == "wrong_scale" and (state["g"], state["t"]) in want:
            got.append((det, shape, radec, scale, cat))
        return False, None

    monkeypatch.setattr(falsealarm, "_run", capture)
    rng = np.random.default_rng(3)
    for kind in ("wrong_field", "wrong_scale"):
        state["kind"] = kind
        for g in range(25 if kind == "wrong_field" else 21):
            state["g"], state["t"] = g, 0
            falsealarm.source_list_trials(kind, rng, 30)
    assert len(got) == 2
    for det, shape, radec, scale, cat in got:
        with pytest.raises(SolveError):
            identify_frame(det, shape, radec=radec, scale_arcsec=scale, catalog=cat)
