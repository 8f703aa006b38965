"""The main job: simulate one paper-like cycle and reduce it through the whole chain.

``run_demo(out_dir)`` simulates the ``paper`` scenario (docs/simulator.md: 4096², 16 frames,
8 positions clockwise and counter-clockwise, the paper's Table 5 errors, a 3″ axis tilt with
tiltmeters, anomalous refraction, time-tag jitter, real Gaia DR3 stars), reduces the frames
exactly as a user would reduce real ones (header → extraction → identification → apparent
places at mid-exposure with the header's refraction → compensator over the cycle → TAN
comparison), and writes the station fix beside the simulated truth and the TAN-based fix,
plots and a Markdown report. Nothing of the truth is used by the reduction: the truth is read
only to compare.

Pixels are 0-based with x the column; angles in degrees unless a name says ``_arcsec``.
"""

from __future__ import annotations

import logging
import math
import os
import time

import numpy as np

from zenith_astrometry import atomic
from zenith_astrometry.camera import wrap_lon

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_SEED", "run_demo"]

#: the seed of the demo's cycle (any seed works; this one is the README's figures)
DEFAULT_SEED = 1


def _report(summary, red, truth, plots, out_dir):
    sol = red.solution
    t, f, tf = summary["truth"], summary["fix"], summary["tan_fix"]
    cphi = math.cos(math.radians(t["lat_deg"]))
    e_lat = (f["lat_deg"] - t["lat_deg"]) * 3600
    e_lon = float(wrap_lon(f["lon_deg"] - t["lon_deg"])) * 3600 * cphi
    lines = [
        "# zenith_astrometry demo: one simulated paper-like cycle",
        "",
        f"Scenario `paper` (seed {truth['seed']}): {truth['description']}",
        "",
        "| | Φ (deg) | Λ (deg) | σ_Φ (″) | σ_Λ cos Φ (″) | Φ − truth (″) | (Λ − truth) cos Φ (″) |",
        "|---|---|---|---|---|---|---|",
        f"| truth (astronomical) | {t['lat_deg']:.7f} | {t['lon_deg']:.7f} | | | | |",
        f"| fix (physical model) | {f['lat_deg']:.7f} | {f['lon_deg']:.7f} | "
        f"{f['sigma_lat_arcsec']:.3f} | {f['sigma_lon_arcsec']:.3f} | {e_lat:+.3f} | "
        f"{e_lon:+.3f} |",
    ]
    if tf.get("lat_deg") is not None:
        lines.append(f"| TAN-based fix | {tf['lat_deg']:.7f} | {tf['lon_deg']:.7f} | | | "
                     f"{(tf['lat_deg'] - t['lat_deg']) * 3600:+.3f} | "
                     f"{float(wrap_lon(tf['lon_deg'] - t['lon_deg'])) * 3600 * cphi:+.3f} |")
    lines += [
        "",
        f"Pulls: {e_lat / f['sigma_lat_arcsec']:+.2f} σ (Φ), "
        f"{e_lon / f['sigma_lon_arcsec']:+.2f} σ (Λ). Wall time {summary['wall_s']:.1f} s "
        f"(simulation {summary['timing']['simulate_s']:.1f} s, reduction "
        f"{summary['timing']['reduce_s']:.1f} s).",
    ]
    from zenith_astrometry.budget import report_lines

    tan = red.tan
    lines += report_lines(sol, tan.fix if tan is not None else None)
    lines += [
        "",
        f"Stars used {sol.n_stars} in {len(sol.frames)} frames, rejected "
        f"{len(sol.rejected)}; residual rms {sol.rms_px:.3f} px per axis; per-frame error "
        f"component σ_f = {sol.frame_sigma_arcsec:.3f}″ (simulated anomalous refraction "
        f"{truth['errors']['anomalous_refraction_arcsec']}″ per axis).",
        "",
        "## Fitted error parameters against the truth",
        "",
        "| parameter | fitted | σ | truth | unit |",
        "|---|---|---|---|---|",
    ]
    cam = truth["camera"]
    truth_err = {"dfocal": cam["focal_mm"] - cam["focal_mm_nominal"],
                 "dxc": cam["xc"] - (cam["width"] - 1) / 2,
                 "dyc": cam["yc"] - (cam["height"] - 1) / 2,
                 "dbeta_rms": float(np.sqrt(np.mean([fr["dbeta_arcsec"] ** 2
                                                     for fr in truth["frames"]])))}
    for r in sol.error_table():
        tv = truth_err.get(str(r["key"]))
        lines.append(f"| {r['parameter']} | {r['value']:.4g} | {r['sigma']:.2g} | "
                     f"{'' if tv is None else f'{tv:.4g}'} | {r['unit']} |")
    lines += ["", "## Solver notes", ""] + [f"- {n}" for n in sol.notes]
    lines += ["", "## Figures", ""]
    for name, p in plots.items():
        lines.append(f"![{name}]({os.path.basename(p)})")
    lines += ["", f"Annotated frames, their `.head`/`.wcs` sidecars, `fix.json` and the "
              f"cycle's own plots: `{os.path.relpath(summary['reduced_dir'], out_dir)}/` "
              f"(refraction: {', '.join(red.provenance['refraction_sources'])})."]
    path = os.path.join(out_dir, "report.md")
    atomic.write_text(path, "\n".join(lines) + "\n")
    return path


def run_demo(out_dir, seed: int = DEFAULT_SEED, size: int | None = None, progress=True,
             keep_frames=True, overrides=None, eop=None) -> dict:
    """Simulate the paper cycle, reduce it, compare with the truth; write report and plots.

    ``size`` runs the same field on smaller frames; ``overrides`` changes scenario settings
    (e.g. ``{"positions": 8, "direction": "cw"}`` for a quicker test cycle). ``eop``: a
    user's IERS file (``--eop``, as every reducing command): the cycle is simulated and
    reduced with its UT1−UTC and polar motion (checked before anything is simulated).

    Returns the summary dict printed by ``zenith-astrometry demo --json`` (docs/cli.md):
    ``truth``, ``fix``, ``tan_fix``, ``wall_s`` and the extra keys documented there.
    """
    from zenith_astrometry import chain
    from zenith_astrometry.apparent import use_eop_file
    from zenith_astrometry.simulate import scenario, simulate_cycle

    t0 = time.perf_counter()
    options = chain.ChainOptions(progress=progress, eop=eop)   # the IERS file checked first
    os.makedirs(out_dir, exist_ok=True)
    sim_dir = os.path.join(out_dir, "frames")
    sc = scenario("paper", size=size, **(overrides or {}))
    log.info("simulating the paper cycle (%d frames, %d x %d px) into %s", sc.positions,
             sc.width, sc.height, sim_dir)
    with use_eop_file(options.eop):
        cyc = simulate_cycle(sc, sim_dir, seed=seed, progress=progress)
    t1 = time.perf_counter()
    log.info("reducing %d frames", len(cyc.files))
    from zenith_astrometry.plots import plot_fix_per_frame, plot_residual_quiver

    reduced_dir = os.path.join(out_dir, "annotated")
    red = chain.reduce_cycle(cyc.files, reduced_dir, options)
    t2 = time.perf_counter()
    truth = cyc.truth
    sol = red.solution
    st = sol.station()
    tan_fix = ((red.tan.fix if red.tan is not None else None) or {})
    summary = {
        "truth": {"lat_deg": truth["station"]["lat_deg"], "lon_deg": truth["station"]["lon_deg"]},
        "fix": {"lat_deg": st["lat_deg"], "lon_deg": st["lon_deg"],
                "sigma_lat_arcsec": st["sigma_lat_arcsec"],
                "sigma_lon_arcsec": st["sigma_lon_arcsec"]},
        "tan_fix": {"lat_deg": tan_fix.get("lat_deg"), "lon_deg": tan_fix.get("lon_deg")},
    }
    cphi = math.cos(math.radians(summary["truth"]["lat_deg"]))
    err_lat = (st["lat_deg"] - summary["truth"]["lat_deg"]) * 3600
    err_lon = float(wrap_lon(st["lon_deg"] - summary["truth"]["lon_deg"])) * 3600 * cphi
    summary["error_arcsec"] = {"lat": err_lat, "lon": err_lon}
    summary["pull"] = {"lat": err_lat / st["sigma_lat_arcsec"],
                       "lon": err_lon / st["sigma_lon_arcsec"]}
    summary["dov"] = sol.dov()
    summary["truth_dov"] = {"xi_arcsec": truth["station"]["xi_arcsec"],
                            "eta_arcsec": truth["station"]["eta_arcsec"]}
    summary["n_stars"] = sol.n_stars
    summary["n_rejected"] = len(sol.rejected)
    summary["rms_px"] = sol.rms_px
    summary["n_frames"] = len(sol.frames)
    summary["skipped"] = red.skipped
    summary["annotated"] = [red.outputs[f.key] for f in red.frames if f.key in red.outputs]
    summary["reduced_dir"] = reduced_dir
    summary["refraction_sources"] = red.provenance["refraction_sources"]
    summary["eop"] = options.eop
    plots = {"residuals_quiver": plot_residual_quiver(
                 sol, os.path.join(out_dir, "residuals_quiver.png")),
             "fix_per_frame": plot_fix_per_frame(
                 sol, os.path.join(out_dir, "fix_per_frame.png"), red.tan,
                 reference=(truth["station"]["lon_deg"], truth["station"]["lat_deg"]))["path"]}
    t3 = time.perf_counter()
    summary["wall_s"] = t3 - t0
    summary["timing"] = {"simulate_s": t1 - t0, "reduce_s": t2 - t1, "report_s": t3 - t2}
    summary["plots"] = plots
    summary["report"] = _report(summary, red, truth, plots, out_dir)
    summary["wall_s"] = time.perf_counter() - t0
    fixdoc = sol.to_dict()
    fixdoc["tan"] = red.tan.to_dict() if red.tan is not None else None
    atomic.write_json(os.path.join(out_dir, "demo.json"), {**summary, "solution": fixdoc})
    if not keep_frames:
        for f in cyc.files:
            os.unlink(f)
    return summary
