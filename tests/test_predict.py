"""Identification by prediction (the zenith-camera start): nearest neighbour to the predicted
pixels with a growing tolerance, accepted by the same odds as pattern matching; pattern
matching only when the prediction fails."""

import math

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


# --- a nominal focal length off by up to the scale tolerance: never a wrong pair --------
#
# With --scale-tolerance 0.1 and the nominal focal length 5–9 % off, the first (3 px)
# tolerance is accepted while its verification still pairs some edge stars by a model that
# has not followed the scale yet (chance neighbours of their mispredicted pixels); the
# refinement used to keep those pairs (1–5 wrong of 18–46). It now starts from the verified
# pairs nearest the frame centre that agree on one similarity and grows the matched region
# outwards, every pair re-decided by the refitted model.

FOCAL_FACTORS = (1 / 1.09, 0.93, 0.95, 1.05, 1.07, 1.09)


def _truth_of(res, det):
    got = np.array(["" if c is None else c for c in res.stars["catalog_id"]])
    order = {round(float(v), 9): i for i, v in enumerate(det["x"])}
    rows = [order[round(float(v), 9)] for v in res.stars["x"]]
    return got, np.asarray(det["truth"])[rows]


@pytest.mark.parametrize("seed", [0, 3, 8])
def test_prediction_with_a_focal_error_inside_the_tolerance_pairs_no_star_wrong(seed):
    wrong, matched = {}, {}
    for ff in FOCAL_FACTORS:
        det, site, time, cat, nominal = _frame({"focal_mm": 200.0 * ff}, seed=seed)
        res = identify_frame(det, SHAPE, site=site, time=time, camera=nominal, catalog=cat,
                             scale_tolerance=0.1)
        assert res.decision["accepted"]
        got, truth = _truth_of(res, det)
        ok = got != ""
        wrong[ff] = int((got[ok] != truth[ok]).sum())
        matched[ff] = int(ok.sum())
    assert all(v == 0 for v in wrong.values()), wrong
    # and the match is grown over the frame, not stopped at the centre (50 true stars)
    assert min(matched.values()) >= 45, matched


def test_refinement_drops_wrong_verified_pairs_at_the_edge():
    """The refinement shared by both paths: verified pairs with chance neighbours given to
    three edge stars (the verified model's prediction 6 % short there) are re-decided by
    the model grown from the centre; the edge stars end right or unmatched."""
    from scipy.spatial import cKDTree

    from zenith_astrometry.identify import refine_match
    from zenith_astrometry.matching import Transform

    det, site, time, cat, nominal = _frame({"focal_mm": 200.0 * 1.06}, seed=3)
    h, w = SHAPE
    ref, _mag = _predicted_plane(nominal, cat, site, time)
    ref = ref - [(w - 1) / 2, (h - 1) / 2]
    ids = np.asarray(cat["id"]).astype(str)[np.argsort(np.asarray(cat["mag"]),
                                                       kind="stable")]
    dxy = np.column_stack([det["x"], det["y"]])
    truth = np.asarray(det["truth"])
    row = {c: k for k, c in enumerate(ids)}
    true_i = np.flatnonzero(truth != "")
    true_j = np.array([row[c] for c in truth[true_i]])
    centred = dxy[true_i] - [(w - 1) / 2, (h - 1) / 2]
    r = np.hypot(*centred.T)
    inner = np.argsort(r)[:12]
    edge = np.argsort(-r)[:3]
    # a wrong verified pair for each edge star: the reference star nearest to where the
    # unscaled (nominal) prediction puts it, other than its own
    tree = cKDTree(ref)
    wrong_j = []
    for k in edge:
        _d, jj = tree.query(centred[k], k=2)
        wrong_j.append(int(jj[0] if jj[0] != true_j[k] else jj[1]))
    di = np.concatenate([true_i[inner], true_i[edge]])
    ri = np.concatenate([true_j[inner], wrong_j])
    res = refine_match(dxy, ref, SHAPE, di, ri, det_sigma=np.full(len(dxy), 0.1),
                       parity=1, transform=Transform(1 + 0j, -((w - 1) / 2 + 1j * (h - 1) / 2),
                                                     1),
                       anchor=((w - 1) / 2, (h - 1) / 2))
    pairs = dict(zip(res.det_index.tolist(), res.ref_index.tolist()))
    assert all(ids[j] == truth[i] for i, j in pairs.items())
    assert len(pairs) >= 45


def _rendered(tmp_path, focal_factor, seed):
    """A rendered FITS frame of ``_frame``'s stars (and its spurious sources) with the
    site, time and a FOCALLEN ``focal_factor`` × the true one in the header; the
    instrument file's θ₀ and parity are right. Returns the path, the instrument TOML, the
    catalogue and {catalogue id: true pixel}."""
    from astropy.io import fits
    from starfield import render

    det, _site, _time, cat, _nominal = _frame({}, seed=seed)
    img = render(SHAPE, np.asarray(det["x"]), np.asarray(det["y"]),
                 3000.0 * np.asarray(det["flux"]), sigma=1.3,
                 rng=np.random.default_rng(seed))
    h = fits.Header()
    h["DATE-OBS"] = "2024-03-01T22:10:00"
    h["EXPTIME"] = 1.0
    h["OBSGEO-B"], h["OBSGEO-L"], h["OBSGEO-H"] = 52.4, 9.7, 100.0
    h["FOCALLEN"] = 200.0 * focal_factor
    h["XPIXSZ"] = h["YPIXSZ"] = 20.0
    path = tmp_path / f"f{seed}_{focal_factor:.3f}.fits"
    fits.PrimaryHDU(img.astype(np.float32), header=h).writeto(path)
    toml = tmp_path / "inst.toml"
    toml.write_text("[camera]\ntheta0_deg = 30.0\nparity = -1\n\n"
                    "[identify]\nscale_tolerance = 0.1\n")
    truth = {str(c): (float(x), float(y)) for c, x, y in zip(det["truth"], det["x"], det["y"])
             if c}
    return path, toml, cat, truth


def _right(ids, xs, ys, truth, tol=1.0):
    """Every identified detection lies within ``tol`` px of its catalogue star's true pixel;
    returns the number identified."""
    n = 0
    for c, x, y in zip(ids, xs, ys):
        if c is None:
            continue
        assert str(c) in truth, f"{c} is not on the frame"
        tx, ty = truth[str(c)]
        assert math.hypot(float(x) - tx, float(y) - ty) <= tol, (c, x, y, tx, ty)
        n += 1
    return n


@pytest.mark.parametrize("focal_factor,seed", [(1.07, 3), (1.08, 8)])
def test_a_focal_error_inside_the_tolerance_through_the_chain_and_the_command(
        tmp_path, capsys, monkeypatch, focal_factor, seed):
    """The same through chain.reduce_frame (every door's one chain) on a rendered frame and
    through the identify command: identified by prediction, every pair right."""
    import json

    import zenith_astrometry.identify as ident
    from zenith_astrometry import chain
    from zenith_astrometry.cli import main
    from zenith_astrometry.frames import load_instrument

    path, toml, cat, truth = _rendered(tmp_path, focal_factor, seed)
    opts = chain.ChainOptions(instrument=load_instrument(str(toml)), catalog=cat)
    fs = chain.reduce_frame(str(path), opts)
    dec = fs.report["identification"]["decision"]
    assert dec["accepted"] and dec["method"] == "prediction"
    st = fs.identified
    assert _right(st["catalog_id"], st["x"], st["y"], truth) >= 40
    monkeypatch.setattr(ident, "_catalog_cone", lambda *a, **k: cat)
    rc = main(["identify", str(path), "--config", str(toml), "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["decision"]["method"] == "prediction"
    s_ = doc["stars"]
    assert _right([d["catalog_id"] for d in s_], [d["x"] for d in s_], [d["y"] for d in s_],
                  truth) >= 40
