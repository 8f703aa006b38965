"""The seed paper's error analysis (design note, section 3, "the paper's four error factors").

For each error factor (turntable Δβ, optical-axis tilt ΔΛ/ΔΦ, focal Δf, principal point
Δx′/Δy′), the physical optical-axis offset and composites, prints every star's image-coordinate
change dx = x(with the error) − x(without) per turntable position, first order (analytic
Jacobian) and exact (difference of the full model), with the largest |dx|, |dy| and the
largest fluctuation about the mean per case; writes one quiver plot (PNG) per case into
--out. Pixels are 0-based, x the column.
"""

from __future__ import annotations

import logging
import os
import sys

from zenith_astrometry import atomic
from zenith_astrometry.commands import number

log = logging.getLogger(__name__)

#: the paper's figures (design note section 3), for the comparison printed at the end
PAPER_FIGURES = {
    "focal_1mm": {"max_abs_dx": 4.01, "max_abs_dy": 3.68, "fluct_dx": 2.38, "fluct_dy": 3.04},
    "turntable_2arcmin": {"max_abs_dx": 1.28, "max_abs_dy": 1.40, "fluct_dx": 1.06,
                          "fluct_dy": 1.41},
}


def add_arguments(parser) -> None:
    parser.add_argument("--scenario", choices=["paper"], default="paper",
                        help="the simulation set-up (default and only choice: the paper's: "
                        "108°E 33°N, f = 600 mm, 9 µm, 4096×4096, 8 positions 0°…315°)")
    parser.add_argument("--stars", choices=["auto", "synthetic", "catalog"], default="auto",
                        help="star field: real catalogue stars at --time (needs the catalogue "
                        "store), a fixed-seed synthetic field, or auto (catalogue where the "
                        "store is present, else synthetic; the default)")
    parser.add_argument("--time", default=None,
                        help="instant of the catalogue field (ISO, UTC; default "
                        "2017-07-15T15:00:00, a night of the paper's July 2017 observations)")
    parser.add_argument("--mag-limit", type=number(-2, 25, unit="mag"), default=None,
                        help="faintest catalogue magnitude (default: the store's own limit)")
    parser.add_argument("--seed", type=number(0, 2**32 - 1, integer=True),
                        default=2017, help="seed of the synthetic field")
    parser.add_argument("--n-synthetic", type=number(1, 10**6, integer=True), default=267,
                        help="directions of the synthetic field (267 ≈ 170 on the sensor)")
    parser.add_argument("--cases", default=None,
                        help="comma-separated case names to run (default all; see docs/cli.md)")
    parser.add_argument("--out", default=None,
                        help="folder for the quiver plots (one PNG per case) and errors.json; "
                        "nothing is written without it")
    parser.add_argument("--rows", type=number(0, integer=True), default=None,
                        help="per-star rows printed per case (default all; 0: summaries only)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON document (see docs/cli.md, section errors)")


def _field(args, model):
    from zenith_astrometry import error_analysis as ea
    from zenith_astrometry.exceptions import CatalogError

    if args.stars in ("auto", "catalog"):
        try:
            return ea.catalog_field(model, time=args.time, mag_limit=args.mag_limit)
        except (ImportError, AttributeError, CatalogError) as exc:
            if args.stars == "catalog":
                if isinstance(exc, CatalogError):
                    raise
                raise CatalogError(f"the catalogue is not available in this build ({exc})")\
                    from exc
            log.warning("catalogue stars unavailable (%s); using the synthetic field", exc)
    return ea.synthetic_field(model, n=args.n_synthetic, seed=args.seed)


def build_document(model, field_, results, bounds, plots=None) -> dict:
    """The JSON document of ``errors`` (keys documented in docs/cli.md, section errors)."""
    cases = []
    for r in results:
        st = r.stats()
        c = r.case
        rx, ry = r.remainder
        entry = {
            "name": c.name,
            "description": c.description,
            "kind": c.kind,
            "parts": list(c.parts),
            "parameters": c.factors.as_dict(),
            "stars": [
                {"id": str(i), "position": int(p), "rotation_deg": float(b),
                 "x": float(x), "y": float(y), "dx": float(dx), "dy": float(dy),
                 "dx_exact": float(ex), "dy_exact": float(ey),
                 "remainder_x": float(a), "remainder_y": float(b2)}
                for i, p, b, x, y, dx, dy, ex, ey, a, b2 in zip(
                    r.ids, r.position, r.rotation_deg, r.x, r.y, r.dx, r.dy, r.dx_exact,
                    r.dy_exact, rx, ry)
            ],
        }
        entry.update(st)
        entry["positions"] = r.position_stats()
        if c.name in PAPER_FIGURES:
            entry["paper"] = PAPER_FIGURES[c.name]
        cases.append(entry)
    return {
        "cases": cases,
        "scenario": "paper",
        "camera": {
            "lon_deg": model.lon_deg, "lat_deg": model.lat_deg, "focal_mm": model.focal_mm,
            "pixel_um": model.pixel_um, "focal_px": model.focal_px, "width": model.width,
            "height": model.height, "xc": model.xc, "yc": model.yc,
            "theta0_deg": model.theta0_deg, "sense": model.sense, "parity": model.parity,
        },
        "star_field": {"source": field_.source, "n_field": len(field_.ids), **field_.meta},
        "bounds": bounds,
        "plots": plots or [],
    }


def _fmt(v, w=9, p=4):
    return f"{v:{w}.{p}f}"


def print_tables(results, bounds, field_, rows, out=None) -> None:
    w = (out or sys.stdout).write
    src = field_.source
    w(f"Star field: {src}"
      + (f" (seed {field_.meta.get('seed')}, {len(field_.ids)} directions, uniform in the "
         f"tangent plane within {field_.meta.get('radius_deg'):.3f}° of the zenith)"
         if src == "synthetic" else
         f" ({len(field_.ids)} catalogue stars at {field_.meta.get('time_utc')} UTC)")
      + "\n")
    w("dx = x(with the error) − x(without); first order from the analytic Jacobian, "
      "'exact' from the full model; pixels 0-based, x = column.\n\n")
    for r in results:
        c = r.case
        st = r.stats()
        w(f"== {c.name}: {c.description}\n")
        n = len(r.dx) if rows is None else min(rows, len(r.dx))
        if n:
            w(f"{'star':>10} {'pos':>3} {'x':>9} {'y':>9} {'dx':>9} {'dy':>9} "
              f"{'dx_exact':>9} {'dy_exact':>9}\n")
            for i in range(n):
                w(f"{r.ids[i]:>10} {r.position[i]:3d} {_fmt(r.x[i], 9, 2)} {_fmt(r.y[i], 9, 2)}"
                  f" {_fmt(r.dx[i])} {_fmt(r.dy[i])} {_fmt(r.dx_exact[i])}"
                  f" {_fmt(r.dy_exact[i])}\n")
            if n < len(r.dx):
                w(f"   … {len(r.dx) - n} more rows (--rows)\n")
        w("  per position (pos, β, n, max|dx|, max|dy|, fluct dx, fluct dy, mean dx, mean dy):\n")
        for p in r.position_stats():
            w(f"    {p['position']:d} {p['rotation_deg']:6.1f}° {p['n_stars']:4d} "
              f"{p['max_abs_dx']:8.4f} {p['max_abs_dy']:8.4f} {p['fluct_dx']:8.4f} "
              f"{p['fluct_dy']:8.4f} {p['mean_dx']:8.4f} {p['mean_dy']:8.4f}\n")
        w(f"  {st['n_stars']} star images; largest |dx|, |dy| = {st['max_abs_dx']:.4f}, "
          f"{st['max_abs_dy']:.4f} px (exact {st['max_abs_dx_exact']:.4f}, "
          f"{st['max_abs_dy_exact']:.4f}); largest fluctuation about the mean = "
          f"{st['fluct_dx']:.4f}, {st['fluct_dy']:.4f} px\n")
        w(f"  second-order remainder (exact − first order): max {st['remainder_max_px']:.3e} px;"
          f" estimate ½ΔpᵀHΔp: max {st['second_order_max_px']:.3e} px; their difference "
          f"{st['third_order_max_px']:.1e} px\n")
        if st.get("spread_bound_px") is not None:
            w(f"  spread about the pivot's shift (per frame): max {st['spread_about_pivot_px']:.4f}"
              f" px; bound F·(|ΔΛ sin Φ|·ρ + |ω⊥|·ρ²) + 2·second order = "
              f"{st['spread_bound_px']:.4f} px\n")
        w("\n")
    # Summary and the paper's figures.
    w("== summary (px): case, largest |dx|, |dy|, fluctuation dx, dy (all positions pooled),"
      " largest per-position fluctuation dx, dy, second-order remainder\n")
    for r in results:
        st = r.stats()
        ps = r.position_stats()
        pfx = max(p["fluct_dx"] for p in ps)
        pfy = max(p["fluct_dy"] for p in ps)
        w(f"  {r.case.name:26s} {st['max_abs_dx']:8.4f} {st['max_abs_dy']:8.4f} "
          f"{st['fluct_dx']:8.4f} {st['fluct_dy']:8.4f}   {pfx:8.4f} {pfy:8.4f} "
          f"{st['remainder_max_px']:9.2e}\n")
    w("\n== next to the paper's figures and the bounds of the stated geometry (px)\n")
    by = {r.case.name: r.stats() for r in results}
    for name, fig in PAPER_FIGURES.items():
        if name not in by:
            continue
        st = by[name]
        w(f"  {name}: here max |dx|, |dy| = {st['max_abs_dx']:.2f} / {st['max_abs_dy']:.2f}, "
          f"fluct {st['fluct_dx']:.2f} / {st['fluct_dy']:.2f}; paper "
          f"{fig['max_abs_dx']:.2f} / {fig['max_abs_dy']:.2f}, fluct "
          f"{fig['fluct_dx']:.2f} / {fig['fluct_dy']:.2f}\n")
    for k, v in bounds.items():
        w(f"  bound {k}: {v:.3f}\n")
    w("  (see docs/error-analysis.md and benchmarks/paper_figures.py for the readings of the "
      "paper's set-up)\n")


def quiver_plot(model, result, path) -> None:
    """One PNG of a case's displacement field: :func:`zenith_astrometry.plots.plot_error_field`
    (kept here as an alias for one release)."""
    from zenith_astrometry import plots

    plots.plot_error_field(model, result, path)


def run(args) -> int:
    from zenith_astrometry import error_analysis as ea
    from zenith_astrometry.atomic import json_text
    from zenith_astrometry.commands import emit_json, progress
    from zenith_astrometry.exceptions import InputError

    if args.rows is not None and args.rows < 0:
        raise InputError("--rows must be 0 or positive")
    model = ea.paper_model()
    field_ = _field(args, model)
    cases = ea.paper_cases()
    if args.cases:
        wanted = [c.strip() for c in args.cases.split(",") if c.strip()]
        known = {c.name for c in cases}
        unknown = [w for w in wanted if w not in known]
        if unknown or not wanted:
            raise InputError(f"unknown case(s) {', '.join(unknown) or '(none given)'}; the cases "
                             f"are {', '.join(c.name for c in cases)}")
        cases = [c for c in cases if c.name in wanted]
    from tqdm import tqdm

    with tqdm(total=len(cases), desc="errors", unit="case", file=sys.stderr,
              disable=None if progress(args) else True) as bar:
        results = ea.analyse(model, field_, cases,
                             progress=lambda done, total: bar.update(1))
    bounds = ea.per_axis_bounds(model, ea.Factors(dfocal_mm=1.0, dbeta_arcsec=120.0))
    bounds = {
        "focal_1mm_per_axis_px": bounds["focal_per_axis_px"],
        "focal_1mm_corner_px": bounds["focal_corner_px"],
        "turntable_2arcmin_per_axis_px": bounds["turntable_per_axis_px"],
        "turntable_2arcmin_corner_px": bounds["turntable_corner_px"],
    }
    plots = []
    if args.out:
        if os.path.exists(args.out) and not os.path.isdir(args.out):
            raise InputError(f"--out {args.out} exists and is not a folder")
        os.makedirs(args.out, exist_ok=True)
        for r in results:
            path = os.path.join(args.out, f"errors_{r.case.name}.png")
            quiver_plot(model, r, path)
            plots.append(path)
        log.info("wrote %d quiver plots into %s", len(plots), args.out)
    doc = build_document(model, field_, results, bounds, plots)
    if args.out:
        atomic.write_text(os.path.join(args.out, "errors.json"), json_text(doc, indent=None))
    if args.json:
        emit_json(doc)
    else:
        print_tables(results, bounds, field_, args.rows)
    return 0
