"""The one plotting module: figures of a cycle fit, a campaign, an identification and the
error analysis (PNG, written atomically through :mod:`zenith_astrometry.atomic`).

Pixel axes are 0-based with x the column; angles on the sky in arcsec, Λ differences
multiplied by cos Φ.
"""

from __future__ import annotations

import math
import os

import numpy as np

from zenith_astrometry import atomic
from zenith_astrometry.camera import wrap_lon

__all__ = ["plot_cycle", "plot_fix_vs_truth", "plot_residual_quiver"]


def plot_cycle(solution, out_dir, tan=None) -> list:
    """Two PNGs of a cycle fit (written atomically; returns their paths).

    ``residuals.png``: the residuals observed − model of every accepted star at its pixel
    (0-based, x = column), all frames, arrows exaggerated (scale in the title), rejected
    stars as red crosses; ``fix_per_frame.png``: each frame's own fix (Φ, Λ·cos Φ against
    the cycle fix, arcsec, with 1σ bars) in frame order, with the cycle's ±1σ band and the
    TAN-based fix.
    """

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    paths = []

    def save(fig, name):
        path = os.path.join(out_dir, name)
        atomic.savefig(fig, path)
        paths.append(path)

    r = solution.residuals
    ok = ~np.asarray(r["rejected"], bool)
    x, y = np.asarray(r["x"], float), np.asarray(r["y"], float)
    dx, dy = np.asarray(r["dx"], float), np.asarray(r["dy"], float)
    m = solution.model
    rms = max(solution.rms_px, 1e-6)
    exaggerate = 0.05 * max(m.width, m.height) / (3 * rms)
    fig, ax = plt.subplots(figsize=(7, 7 * m.height / m.width + 0.6))
    q = ax.quiver(x[ok], y[ok], dx[ok], dy[ok], angles="xy", scale_units="xy",
                  scale=1.0 / exaggerate, width=0.002, color="k")
    ax.quiverkey(q, 0.9, -0.1, 3 * rms, f"{3 * rms:.3f} px", labelpos="W")
    if (~ok).any():
        ax.plot(x[~ok], y[~ok], "rx", ms=5, label=f"rejected ({int((~ok).sum())})")
        ax.legend(loc="lower right", fontsize=8)
    ax.plot(m.xc, m.yc, "b+", ms=12)
    ax.set_xlim(-0.5, m.width - 0.5)
    ax.set_ylim(-0.5, m.height - 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [px, 0-based]")
    ax.set_ylabel("y [px]")
    ax.set_title(f"residuals, {len(solution.frames)} frame(s), RMS {solution.rms_px:.3f} px "
                 f"per axis, arrows ×{exaggerate:.0f}; + pivot", fontsize=9)
    fig.tight_layout()
    save(fig, "residuals.png")

    st = solution.station()
    cphi = math.cos(math.radians(st["lat_deg"]))
    fr = solution.frames
    idx = np.arange(len(fr))
    dlat = np.array([(f.lat_deg - st["lat_deg"]) * 3600 for f in fr])
    dlon = np.array([float((f.lon_deg - st["lon_deg"] + 180) % 360 - 180) * 3600 * cphi
                     for f in fr])
    slat = np.array([f.sigma_lat_arcsec for f in fr])
    slon = np.array([f.sigma_lon_arcsec for f in fr])
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for ax, d, s, name, sc in ((axes[0], dlat, slat, "Φ", st["sigma_lat_arcsec"]),
                               (axes[1], dlon, slon, "Λ·cos Φ", st["sigma_lon_arcsec"])):
        ax.errorbar(idx, d, yerr=s, fmt="o", ms=4, capsize=2)
        ax.axhspan(-sc, sc, color="0.85", label="cycle fit ±1σ")
        ax.axhline(0, color="k", lw=0.8)
        if tan is not None and tan.fix:
            t = (tan.fix["lat_deg"] - st["lat_deg"]) * 3600 if name == "Φ" else float(
                (tan.fix["lon_deg"] - st["lon_deg"] + 180) % 360 - 180) * 3600 * cphi
            ax.axhline(t, color="C3", ls="--", lw=1, label="TAN-based fix")
        ax.set_ylabel(f"{name} − cycle [″]")
        ax.legend(fontsize=8, loc="upper right")
    axes[1].set_xticks(idx)
    axes[1].set_xticklabels([f"{f.rotation_deg:g}°" for f in fr], fontsize=7, rotation=45)
    axes[1].set_xlabel("frame (turntable angle)")
    axes[0].set_title(f"fix per frame; cycle Φ = {st['lat_deg']:.7f}° ± "
                      f"{st['sigma_lat_arcsec']:.3f}″, Λ = {st['lon_deg']:.7f}° ± "
                      f"{st['sigma_lon_arcsec']:.3f}″", fontsize=9)
    fig.tight_layout()
    save(fig, "fix_per_frame.png")
    return paths


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_residual_quiver(solution, path) -> str:
    """The residuals (observed − model) of every accepted star of a cycle fit as arrows at
    their pixels (all frames; rejected stars as red crosses); returns ``path``."""
    plt = _pyplot()
    res = solution.residuals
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
    ax.set_xlim(-0.5, solution.model.width - 0.5)
    ax.set_ylim(-0.5, solution.model.height - 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (px, 0-based column)")
    ax.set_ylabel("y (px)")
    ax.set_title(f"residuals of the cycle fit, all frames (rms {solution.rms_px:.3f} px)")
    atomic.savefig(fig, path)
    return path


def plot_fix_vs_truth(solution, truth_station, path) -> str:
    """Each frame's own fix and the cycle fix (±1σ) against a known (simulated) station
    (``truth_station``: ``lon_deg``, ``lat_deg``), arcsec on the sky; returns ``path``."""
    plt = _pyplot()
    st = solution.station()
    tl, tb = truth_station["lon_deg"], truth_station["lat_deg"]
    cphi = math.cos(math.radians(tb))
    fr = solution.frames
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
    axs[0].legend(fontsize=8, ncol=3, loc="best")
    axs[1].set_xlabel("frame of the cycle")
    axs[0].set_title("station fix per frame and for the cycle")
    atomic.savefig(fig, path)
    return path
