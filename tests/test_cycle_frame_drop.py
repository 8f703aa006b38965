"""A frame whose stars the cycle fit rejects as outliers is left out of the cycle (skipped and
named), not the end of the cycle: the others give the fix they give without it."""

import dataclasses

import numpy as np
import pytest
from helpers import need_catalogue

from zenith_astrometry import chain, simulate


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    need_catalogue()
    folder = tmp_path_factory.mktemp("drop")
    sc = simulate.scenario("paper", size=256, positions=8, mag_limit=10.0)
    cyc = simulate.simulate_cycle(sc, str(folder), seed=4, workers=1, progress=False)
    opts = chain.ChainOptions(workers=1, sidecars=False, tan=False, screen=False)
    good, skipped = chain.reduce_frames(cyc.files, opts)
    assert not skipped and len(good) == 8
    return good, opts


def _scrambled(fs, seed):
    t = fs.stars.copy()
    ang = np.random.default_rng(seed).uniform(0, 2 * np.pi, len(t) - 3)
    t["x"][3:] = np.asarray(t["x"][3:]) + 40 * np.cos(ang)
    t["y"][3:] = np.asarray(t["y"][3:]) + 40 * np.sin(ang)
    return dataclasses.replace(fs, stars=t)


def test_a_frame_emptied_by_rejection_is_left_out(frames):
    good, opts = frames
    bad = good[2]
    n = len(bad.stars)
    assert n >= 8
    # all but three stars 40 px off in a random direction each: wrong pairs, gross outliers
    broken = _scrambled(bad, 1)
    res = chain.solve_cycle([*good[:2], broken, *good[3:]], opts)
    assert [s["file"] for s in res.skipped] == [bad.path]
    assert "outliers" in res.skipped[0]["reason"] and bad.key in res.skipped[0]["reason"]
    ref = chain.solve_cycle([*good[:2], *good[3:]], opts)
    a, b = res.solution.station(), ref.solution.station()
    assert a["lat_deg"] == pytest.approx(b["lat_deg"], abs=1e-12)
    assert a["lon_deg"] == pytest.approx(b["lon_deg"], abs=1e-12)
    assert len(res.frames) == 7
