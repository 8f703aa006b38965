"""Star extraction: completeness, centroid accuracy against the stated uncertainties, flags,
thresholds from the frame's own noise, sep vs photutils, the Cramér–Rao bound."""

import math

import numpy as np
import pytest
from starfield import random_field, render

from zenith_astrometry.exceptions import InputError
from zenith_astrometry.extraction import FLAGS, centroid_crb, extract, flag_names

SHAPE = (256, 256)


def _match(t, x, y, tol=1.5):
    """Index into t of the detection nearest each true star (−1 if none within tol)."""
    idx = []
    for xi, yi in zip(x, y):
        d = np.hypot(t["x"] - xi, t["y"] - yi)
        k = int(np.argmin(d)) if len(d) else -1
        idx.append(k if k >= 0 and d[k] < tol else -1)
    return np.array(idx)


def test_columns_and_conventions():
    """A star at the centre of pixel (40, 25) is at x = 40, y = 25 (0-based, x column)."""
    img = render((64, 96), [40.0], [25.0], [20000.0], rng=np.random.default_rng(1))
    t = extract(img)
    for c in ("x", "y", "sigma_x", "sigma_y", "flux", "snr", "fwhm", "flags"):
        assert c in t.colnames
    k = int(np.argmax(t["flux"]))
    assert abs(t["x"][k] - 40.0) < 0.05 and abs(t["y"][k] - 25.0) < 0.05
    assert abs(t["fwhm"][k] - 1.3 * 2.3548) < 0.4
    assert abs(t["flux"][k] / 20000.0 - 1) < 0.05


@pytest.mark.parametrize("method", ["sep", "photutils"])
def test_completeness_and_pulls(method):
    """All isolated stars are found; (measured − true)/sigma has unit scatter."""
    pulls = []
    for seed in (11, 12, 13)[: 3 if method == "sep" else 2]:
        rng = np.random.default_rng(seed)
        x, y, f = random_field(SHAPE, 80, rng, flux_range=(1500.0, 30000.0))
        img = render(SHAPE, x, y, f, sky=200.0, read_noise=8.0, gain=2.0, rng=rng)
        t = extract(img, method=method, gain=2.0)
        idx = _match(t, x, y)
        assert (idx >= 0).mean() == 1.0
        m = t[idx]
        pulls.append((m["x"] - x) / m["sigma_x"])
        pulls.append((m["y"] - y) / m["sigma_y"])
    p = np.concatenate(pulls)
    n = len(p)
    se = 1.0 / math.sqrt(2 * n)  # standard error of a sample std
    assert abs(np.mean(p)) < 3.0 / math.sqrt(n) + 0.05
    assert abs(np.std(p) - 1.0) < 3 * se + 0.1, np.std(p)


def test_sep_and_photutils_agree_on_clean_stars():
    rng = np.random.default_rng(5)
    x, y, f = random_field(SHAPE, 60, rng, flux_range=(5000.0, 40000.0))
    img = render(SHAPE, x, y, f, sky=150.0, read_noise=6.0, rng=rng)
    a = extract(img, method="sep")
    b = extract(img, method="photutils")
    ia, ib = _match(a, x, y), _match(b, x, y)
    ok = (ia >= 0) & (ib >= 0)
    assert ok.sum() >= 0.95 * len(x)
    dx = a["x"][ia[ok]] - b["x"][ib[ok]]
    dy = a["y"][ia[ok]] - b["y"][ib[ok]]
    sig = np.hypot(a["sigma_x"][ia[ok]], b["sigma_x"][ib[ok]])
    assert np.median(np.abs(dx)) < 0.02 and np.median(np.abs(dy)) < 0.02
    assert np.all(np.abs(dx) < 4 * sig + 0.01)


def test_threshold_from_the_frames_own_noise():
    """Scaling the frame does not change the detections; pure noise gives (almost) none."""
    rng = np.random.default_rng(7)
    x, y, f = random_field(SHAPE, 40, rng, flux_range=(300.0, 5000.0))
    img = render(SHAPE, x, y, f, sky=100.0, read_noise=5.0, rng=rng)
    a = extract(img)
    b = extract(img * 1000.0 + 12345.0)
    assert len(a) == len(b)
    np.testing.assert_allclose(np.sort(a["x"]), np.sort(b["x"]), atol=1e-6)
    noise = render((512, 512), [], [], [], sky=100.0, read_noise=5.0,
                   rng=np.random.default_rng(8))
    assert len(extract(noise)) <= 2


def test_flags_saturated_edge_elongated():
    rng = np.random.default_rng(9)
    shape = (128, 160)
    img = render(shape, [40.0, 2.0], [60.0, 70.0], [2e6, 20000.0], rng=rng)
    img += render(shape, [100.0], [60.0], [40000.0], trail=8.0, trail_angle_deg=30.0,
                  noise=False, sky=0.0)
    img = np.minimum(img, 30000.0)
    t = extract(img, saturation=30000.0)
    idx = _match(t, [40.0, 2.0, 100.0], [60.0, 70.0, 60.0], tol=2.0)
    assert np.all(idx >= 0)
    assert t["flags"][idx[0]] & FLAGS["saturated"]
    assert t["flags"][idx[1]] & FLAGS["edge"]
    tr = t[idx[2]]
    assert tr["flags"] & FLAGS["elongated"] and "elongated" in flag_names(tr["flags"])
    # the trailed star keeps an accurate mid-exposure centroid (symmetric trail)
    assert abs(tr["x"] - 100.0) < 0.1 and abs(tr["y"] - 60.0) < 0.1
    # second-moment axis ratio of the trail ≈ 2.0 (the window correction assumes a Gaussian)
    assert 1.6 < tr["elongation"] < 3.0


def test_bad_input():
    with pytest.raises(InputError):
        extract(np.zeros((5, 5)))
    with pytest.raises(InputError):
        extract(np.zeros((64, 64)), method="daofind")
    with pytest.raises(InputError, match="noise"):
        extract(np.zeros((64, 64)))


def test_crb_limits():
    """Photon-limited: σ² → (s² + 1/12)/N; background-limited: σ² → 8π s⁴ b / N² (s ≫ 1)."""
    s = 3.0
    cx, _cy = centroid_crb(1e6, 0.0, s, read_noise=0.0)
    assert cx == pytest.approx(math.sqrt((s * s + 1 / 12) / 1e6), rel=0.02)
    cx, _ = centroid_crb(1000.0, 1e4, s)
    assert cx == pytest.approx(math.sqrt(8 * math.pi * s**4 * 1e4) / 1000.0, rel=0.03)
    # rotated elongated PSF: rotating by 90° swaps the axes
    a = centroid_crb(5000.0, 100.0, 3.0, 1.5, 0.0)
    b = centroid_crb(5000.0, 100.0, 3.0, 1.5, 90.0 + 1e-9)
    assert a[0] == pytest.approx(b[1], rel=0.01) and a[1] == pytest.approx(b[0], rel=0.01)


def test_real_frames_sep_vs_photutils(real_data):
    """Both engines agree on the clean, bright stars of a real 16-bit frame."""
    from zenith_astrometry.frames import read_frame

    fr = read_frame(f"{real_data}/tetra3/2019-07-29T204726_Alt40_Azi45_Try1.tiff")
    a = extract(fr)
    b = extract(fr, method="photutils", fwhm=a.meta["fwhm_filter"])
    assert 50 < len(a) < 1000
    clean = a[((a["flags"] & (FLAGS["saturated"] | FLAGS["edge"] | FLAGS["blended"])) == 0)
              & (a["snr"] > 30)]
    assert len(clean) >= 8
    d = []
    for r in clean:
        dist = np.hypot(b["x"] - r["x"], b["y"] - r["y"])
        assert dist.min() < 0.5
        d.append(dist.min())
    assert np.median(d) < 0.05


def test_sep_filter_and_measured_detection_agree():
    """sep's own matched filter finds the same stars at the same centroids as the costlier
    detection on the fully filtered frame with its own background mesh."""
    rng = np.random.default_rng(21)
    x, y, f = random_field(SHAPE, 60, rng, flux_range=(1500.0, 30000.0))
    img = render(SHAPE, x, y, f, sky=200.0, read_noise=8.0, gain=2.0, rng=rng)
    a = extract(img, gain=2.0, detection="sep")
    b = extract(img, gain=2.0, detection="measured")
    assert a.meta["detection"] == "sep" and b.meta["detection"] == "measured"
    ia, ib = _match(a, x, y), _match(b, x, y)
    assert (ia >= 0).all() and (ib >= 0).all()
    # the same windowed centroid (its window set by the flux and the measured noise): far
    # inside the centroid errors
    for c, s in (("x", "sigma_x"), ("y", "sigma_y")):
        assert np.all(np.abs(a[c][ia] - b[c][ib]) < 0.1 * a[s][ia])
    np.testing.assert_allclose(a["sigma_x"][ia], b["sigma_x"][ib], rtol=0.05)
    # white noise: both measure a filtered-noise ratio near 1 (sep's clipped rms is a few
    # per cent low)
    assert 0.98 < a.meta["noise_correlation"] / b.meta["noise_correlation"] < 1.06
    # the sampled mesh of the filtered frame: the same stars and centroids
    c = extract(img, gain=2.0, detection="sampled")
    assert c.meta["detection"] == "sampled"
    ic = _match(c, x, y)
    assert (ic >= 0).all()
    for k, s in (("x", "sigma_x"), ("y", "sigma_y")):
        assert np.all(np.abs(c[k][ic] - b[k][ib]) < 0.1 * b[s][ib])
    assert 0.95 < c.meta["noise_correlation"] / b.meta["noise_correlation"] < 1.05
    with pytest.raises(InputError, match="detection"):
        extract(img, detection="fancy")


def test_correlated_noise_sets_the_threshold():
    """Spatially correlated noise (a smoothed, debayer-like field) has a filtered rms well
    above its white-noise value: the measured ratio lifts the threshold, so pure correlated
    noise gives (almost) no detections, and stars are still found."""
    from scipy import ndimage

    rng = np.random.default_rng(31)
    shape = (512, 512)
    noise = ndimage.gaussian_filter(rng.normal(0.0, 1.0, shape), 0.8)
    noise *= 10.0 / noise.std()
    t = extract(noise + 500.0, fwhm=3.0)
    assert t.meta["noise_correlation"] > 1.5
    assert len(t) <= 2
    x, y, f = random_field(shape, 40, rng, flux_range=(20000.0, 60000.0))
    img = render(shape, x, y, f, sky=0.0, noise=False) + noise + 500.0
    s = extract(img, fwhm=3.0)
    assert (_match(s, x, y) >= 0).mean() == 1.0


def test_offset_background_switches_to_sampled_detection():
    """An integer sky whose mode-based background sits a fraction of the filtered noise off
    the filtered frame's level (0.1 ≤ offset < 1 σ): ``auto`` thresholds at the sampled
    mesh's local level; the same stars, and noise peaks as rare as the measured mesh's."""
    rng = np.random.default_rng(43)
    shape = (512, 512)
    x, y, f = random_field(shape, 40, rng, flux_range=(800.0, 20000.0))
    img = np.round(render(shape, x, y, f, sky=20.0, read_noise=3.0, gain=1.0, rng=rng)
                   + 500.3)
    t = extract(img, fwhm=3.0)
    assert t.meta["detection"] == "sampled"
    m = extract(img, fwhm=3.0, detection="measured")
    it, im = _match(t, x, y), _match(m, x, y)
    assert (it >= 0).mean() >= 0.95 and (im >= 0).mean() >= 0.95
    assert len(t) <= len(x) + 3 and len(m) <= len(x) + 3


def test_quantised_background_switches_to_measured_detection():
    """A low-count, integer-valued sky (mode ≠ mean) leaves the filtered background off
    zero: ``auto`` detects on the filtered frame's own mesh and does not drown in noise."""
    rng = np.random.default_rng(41)
    shape = (384, 384)
    x, y, f = random_field(shape, 25, rng, flux_range=(3000.0, 20000.0))
    img = np.round(render(shape, x, y, f, sky=0.8, read_noise=0.5, gain=1.0, rng=rng))
    t = extract(img, fwhm=3.0)
    assert t.meta["detection"] == "measured"
    assert (_match(t, x, y) >= 0).mean() >= 0.95
    assert len(t) < 2 * len(x)


@pytest.mark.parametrize("mu, sigma", [(0.0, 3.0), (2.0, 3.0), (0.5, 1.2)])
def test_clipped_sky_noise_from_its_lowest_levels(mu, sigma):
    """An 8-bit sky clipped at 0 (Gaussian noise of mean μ and σ, rounded): its σ from the
    two lowest levels, within 3 standard errors (delta method on the two fractions), while
    the clipped values' own rms is far below it; an unclipped sky gives None."""
    from scipy.stats import norm

    from zenith_astrometry.extraction import clipped_sky_sigma

    rng = np.random.default_rng(11)
    n = 300_000
    sky = np.clip(np.rint(rng.normal(mu, sigma, n)), 0, 255).reshape(500, 600)
    est = clipped_sky_sigma(sky)
    f0 = norm.cdf((0.5 - mu) / sigma)
    f1 = norm.cdf((1.5 - mu) / sigma)
    z0, z1 = norm.ppf(f0), norm.ppf(f1)
    # var of ẑ = var(F̂)/φ(z)²; F̂0 and F̂1 are nested fractions (cov = F0(1 − F1)/n)
    p0, p1 = norm.pdf(z0), norm.pdf(z1)
    var_gap = (f0 * (1 - f0) / p0**2 + f1 * (1 - f1) / p1**2
               - 2 * f0 * (1 - f1) / (p0 * p1)) / n
    se = sigma**2 * math.sqrt(var_gap)   # σ = 1/gap: dσ = σ² d(gap)
    assert abs(est - sigma) <= 3 * se + 1e-9, (est, sigma, se)
    assert float(np.std(sky[sky > 0])) < sigma
    assert clipped_sky_sigma(np.rint(rng.normal(40.0, sigma, (200, 300)))) is None


def test_photutils_has_the_clipped_sky_and_rounding_floor():
    """An 8-bit sky clipped at 0 (half the pixels at 0: their rms is far below the sky's
    noise): both engines state their centroid σ from the same per-pixel noise model
    (``pixel_variance`` with the clipped sky's σ from its lowest levels and the rounding):
    the photutils PSF fit's σ agrees with the sep engine's (it was 0.59 × without the
    floor)."""
    ratios = []
    for seed in range(2):
        rng = np.random.default_rng(100 + seed)
        shape = (300, 300)
        x, y, f = random_field(shape, 50, rng, flux_range=(150.0, 3000.0))
        img = np.clip(np.rint(render(shape, x, y, f, sigma=1.3, sky=0.3, read_noise=2.0,
                                     gain=1.0, rng=rng)), 0, 255)
        a = extract(img, fwhm=3.06, quantisation_var=1 / 12)
        b = extract(img, method="photutils", fwhm=3.06, quantisation_var=1 / 12)
        assert a.meta["clipped_sky_sigma"] > 1.5 * a.meta["background_rms"]
        ia, ib = _match(a, x, y), _match(b, x, y)
        ok = (ia >= 0) & (ib >= 0)
        clean = ok & ((a["flags"][np.maximum(ia, 0)] & 7) == 0) & (
            (b["flags"][np.maximum(ib, 0)] & 7) == 0)
        ratios += list(b["sigma_x"][ib[clean]] / a["sigma_x"][ia[clean]])
    assert len(ratios) >= 60
    assert 0.85 < np.median(ratios) < 1.15


def test_matched_filter_is_the_2d_correlation_and_the_threshold_map_bilinear():
    """The separable matched filter of the detection (blocks of rows, float32) equals
    scipy's 2-D correlation with g gᵀ (zero beyond the frame) for any block size and frame
    shape; the per-cell level applied in place is scipy's bilinear interpolation between
    the cell centres (constant beyond them), and its inverse undoes it."""
    from scipy import ndimage
    from scipy.interpolate import RegularGridInterpolator

    from zenith_astrometry import extraction as ex

    rng = np.random.default_rng(3)
    for shape, fwhm, block in (((100, 77), 3.0, 8), ((33, 130), 6.0, 32), ((5, 40), 2.0, 2)):
        img = rng.normal(size=shape).astype(np.float32)
        g = ex._gaussian_profile(fwhm)
        assert abs(float(g.sum()) - 1.0) < 1e-6 and len(g) == 2 * math.ceil(
            3 * fwhm / ex.FWHM_SIGMA) + 1
        out = ex._matched_filter(img, g, np.empty_like(img), block=block)
        ref = ndimage.correlate(img.astype(np.float64), np.outer(g, g).astype(np.float64),
                                mode="constant")
        assert np.abs(out - ref).max() < 1e-5
    cells = rng.uniform(0.5, 2.0, size=(4, 5))
    yc, xc = np.array([10.0, 30, 50, 70]), np.array([5.0, 20, 40, 60, 70])
    a = np.ones((90, 80), np.float32)
    ex._scale_by_cells(a, cells, yc, xc, block=7)
    yy, xx = np.mgrid[0:90, 0:80]
    ref = RegularGridInterpolator((yc, xc), cells)(
        np.c_[np.clip(yy.ravel(), yc[0], yc[-1]), np.clip(xx.ravel(), xc[0], xc[-1])])
    assert np.abs(a - ref.reshape(a.shape)).max() < 1e-6
    ex._scale_by_cells(a, cells, yc, xc, inverse=True, block=7)
    assert np.abs(a - 1.0).max() < 1e-6
    times = rng.uniform(0.5, 2.0, size=a.shape).astype(np.float32)
    ex._scale_by_cells(a, cells, yc, xc, block=7, times=times)
    assert np.abs(a - ref.reshape(a.shape) * times).max() < 1e-5


def test_filter_keeps_the_callers_blas_threads():
    """The filter runs BLAS on one thread while it runs; threads extracting at once leave
    the caller's thread pools as they were."""
    import threading

    from threadpoolctl import threadpool_info, threadpool_limits

    img = render((128, 128), [40.0, 90.0], [30.0, 100.0], [20000.0, 9000.0],
                 rng=np.random.default_rng(2))
    with threadpool_limits(limits=2, user_api="blas"):
        before = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
        errors = []

        def run():
            try:
                for _ in range(3):
                    assert len(extract(img)) == 2
            except Exception as exc:  # pragma: no cover - reported below
                errors.append(exc)

        threads = [threading.Thread(target=run) for _ in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        after = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    assert not errors
    assert after == before


def test_filter_workspace_is_per_thread_and_never_stale():
    """The matched-filtered frame lives in an array reused from frame to frame, one per
    thread: frames of other shapes in between, or extracted at the same time in another
    thread, leave a frame's detections exactly as they are alone."""
    import threading

    from zenith_astrometry.extraction import release_workspace

    rng = np.random.default_rng(7)
    shapes = ((160, 200), (128, 96))
    imgs = []
    for shape in shapes:
        x, y, f = random_field(shape, 12, rng)
        imgs.append(render(shape, x, y, f, rng=rng))
    alone = []
    for img in imgs:
        release_workspace()
        alone.append(extract(img, gain=1.0))
    again = [extract(imgs[1], gain=1.0), extract(imgs[0], gain=1.0)][::-1]
    out = [None, None]

    def run(i):
        out[i] = extract(imgs[i], gain=1.0)
        release_workspace()

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for ref, a, b in zip(alone, again, out):
        assert len(ref) >= 8
        for t in (a, b):
            assert len(t) == len(ref)
            assert np.array_equal(t["x"], ref["x"]) and np.array_equal(t["flags"], ref["flags"])


def _window_reference(sub, rms, x, y, sw, corr, gain, floor):
    """The windowed centroid's σ and moments star by star, each box of ±⌈4σ_w⌉ px cut
    from the frame (clipped at its edges): the reference for the stacked computation."""
    from zenith_astrometry.extraction import pixel_variance

    h, w = sub.shape
    out = np.full((len(x), 5), np.nan)
    for i in range(len(x)):
        r = math.ceil(4.0 * sw[i])
        xi, yi = round(x[i]), round(y[i])
        x0, x1, y0, y1 = max(xi - r, 0), min(xi + r + 1, w), max(yi - r, 0), min(yi + r + 1, h)
        img = sub[y0:y1, x0:x1].astype(np.float64)
        v = pixel_variance(rms[y0:y1, x0:x1], corr, floor) + np.maximum(img, 0) / gain
        dx = np.arange(x0, x1)[None, :] - x[i]
        dy = np.arange(y0, y1)[:, None] - y[i]
        wgt = np.exp(-0.5 * (dx**2 + dy**2) / sw[i] ** 2) * (dx**2 + dy**2 <= (4 * sw[i]) ** 2)
        s, s2 = (wgt * img).sum(), sw[i] ** 2
        out[i, 0] = math.sqrt((wgt**2 * dx**2 * v).sum()) / (s - (wgt * img * dx**2).sum() / s2)
        out[i, 1] = math.sqrt((wgt**2 * dy**2 * v).sum()) / (s - (wgt * img * dy**2).sum() / s2)
        m = np.array([[(wgt * img * dx * dx).sum(), (wgt * img * dx * dy).sum()],
                      [(wgt * img * dx * dy).sum(), (wgt * img * dy * dy).sum()]]) / s
        c = m @ np.linalg.inv(s2 * np.eye(2) - m) * s2
        out[i, 2:] = c[0, 0], c[1, 1], c[0, 1]
    return out


def test_window_sigma_and_moments_stacked_equals_star_by_star():
    """The stacked (one numpy pass) windowed σ and moments equal the star-by-star
    computation, also for stars at the frame's edges and corners and for windows of
    several sizes (boxes of several sizes, chunks of the stack)."""
    from zenith_astrometry import extraction as ex

    rng = np.random.default_rng(3)
    x = np.r_[rng.uniform(20, 236, 30), 0.3, 255.2, 2.0, 128.0, 254.6]
    y = np.r_[rng.uniform(20, 236, 30), 128.0, 3.1, 0.4, 255.4, 254.9]
    sw = np.r_[rng.uniform(1.0, 4.0, 30), 1.5, 2.5, 3.3, 1.1, 2.0]
    img = render(SHAPE, x, y, np.full(len(x), 8000.0), sky=100.0, read_noise=5.0,
                 gain=2.0, rng=rng) - 100.0
    rms = np.full(SHAPE, 8.0, np.float32) + rng.uniform(0, 1, SHAPE).astype(np.float32)
    ref = _window_reference(img, rms, x, y, sw, 1.2, 2.0, (3.0, 0.1))
    old = ex.WINDOW_CHUNK
    try:
        for chunk in (old, 300):  # one pass, and a stack cut into chunks of ≈ 1 box
            ex.WINDOW_CHUNK = chunk
            sx, sy, mom = ex._window_sigma_and_moments(img, rms, x, y, sw, 1.2, 2.0,
                                                       (3.0, 0.1))
            got = np.column_stack([sx, sy, mom])
            assert np.isfinite(got).all()
            np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
    finally:
        ex.WINDOW_CHUNK = old


def test_sharp_rows_do_not_change_the_stars_measurement():
    """Single-pixel events are told before the measurement, and only the other rows are
    measured: the stars of a frame with hot pixels far from them are measured exactly as
    without them (the same detections, positions, σ, shapes); a hot pixel keeps its
    pixel's position."""
    from zenith_astrometry import extraction as ex

    rng = np.random.default_rng(8)
    x, y, f = random_field(SHAPE, 40, rng, flux_range=(3000.0, 30000.0))
    img = render(SHAPE, x, y, f, sky=150.0, read_noise=6.0, gain=2.0,
                 rng=rng).astype(np.float32)
    sub = img - 150.0
    rms = np.full(SHAPE, float(np.std(sub[sub < 30])), np.float32)
    obj, _seg0, meta = ex._detect(sub, rms, None, 3.0, 5.0, 3, True, False, 64, "sep")
    d_star = np.min(np.hypot(obj["x"][:, None] - x, obj["y"][:, None] - y), axis=1)
    assert (d_star < 1.0).all()
    hot = sub.copy()
    far = [(hx, hy) for hx, hy in rng.uniform(8, 248, (400, 2)).round()
           if np.min(np.hypot(x - hx, y - hy)) > 12][:8]
    for hx, hy in far:
        hot[int(hy), int(hx)] += 3000.0
    obj_h, _seg, _m = ex._detect(hot, rms, None, 3.0, 5.0, 3, True, False, 64, "sep")
    t0 = ex._measure_sep(sub, rms, obj, None, 3.0, None, None, 2.0, meta["noise_correlation"])
    t1 = ex._measure_sep(hot, rms, obj_h, None, 3.0, None, None, 2.0,
                         meta["noise_correlation"])
    sharp = (np.asarray(t1["flags"]) & FLAGS["sharp"]) != 0
    assert sharp.sum() == len(far) and not (np.asarray(t0["flags"]) & FLAGS["sharp"]).any()
    stars = t1[~sharp]
    assert len(stars) == len(t0)
    for c in ("x", "y", "sigma_x", "sigma_y", "a", "b", "fwhm", "flux", "flags"):
        np.testing.assert_allclose(np.asarray(stars[c], float), np.asarray(t0[c], float),
                                   rtol=1e-12, err_msg=c)
    hp = np.column_stack([t1["x"], t1["y"]])[sharp]
    assert np.abs(np.sort(hp[:, 0]) - np.sort([p[0] for p in far])).max() < 0.05


def test_mask_near_grid_points_is_the_dilated_mask():
    """The sampled mesh leaves out the grid points within the filter's half-width of a
    masked pixel: read from the masked pixels' coordinates, they are exactly those of the
    mask dilated by the (2r + 1)² box (scipy), for any frame size, radius and mask."""
    from scipy import ndimage

    from zenith_astrometry import extraction as ex

    rng = np.random.default_rng(0)
    for shape, r, k in (((300, 257), 4, 50), ((97, 130), 6, 5), ((64, 64), 2, 400),
                        ((50, 61), 9, 3), ((40, 40), 4, 0)):
        m = np.zeros(shape, bool)
        m[rng.integers(0, shape[0], k), rng.integers(0, shape[1], k)] = True
        m[:3, :5] |= k > 100  # a masked block in a corner
        st = ex.MESH_STEP
        nxs = max(1, (shape[1] - 2 * r - 1) // st + 1)
        nys = max(1, (shape[0] - 2 * r - 1) // st + 1)
        ys, xs = r + st * np.arange(nys), r + st * np.arange(nxs)
        ref = ndimage.binary_dilation(m, np.ones((2 * r + 1, 2 * r + 1), bool))[
            np.ix_(ys, xs)]
        assert (ex._near_mask(m, r, st, nys, nxs) == ref).all()
        assert ref.any() == (k > 0)


def test_pixel_stack_overflow_extracts_again_with_a_larger_stack(monkeypatch):
    """sep's pixel stack starts at its default and grows to a tenth of the frame only
    where it overflows: a frame whose isophotes overflow a small first stack gives the
    same detections as with a stack large enough from the start."""
    import sep

    from zenith_astrometry import extraction as ex

    rng = np.random.default_rng(4)
    x, y, f = random_field(SHAPE, 30, rng, flux_range=(20000.0, 200000.0))
    img = render(SHAPE, x, y, f, sky=100.0, read_noise=5.0, gain=2.0, rng=rng)
    ref = extract(img, fwhm=3.0)
    orig, calls = sep.extract, []

    def spy(*a, **k):
        calls.append(1)
        return orig(*a, **k)

    monkeypatch.setattr(sep, "extract", spy)
    monkeypatch.setattr(ex, "PIXSTACK", 30)  # smaller than a bright star's isophote
    t = extract(img, fwhm=3.0)
    assert len(calls) == 2  # overflowed, then extracted with a tenth of the frame
    assert len(t) == len(ref) >= 20
    for c in ("x", "y", "sigma_x", "flux", "flags"):
        np.testing.assert_allclose(np.asarray(t[c], float), np.asarray(ref[c], float),
                                   rtol=1e-12, err_msg=c)
