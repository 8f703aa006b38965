"""Consistency of the simulator and the compensator, without images.

Builds the solver star table of a ``paper`` cycle directly from the simulator's geometry
(exact mid-exposure pixels of the catalogue stars from the true camera model, apparent
places with the header's refraction), optionally perturbed by what a real cycle has per
frame (tiltmeter noise, anomalous refraction), and fits it with ``solver.fit_cycle``. With
no perturbation the fit must reproduce the truth exactly; with the per-frame perturbations
the residual RMS must stay at the perturbation's size (≈ 0.03 px), and the pivot near the
truth.

    python benchmarks/bench_solver_on_simulator.py [--seed 1]
"""

import argparse
import math

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--noise", type=float, default=0.02,
                    help="centroid noise added to every star (px, per axis), also its sigma")
    ap.add_argument("--fit-axis", action="store_true", help="fit the optical-axis offset")
    ap.add_argument("--no-axis", action="store_true",
                    help="simulate without the optical-axis offset")
    a = ap.parse_args(argv)

    from astropy.table import Table, vstack

    from zenith_astrometry import apparent, catalog
    from zenith_astrometry import simulate as S
    from zenith_astrometry.camera import ARCSEC, CameraModel, FrameState, unit_vector
    from zenith_astrometry.exceptions import SolveError
    from zenith_astrometry.solver import fit_cycle

    sc = S.scenario("paper", **({"axis_x_arcsec": 0.0, "axis_y_arcsec": 0.0}
                                 if a.no_axis else {}))
    cam, site = sc.camera(), S._site(sc)
    plan = S._frame_plan(sc, np.random.default_rng(np.random.SeedSequence(a.seed).spawn(3)[0]))
    ra0, dec0, rad = S._cycle_cone(sc, site, plan["t_true"])
    cat = catalog.cone(ra0, dec0, rad, mag_limit=sc.mag_limit)
    from zenith_astrometry.camera import enu_matrix

    enu = enu_matrix(cam.lon_deg, cam.lat_deg)
    refr = {"pressure": sc.pressure_hpa, "temperature": sc.temperature_c,
            "humidity": sc.humidity_pct / 100}
    variants = {"exact": (False, False), "tilt noise": (True, False),
                "anomalous refraction": (False, True), "both": (True, True)}
    nominal = CameraModel(lon_deg=sc.geodetic_lon_deg, lat_deg=sc.geodetic_lat_deg,
                          focal_mm=sc.focal_mm, pixel_um=sc.pixel_um, width=sc.width,
                          height=sc.height)
    for name, (tilt_noise, ar) in variants.items():
        nrng = np.random.default_rng(a.seed + 1000)
        tabs = []
        for k in range(len(plan["rotation"])):
            t = plan["t_true"][k]
            app = apparent.apparent_places(cat, site, t, refraction=refr)
            v = unit_vector(np.asarray(app["lon"]), np.asarray(app["lat"]))
            if ar:
                de, dn = plan["ar"][k] * ARCSEC
                v = S._tangent_shift(v, enu[0], enu[1], de, dn)
            st0 = FrameState(rotation_deg=plan["rotation"][k], dbeta_arcsec=plan["dbeta"][k])
            tx, ty = S.axis_tilt_components(cam, st0, *plan["tilt_en"])
            st = FrameState(rotation_deg=plan["rotation"][k], dbeta_arcsec=plan["dbeta"][k],
                            tilt_x_arcsec=tx, tilt_y_arcsec=ty)
            x, y = cam.project_vectors(v, st)
            x = x + nrng.normal(0, a.noise, x.shape) if a.noise > 0 else x
            y = y + nrng.normal(0, a.noise, y.shape) if a.noise > 0 else y
            ok = (x > 0) & (x < sc.width - 1) & (y > 0) & (y < sc.height - 1)
            n = int(ok.sum())
            rx, ry = (tx + plan["tilt_noise"][k, 0], ty + plan["tilt_noise"][k, 1]) \
                if tilt_noise else (tx, ty)
            tabs.append(Table({"id": np.asarray(cat["id"])[ok].astype(str), "x": x[ok],
                               "y": y[ok], "sigma": np.full(n, max(a.noise, 0.002)),
                               "lon": np.asarray(app["lon"])[ok],
                               "lat": np.asarray(app["lat"])[ok], "frame": np.full(n, k),
                               "rotation": np.full(n, plan["rotation"][k]),
                               "tilt_x": np.full(n, rx), "tilt_y": np.full(n, ry)}))
        try:
            sol = fit_cycle(vstack(tabs), nominal, fit_axis=a.fit_axis,
                            geodetic=(sc.geodetic_lon_deg, sc.geodetic_lat_deg))
        except SolveError as exc:
            print(f"{name:22s} fit failed: {exc}")
            continue
        s = sol.station()
        c = math.cos(math.radians(sc.lat_deg))
        print(f"{name:22s} rms {sol.rms_px:.4f} px  pivot error "
              f"({sol.model.xc - cam.xc:+.3f}, {sol.model.yc - cam.yc:+.3f}) px  "
              f"ΔΦ {(s['lat_deg'] - sc.lat_deg) * 3600:+.4f}″  "
              f"ΔΛcosΦ {(s['lon_deg'] - sc.lon_deg) * 3600 * c:+.4f}″  "
              f"σ {s['sigma_lat_arcsec']:.4f}″  σ_f {sol.frame_sigma_arcsec:.4f}″")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
