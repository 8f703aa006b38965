"""Identification by prediction (the zenith-camera start): nearest neighbour to the predicted
pixels with a growing tolerance, accepted by the same odds as pattern matching; pattern
matching only when the prediction fails."""

import numpy as np
import pytest
from astropy.table import Table
from test_identify import SHAPE, sky_catalog

from zenith_astrometry.exceptions import SolveError
from zenith_astrometry.identify import identify_frame


def _frame(nominal_errors, seed=8, n=50):
    import astropy.units as u
    from astropy.coordinates import EarthLocation
    from astropy.time import Time

    from zenith_astrometry.apparent import apparent_places, zenith_icrs
    from zenith_astrometry.camera import CameraModel

    site = EarthLocation.from_geodetic(9.7 * u.deg, 52.4 * u.deg, 100 * u.m)
    time = Time("2024-03-01T22:10:00", scale="utc")
    zra, zdec = zenith_icrs(site, time)
    rng = np.random.default_rng(seed)
    cat = sky_catalog(zra, zdec, 4.0, 2500, rng)
    truth = CameraModel(lon_deg=9.7, lat_deg=52.4, focal_mm=200.0, pixel_um=20.0,
                        width=SHAPE[1], height=SHAPE[0], theta0_deg=30.0, parity=-1)
    app = apparent_places(cat, site, time)
    x, y = truth.project(np.asarray(app["lon"]), np.asarray(app["lat"]))
    on = np.flatnonzero((x > 2) & (x < SHAPE[1] - 3) & (y > 2) & (y < SHAPE[0] - 3))[:n]
    # plus spurious detections (uncatalogued stars, hot pixels), a third of the list
    k = n // 3
    sx = rng.uniform(0, SHAPE[1] - 1, k)
    sy = rng.uniform(0, SHAPE[0] - 1, k)
    det = Table({"x": np.concatenate([x[on] + rng.normal(0, 0.1, len(on)), sx]),
                 "y": np.concatenate([y[on] + rng.normal(0, 0.1, len(on)), sy]),
                 "flux": np.concatenate([10 ** (-0.4 * (np.asarray(cat["mag"][on]) - 12)),
                                         rng.uniform(0.5, 5.0, k)]),
                 "sigma_x": np.full(len(on) + k, 0.1), "sigma_y": np.full(len(on) + k, 0.1),
                 "truth": np.concatenate([np.asarray(cat["id"][on]).astype(str),
                                          np.full(k, "")])})
    return det, site, time, cat, truth.replace(**nominal_errors)


def _check(res, det):
    got = np.array(["" if c is None else c for c in res.stars["catalog_id"]])
    order = {round(float(v), 9): i for i, v in enumerate(det["x"])}
    rows = [order[round(float(v), 9)] for v in res.stars["x"]]
    truth = np.asarray(det["truth"])[rows]
    ok = got != ""
    assert np.all(got[ok] == truth[ok])      # no wrong identification
    return int(ok.sum())


@pytest.mark.parametrize("errors", [
    {},                                                   # the nominal camera is right
    {"theta0_deg": 30.3, "focal_mm": 200.6},              # 0.3° and 0.3 % off
    {"xc": (SHAPE[1] - 1) / 2 + 25.0, "yc": (SHAPE[0] - 1) / 2 - 15.0},  # pivot 29 px off
])
def test_prediction_identifies_with_a_nominal_camera(errors):
    det, site, time, cat, nominal = _frame(errors)
    res = identify_frame(det, SHAPE, site=site, time=time, camera=nominal, catalog=cat)
    assert res.decision["method"] == "prediction"
    assert res.decision["accepted"]
    assert res.decision["log_odds"] >= res.decision["threshold"]
    assert _check(res, det) >= 45
    assert not any("pattern matching" in n for n in res.notes)


def test_wrong_parity_falls_back_to_pattern_matching():
    det, site, time, cat, nominal = _frame({"parity": 1, "theta0_deg": 130.0})
    res = identify_frame(det, SHAPE, site=site, time=time, camera=nominal, catalog=cat)
    assert res.decision.get("method") != "prediction"
    assert any("pattern matching instead" in n for n in res.notes)
    assert _check(res, det) >= 45


def test_prediction_alone_refuses_a_wrong_field():
    """Predicted pixels of another sky: no tolerance reaches the odds (a SolveError with the
    decision), never a chance identification."""
    from zenith_astrometry.predict import match_predicted

    det, *_ = _frame({})
    rng = np.random.default_rng(3)
    ref = np.column_stack([rng.uniform(0, SHAPE[1], 300), rng.uniform(0, SHAPE[0], 300)])
    dxy = np.column_stack([det["x"], det["y"]])
    with pytest.raises(SolveError) as exc:
        match_predicted(dxy, ref, SHAPE, det_sigma=np.full(len(dxy), 0.1))
    assert exc.value.decision["accepted"] is False


def _predicted_plane(nominal, cat, site, time):
    from zenith_astrometry.apparent import apparent_places

    app = apparent_places(cat, site, time)
    px, py = nominal.project(np.asarray(app["lon"]), np.asarray(app["lat"]))
    o = np.argsort(np.asarray(cat["mag"]), kind="stable")
    ref = np.column_stack([px, py])[o]
    ok = np.all(np.isfinite(ref), axis=1)
    return ref[ok], np.asarray(cat["mag"])[o][ok]


@pytest.mark.parametrize("focal_factor", [1.08, 0.9])
def test_prediction_refuses_a_scale_outside_the_searched_range(focal_factor):
    """A nominal focal length 8 % / 10 % off (outside the searched ±3 %): the tolerances'
    refits would follow the scale and accept it; a hypothesis whose verified model left
    the range is not counted, as in pattern matching, so the prediction is refused — and
    accepted, at the scale the data say, when the range is wide enough."""
    from zenith_astrometry.identify import _model_scale
    from zenith_astrometry.predict import match_predicted

    det, site, time, cat, nominal = _frame({"focal_mm": 200.0 * focal_factor})
    ref, mag = _predicted_plane(nominal, cat, site, time)
    dxy = np.column_stack([det["x"], det["y"]])
    kw = dict(det_sigma=np.full(len(dxy), 0.1), det_flux=np.asarray(det["flux"]),
              ref_mag=mag)
    with pytest.raises(SolveError) as exc:
        match_predicted(dxy, ref, SHAPE, **kw)
    d = exc.value.decision
    assert d["accepted"] is False and d["n_off_scale"] >= 1
    res = match_predicted(dxy, ref, SHAPE, scale_range=(0.85, 1.15), **kw)
    assert res.decision["accepted"] and res.decision["n_off_scale"] == 0
    # pixels → predicted plane: the nominal plate scale is off by 1/focal_factor
    assert _model_scale(res.mapping) == pytest.approx(focal_factor, rel=0.01)


def test_identify_frame_passes_its_scale_range_to_the_prediction():
    """Through identify_frame (the site start): the searched range is ``scale_tolerance``;
    at 3 % the 8 %-short camera is not identified by prediction, at 12 % it is."""
    det, site, time, cat, nominal = _frame({"focal_mm": 184.0})
    res = identify_frame(det, SHAPE, site=site, time=time, camera=nominal, catalog=cat,
                         scale_tolerance=0.12)
    assert res.decision["method"] == "prediction"
    assert _check(res, det) >= 45
    try:
        res3 = identify_frame(det, SHAPE, site=site, time=time, camera=nominal, catalog=cat)
    except SolveError:
        return  # pattern matching refuses it too (its scale range is the same)
    assert res3.decision.get("method") != "prediction"
    assert any("scale range" in n for n in res3.notes)
