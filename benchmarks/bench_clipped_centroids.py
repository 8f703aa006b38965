"""Centroids of faint elongated stars on an 8-bit sky clipped at 0 against the truth and the
Cramér–Rao bound of the censored, quantised pixel model, for both extraction engines
(issue 11: the wide-lens frames feb16/2 and /3; docs/frames.md, "Measured on the real
frames").

A 1392 × 1040 frame of elliptical Gaussian stars (σ 6.5 × 3.0 px at −65°, fluxes
300–5,000 ADU on a 70-px grid), the sky and noise of ``tests/test_centroid_clipped.py``
(−0.53 ADU, σ 1.87 ADU, rounded and clipped to 0…255); per flux bin (the same stars for
both engines) the rms error per axis, the bound and the stated σ.

    python benchmarks/bench_clipped_centroids.py [--seed 1]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import test_centroid_clipped as tc  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    warnings.simplefilter("ignore")
    from scipy.spatial import cKDTree

    from zenith_astrometry.extraction import extract
    from zenith_astrometry.frames import frame_from_image

    rng = np.random.default_rng(args.seed)
    h, w = 1040, 1392
    gx, gy = np.meshgrid(np.arange(50.0, w - 50, 70.0), np.arange(50.0, h - 50, 70.0))
    xs = gx.ravel() + rng.uniform(-0.5, 0.5, gx.size)
    ys = gy.ravel() + rng.uniform(-0.5, 0.5, gy.size)
    flux = 10 ** rng.uniform(math.log10(300.0), math.log10(5000.0), xs.size)
    img = np.full((h, w), tc.SKY)
    r = 30
    for x0, y0, f in zip(xs, ys, flux):
        xa, ya = int(x0) - r, int(y0) - r
        yy, xx = np.mgrid[ya:ya + 2 * r + 1, xa:xa + 2 * r + 1]
        img[ya:ya + 2 * r + 1, xa:xa + 2 * r + 1] += tc._profile(xx - x0, yy - y0, f)[0]
    data = np.clip(np.round(img + rng.normal(0.0, tc.NOISE, img.shape)), 0, 255).astype(
        np.uint8)
    mgrid, jgrid = tc._fisher_per_pixel()
    crb = np.array([tc._crb(x, y, f, mgrid, jgrid) for x, y, f in zip(xs, ys, flux)])
    print(f"{len(xs)} stars, {100 * (data == 0).mean():.0f} % of the pixels 0")
    print("| engine | flux ADU | n | rms error x / y px | bound x / y px | ratio x / y "
          "| stated σ x px |")
    print("|---|---|---|---|---|---|---|")
    for method in ("sep", "photutils"):
        det = extract(frame_from_image(data), method=method)
        d, j = cKDTree(np.column_stack([det["x"], det["y"]])).query(np.column_stack([xs, ys]))
        ok = d < 5
        ex = np.asarray(det["x"], float)[j] - xs
        ey = np.asarray(det["y"], float)[j] - ys
        sx = np.asarray(det["sigma_x"], float)[j]
        for lo, hi in ((300, 600), (600, 1200), (1200, 2500), (2500, 5000)):
            b = ok & (flux >= lo) & (flux < hi)
            if b.sum() < 5:
                continue
            rx, ry = np.sqrt(np.mean(ex[b] ** 2)), np.sqrt(np.mean(ey[b] ** 2))
            cx, cy = np.sqrt(np.mean(crb[b, 0] ** 2)), np.sqrt(np.mean(crb[b, 1] ** 2))
            print(f"| {method} | {lo}–{hi} | {b.sum()} | {rx:.3f} / {ry:.3f} | "
                  f"{cx:.3f} / {cy:.3f} | {rx / cx:.2f} / {ry / cy:.2f} | "
                  f"{np.sqrt(np.mean(sx[b] ** 2)):.3f} |")


if __name__ == "__main__":
    main()
