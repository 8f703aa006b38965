"""A frame's apparent places computed once (issue 12): ``apparent.FieldPlaces`` gives any
subset of its stars with any refraction the numbers of ``apparent_places`` on that subset,
and the chain, which computes them once per frame, gives the same star tables and the same
fix as computing them twice (identification cone, then the identified stars)."""

import glob

import numpy as np
import pytest
from astropy.coordinates import EarthLocation
from astropy.time import Time

from zenith_astrometry import apparent, chain
from zenith_astrometry.simulate import scenario, simulate_cycle, synthetic_star_field

SITE = EarthLocation.from_geodetic(108.0, 33.0, 450.0)
TIME = Time("2025-07-15T15:02:30.25", scale="utc")
COLUMNS = ("ra", "dec", "lon", "lat", "zd")


@pytest.fixture(scope="module")
def stars():
    sc = scenario("paper", size=400, keep="scale", positions=8, direction="cw")
    cat = synthetic_star_field(sc, seed=4, density_deg2=1500, mag_min=7)
    assert len(cat) > 50
    return cat


@pytest.mark.parametrize("frame, refraction", [
    ("itrs", None), ("itrs", True),
    ("itrs", {"pressure": 870.0, "temperature": -3.0, "humidity": 0.4}),
    ("gast", None)])
def test_subsets_equal_apparent_places(stars, frame, refraction):
    field = apparent.FieldPlaces(stars, SITE, TIME, frame=frame)
    rng = np.random.default_rng(7)
    rows = np.sort(rng.choice(len(stars), size=len(stars) // 3, replace=False))
    for sel in (rows, None):
        got = field.table(sel, refraction=refraction)
        ref = apparent.apparent_places(stars if sel is None else stars[sel], SITE, TIME,
                                       frame=frame, refraction=refraction)
        assert got.colnames == ref.colnames
        for c in COLUMNS:
            # the same operations on the same rows: equal to the last bit
            np.testing.assert_array_equal(np.asarray(got[c]), np.asarray(ref[c]), c)
        assert list(got["id"]) == list(ref["id"])
        assert got.meta == ref.meta
    # refraction lifts every star towards the zenith: the refracted subset is not the
    # unrefracted one
    if refraction:
        zd0 = np.asarray(field.table(rows)["zd"])
        assert np.all(np.asarray(field.table(rows, refraction=refraction)["zd"]) < zd0)


def test_gast_refuses_refraction(stars):
    from zenith_astrometry.exceptions import InputError

    with pytest.raises(InputError, match="itrs"):
        apparent.FieldPlaces(stars, SITE, TIME, frame="gast").table(refraction=True)


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    root = tmp_path_factory.mktemp("fpsim")
    sc = scenario("paper", size=400, keep="scale", positions=8, direction="cw")
    cat = synthetic_star_field(sc, seed=2, density_deg2=1500, mag_min=7)
    simulate_cycle(sc, str(root / "frames"), seed=5, stars=cat, workers=1, progress=False)
    frames = sorted(glob.glob(str(root / "frames" / "frame_*.fits")))[0:7:2]
    return frames, chain.ChainOptions(catalog=cat, workers=1, refraction="auto")


def test_chain_computes_places_once_and_gets_the_same_fix(cycle, monkeypatch):
    frames, opts = cycle
    calls = []
    natural = apparent._natural_to_itrs

    def counted(*a, **k):
        calls.append(len(a[0]))
        return natural(*a, **k)

    monkeypatch.setattr(apparent, "_natural_to_itrs", counted)
    once, skipped = chain.reduce_frames(frames, opts)
    assert not skipped and len(once) == len(frames)
    # one computation per frame, for the whole catalogue cone
    assert len(calls) == len(frames)
    calls.clear()

    # the chain before: identification computes the cone's places, frame_places the
    # identified stars' again
    from zenith_astrometry import identify

    def twice(fd, det, opts, start, reextract=None, step=None):
        cat = chain._catalog_for(fd, opts, start)
        kwargs = {**opts.instrument.get("identify", {}), **opts.identify, **start}
        kwargs.setdefault("reextract", reextract)
        kwargs.pop("mag_limit", None)
        kwargs.setdefault("time", fd.time)
        return identify.identify_frame(det, fd.shape, catalog=cat, mag_limit=opts.mag_limit,
                                       **kwargs), None

    monkeypatch.setattr(chain, "_identify", twice)
    before, skipped = chain.reduce_frames(frames, opts)
    assert not skipped
    assert len(calls) == 2 * len(frames)
    for a, b in zip(once, before):
        assert a.refraction is not None            # refraction applied to the reused places
        assert len(a.stars) == len(b.stars) > 10
        for c in ("x", "y", "lon", "lat", "sigma"):
            np.testing.assert_array_equal(np.asarray(a.stars[c]), np.asarray(b.stars[c]), c)
    fa = chain.solve_cycle(once, opts).solution
    fb = chain.solve_cycle(before, opts).solution
    assert fa.model.lat_deg == fb.model.lat_deg and fa.model.lon_deg == fb.model.lon_deg
