"""Throughput of the camera model: forward (L, B) → (x, y) plus exact inverse, 10⁶ stars.

Run: ``PYTHONPATH=. python benchmarks/bench_model.py [--n 1000000] [--repeat 5]``

Prints stars per second (forward + inverse of every star counts as one star) for the
paper's camera (no distortion) and for a full model (optical-axis offset, tiltmeter
readings, k1/k2 distortion, whose inverse iterates), one frame and one frame per star (the
turntable angle varying star by star), plus the round-trip error as a check.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from zenith_astrometry.camera import CameraModel, FrameState


def stars(model, n, seed=1):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, model.width - 1, n)
    y = rng.uniform(0, model.height - 1, n)
    return model.replace(k1=0.0, k2=0.0).unproject(x, y)


def bench(model, frame, lon, lat, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        x, y = model.project(lon, lat, frame)
        lon2, lat2 = model.unproject(x, y, frame)
        best = min(best, time.perf_counter() - t0)
    x2, y2 = model.project(lon2, lat2, frame)
    err = float(np.nanmax(np.hypot(x2 - x, y2 - y)))
    return best, err


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    paper = CameraModel(lon_deg=108.0, lat_deg=33.0)
    full = CameraModel(lon_deg=108.0, lat_deg=33.0, parity=-1, theta0_deg=12.0,
                       axis_x_arcsec=60.0, axis_y_arcsec=-40.0, k1=0.02, k2=-0.3,
                       ppx=2050.0, ppy=2040.0)
    n = args.n
    rng = np.random.default_rng(2)
    per_star = FrameState(rotation_deg=45.0 * rng.integers(0, 8, n), dbeta_arcsec=5.0,
                          tilt_x_arcsec=3.0, tilt_y_arcsec=-2.0)
    one = FrameState(rotation_deg=45.0, tilt_x_arcsec=3.0, tilt_y_arcsec=-2.0)
    print(f"forward + inverse, {n} stars, best of {args.repeat}")
    for label, model in (("paper model (no distortion)", paper),
                         ("full model (axis offset, tilt, k1/k2)", full)):
        lon, lat = stars(model, n)
        for flabel, frame in (("one frame", one), ("frame per star", per_star)):
            t, err = bench(model, frame, lon, lat, args.repeat)
            print(f"  {label:40s} {flabel:15s} {n / t:12.3e} stars/s  ({t:.3f} s; "
                  f"round trip ≤ {err:.1e} px)")


if __name__ == "__main__":
    main()
