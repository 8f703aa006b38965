"""Centroid accuracy against the Cramér–Rao bound, and extraction + identification speed.

  python benchmarks/bench_extraction.py [--method sep|photutils|both] [--seeds N]
      [--size 4096] [--store PATH] [--detection auto|sep|sampled|measured|both]

1. Accuracy. Isolated, pixel-integrated Gaussian stars (σ = 1.3 px, random sub-pixel
   positions) on a flat sky (B = 200 e⁻/px, read noise 5 e⁻, gain 1), Poisson noise; for
   each flux the RMS centroid error per axis against the truth, the mean stated
   ``sigma_x``/``sigma_y``, and the Cramér–Rao bound of the centroid for that flux,
   background and PSF, computed numerically from the Fisher information of the pixelised
   PSF with Poisson + read noise (``extraction.centroid_crb``, averaged over sub-pixel
   phases). Printed: error / CRB (aim ≤ 1.2) and stated σ / error (≈ 1 if the
   uncertainties are honest).
2. Speed. One SIZE × SIZE frame of the paper's camera (3.09″/px, ≈ 3.5° field) with the
   catalogue's stars to V = 10.5 around a zenith (synthetic stars of the same density if
   no catalogue store is found) and faint background stars; times of extraction and of
   identification from ``--radec`` + ``--scale`` (median of 3 runs after a warm-up).
"""

import argparse
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

from starfield import render  # noqa: E402  (tests/starfield.py: pixel-integrated stars)

from zenith_astrometry.extraction import centroid_crb, extract  # noqa: E402


def accuracy(method, seeds, sigma=1.3, sky=200.0, rn=5.0, detection="auto"):
    fluxes = [500.0, 1000.0, 2000.0, 5000.0, 20000.0, 100000.0]
    shape = (600, 600)
    gx, gy = np.meshgrid(np.arange(25, 575, 25.0), np.arange(25, 575, 25.0))
    print(f"\n[accuracy] method={method}, detection={detection}, PSF σ={sigma} px, "
          f"sky={sky} e-/px, read noise={rn} e-, {seeds} frame(s) of {gx.size} stars per flux")
    print(f"{'flux e-':>9} {'SNR':>6} {'rms err px':>11} {'CRB px':>9} {'err/CRB':>8} "
          f"{'stated/err':>10} {'found':>6}")
    rows = []
    for flux in fluxes:
        errs, stated, found, crbs, snrs = [], [], 0, [], []
        for seed in range(seeds):
            rng = np.random.default_rng(1000 + seed)
            x = gx.ravel() + rng.uniform(-0.5, 0.5, gx.size)
            y = gy.ravel() + rng.uniform(-0.5, 0.5, gy.size)
            img = render(shape, x, y, np.full(x.size, flux), sigma=sigma, sky=sky,
                         read_noise=rn, gain=1.0, rng=rng)
            t = extract(img, method=method, gain=1.0, fwhm=2.3548 * sigma,
                        **({"detection": detection} if method == "sep" else {}))
            for xi, yi in zip(x, y):
                d = np.hypot(t["x"] - xi, t["y"] - yi)
                k = int(np.argmin(d)) if len(d) else -1
                if k < 0 or d[k] > 2.0:
                    continue
                found += 1
                errs.append((t["x"][k] - xi, t["y"][k] - yi))
                stated.append((t["sigma_x"][k], t["sigma_y"][k]))
                snrs.append(t["snr"][k])
            for xi, yi in zip(x[:30], y[:30]):
                crbs.append(centroid_crb(flux, sky, sigma, read_noise=rn, gain=1.0,
                                         x0=xi - round(xi), y0=yi - round(yi)))
        errs = np.array(errs)
        rms = float(np.sqrt(np.mean(errs**2)))
        crb = float(np.sqrt(np.mean(np.array(crbs) ** 2)))
        st = float(np.sqrt(np.mean(np.array(stated) ** 2)))
        n_all = seeds * gx.size
        rows.append((flux, rms / crb))
        print(f"{flux:9.0f} {np.median(snrs):6.1f} {rms:11.4f} {crb:9.4f} {rms / crb:8.3f} "
              f"{st / rms:10.3f} {found:3d}/{n_all}")
    return rows


def speed(size, store, repeat=3):
    from zenith_astrometry.exceptions import CatalogError
    from zenith_astrometry.identify import identify_frame, inverse_gnomonic

    scale = 3.0939  # 9 µm / 600 mm
    ra0, dec0 = 300.0, 33.0  # a Xi'an (φ = 33°) zenith in Cygnus, as the seed paper
    rng = np.random.default_rng(5)
    radius = 0.5 * math.hypot(size, size) * scale / 3600 * 1.3
    try:
        from zenith_astrometry.catalog import cone

        cat = cone(ra0, dec0, radius, store=store)
        src = "catalogue store"
    except (CatalogError, ImportError) as exc:
        print(f"(no catalogue store: {exc}; using synthetic stars)")
        sys.path.insert(0, os.path.join(HERE, "..", "tests"))
        from test_identify import sky_catalog

        cat = sky_catalog(ra0, dec0, radius, int(14 * math.pi * radius**2), rng)
        src = "synthetic stars"
    from zenith_astrometry.identify import gnomonic

    xi, eta = gnomonic(cat["ra"], cat["dec"], ra0, dec0)
    F = 1 / math.radians(scale / 3600)
    rot = math.radians(37.0)
    u, v = -xi * F, eta * F  # sky as seen, then rotated
    x = (size - 1) / 2 + math.cos(rot) * u - math.sin(rot) * v
    y = (size - 1) / 2 + math.sin(rot) * u + math.cos(rot) * v
    on = (x > 5) & (x < size - 6) & (y > 5) & (y < size - 6)
    flux = 10 ** (-0.4 * (np.asarray(cat["mag"], float)[on] - 19.5))  # V 10.5: 4000 e-
    # plus faint field stars below the catalogue limit (V 10.5–13)
    nf = 3 * int(on.sum())
    fx = rng.uniform(5, size - 6, nf)
    fy = rng.uniform(5, size - 6, nf)
    ff = 10 ** (-0.4 * (rng.uniform(10.5, 13.0, nf) - 19.5))
    t0 = time.perf_counter()
    img = render((size, size), np.concatenate([x[on], fx]), np.concatenate([y[on], fy]),
                 np.concatenate([flux, ff]), sigma=1.5, sky=300.0, read_noise=8.0,
                 trail=2.0, trail_angle_deg=0.0, rng=rng)
    print(f"\n[speed] {size}×{size} frame, {int(on.sum())} {src} to V=10.5 on the frame "
          f"+ {nf} fainter stars, trailed 2 px (rendered in {time.perf_counter() - t0:.1f} s)")
    hra, hdec = (float(v) for v in inverse_gnomonic(math.radians(0.2), math.radians(-0.15),
                                                    ra0, dec0))
    times_e, times_i = [], []
    extract(img)  # warm-up
    for _ in range(repeat):
        t0 = time.perf_counter()
        det = extract(img)
        times_e.append(time.perf_counter() - t0)
    res = identify_frame(det, img.shape, radec=(hra, hdec), scale_arcsec=scale * 1.02,
                         catalog=cat)
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = identify_frame(det, img.shape, radec=(hra, hdec), scale_arcsec=scale * 1.02,
                             catalog=cat)
        times_i.append(time.perf_counter() - t0)
    print(f"extraction (sep): {np.median(times_e):.2f} s, {len(det)} detections")
    print(f"identification (--radec off by 0.25°, --scale +2 %): {np.median(times_i):.2f} s, "
          f"{res.n_matched} matched, {res.n_unmatched} unmatched, {res.n_ambiguous} "
          f"ambiguous, TAN-SIP rms {res.rms_px:.3f} px")
    try:
        load = os.getloadavg()[0]
        print(f"(load average {load:.1f} on {os.cpu_count()} cores)")
    except OSError:
        pass


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--method", choices=("sep", "photutils", "both"), default="both")
    p.add_argument("--seeds", type=int, default=2, help="frames per flux")
    p.add_argument("--size", type=int, default=4096, help="speed-test frame size (px)")
    p.add_argument("--store", help="catalogue store (default location otherwise)")
    p.add_argument("--skip-speed", action="store_true")
    p.add_argument("--detection", choices=("auto", "sep", "sampled", "measured", "both"),
                   default="auto",
                   help="sep engine's detection (both: sep, sampled and measured)")
    args = p.parse_args()
    methods = ("sep", "photutils") if args.method == "both" else (args.method,)
    dets = ("sep", "sampled", "measured") if args.detection == "both" else (args.detection,)
    for m in methods:
        for d in (dets if m == "sep" else ("auto",)):
            accuracy(m, args.seeds, detection=d)
    if not args.skip_speed:
        speed(args.size, args.store)


if __name__ == "__main__":
    main()
