"""Single-pixel events (hot pixels, cosmic-ray hits) are flagged ``sharp`` by extraction
(issue 11 Build 3): against the simulator's hot-pixel truth, on undersampled frames (nothing
flagged) and on real frames (no reference star flagged; the flagged pixels are the
sensor's fixed hot pixels)."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree
from starfield import random_field, render

from zenith_astrometry import simulate as S
from zenith_astrometry.extraction import FLAGS, extract, sharp_events
from zenith_astrometry.frames import read_frame
from zenith_astrometry.identify import not_stars


def _sharp(t):
    return (np.asarray(t["flags"]) & FLAGS["sharp"]) != 0


@pytest.fixture(scope="module")
def hot_frames(tmp_path_factory):
    """One 512² simulator frame (trailed Moffat stars, the paper's plate scale) with hot
    pixels outnumbering the stars, and the same frame without hot pixels."""
    out = {}
    for hpf in (0.0, 3e-4):
        sc = S.scenario("paper", size=512, keep="scale")
        sc = dataclasses.replace(sc, positions=2, direction="cw", hot_pixel_fraction=hpf,
                                 cosmic_rate_cm2_s=0.0)
        stars = S.synthetic_star_field(sc, seed=3, density_deg2=200.0, mag_min=8.0)
        cyc = S.simulate_cycle(sc, str(tmp_path_factory.mktemp("hot")), seed=11,
                               stars=stars, workers=1, progress=False)
        out[hpf] = (cyc, extract(read_frame(cyc.files[0])))
    return out


def test_hot_pixels_flagged_against_the_simulators_truth(hot_frames):
    cyc, t = hot_frames[3e-4]
    hp = cyc.truth["image"]["hot_pixels"]
    hot_xy = np.column_stack([hp["x"], hp["y"]])
    st = cyc.stars[np.asarray(cyc.stars["frame"]) == 0]
    star_xy = np.column_stack([st["x_mid"], st["y_mid"]])
    xy = np.column_stack([t["x"], t["y"]])
    d_hot, _ = cKDTree(hot_xy).query(xy)
    d_star, _ = cKDTree(star_xy).query(xy)
    d_hot_star, _ = cKDTree(star_xy).query(hot_xy)
    sharp = _sharp(t)
    # a hot pixel clear of the stars' light (6 px), 3 px clear of the frame edge
    clear = d_hot_star[cKDTree(hot_xy).query(xy)[1]] > 6.0
    inner = (t["x"] > 3) & (t["x"] < 508) & (t["y"] > 3) & (t["y"] < 508)
    hot = (d_hot < 0.6) & clear & inner
    star = (d_star < 2.0) & (d_hot > 6.0)
    assert hot.sum() > star.sum() >= 15  # hot pixels are the majority of the detections
    # recall: every isolated hot pixel of the sensor that was detected is flagged
    assert sharp[hot].mean() >= 0.95
    # no star is ever flagged; whatever else is flagged is hot-pixel light
    assert not sharp[star].any()
    assert (d_hot[sharp] < 4.0).all()
    # the frame's PSF estimate ignores them: the same as on the frame without hot pixels
    _c0, t0 = hot_frames[0.0]
    assert t.meta["fwhm_filter"] == t0.meta["fwhm_filter"]
    assert t0.meta["sharp"]["n_sharp"] == 0
    good = ~sharp & ((np.asarray(t["flags"]) & 7) == 0) & (t["snr"] > 20)
    g0 = ((np.asarray(t0["flags"]) & 7) == 0) & (t0["snr"] > 20)
    assert np.median(t["fwhm"][good]) == pytest.approx(np.median(t0["fwhm"][g0]), rel=0.05)
    # identification rejects exactly the flagged detections as hot pixels
    labels = not_stars(t)
    assert ((labels == "hot_pixel") == sharp).all()


def test_undersampled_frame_flags_no_star():
    """A PSF of FWHM 0.8 px: single pixels and stars cannot be told apart at most SNRs;
    no star is flagged (200 stars, 3 seeds)."""
    shape = (256, 256)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        x, y, f = random_field(shape, 200, rng, flux_range=(300.0, 200000.0))
        img = render(shape, x, y, f, sigma=0.34, rng=rng)
        t = extract(img, fwhm=0.8, gain=1.0)
        d, _ = cKDTree(np.column_stack([x, y])).query(np.column_stack([t["x"], t["y"]]))
        assert (d < 1.0).sum() >= 100
        assert not _sharp(t)[d < 1.0].any()


def test_sharp_events_needs_the_frames_psf_and_uses_the_local_sky():
    """Hot pixels among well-sampled stars are flagged; without PSF stars nothing is; a
    sky offset the background mesh missed does not turn a star into a hot pixel."""
    shape = (200, 200)
    rng = np.random.default_rng(5)
    x, y, f = random_field(shape, 40, rng, flux_range=(5000.0, 50000.0))
    img = render(shape, x, y, f, sigma=1.2, sky=0.0, rng=rng)
    hx = np.array([17.0, 150.0, 88.0])
    hy = np.array([181.0, 33.0, 120.0])
    near = cKDTree(np.column_stack([x, y])).query(np.column_stack([hx, hy]))[0]
    assert (near > 8).all()
    img[hy.astype(int), hx.astype(int)] += 3000.0
    rms = np.full(shape, 5.0)
    sx = np.concatenate([x, hx])
    sy = np.concatenate([y, hy])
    sharp, info = sharp_events(img, sx, sy, rms, gain=1.0, ring=4)
    assert sharp[len(x):].all() and not sharp[:len(x)].any()
    assert info["n_psf_stars"] >= 5 and 1.0 < info["psf_sigma_median"] < 1.4
    # no PSF stars: nothing is flagged
    sharp, info = sharp_events(img, hx, hy, rms, gain=1.0, ring=4)
    assert not sharp.any() and info["psf_sigma_ref"] is None
    # a sky 6σ below the mesh's around every object: the local ring takes it out
    sharp, _info = sharp_events(img - 30.0, sx, sy, rms, gain=1.0, ring=4)
    assert sharp[len(x):].all() and not sharp[:len(x)].any()


def test_photutils_engine_flags_the_same_hot_pixels():
    shape = (200, 200)
    rng = np.random.default_rng(7)
    x, y, f = random_field(shape, 30, rng, flux_range=(5000.0, 50000.0))
    img = render(shape, x, y, f, sigma=1.2, sky=100.0, rng=rng)
    hx = np.array([17, 150, 88, 40])
    hy = np.array([181, 33, 120, 60])
    keep = cKDTree(np.column_stack([x, y])).query(np.column_stack([hx, hy]))[0] > 8
    hx, hy = hx[keep], hy[keep]
    img[hy, hx] += 4000.0
    for method in ("sep", "photutils"):
        t = extract(img, method=method, gain=1.0)
        d, _ = cKDTree(np.column_stack([hx, hy])).query(np.column_stack([t["x"], t["y"]]))
        assert (_sharp(t) == (d < 0.6)).all(), method
        assert _sharp(t).sum() == len(hx)


def test_not_stars_uses_the_flag_and_falls_back_on_fwhm():
    from astropy.table import Table

    n = 12
    t = Table({"x": np.arange(n, dtype=float), "y": np.zeros(n), "snr": np.full(n, 50.0),
               "fwhm": np.r_[np.full(8, 1.0), np.full(4, 4.0)],
               "flags": np.r_[np.zeros(10, int), np.full(2, FLAGS["sharp"])]})
    t.meta["sharp"] = {"n_sharp": 2}
    lab = not_stars(t)
    assert list(lab == "hot_pixel") == [False] * 10 + [True] * 2
    del t.meta["sharp"]  # a source list whose extraction did not run the test
    lab = not_stars(t)
    assert (lab == "hot_pixel").sum() == 0  # the FWHM rule: the median is 1.0 px
    t["fwhm"] = np.r_[np.full(8, 4.0), np.full(4, 1.0)]
    assert list(not_stars(t) == "hot_pixel") == [False] * 8 + [True] * 4


def test_real_frames_no_reference_star_flagged(real_data):
    """astrometry.net's matched stars (.corr) are never flagged; on the tetra3 frames
    (four pointings, one sensor) every flagged detection sits at a pixel where another
    pointing also has a flagged detection: the sensor's fixed hot pixels."""
    import realcheck
    from astropy.io import fits

    n_corr = 0
    for p in realcheck.astrometry_net_frames(real_data):
        t = extract(read_frame(p))
        c = fits.getdata(p[:-4] + ".corr")
        fx, fy = c["field_x"] - 1.0, c["field_y"] - 1.0  # 1-based FITS pixels
        d, j = cKDTree(np.column_stack([t["x"], t["y"]])).query(np.column_stack([fx, fy]))
        assert not _sharp(t)[j[d < 2.0]].any(), p
        n_corr += int((d < 2.0).sum())
    assert n_corr >= 100
    frames, flagged = [], []
    for p, _r in realcheck.tetra3_frames(real_data):
        fr = read_frame(p)
        t = extract(fr)
        frames.append((np.asarray(fr.data, float), t.meta["background_rms"]))
        flagged.append(np.rint(np.column_stack([t["x"], t["y"]])[_sharp(t)]).astype(int))
    assert len(flagged) == 4 and sum(map(len, flagged)) >= 8
    # a fixed hot pixel: in every other pointing (other stars) the same pixel stands
    # 5 background σ above its 5×5 neighbourhood
    for i, f in enumerate(flagged):
        for j, (data, rms) in enumerate(frames):
            if j == i:
                continue
            for x, y in f:
                box = data[y - 2:y + 3, x - 2:x + 3]
                assert data[y, x] - np.median(box) > 5.0 * rms, (i, j, x, y)


def test_cosmic_ray_clusters_of_2_to_4_pixels_flagged():
    """Cosmic-ray hits of 2, 3 and 4 pixels (a pair, an L, a 2 × 2 square) among
    well-sampled stars (σ = 1.5 px) are flagged ``sharp`` through the extraction (both
    engines), the stars never; on an undersampled frame (σ = 0.45 px) no star is flagged by
    the cluster test either (its ring-2/core ratio is within the noise)."""
    shape = (256, 256)
    clusters = [[(0, 0), (1, 0)], [(0, 0), (1, 0), (0, 1)], [(0, 0), (1, 0), (0, 1), (1, 1)],
                [(0, 0), (0, 1)], [(0, 0), (1, 1)], [(0, 0), (1, 0), (1, 1), (2, 1)]]
    for seed in (1, 2):
        rng = np.random.default_rng(seed)
        x, y, f = random_field(shape, 40, rng, flux_range=(5000.0, 60000.0))
        img = render(shape, x, y, f, sigma=1.5, sky=100.0, rng=rng)
        tree = cKDTree(np.column_stack([x, y]))
        cx, cy = [], []
        while len(cx) < len(clusters):
            px, py = (int(v) for v in rng.integers(12, 244, 2))
            if tree.query([px, py])[0] > 10 and all(math.hypot(px - a, py - b) > 10
                                                     for a, b in zip(cx, cy)):
                cx.append(px)
                cy.append(py)
        for (px, py), pix in zip(zip(cx, cy), clusters):
            for dx, dy in pix:
                img[py + dy, px + dx] += rng.uniform(1500.0, 4000.0)
        for method in ("sep", "photutils"):
            t = extract(img, method=method, gain=1.0)
            xy = np.column_stack([t["x"], t["y"]])
            d_cr = cKDTree(np.column_stack([cx, cy])).query(xy)[0]
            d_star = tree.query(xy)[0]
            hit = d_cr < 2.0
            assert hit.sum() >= len(clusters) - 1, (method, seed)
            assert _sharp(t)[hit].all(), (method, seed, t[hit])
            assert not _sharp(t)[(d_star < 1.5) & (d_cr > 8)].any(), (method, seed)
            assert t.meta["sharp"]["n_cluster"] >= len(clusters) - 3
    rng = np.random.default_rng(4)
    x, y, f = random_field(shape, 150, rng, flux_range=(300.0, 200000.0))
    img = render(shape, x, y, f, sigma=0.45, rng=rng)
    t = extract(img, fwhm=1.06, gain=1.0)
    d, _ = cKDTree(np.column_stack([x, y])).query(np.column_stack([t["x"], t["y"]]))
    assert (d < 1.0).sum() >= 80
    assert not _sharp(t)[d < 1.0].any()


def test_sparse_frame_with_few_psf_stars_flags_hot_pixels():
    """A sparse frame (1–4 stars, σ = 1.2 px) with hot pixels: fewer than 5 PSF stars, so
    the PSF's lower bound is the smallest measured width less 3 × its own measurement error;
    every hot pixel is flagged and no star, over 20 seeds (fainter stars included); with no
    PSF star nothing is flagged."""
    shape = (160, 160)
    n_hot = n_flagged_hot = n_star_flagged = n_stars = 0
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        x, y, f = random_field(shape, 2 + seed % 3, rng, flux_range=(1500.0, 40000.0))
        ns = len(x)  # the field keeps the stars clear of each other: 1–4 of them
        img = render(shape, x, y, f, sigma=1.2, sky=0.0, rng=rng)
        hx, hy = [], []
        while len(hx) < 3:
            px, py = (int(v) for v in rng.integers(12, 148, 2))
            if np.min(np.hypot(x - px, y - py)) > 10:
                hx.append(px)
                hy.append(py)
        img[hy, hx] += rng.uniform(800.0, 3000.0, 3)
        rms = np.full(shape, 5.0)
        sx, sy = np.concatenate([x, hx]), np.concatenate([y, hy])
        sharp, info = sharp_events(img, sx, sy, rms, gain=1.0, ring=4)
        assert 1 <= info["n_psf_stars"] <= 4
        assert info["psf_sigma_ref"] is not None and info["psf_sigma_ref"] < 1.2
        n_hot += 3
        n_flagged_hot += int(sharp[ns:].sum())
        n_star_flagged += int(sharp[:ns].sum())
        n_stars += ns
    assert n_star_flagged == 0, (n_star_flagged, n_stars)
    assert n_flagged_hot >= 0.95 * n_hot, (n_flagged_hot, n_hot)
    # no PSF star at all: nothing is tested
    sharp, info = sharp_events(img, np.array(hx, float), np.array(hy, float), rms, gain=1.0,
                               ring=4)
    assert not sharp.any() and info["psf_sigma_ref"] is None
