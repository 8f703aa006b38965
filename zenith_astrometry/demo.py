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

import json
import logging
import math
import os
import time

import numpy as np

from zenith_astrometry.camera import wrap_lon
from zenith_astrometry.exceptions import SolveError

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_SEED", "reduce_cycle_files", "run_demo"]

#: the seed of the demo's cycle (any seed works; this one is the README's figures)
DEFAULT_SEED = 1


def _progress(iterable, desc, enabled, total=None):
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, unit="frame", disable=not enabled, leave=False,
                total=total)


def _reduce_one(job):
    """One frame through :func:`zenith_astrometry.reduce.frame_stars` (header → extraction →
    identification → apparent places with the header's refraction): a solver star table."""
    from zenith_astrometry import reduce

    k, path = job
    try:
        fs = reduce.frame_stars(path, key=str(k))
    except SolveError as exc:
        return k, None, None, None, str(exc), None
    fd = fs.frame
    tu = fd.time.utc
    tu.precision = 6
    info = {"time_utc": tu.isot, "file": os.path.basename(path),
            "height_m": float(fd.site.height.to_value("m")),
            "refraction": fs.apparent_meta.get("refraction")}
    counts = {"file": os.path.basename(path), "n_detected": int(fs.n_detected),
              "n_matched": int(fs.n_matched), "n_used": len(fs.stars)}
    return k, fs.stars, info, counts, None, reduce._nominal_camera(fd, {}, fs.shape)


def reduce_cycle_files(files, out_dir=None, progress=True, fit_kwargs=None, workers=None):
    """Reduce FITS frames of one cycle through the full chain.

    The chain: ``frames.read_frame`` (header conventions, ``TIMESYS``),
    ``extraction.extract`` (sep), ``identify.identify_frame`` from the header's site, time,
    turntable angle and nominal focal length / pixel size (any θ₀ and parity),
    ``apparent.apparent_places`` at the header's mid-exposure time with the header's
    refraction, then ``solver.fit_cycle`` over the cycle (tiltmeter readings per frame,
    geodetic site for the deflection of the vertical) and ``tanfit.tan_comparison``.
    The per-frame steps run in up to ``workers`` processes (default 2). A frame that cannot
    be read or identified is skipped with a warning.

    Returns
    -------
    dict with ``solution`` (:class:`~zenith_astrometry.solver.CycleSolution`), ``tan``
    (:class:`~zenith_astrometry.tanfit.TanComparison`), ``stars`` (the solver star table),
    ``frames`` (per-frame identification counts), ``skipped``, ``nominal``.
    """
    from concurrent.futures import ProcessPoolExecutor

    from astropy.table import vstack

    from zenith_astrometry import apparent, catalog, extraction, frames, identify  # noqa: F401
    from zenith_astrometry.solver import fit_cycle
    from zenith_astrometry.tanfit import tan_comparison

    # load the Earth-orientation table once, before the workers fork (each would read it)
    apparent.iers_version()
    jobs = list(enumerate(files))
    if workers is None:
        workers = min(2, os.cpu_count() or 1, len(jobs))
    if workers > 1:
        import multiprocessing as mp

        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
            results = list(_progress(ex.map(_reduce_one, jobs), "reduce: extract + identify",
                                     progress, total=len(jobs)))
    else:
        results = [_reduce_one(j) for j in _progress(jobs, "reduce: extract + identify",
                                                     progress)]
    tables, info, per_frame, skipped, nominal = [], {}, [], [], None
    for k, t, inf, counts, reason, nom in sorted(results, key=lambda r: r[0]):
        if t is None:
            log.warning("%s skipped: %s", files[k], reason)
            skipped.append({"file": os.path.basename(files[k]), "reason": reason})
            continue
        tables.append(t)
        info[str(k)] = inf
        per_frame.append(counts)
        nominal = nominal or nom
    if not tables:
        raise SolveError("no frame of the cycle could be identified")
    stars = vstack(tables)
    geod = (nominal.lon_deg, nominal.lat_deg)
    sol = fit_cycle(stars, nominal, geodetic=geod, frame_info=info, **(fit_kwargs or {}))
    rejected = np.asarray(sol.residuals["rejected"], bool)
    tan = tan_comparison(stars, geod, exclude=rejected, width=nominal.width,
                         height=nominal.height)
    return {"solution": sol, "tan": tan, "stars": stars, "frames": per_frame,
            "skipped": skipped, "nominal": nominal, "info": info,
            "height_m": next(iter(info.values()))["height_m"]}


def _annotate(files, red, out_dir, progress=True):
    """Annotated copies of the frames (``annotate.annotate_frame``: ZA_ keywords, TAN-SIP WCS
    of the model, ZA_STARS and ZA_TAN tables) in ``out_dir``."""
    from astropy import units as u
    from astropy.coordinates import EarthLocation
    from astropy.time import Time

    from zenith_astrometry import annotate

    sol = red["solution"]
    nom = red["nominal"]
    site = EarthLocation.from_geodetic(nom.lon_deg * u.deg, nom.lat_deg * u.deg,
                                       red.get("height_m", 0.0) * u.m)
    paths = []
    for fr in _progress(sol.frames, "annotate frames", progress):
        k = int(fr.key)
        src = files[k]
        out = os.path.join(out_dir, os.path.basename(src).replace(".fits", "_za.fits"))
        t = Time(fr.time_utc, scale="utc") if fr.time_utc else None
        refr = red.get("info", {}).get(fr.key, {}).get("refraction")
        r = annotate.annotate_frame(src, out, sol, fr.key, tan=red["tan"], site=site, time=t,
                                    refraction=refr)
        paths.append(r["path"])
    return paths, None


def _plots(red, truth, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sol = red["solution"]
    res = sol.residuals
    paths = {}
    ok = ~np.asarray(res["rejected"], bool)
    x, y = np.asarray(res["x"], float), np.asarray(res["y"], float)
    dx, dy = np.asarray(res["dx"], float), np.asarray(res["dy"], float)
    fig, ax = plt.subplots(figsize=(7, 7))
    scale_px = max(0.05, 4 * float(np.sqrt(np.mean((dx[ok] ** 2 + dy[ok] ** 2) / 2))))
    q = ax.quiver(x[ok], y[ok], dx[ok], dy[ok], angles="xy", scale_units="xy",
                  scale=scale_px / 150.0, width=0.002, color="C0")
    ax.quiverkey(q, 0.80, -0.10, scale_px, f"{scale_px:.2f} px", labelpos="E")
    if np.any(~ok):
        ax.plot(x[~ok], y[~ok], "rx", ms=5, label="rejected")
        ax.legend(loc="lower right")
    ax.set_xlim(0, sol.model.width - 1)
    ax.set_ylim(0, sol.model.height - 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (px, 0-based column)")
    ax.set_ylabel("y (px)")
    ax.set_title(f"residuals of the cycle fit, all frames (rms {sol.rms_px:.3f} px)")
    p = os.path.join(out_dir, "residuals_quiver.png")
    fig.savefig(p, dpi=110, bbox_inches="tight")
    plt.close(fig)
    paths["residuals_quiver"] = p

    st = sol.station()
    tl, tb = truth["station"]["lon_deg"], truth["station"]["lat_deg"]
    cphi = math.cos(math.radians(tb))
    fr = sol.frames
    k = np.arange(len(fr))
    dlon = np.array([float(wrap_lon(f.lon_deg - tl)) * 3600 * cphi for f in fr])
    dlat = np.array([(f.lat_deg - tb) * 3600 for f in fr])
    slon = np.array([f.sigma_lon_arcsec for f in fr])
    slat = np.array([f.sigma_lat_arcsec for f in fr])
    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    cyc = [float(wrap_lon(st["lon_deg"] - tl)) * 3600 * cphi, (st["lat_deg"] - tb) * 3600]
    sig = [st["sigma_lon_arcsec"], st["sigma_lat_arcsec"]]
    for ax, d, s, c, sc, lab in ((axs[0], dlon, slon, cyc[0], sig[0], "Λ − truth (″ on sky)"),
                                 (axs[1], dlat, slat, cyc[1], sig[1], "Φ − truth (″)")):
        ax.errorbar(k, d, yerr=s, fmt="o", ms=4, capsize=2, label="per frame")
        ax.axhline(0, color="k", lw=0.8, label="truth")
        ax.axhspan(c - sc, c + sc, color="C1", alpha=0.3, label="cycle fix ± 1σ")
        ax.axhline(c, color="C1")
        ax.set_ylabel(lab)
    axs[0].legend(fontsize=8, ncol=3)
    axs[1].set_xlabel("frame of the cycle")
    axs[0].set_title("station fix per frame and for the cycle")
    p = os.path.join(out_dir, "fix_per_frame.png")
    fig.savefig(p, dpi=110, bbox_inches="tight")
    plt.close(fig)
    paths["fix_per_frame"] = p
    return paths


def _write_text(path, text):
    import tempfile

    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=d)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def _report(summary, red, truth, plots, out_dir):
    sol = red["solution"]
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

    tan = red.get("tan")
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
    if summary.get("annotation_note"):
        lines += ["", f"Annotated frames: {summary['annotation_note']}"]
    path = os.path.join(out_dir, "report.md")
    _write_text(path, "\n".join(lines) + "\n")
    return path


def run_demo(out_dir, seed: int = DEFAULT_SEED, size: int | None = None, progress=True,
             keep_frames=True, overrides=None) -> dict:
    """Simulate the paper cycle, reduce it, compare with the truth; write report and plots.

    ``size`` runs the same field on smaller frames; ``overrides`` changes scenario settings
    (e.g. ``{"positions": 8, "direction": "cw"}`` for a quicker test cycle).

    Returns the summary dict printed by ``zenith-astrometry demo --json`` (docs/cli.md):
    ``truth``, ``fix``, ``tan_fix``, ``wall_s`` and the extra keys documented there.
    """
    from zenith_astrometry.simulate import scenario, simulate_cycle

    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    sim_dir = os.path.join(out_dir, "frames")
    sc = scenario("paper", size=size, **(overrides or {}))
    log.info("simulating the paper cycle (%d frames, %d x %d px) into %s", sc.positions,
             sc.width, sc.height, sim_dir)
    cyc = simulate_cycle(sc, sim_dir, seed=seed, progress=progress)
    t1 = time.perf_counter()
    log.info("reducing %d frames", len(cyc.files))
    red = reduce_cycle_files(cyc.files, out_dir, progress=progress)
    t2 = time.perf_counter()
    ann_dir = os.path.join(out_dir, "annotated")
    os.makedirs(ann_dir, exist_ok=True)
    annotated, note = _annotate(cyc.files, red, ann_dir, progress=progress)
    truth = cyc.truth
    sol = red["solution"]
    st = sol.station()
    tan_fix = (red["tan"].fix or {})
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
    summary["skipped"] = red["skipped"]
    summary["annotated"] = annotated
    summary["annotation_note"] = note
    plots = _plots(red, truth, out_dir)
    t3 = time.perf_counter()
    summary["wall_s"] = t3 - t0
    summary["timing"] = {"simulate_s": t1 - t0, "reduce_s": t2 - t1, "report_s": t3 - t2}
    summary["plots"] = plots
    summary["report"] = _report(summary, red, truth, plots, out_dir)
    summary["wall_s"] = time.perf_counter() - t0
    fixdoc = sol.to_dict()
    fixdoc["tan"] = red["tan"].to_dict()
    _write_text(os.path.join(out_dir, "demo.json"), json.dumps(_jsonable(
        {**summary, "solution": fixdoc}), indent=1) + "\n")
    if not keep_frames:
        for f in cyc.files:
            os.unlink(f)
    return summary


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.integer | np.bool_):
        return obj.item()
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    return obj
