"""Every plot the package draws, and the numbers behind the quality plots.

Two layers, so that a plot can be checked against the numbers it shows:

* **statistics** (pure functions of arrays, no matplotlib): :func:`binned_map` (mean residual
  vector per sensor cell), :func:`binned_profile` (mean residuals in bins of a quantity:
  magnitude, colour, pixel phase), :func:`pixel_phase`, :func:`normalised_residuals` and
  :func:`quality_statistics`, which gathers them for a cycle solution's residual table;
* **figures** (matplotlib, Agg, written atomically through :mod:`zenith_astrometry.atomic`):
  :func:`plot_quality` (the SCAMP-style check-plots), :func:`plot_residual_quiver`,
  :func:`plot_fix_per_frame`, :func:`plot_cycle` (all plots of one cycle) and
  :func:`plot_dov_time_series` (ξ, η per cycle over a campaign); and the figures of the
  other commands: :func:`plot_identification` (``identify --plot``), :func:`plot_error_field`
  (``errors``), :func:`plot_star_chart` (``stars --plot``).

Conventions: pixels 0-based with x the column, the centre of the first pixel at (0, 0), so
a sensor of width W spans x ∈ [−0.5, W − 0.5]; residuals are observed − model (px); the
pixel phase of a coordinate is its distance from the centre of the pixel it falls in,
``x − round(x)`` ∈ [−0.5, 0.5) (0 = the pixel centre). Angles in degrees unless a name says
``_arcsec``; longitudes east-positive.
"""

from __future__ import annotations

import math
import os

import numpy as np

from zenith_astrometry import atomic

__all__ = [
    "COLOUR_COLUMNS",
    "CYCLE_PLOT_PARTS",
    "binned_map",
    "binned_profile",
    "colour_column",
    "normalised_residuals",
    "pixel_phase",
    "plot_cycle",
    "plot_dov_time_series",
    "plot_error_field",
    "plot_fix_per_frame",
    "plot_identification",
    "plot_quality",
    "plot_residual_quiver",
    "plot_star_chart",
    "quality_statistics",
    "warm_up",
]

#: colour columns looked for in a residual table, first found wins: Johnson B−V (the
#: catalogue store's ``b_v``), Gaia BP−RP
COLOUR_COLUMNS = (("b_v", "B−V"), ("bp_rp", "BP−RP"), ("colour", "colour"),
                  ("color", "colour"))


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------

def pixel_phase(v) -> np.ndarray:
    """Pixel phase of 0-based pixel coordinates: ``v − round(v)`` in [−0.5, 0.5).

    0 is the centre of a pixel (integer coordinate), ±0.5 its edges.
    """
    v = np.asarray(v, dtype=float)
    return v - np.floor(v + 0.5)


def _cell_stats(idx, n_cells, dx, dy):
    """Per-cell count, mean and standard error of the mean of dx, dy (cells 0..n_cells−1)."""
    count = np.bincount(idx, minlength=n_cells).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = {"count": count.astype(int)}
        for name, v in (("dx", dx), ("dy", dy)):
            s1 = np.bincount(idx, weights=v, minlength=n_cells)
            s2 = np.bincount(idx, weights=v * v, minlength=n_cells)
            mean = s1 / count
            var = (s2 - count * mean**2) / (count - 1)          # sample variance
            sem = np.sqrt(np.maximum(var, 0.0) / count)
            mean[count == 0] = np.nan
            sem[count < 2] = np.nan
            out[f"mean_{name}"] = mean
            out[f"sem_{name}"] = sem
    return out


def binned_map(x, y, dx, dy, width, height, nbins=None, min_count: int = 3) -> dict:
    """Mean residual vector per cell of a grid over the sensor.

    Parameters
    ----------
    x, y : 0-based pixel coordinates (x the column) of the stars.
    dx, dy : their residuals (px).
    width, height : sensor size (px); cells tile [−0.5, W − 0.5] × [−0.5, H − 0.5].
    nbins : (nx, ny) or one int; default about 10 stars per cell, 2–12 cells per axis.
    min_count : cells with fewer stars get NaN means (too noisy to show).

    Returns
    -------
    dict with ``x_edges`` (nx + 1), ``y_edges`` (ny + 1), ``x_centres``, ``y_centres`` and
    (ny, nx) arrays ``count``, ``mean_dx``, ``mean_dy``, ``sem_dx``, ``sem_dy`` (row = y);
    ``chi2``, ``dof``: Σ n·mean²/s² over the cells with ≥ ``min_count`` stars (s² the
    per-axis variance of all the residuals about zero, pooled over the sensor, so that the
    statistic is χ²-distributed with ``dof`` = two terms per cell when the residuals have no
    pattern; a per-cell s would inflate it by ν/(ν − 2) for ν + 1 stars per cell).
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    dx, dy = np.asarray(dx, float), np.asarray(dy, float)
    n = len(x)
    if nbins is None:
        k = int(np.clip(round(math.sqrt(max(n, 1) / 10.0)), 2, 12))
        nbins = (k, k)
    nx, ny = (int(nbins), int(nbins)) if np.isscalar(nbins) else (int(nbins[0]),
                                                                 int(nbins[1]))
    xe = np.linspace(-0.5, width - 0.5, nx + 1)
    ye = np.linspace(-0.5, height - 0.5, ny + 1)
    ix = np.clip(np.searchsorted(xe, x, side="right") - 1, 0, nx - 1)
    iy = np.clip(np.searchsorted(ye, y, side="right") - 1, 0, ny - 1)
    st = _cell_stats(iy * nx + ix, nx * ny, dx, dy)
    out = {"x_edges": xe, "y_edges": ye, "x_centres": 0.5 * (xe[1:] + xe[:-1]),
           "y_centres": 0.5 * (ye[1:] + ye[:-1])}
    few = st["count"] < min_count
    for key, v in st.items():
        v = v.astype(float) if key != "count" else v
        if key != "count":
            v[few] = np.nan
        out[key] = v.reshape(ny, nx)
    good = ~few
    s2x = float(np.mean(dx * dx)) if n else 1.0
    s2y = float(np.mean(dy * dy)) if n else 1.0
    c = st["count"][good]
    chi2 = float(np.sum(c * st["mean_dx"][good] ** 2) / max(s2x, 1e-300)
                 + np.sum(c * st["mean_dy"][good] ** 2) / max(s2y, 1e-300))
    out["chi2"] = chi2
    out["dof"] = int(2 * good.sum())
    return out


def binned_profile(q, dx, dy, nbins: int | None = None, edges=None, min_count: int = 3) -> dict:
    """Mean residuals in bins of a quantity (magnitude, colour, pixel phase, …).

    Bins are equal-count (quantiles of ``q``) unless ``edges`` are given; NaN values of
    ``q`` are left out. Returns ``edges``, ``centres`` (mean q per bin), ``count``,
    ``mean_dx``, ``mean_dy``, ``sem_dx``, ``sem_dy`` (NaN for bins with < ``min_count``).
    """
    q = np.asarray(q, float)
    dx, dy = np.asarray(dx, float), np.asarray(dy, float)
    ok = np.isfinite(q)
    q, dx, dy = q[ok], dx[ok], dy[ok]
    if edges is None:
        nb = nbins or int(np.clip(len(q) // 25, 2, 10))
        edges = np.unique(np.quantile(q, np.linspace(0, 1, nb + 1))) if len(q) else np.array(
            [0.0, 1.0])
        if len(edges) < 2:
            edges = np.array([edges[0] - 0.5, edges[0] + 0.5])
    edges = np.asarray(edges, float)
    nb = len(edges) - 1
    idx = np.clip(np.searchsorted(edges, q, side="right") - 1, 0, nb - 1)
    st = _cell_stats(idx, nb, dx, dy)
    with np.errstate(invalid="ignore", divide="ignore"):
        centres = np.bincount(idx, weights=q, minlength=nb) / st["count"]
    few = st["count"] < min_count
    for key in ("mean_dx", "mean_dy", "sem_dx", "sem_dy"):
        st[key][few] = np.nan
    return {"edges": edges, "centres": centres, **st}


def normalised_residuals(residuals) -> tuple[np.ndarray, np.ndarray, str]:
    """Residuals of the accepted stars divided by their fitted σ.

    The σ is the one the fit weighted them with, ``1/√weight`` (centroid σ with the error
    floor, times the common scale). The per-frame error component is not in it, so a cycle
    with a per-frame component shows a histogram somewhat wider than N(0, 1). Without a
    ``weight`` column the residuals are divided by their per-axis RMS. Returns
    (dx/σ, dy/σ, a description of σ).
    """
    r = residuals
    ok = ~np.asarray(r["rejected"], bool)
    dx, dy = np.asarray(r["dx"], float)[ok], np.asarray(r["dy"], float)[ok]
    if "weight" in r.colnames:
        w = np.asarray(r["weight"], float)[ok]
        good = w > 0
        s = np.where(good, 1.0 / np.sqrt(np.where(good, w, 1.0)), np.nan)
        return dx / s, dy / s, "σ of the fit (centroid σ ⊕ floor, × scale)"
    rms = math.sqrt(np.mean((dx * dx + dy * dy) / 2.0)) if len(dx) else 1.0
    return dx / rms, dy / rms, "per-axis RMS"


def colour_column(residuals) -> tuple[str | None, str | None]:
    """(column, label) of the first colour column of the table with finite values, else
    (None, None)."""
    for name, label in COLOUR_COLUMNS:
        if name in residuals.colnames:
            v = np.asarray(residuals[name], float)
            if np.isfinite(v).sum() >= 3:
                return name, label
    return None, None


def quality_statistics(residuals, width, height, nbins_map=None) -> dict:
    """The numbers behind the quality plots of one cycle solution's residual table.

    ``residuals`` is :attr:`zenith_astrometry.solver.CycleSolution.residuals` (``x``, ``y``,
    ``dx``, ``dy``, ``rejected``, optional ``weight``, ``mag``, a colour column of
    :data:`COLOUR_COLUMNS`). Only accepted stars enter. Returns a dict: ``n_stars``,
    ``map`` (:func:`binned_map`), ``mag`` and ``colour`` (:func:`binned_profile`, or None
    when the column is missing; ``colour_column``, ``colour_label``), ``phase_x``,
    ``phase_y`` (profiles against the pixel phase of x and of y, fixed bins of 0.1 px),
    ``normalised`` (``dx``, ``dy``, ``std_dx``, ``std_dy``, ``sigma``), and ``notes`` (what
    was unavailable and why).
    """
    r = residuals
    ok = ~np.asarray(r["rejected"], bool)
    x, y = np.asarray(r["x"], float)[ok], np.asarray(r["y"], float)[ok]
    dx, dy = np.asarray(r["dx"], float)[ok], np.asarray(r["dy"], float)[ok]
    notes = []
    out = {"n_stars": int(ok.sum()),
           "map": binned_map(x, y, dx, dy, width, height, nbins=nbins_map)}
    if "mag" in r.colnames and np.isfinite(np.asarray(r["mag"], float)[ok]).sum() >= 3:
        out["mag"] = binned_profile(np.asarray(r["mag"], float)[ok], dx, dy)
    else:
        out["mag"] = None
        notes.append("magnitude: unavailable (the star table carries no catalogue magnitude)")
    col, label = colour_column(r)
    out["colour_column"], out["colour_label"] = col, label
    if col is not None:
        out["colour"] = binned_profile(np.asarray(r[col], float)[ok], dx, dy)
    else:
        out["colour"] = None
        notes.append("colour: unavailable (the catalogue rows carry no B−V or BP−RP; the "
                     "chromatic-refraction check needs a catalogue with colours)")
    phase_edges = np.linspace(-0.5, 0.5, 11)
    out["phase_x"] = binned_profile(pixel_phase(x), dx, dy, edges=phase_edges)
    out["phase_y"] = binned_profile(pixel_phase(y), dx, dy, edges=phase_edges)
    nx, ny, how = normalised_residuals(r)
    out["normalised"] = {"dx": nx, "dy": ny, "std_dx": float(np.nanstd(nx)),
                         "std_dy": float(np.nanstd(ny)), "sigma": how}
    out["notes"] = notes
    return out


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------

def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _profile_panel(ax, prof, q_all, dx_all, dy_all, xlabel):
    ax.plot(q_all, dx_all, ".", ms=1.5, color="C0", alpha=0.25)
    ax.plot(q_all, dy_all, ".", ms=1.5, color="C3", alpha=0.25)
    c = prof["centres"]
    ax.errorbar(c - 0.0, prof["mean_dx"], yerr=prof["sem_dx"], fmt="o-", ms=4, color="C0",
                capsize=2, label="mean dx ± s.e.")
    ax.errorbar(c, prof["mean_dy"], yerr=prof["sem_dy"], fmt="s-", ms=4, color="C3",
                capsize=2, label="mean dy ± s.e.")
    ax.axhline(0, color="k", lw=0.7)
    # the axis to the binned means (the scatter of single stars would hide them)
    lo = np.nanmin(np.concatenate([prof["mean_dx"] - prof["sem_dx"],
                                   prof["mean_dy"] - prof["sem_dy"], [0.0]]))
    hi = np.nanmax(np.concatenate([prof["mean_dx"] + prof["sem_dx"],
                                   prof["mean_dy"] + prof["sem_dy"], [0.0]]))
    if np.isfinite(lo) and np.isfinite(hi) and hi > lo:
        pad = 0.6 * (hi - lo)
        ax.set_ylim(lo - pad, hi + pad)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("residual (px)")
    ax.grid(alpha=0.3)


def plot_quality(residuals, out_dir, width, height, prefix: str = "quality_",
                 stats: dict | None = None) -> dict:
    """The SCAMP-style check-plots of one cycle fit; returns ``{name: path}``.

    ``<prefix>map.png`` (mean residual vector per sensor cell, arrows and ``|mean|`` shading,
    star counts), ``<prefix>mag.png`` (against catalogue magnitude), ``<prefix>colour.png``
    (against B−V or BP−RP: chromatic refraction; not written when no colour is carried),
    ``<prefix>phase.png`` (against the pixel phase of x and y: pixel-locking of the
    centroids) and ``<prefix>hist.png`` (normalised residuals against N(0, 1)). The numbers
    are :func:`quality_statistics` (pass ``stats`` to reuse them).
    """
    plt = _plt()
    st = stats or quality_statistics(residuals, width, height)
    r = residuals
    ok = ~np.asarray(r["rejected"], bool)
    x, y = np.asarray(r["x"], float)[ok], np.asarray(r["y"], float)[ok]
    dx, dy = np.asarray(r["dx"], float)[ok], np.asarray(r["dy"], float)[ok]
    paths = {}

    def save(fig, name):
        p = os.path.join(out_dir, f"{prefix}{name}.png")
        atomic.savefig(fig, p)
        paths[name] = p

    # binned map
    m = st["map"]
    amp = np.hypot(m["mean_dx"], m["mean_dy"])
    fig, ax = plt.subplots(figsize=(7, 7 * height / width + 0.8))
    top = float(np.nanmax(amp)) if np.isfinite(amp).any() else 1.0
    im = ax.pcolormesh(m["x_edges"], m["y_edges"], np.ma.masked_invalid(amp), cmap="Greys",
                       vmin=0, vmax=1.6 * max(top, 1e-9))
    fig.colorbar(im, ax=ax, label="|mean residual| (px)", shrink=0.8)
    xc, yc = np.meshgrid(m["x_centres"], m["y_centres"])
    big = np.nanmax(amp) if np.isfinite(amp).any() else 1.0
    cell = min(width / len(m["x_centres"]), height / len(m["y_centres"]))
    scale = 0.45 * cell / max(big, 1e-9)
    q = ax.quiver(xc, yc, m["mean_dx"], m["mean_dy"], angles="xy", scale_units="xy",
                  scale=1.0 / scale, color="C3", width=0.004)
    ax.quiverkey(q, 0.85, -0.09, float(big), f"{big:.3f} px", labelpos="W")
    for j in range(len(m["y_centres"])):
        for i in range(len(m["x_centres"])):
            ax.text(m["x_centres"][i], m["y_edges"][j] + 0.04 * cell, str(m["count"][j, i]),
                    ha="center", va="bottom", fontsize=6, color="C0")
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(-0.5, height - 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (px, 0-based column)")
    ax.set_ylabel("y (px)")
    ax.set_title(f"mean residual per cell ({st['n_stars']} stars; blue: count); "
                 f"χ² = {m['chi2']:.1f} for {m['dof']} terms (no pattern: "
                 f"{m['dof']} ± {math.sqrt(2 * max(m['dof'], 1)):.0f})", fontsize=9)
    fig.tight_layout()
    save(fig, "map")

    if st["mag"] is not None:
        fig, ax = plt.subplots(figsize=(7, 4))
        _profile_panel(ax, st["mag"], np.asarray(r["mag"], float)[ok], dx, dy,
                       "catalogue magnitude")
        ax.set_title("residuals against magnitude (equal-count bins)", fontsize=9)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.tight_layout()
        save(fig, "mag")
    if st["colour"] is not None:
        col = st["colour_column"]
        fig, ax = plt.subplots(figsize=(7, 4))
        _profile_panel(ax, st["colour"], np.asarray(r[col], float)[ok], dx, dy,
                       f"{st['colour_label']} (mag)")
        ax.set_title(f"residuals against colour {st['colour_label']} (chromatic refraction)",
                     fontsize=9)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.tight_layout()
        save(fig, "colour")

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), sharey=True)
    _profile_panel(axes[0], st["phase_x"], pixel_phase(x), dx, dy, "pixel phase of x (px)")
    _profile_panel(axes[1], st["phase_y"], pixel_phase(y), dx, dy, "pixel phase of y (px)")
    axes[1].set_ylabel("")
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle("residuals against pixel phase (0 = pixel centre)", fontsize=9)
    fig.tight_layout()
    save(fig, "phase")

    nrm = st["normalised"]
    fig, ax = plt.subplots(figsize=(7, 4))
    both = np.concatenate([nrm["dx"], nrm["dy"]])
    both = both[np.isfinite(both)]
    lim = max(4.0, float(np.nanmax(np.abs(both))) if len(both) else 4.0)
    lim = min(lim, 8.0)
    bins = np.linspace(-lim, lim, 41)
    ax.hist(np.clip(nrm["dx"], -lim, lim), bins=bins, histtype="step", color="C0",
            label=f"dx/σ (std {nrm['std_dx']:.2f})")
    ax.hist(np.clip(nrm["dy"], -lim, lim), bins=bins, histtype="step", color="C3",
            label=f"dy/σ (std {nrm['std_dy']:.2f})")
    g = np.linspace(-lim, lim, 400)
    width_bin = bins[1] - bins[0]
    ax.plot(g, len(nrm["dx"]) * width_bin * np.exp(-0.5 * g * g) / math.sqrt(2 * math.pi),
            "k-", lw=1, label="N(0, 1)")
    ax.set_xlabel(f"residual / σ ({nrm['sigma']})")
    ax.set_ylabel("stars per bin")
    ax.set_title("normalised residuals of the accepted stars", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    save(fig, "hist")
    return paths


def plot_residual_quiver(solution, path) -> str:
    """Residuals observed − model of every accepted star at its pixel (all frames, arrows
    exaggerated, the scale in the title), rejected stars as red crosses, + the pivot."""
    plt = _plt()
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
        ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.06), fontsize=8, frameon=False)
    ax.plot(m.xc, m.yc, "b+", ms=12)
    ax.set_xlim(-0.5, m.width - 0.5)
    ax.set_ylim(-0.5, m.height - 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [px, 0-based]")
    ax.set_ylabel("y [px]")
    ax.set_title(f"residuals, {len(solution.frames)} frame(s), RMS {solution.rms_px:.3f} px "
                 f"per axis, arrows ×{exaggerate:.0f}; + pivot", fontsize=9)
    fig.tight_layout()
    atomic.savefig(fig, path)
    return path


def fix_per_frame_data(solution, tan=None, reference=None) -> dict:
    """The numbers of :func:`plot_fix_per_frame`: per-frame offsets from the reference
    (default the cycle fix), arcsec on the sky: ``dlat``, ``dlon`` (ΔΛ·cos φ), their σ,
    the cycle's offset and σ, the TAN-based fix's offset (None without one)."""
    st = solution.station()
    ref_lon, ref_lat = ((st["lon_deg"], st["lat_deg"]) if reference is None
                        else (float(reference[0]), float(reference[1])))
    cphi = math.cos(math.radians(ref_lat))

    def off(lon, lat):
        return ((lat - ref_lat) * 3600.0,
                float((lon - ref_lon + 180.0) % 360.0 - 180.0) * 3600.0 * cphi)

    fr = solution.frames
    d = np.array([off(f.lon_deg, f.lat_deg) for f in fr]).reshape(-1, 2)
    cyc = off(st["lon_deg"], st["lat_deg"])
    tan_off = None
    if tan is not None and getattr(tan, "fix", None):
        tan_off = off(tan.fix["lon_deg"], tan.fix["lat_deg"])
    return {"dlat": d[:, 0], "dlon": d[:, 1],
            "sigma_lat": np.array([f.sigma_lat_arcsec for f in fr]),
            "sigma_lon": np.array([f.sigma_lon_arcsec for f in fr]),
            "cycle": cyc, "cycle_sigma": (st["sigma_lat_arcsec"], st["sigma_lon_arcsec"]),
            "tan": tan_off, "labels": [f"{f.rotation_deg:g}°" for f in fr]}


def plot_fix_per_frame(solution, path, tan=None, reference=None,
                       reference_label: str = "truth") -> dict:
    """Each frame's own fix (Φ and Λ·cos φ offsets, arcsec, 1σ bars) in frame order, with
    the cycle fix ±1σ and the TAN-based fix.

    Offsets are from ``reference`` (lon, lat in deg, e.g. a simulation's truth) or else
    from the cycle fix. The vertical axis is set by the per-frame points and the cycle
    band only: a TAN-based fix outside it is marked by an arrow at the axis edge with its
    value written beside it, never by stretching the axis. The legend sits outside the
    axes, so it covers no point. Returns ``{"path", "ylim": [(lo, hi) per panel],
    "tan_inside": [bool per panel]}``.
    """
    plt = _plt()
    d = fix_per_frame_data(solution, tan, reference)
    n = len(d["dlat"])
    idx = np.arange(n)
    fig, axes = plt.subplots(2, 1, figsize=(8.5, 5.5), sharex=True)
    info = {"path": path, "ylim": [], "tan_inside": []}
    ref_name = "cycle" if reference is None else reference_label
    for k, (ax, val, sig, name) in enumerate((
            (axes[0], d["dlat"], d["sigma_lat"], "Φ"),
            (axes[1], d["dlon"], d["sigma_lon"], "Λ·cos φ"))):
        c, sc = d["cycle"][k], d["cycle_sigma"][k]
        s = np.where(np.isfinite(sig), sig, 0.0)
        lo = np.nanmin(np.concatenate([val - s, [c - sc]]))
        hi = np.nanmax(np.concatenate([val + s, [c + sc]]))
        if reference is not None:
            lo, hi = min(lo, 0.0), max(hi, 0.0)
        if not np.isfinite(lo) or not np.isfinite(hi) or hi <= lo:
            lo, hi = c - 1.0, c + 1.0
        pad = 0.08 * (hi - lo)
        lo, hi = lo - pad, hi + pad
        ax.axhspan(c - sc, c + sc, color="C1", alpha=0.25, label="cycle fix ± 1σ")
        ax.axhline(c, color="C1", lw=1)
        if reference is not None:
            ax.axhline(0, color="k", lw=0.8, label=reference_label)
        ax.errorbar(idx, val, yerr=sig, fmt="o", ms=4, capsize=2, color="C0",
                    label="per frame ± 1σ", zorder=3)
        inside = None
        if d["tan"] is not None:
            t = d["tan"][k]
            inside = bool(lo <= t <= hi)
            if inside:
                ax.axhline(t, color="C3", ls="--", lw=1, label="TAN-based fix")
            else:
                up = t > hi
                # the arrow in the right margin (beside the axes, under the legend),
                # pointing to the edge the value is beyond
                ax.annotate(f"TAN-based fix\n{t:+.2f}″ ({'above' if up else 'below'})",
                            xy=(1.03, 1.0 if up else 0.0), xycoords="axes fraction",
                            xytext=(1.03, 0.35 if up else 0.65), textcoords="axes fraction",
                            ha="left", va="center", fontsize=8, color="C3",
                            arrowprops={"arrowstyle": "->", "color": "C3"})
        info["tan_inside"].append(inside)
        ax.set_ylim(lo, hi)
        info["ylim"].append((float(lo), float(hi)))
        ax.set_ylabel(f"{name} − {ref_name} (″)")
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    h1, l1 = axes[1].get_legend_handles_labels()
    for h, lab in zip(h1, l1):
        if lab not in labels:
            handles.append(h)
            labels.append(lab)
    # below the axes: the legend covers no point
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=len(labels),
               frameon=False)
    axes[1].set_xticks(idx)
    axes[1].set_xticklabels(d["labels"], fontsize=7, rotation=45)
    axes[1].set_xlabel("frame (turntable angle)")
    st = solution.station()
    axes[0].set_title(f"fix per frame; cycle Φ = {st['lat_deg']:.7f}° ± "
                      f"{st['sigma_lat_arcsec']:.3f}″, Λ = {st['lon_deg']:.7f}° ± "
                      f"{st['sigma_lon_arcsec']:.3f}″", fontsize=9)
    # the bottom strip holds the legend, the right margin the off-axis marks
    fig.tight_layout(rect=(0.0, 0.05, 0.86, 1.0))
    atomic.savefig(fig, path)
    return info


#: the parts of :func:`plot_cycle`, each drawn on its own (a writer process each): the fit's
#: two plots, and the quality check-plots
CYCLE_PLOT_PARTS = ("fit", "quality")


def plot_cycle(solution, out_dir, tan=None, quality: bool = True, part: str | None = None) -> list:
    """All PNGs of one cycle fit in ``out_dir`` (written atomically; returns their paths).

    ``residuals.png`` (:func:`plot_residual_quiver`), ``fix_per_frame.png``
    (:func:`plot_fix_per_frame`) and, with ``quality``, the check-plots of
    :func:`plot_quality` (``quality_*.png``). ``part`` (one of :data:`CYCLE_PLOT_PARTS`)
    draws only the fit's two plots (``"fit"``) or only the check-plots (``"quality"``): the
    same files as the whole, so that the two can be drawn in parallel.
    """
    if part is not None and part not in CYCLE_PLOT_PARTS:
        raise ValueError(f"part must be one of {CYCLE_PLOT_PARTS}, not {part!r}")
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    if part in (None, "fit"):
        paths += [plot_residual_quiver(solution, os.path.join(out_dir, "residuals.png")),
                  plot_fix_per_frame(solution, os.path.join(out_dir, "fix_per_frame.png"),
                                     tan)["path"]]
    if quality and part in (None, "quality"):
        m = solution.model
        paths += list(plot_quality(solution.residuals, out_dir, m.width, m.height).values())
    return paths


def warm_up() -> None:
    """Import pyplot (Agg) and draw one small figure with text (what the first plot of a
    process loads: the backend, the font list and a font), so that processes forked
    afterwards draw at once. Nothing is written."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(1, 1))
    ax.set_title("0")
    fig.canvas.draw()
    plt.close(fig)


def plot_dov_time_series(table, path: str, reference: dict | None = None) -> None:
    """Plot ξ and η (or Φ, Λ offsets from their mean) with 1σ bars against time.

    ``table`` has columns ``status`` ('ok' rows are drawn), ``station``, ``time_utc``
    (ISO), ``xi_arcsec``, ``eta_arcsec``, ``sigma_xi_arcsec``, ``sigma_eta_arcsec``,
    ``lat_deg``, ``lon_deg``, ``sigma_lat_arcsec``, ``sigma_lon_arcsec`` (the campaign's
    per-cycle table). The view geodesists use to see anomalous refraction drift over a
    night: one panel for the north–south and one for the east–west component (arcsec, on
    the sky), one series per station, the weighted mean and √χ²ᵣ of each series written in
    the panel. ``reference`` maps station → ``{"xi_arcsec", "eta_arcsec"}`` (the station
    register's reference DOV), drawn as dotted lines.
    """
    from astropy.time import Time

    from zenith_astrometry.camera import wrap_lon

    plt = _plt()
    ok = np.array([s == "ok" for s in table["status"]])
    t = table[ok]
    times = Time(list(t["time_utc"]), format="isot", scale="utc")
    use_dov = np.all(np.isfinite(np.asarray(t["xi_arcsec"], dtype=float)))
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(8, 5.5))
    stations = sorted(set(t["station"]))
    for si, station in enumerate(stations):
        m = np.array([s == station for s in t["station"]])
        hours = (times[m].jd - times.jd.min()) * 24.0
        if use_dov:
            ns, ew = np.asarray(t["xi_arcsec"])[m], np.asarray(t["eta_arcsec"])[m]
            sns, sew = np.asarray(t["sigma_xi_arcsec"])[m], np.asarray(t["sigma_eta_arcsec"])[m]
        else:
            lat = np.asarray(t["lat_deg"], dtype=float)[m]
            lon = np.asarray(t["lon_deg"], dtype=float)[m]
            ns = (lat - lat.mean()) * 3600.0
            ew = wrap_lon(lon - lon.mean()) * 3600.0 * math.cos(math.radians(lat.mean()))
            sns = np.asarray(t["sigma_lat_arcsec"])[m]
            sew = np.asarray(t["sigma_lon_arcsec"])[m]
        for k, (ax, val, sig) in enumerate(((axes[0], ns, sns), (axes[1], ew, sew))):
            line = ax.errorbar(hours, val, yerr=sig, fmt="o-", ms=4, capsize=2,
                               label=station)
            colour = line[0].get_color()
            w = 1.0 / np.asarray(sig, float) ** 2
            if np.all(np.isfinite(w)) and len(val) > 1:
                mean = float(np.sum(w * val) / np.sum(w))
                chi2 = float(np.sum(w * (np.asarray(val) - mean) ** 2) / (len(val) - 1))
                ax.axhline(mean, ls="--", lw=0.8, color=colour)
                ax.text(0.01, 0.03 + 0.08 * si, f"{station}: weighted mean {mean:.3f}\u2033 "
                        f"\u00b1 {1 / np.sqrt(np.sum(w)):.3f}\u2033, scatter/\u03c3: "
                        f"\u221a\u03c7\u00b2\u1d63 = {np.sqrt(chi2):.2f}",
                        transform=ax.transAxes, fontsize="small")
            ref = (reference or {}).get(station)
            key = ("xi_arcsec", "eta_arcsec")[k]
            if use_dov and ref and ref.get(key) is not None:
                ax.axhline(float(ref[key]), ls=":", lw=1.2, color=colour)
    if use_dov:
        axes[0].set_ylabel("ξ = Φ − φ (arcsec)")
        axes[1].set_ylabel("η = (Λ − λ) cos φ (arcsec)")
    else:
        axes[0].set_ylabel("Φ − mean (arcsec)")
        axes[1].set_ylabel("(Λ − mean) cos Φ (arcsec)")
    t0 = times.min().isot if len(times) else ""
    axes[1].set_xlabel(f"hours since {t0} UTC")
    title = "Station fix per cycle over the campaign (1σ"
    title += "; dotted: register's reference DOV)" if reference else ")"
    axes[0].set_title(title)
    if len(stations) > 1:
        axes[0].legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    atomic.savefig(fig, path)


# --------------------------------------------------------------------------------------------
# figures of the other commands (moved here from identify, commands/errors, commands/stars)
# --------------------------------------------------------------------------------------------

def plot_identification(ident, data, path, title=None, resid_scale=None) -> str:
    """The identification of one frame: the frame (asinh stretch), detections, identified
    stars and their TAN-SIP residual vectors (magnified), and the residuals against the
    distance from the frame centre. ``ident`` is an
    :class:`zenith_astrometry.identify.Identification`; pixels 0-based, x the column."""
    plt = _plt()
    st = ident.stars
    m = np.array([c is not None for c in st["catalog_id"]])
    h, w = data.shape
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5.5),
                                  gridspec_kw={"width_ratios": [1.6, 1]})
    lo, hi = np.percentile(data[:: max(1, h // 512), :: max(1, w // 512)], [5, 99.7])
    ax.imshow(np.arcsinh((data - lo) / max(hi - lo, 1e-9) * 10), origin="lower",
              cmap="gray", interpolation="nearest")
    ax.scatter(st["x"][~m], st["y"][~m], s=30, facecolors="none", edgecolors="tab:orange",
               linewidths=0.7, label=f"unmatched ({int((~m).sum())})")
    ax.scatter(st["x"][m], st["y"][m], s=40, facecolors="none", edgecolors="tab:cyan",
               linewidths=0.9, label=f"identified ({int(m.sum())})")
    rx, ry = np.asarray(st["resid_x"][m], float), np.asarray(st["resid_y"][m], float)
    if resid_scale is None:
        rr = np.hypot(rx, ry)
        resid_scale = 0.05 * max(w, h) / max(float(np.percentile(rr, 90)) if len(rr) else 1,
                                             1e-3)
    ax.quiver(st["x"][m], st["y"][m], rx * resid_scale, ry * resid_scale, angles="xy",
              scale_units="xy", scale=1, color="tab:red", width=0.002,
              label=f"residual × {resid_scale:.0f}")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(-0.5, h - 0.5)
    ax.set_xlabel("x (px, 0-based)")
    ax.set_ylabel("y (px, 0-based)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "identification")
    r = np.hypot(np.asarray(st["x"][m], float) - (w - 1) / 2,
                 np.asarray(st["y"][m], float) - (h - 1) / 2)
    ax2.plot(r, rx, ".", ms=4, label="x residual")
    ax2.plot(r, ry, ".", ms=4, label="y residual")
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_xlabel("distance from the frame centre (px)")
    ax2.set_ylabel("TAN-SIP residual (px)")
    ax2.set_title(f"rms {ident.rms_px:.3f} px, {ident.n_matched} stars")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    atomic.savefig(fig, path)
    return path


def _nice_step(v: float) -> float:
    """A round arrow-key length (1, 2 or 5 × 10ⁿ) not above ``v``."""
    if not np.isfinite(v) or v <= 0:
        return 1.0
    e = math.floor(math.log10(v))
    for m in (5.0, 2.0, 1.0):
        if m * 10**e <= v:
            return m * 10**e
    return 10**e


def plot_error_field(model, result, path) -> str:
    """One PNG of an error case's displacement field over the sensor (``errors`` command;
    ``result`` an :class:`zenith_astrometry.error_analysis` case result), arrows exaggerated.

    Panels: (a) position 0; (b) all positions overlaid, colour = position; (c) all
    positions with each position's mean displacement removed (the per-frame fluctuation).
    Pixel axes 0-based, x the column, y up; the cross marks the pivot (x_c, y_c).
    """
    plt = _plt()
    r = result
    dxm = np.zeros_like(r.dx)
    dym = np.zeros_like(r.dy)
    for k in np.unique(r.position):
        sel = r.position == k
        dxm[sel] = r.dx[sel] - r.dx[sel].mean()
        dym[sel] = r.dy[sel] - r.dy[sel].mean()
    sel0 = r.position == r.position.min()
    panels = [
        (f"(a) position 0 (β = {r.rotation_deg[sel0][0]:.0f}°)", r.x[sel0], r.y[sel0],
         r.dx[sel0], r.dy[sel0], "k"),
        ("(b) all positions, colour = position", r.x, r.y, r.dx, r.dy, r.position),
        ("(c) all positions, mean of each position removed", r.x, r.y, dxm, dym, r.position),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(18, 6.8), constrained_layout=True)
    for ax, (title, x, y, u, v, col) in zip(axes, panels, strict=True):
        mag = np.hypot(u, v)
        top = float(np.max(mag)) if mag.size else 0.0
        ax.plot([model.xc], [model.yc], "r+", ms=14, mew=2)
        ax.set_xlim(-0.5, model.width - 0.5)
        ax.set_ylim(-0.5, model.height - 0.5)
        ax.set_aspect("equal")
        ax.set_xlabel("x (px, 0-based column)")
        ax.set_ylabel("y (px)")
        if top < 1e-9:
            # nothing to draw: an exactly uniform field has no residual
            ax.plot(x, y, ".", ms=2, color="0.6")
            ax.text(0.5, 0.5, "|d| < 1e-9 px everywhere\n(an exactly uniform shift)",
                    transform=ax.transAxes, ha="center", va="center", fontsize=12)
            ax.set_title(f"{title}\nlargest |d| = {top:.1e} px", fontsize=10)
            continue
        key = _nice_step(top)
        # the longest arrow spans 10 % of the sensor width
        scale = top / (0.10 * model.width)
        if isinstance(col, str):
            q = ax.quiver(x, y, u, v, color=col, angles="xy", scale_units="xy", scale=scale,
                          width=0.003)
        else:
            q = ax.quiver(x, y, u, v, col, cmap="viridis", angles="xy", scale_units="xy",
                          scale=scale, width=0.003)
        ax.quiverkey(q, 0.80, -0.11, key, f"{key:g} px", labelpos="E", coordinates="axes")
        ax.set_title(f"{title}\nlargest |d| = {top:.3g} px, arrows ×{1 / scale:.3g}",
                     fontsize=10)
    st = r.stats()
    fig.suptitle(f"{r.case.name}: {r.case.description}\nlargest |dx|, |dy| = "
                 f"{st['max_abs_dx']:.3f}, {st['max_abs_dy']:.3f} px; fluctuation about the "
                 f"mean {st['fluct_dx']:.3f}, {st['fluct_dy']:.3f} px; + = pivot",
                 fontsize=11)
    atomic.savefig(fig, path)
    return path


def plot_star_chart(ap, zenith, radius, path, doc) -> str:
    """Chart of the stars about the geodetic zenith (``stars`` command), gnomonic, sky view
    (north up, east left); ``ap`` has ``lon``, ``lat`` (deg, Earth-fixed) and ``mag``."""
    plt = _plt()
    lon0, lat0 = np.radians(zenith["lon_deg"]), np.radians(zenith["lat_deg"])
    lon, lat = np.radians(np.asarray(ap["lon"])), np.radians(np.asarray(ap["lat"]))
    cosc = np.sin(lat0) * np.sin(lat) + np.cos(lat0) * np.cos(lat) * np.cos(lon - lon0)
    xi = np.degrees(np.cos(lat) * np.sin(lon - lon0) / cosc)
    eta = np.degrees((np.cos(lat0) * np.sin(lat) - np.sin(lat0) * np.cos(lat)
                      * np.cos(lon - lon0)) / cosc)
    mag = np.asarray(ap["mag"], dtype=float)
    size = 4.0 * np.clip(11.5 - mag, 0.3, 12.0) ** 1.6
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    ax.scatter(xi, eta, s=size, c="k", edgecolors="none")
    ax.add_patch(plt.Circle((0, 0), radius, fill=False, ls="--", lw=0.8, color="0.5"))
    ax.plot(0, 0, "+", color="tab:red", ms=12)
    ax.set_xlim(radius * 1.05, -radius * 1.05)  # east to the left, as seen looking up
    ax.set_ylim(-radius * 1.05, radius * 1.05)
    ax.set_aspect("equal")
    ax.set_xlabel("east of the geodetic zenith (deg, gnomonic)")
    ax.set_ylabel("north of the geodetic zenith (deg)")
    ax.set_title(f"{len(ap)} stars, {doc['time_utc'][:19]} UTC\n"
                 f"site {zenith['lat_deg']:+.4f}, {zenith['lon_deg']:+.4f}; "
                 f"{doc['frame'].split(',')[0]}", fontsize=9)
    path = os.path.abspath(path)
    atomic.savefig(fig, path)
    return path
