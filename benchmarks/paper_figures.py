"""Which reading of the seed paper's set-up reproduces its error figures?

Run: ``PYTHONPATH=. python benchmarks/paper_figures.py``

The paper reports, for Δf = 1 mm, largest |Δx|, |Δy| ≈ 4.01 / 3.68 px and "maximum
fluctuation about the mean" 2.38 / 3.04 px; for the turntable error (Δβ = 2′) 1.28 / 1.40 px
and 1.06 / 1.41 px. The stated geometry (f = 600 mm, 9 µm, 4096 × 4096 px, pivot at the
centre) bounds the per-axis displacements by (W/2)·Δf/f = 3.41 px and (W/2)·Δβ = 1.19 px.

Part 1 evaluates readings of the set-up with the full camera model (exact differences,
8 positions 0°…315°, a fixed-seed synthetic field of the paper camera's density, ≈ 170 stars
per 4096² px); part 2 is model-free: what the paper's eight figures imply about the star
offsets they were computed from, and whether they are consistent with each other.
Statistics as in ``errors``: largest |d| and largest |d − mean d| over all star images of
the case (all positions pooled).
"""

from __future__ import annotations

import numpy as np

from zenith_astrometry import error_analysis as ea
from zenith_astrometry.camera import ARCSEC, FrameState, enu_matrix, vector_to_lonlat

PAPER = {"focal": (4.01, 3.68, 2.38, 3.04), "turntable": (1.28, 1.40, 1.06, 1.41)}
DENSITY = 170.0 / 4096**2          # stars per px² (the paper camera's ≈ 170 per frame)
SEED = 2017


def field_disc(model, radius_px, seed=SEED):
    """Uniform directions in the tangent plane about the zenith within radius_px·(1/F)."""
    n = max(1, round(DENSITY * np.pi * radius_px**2))
    rng = np.random.default_rng(seed)
    r = radius_px / model.focal_px * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    m = enu_matrix(model.lon_deg, model.lat_deg)
    v = m[2] + (r * np.cos(a))[:, None] * m[0] + (r * np.sin(a))[:, None] * m[1]
    lon, lat = vector_to_lonlat(v)
    return ea.StarField(np.array([f"S{i}" for i in range(n)]), lon, lat, "synthetic")


def field_box(model, half_deg, seed=SEED):
    """Uniform in (L, B) within ±half_deg of the zenith in both (L not scaled by cos B)."""
    area_px = (2 * half_deg * np.pi / 180 * model.focal_px) ** 2 * np.cos(np.radians(33.0))
    n = round(DENSITY * area_px)
    rng = np.random.default_rng(seed)
    lon = model.lon_deg + rng.uniform(-half_deg, half_deg, n)
    lat = model.lat_deg + rng.uniform(-half_deg, half_deg, n)
    return ea.StarField(np.array([f"S{i}" for i in range(n)]), lon, lat, "synthetic")


def stats(dx, dy):
    return (np.max(np.abs(dx)), np.max(np.abs(dy)), np.max(np.abs(dx - dx.mean())),
            np.max(np.abs(dy - dy.mean())))


def evaluate(model, field, factors, clip=True, positions=ea.PAPER_POSITIONS_DEG, radial=False):
    """Pooled statistics of the exact displacements over the positions."""
    dxs, dys = [], []
    for beta in positions:
        fr = FrameState(rotation_deg=beta)
        if clip:
            idx, _, _ = ea.stars_on_sensor(model, field, fr)
        else:
            idx = np.arange(len(field.ids))
        _, _, dx, dy = ea.displacement(model, field.lon[idx], field.lat[idx], fr, factors)
        dxs.append(dx)
        dys.append(dy)
    dx, dy = np.concatenate(dxs), np.concatenate(dys)
    if radial:
        d = np.hypot(dx, dy)
        return (np.max(d), np.max(d), np.max(np.abs(d - d.mean())), np.max(np.abs(d - d.mean())))
    return stats(dx, dy)


def row(label, focal, turn, note=""):
    f = " ".join(f"{v:5.2f}" for v in focal)
    t = " ".join(f"{v:5.2f}" for v in turn)
    print(f"  {label:52s} {f} | {t}  {note}")


def part1():
    base = ea.paper_model()
    F1, B2 = ea.Factors(dfocal_mm=1.0), ea.Factors(dbeta_arcsec=120.0)
    corner = np.hypot(base.width, base.height) / 2
    sensor_field = field_disc(base, corner)
    print("Part 1: readings evaluated with the camera model (exact; px)")
    print(f"  {'reading':52s} {'focal 1 mm: max dx, dy, fluct dx, dy':35s} | turntable 2′: same")
    row("the paper's figures", PAPER["focal"], PAPER["turntable"])
    try:
        cat = ea.catalog_field(base)
        row(f"catalogue stars at {cat.meta['time_utc'][:16]} ({len(cat.ids)} in the cone)",
            evaluate(base, cat, F1), evaluate(base, cat, B2))
    except Exception as exc:  # the store is optional here
        print(f"  (catalogue stars unavailable: {exc})")
    row("stated geometry, stars on the sensor (the CLI)",
        evaluate(base, sensor_field, F1), evaluate(base, sensor_field, B2))
    row("  the same, position 0 only",
        evaluate(base, sensor_field, F1, positions=[0.0]),
        evaluate(base, sensor_field, B2, positions=[0.0]))
    for p in (6.5, 12.0, 15.0):
        m = base.replace(pixel_um=p)
        fld = field_disc(m, np.hypot(m.width, m.height) / 2)
        row(f"pixel {p} µm (4096² px sensor)", evaluate(m, fld, F1), evaluate(m, fld, B2),
            "pixel size drops out in px")
    m = base.replace(theta0_deg=180.0)
    row("F with a minus sign (θ₀ = 180°)", evaluate(m, sensor_field, F1),
        evaluate(m, sensor_field, B2))
    m = base.replace(parity=-1)
    row("parity −1", evaluate(m, sensor_field, F1), evaluate(m, sensor_field, B2))
    m = base.replace(xc=-0.5, yc=-0.5)
    fld = field_disc(m, 2 * corner)
    row("distances from a corner (pivot at the corner)", evaluate(m, fld, F1),
        evaluate(m, fld, B2))
    row("radial |d| instead of per axis (|d|, |d|, fluct)",
        evaluate(base, sensor_field, F1, radial=True),
        evaluate(base, sensor_field, B2, radial=True))
    row("field radius with the corners, not clipped",
        evaluate(base, sensor_field, F1, clip=False),
        evaluate(base, sensor_field, B2, clip=False), f"(R = {corner:.0f} px)")
    fld = field_disc(base, 2406.0)
    row("field radius 2406 px (2.07°), not clipped", evaluate(base, fld, F1, clip=False),
        evaluate(base, fld, B2, clip=False))
    fld = field_box(base, 1.76)
    row("box ±1.76° in L and B, not clipped", evaluate(base, fld, F1, clip=False),
        evaluate(base, fld, B2, clip=False))
    m = base.replace(width=4812, height=4812)
    fld = field_disc(m, np.hypot(4812, 4812) / 2)
    row("sensor 4812² px (a 10.57 µm pixel for the field)", evaluate(m, fld, F1),
        evaluate(m, fld, B2))
    m = base.replace(xc=base.xc - 358.0, yc=base.yc - 160.0)
    row("pivot off the centre by (−358, −160) px", evaluate(m, sensor_field, F1),
        evaluate(m, sensor_field, B2))
    row("larger errors: Δf = 1.175 mm, Δβ = 2.35′",
        evaluate(base, sensor_field, ea.Factors(dfocal_mm=1.175)),
        evaluate(base, sensor_field, ea.Factors(dbeta_arcsec=141.0)))
    tilt = ea.Factors(dlon_arcsec=60.0, dlat_arcsec=60.0)
    row("tilt 1′ included", evaluate(base, sensor_field, F1 + tilt),
        evaluate(base, sensor_field, B2 + tilt))
    row("focal 1 mm + turntable 1′ (both columns)",
        evaluate(base, sensor_field, F1 + ea.Factors(dbeta_arcsec=60.0)),
        evaluate(base, sensor_field, F1 + ea.Factors(dbeta_arcsec=60.0)),
        "bound 2048·(Δf/f + Δβ) = 4.01")
    b = ea.per_axis_bounds(base, F1 + B2)
    print(f"  bounds: focal per axis {b['focal_per_axis_px']:.3f}, corner "
          f"{b['focal_corner_px']:.3f}; turntable per axis {b['turntable_per_axis_px']:.3f}, "
          f"corner {b['turntable_corner_px']:.3f}")


def part2():
    """Model-free: focal d = (X, Y)·Δf/f and turntable d = (−Y, X)·Δβ of the same stars."""
    kf, kb = 1.0 / 600.0, 120.0 * ARCSEC
    fmx, fmy, ffx, ffy = PAPER["focal"]
    tmx, tmy, tfx, tfy = PAPER["turntable"]
    print("\nPart 2: what the paper's figures imply (model-free)")
    print(f"  focal dx ∝ X and turntable dy ∝ X (the same stars): ratio must be "
          f"(Δf/f)/Δβ = {kf / kb:.3f}")
    for lab, a, b in (("max: focal |dx| / turntable |dy|", fmx, tmy),
                      ("max: focal |dy| / turntable |dx|", fmy, tmx),
                      ("fluct: focal dy / turntable dx", ffy, tfx),
                      ("fluct: focal dx / turntable dy", ffx, tfy)):
        print(f"    {lab:38s} {a:5.2f} / {b:5.2f} = {a / b:6.3f}"
              f"{'   consistent' if abs(a / b / (kf / kb) - 1) < 0.01 else '   INCONSISTENT'}")
    print(f"  star offsets from the rotation centre implied: max |X| = {fmx / kf:.0f} "
          f"(focal) / {tmy / kb:.0f} (turntable) px, max |Y| = {fmy / kf:.0f} / "
          f"{tmx / kb:.0f} px; the sensor's half-width is 2048 px")
    print(f"  exceedance over the per-axis bound: focal {fmx / 3.4133:.3f}, {fmy / 3.4133:.3f};"
          f" turntable {tmy / 1.19148:.3f}, {tmx / 1.19148:.3f} (same factors: geometry, not "
          "error size)")
    # With fluct = max|d − mean|, the extreme star on the + side and mean > 0:
    xm, ym = (fmx - ffx) / kf, (fmy - ffy) / kf
    print(f"  if fluct = max|d − mean d|: mean X = {xm:.0f} px, mean Y = {ym:.0f} px; star set "
          f"X ∈ [{xm - ffx / kf:.0f}, {fmx / kf:.0f}], Y ∈ [{ym - ffy / kf:.0f}, "
          f"{fmy / kf:.0f}] px")
    X = np.array([xm - ffx / kf, fmx / kf])
    Y = np.array([ym - ffy / kf, fmy / kf])
    dxt, dyt = -Y * kb, X * kb
    mx, my = -ym * kb, xm * kb
    print(f"    → turntable predicted: max |dx|, |dy| = {np.max(np.abs(dxt)):.2f} / "
          f"{np.max(np.abs(dyt)):.2f}, fluct {np.max(np.abs(dxt - mx)):.2f} / "
          f"{np.max(np.abs(dyt - my)):.2f}; paper {tmx} / {tmy}, {tfx} / {tfy}")
    print(f"  fluct is translation-invariant: max|X − mean X| = {ffx / kf:.0f} px from the focal "
          f"figure but {tfy / kb:.0f} px from the turntable figure: no single star set gives both")
    print("  pooled over positions that include 90°, 180°, 270° with the pivot at the centre of a "
          "square sensor (or an unclipped field), the star set is invariant under x → y, so "
          f"max |dx| = max |dy|: the paper's {fmx} ≠ {fmy} needs one frame or an off-centre "
          "rotation centre")
    print(f"  if fluct were the standard deviation: σ_Y = {ffy / kf:.0f} px with max |Y| = "
          f"{fmy / kf:.0f} px; a filled field has σ = half-width/√3 "
          f"(= {2048 / np.sqrt(3):.0f} px on this sensor): ruled out")


if __name__ == "__main__":
    part1()
    part2()
