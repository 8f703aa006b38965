"""Speed of the catalogue store and of the apparent-place chain.

  python benchmarks/bench_catalog.py [--store PATH] [--repeat N]

Prints: the time of a 2° cone from the tile store (ms, median over many cones at random
centres after one warm-up pass over the same cones), the stars per cone, and the time of
apparent places for 10,000 stars (s, median of a few runs after a warm-up), plus the erfa
chain against astropy frames for the same stars (max difference, mas).
"""

import argparse
import time

import numpy as np
from astropy.utils import iers

iers.conf.auto_download = False


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", help="store folder (default: the default location)")
    p.add_argument("--repeat", type=int, default=200, help="cones to time")
    args = p.parse_args()

    import astropy.units as u
    from astropy.coordinates import ITRS, EarthLocation, SkyCoord
    from astropy.table import Table
    from astropy.time import Time

    from zenith_astrometry import apparent
    from zenith_astrometry.catalog import open_store

    t0 = time.perf_counter()
    store = open_store(args.store)
    t_open = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    ra = rng.uniform(0, 360, args.repeat)
    dec = np.degrees(np.arcsin(rng.uniform(-1, 1, args.repeat)))
    for a, d in zip(ra, dec):  # warm-up: tiles verified and paged in
        store.cone(a, d, 2.0)
    times, counts = [], []
    for a, d in zip(ra, dec):
        t0 = time.perf_counter()
        t = store.cone(a, d, 2.0)
        times.append(time.perf_counter() - t0)
        counts.append(len(t))
    nstars = store.manifest["counts"]["stars"]
    print(f"store: {store.root} ({nstars} stars), open {t_open * 1e3:.1f} ms")
    print(f"2 deg cone: median {np.median(times) * 1e3:.2f} ms, "
          f"p90 {np.percentile(times, 90) * 1e3:.2f} ms (after warm-up, {args.repeat} cones), "
          f"median {np.median(counts):.0f} stars per cone")

    site = EarthLocation.from_geodetic(13.4 * u.deg, 52.5 * u.deg, 50 * u.m)
    tm = Time("2025-03-10T21:30:00", scale="utc")
    ra0, dec0 = apparent.zenith_icrs(site, tm)
    n = 10000
    r = 5.0 * np.sqrt(rng.uniform(0, 1, n))
    pa = rng.uniform(0, 2 * np.pi, n)
    sdec = dec0 + r * np.cos(pa)
    stars = Table({"ra": (ra0 + r * np.sin(pa) / np.cos(np.radians(sdec))) % 360, "dec": sdec,
                   "pmra": rng.normal(0, 30, n), "pmdec": rng.normal(0, 30, n),
                   "parallax": rng.uniform(0.2, 20, n), "rv": rng.normal(0, 30, n)})
    stars.meta["epoch"] = 2016.0
    apparent.apparent_places(stars, site, tm)  # warm-up
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        ap = apparent.apparent_places(stars, site, tm)
        runs.append(time.perf_counter() - t0)
    print(f"apparent places, {n} stars: median {np.median(runs):.4f} s (5 runs after warm-up)")
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        apparent.apparent_places(stars, site, tm, refraction={"pressure": 1000.0})
        runs.append(time.perf_counter() - t0)
    print(f"  with refraction: median {np.median(runs):.4f} s")

    t0 = time.perf_counter()
    c = SkyCoord(ra=stars["ra"] * u.deg, dec=stars["dec"] * u.deg,
                 pm_ra_cosdec=stars["pmra"] * u.mas / u.yr, pm_dec=stars["pmdec"] * u.mas / u.yr,
                 distance=(stars["parallax"] * u.mas).to(u.pc, u.parallax()),
                 radial_velocity=stars["rv"] * u.km / u.s,
                 obstime=Time(2016.0, format="jyear", scale="tcb"))
    v = c.apply_space_motion(new_obstime=tm).transform_to(
        ITRS(obstime=tm, location=site)).cartesian.xyz.value.T
    t_astropy = time.perf_counter() - t0
    lon = np.degrees(np.arctan2(v[:, 1], v[:, 0]))
    lat = np.degrees(np.arctan2(v[:, 2], np.hypot(v[:, 0], v[:, 1])))
    from zenith_astrometry.catalog.store import angular_distance_deg

    d = angular_distance_deg(ap["lon"], ap["lat"], lon, lat) * 3.6e6
    print(f"astropy frames route for the same stars: {t_astropy:.3f} s; "
          f"max difference {d.max():.6f} mas, median {np.median(d):.6f} mas")


if __name__ == "__main__":
    main()
