"""The per-night HTML report: one self-contained page per observing night.

The page (docs/deliverables.md, "Report") holds, for every station observed that night:
the cycles' fixes and DOV in a table; the night mean of ξ, η per station with its internal
and external (√χ²ᵣ-scaled) σ; the comparison with the station register's reference DOV
(difference, its σ, significance) when the register gives one; ξ and η against time; the
σ budget of every cycle whose ``fix.json`` carries one; and per cycle the per-frame fix,
the residual quiver and the quality plots. Plots are embedded as base64 PNG, so the file
can be mailed or archived alone.

The input is the cycles' ``fix.json`` documents (docs/cli.md) with the folder holding each
cycle's plots (:func:`zenith_astrometry.plots.plot_cycle`), so ``reduce`` (one cycle) and
``campaign`` (many) make the same report. A night is the local evening date
(:func:`zenith_astrometry.combine.night_of`): a night that runs past midnight is one night.
"""

from __future__ import annotations

import base64
import html
import math
import os
import tempfile

import numpy as np

from zenith_astrometry import __version__, atomic

__all__ = ["CycleEntry", "night_means", "write_night_reports", "write_report"]

#: the cycle plots a report embeds, in this order, with their captions
CYCLE_PLOTS = [
    ("fix_per_frame.png", "fix per frame"),
    ("residuals.png", "residuals at their pixels (all frames)"),
    ("quality_map.png", "mean residual per sensor cell"),
    ("quality_mag.png", "residuals against magnitude"),
    ("quality_colour.png", "residuals against colour"),
    ("quality_phase.png", "residuals against pixel phase"),
    ("quality_hist.png", "normalised residuals against N(0, 1)"),
]


class CycleEntry:
    """One cycle of a report: its name, station, ``fix.json`` document, plot folder and
    the register's reference DOV (or None)."""

    def __init__(self, name, station, doc, plot_dir=None, reference=None, notes=()):
        self.name = str(name)
        self.station = str(station or "")
        self.doc = doc
        self.plot_dir = plot_dir
        self.reference = reference
        self.notes = list(notes)

    @property
    def epoch(self) -> str | None:
        return (self.doc.get("time_utc") or {}).get("mean")

    @property
    def dov(self) -> dict:
        return self.doc.get("dov") or {}


def _lon_of(entry: CycleEntry) -> float:
    d = entry.dov
    if d.get("geodetic_lon_deg") is not None:
        return float(d["geodetic_lon_deg"])
    return float(entry.doc["station"]["lon_deg"])


def night_means(entries: list[CycleEntry]) -> list[dict]:
    """Per station: the night mean of ξ, η of its cycles — computed by
    :func:`zenith_astrometry.combine.combine_fixes` (one convention for the internal σ from
    the cycles' σ and the external σ, internal × √χ²ᵣ, with ``combine`` and ``campaign``'s
    ``nights.json``) —, the systematic σ, and the difference from the register's reference
    DOV: its σ (combine's, the larger of internal and external with the reference's σ, and
    the systematic σ in quadrature) and significance."""
    from zenith_astrometry.combine import combine_fixes

    out = []
    for station in sorted({e.station for e in entries}):
        es = [e for e in entries if e.station == station and e.dov.get("xi_arcsec") is not None]
        if not es:
            continue
        # the report's station is the caller's: every cycle of it in one group
        docs = [{**e.doc, "register_station": {**(e.doc.get("register_station") or {}),
                                               "name": station}} for e in es]
        ref = es[0].reference
        ref = ref if ref and ref.get("xi_arcsec") is not None and \
            ref.get("eta_arcsec") is not None else None
        (g,) = combine_fixes(docs, by="station", reference=ref)
        dov, cmp_ = g["dov"], g["comparison"]
        row = {"station": station, "n_cycles": len(es)}
        for comp, part in (("xi", "lat"), ("eta", "lon_sky")):
            m = g[part]
            row[f"{comp}_arcsec"] = dov[f"{comp}_arcsec"]
            row[f"sigma_{comp}_internal_arcsec"] = dov[f"sigma_{comp}_internal_arcsec"]
            row[f"sigma_{comp}_external_arcsec"] = dov[f"sigma_{comp}_external_arcsec"]
            row[f"chi2r_{comp}"] = (m["birge_ratio"] ** 2 if m["birge_ratio"] is not None
                                    else None)
            # the systematic budget (terms common to a cycle): taken as common to the whole
            # night too, so it does not average down over cycles (conservative)
            sys_ = [e.dov.get(f"sigma_{comp}_sys_arcsec") for e in es]
            ssys = (float(np.mean([float(v) for v in sys_]))
                    if all(v is not None for v in sys_) else 0.0)
            row[f"sigma_{comp}_sys_arcsec"] = ssys if ssys else None
            if cmp_ is not None:
                si = cmp_[f"sigma_d{comp}_internal_arcsec"]
                se = cmp_[f"sigma_d{comp}_external_arcsec"]
                sd = math.hypot(max(si, se or 0.0), ssys)
                d = cmp_[f"d{comp}_arcsec"]
                row[f"ref_{comp}_arcsec"] = cmp_[f"{comp}_arcsec"]
                row[f"d{comp}_arcsec"] = d
                row[f"sigma_d{comp}_arcsec"] = sd
                row[f"z_{comp}"] = d / sd if sd > 0 else None
        out.append(row)
    return out


# --------------------------------------------------------------------------------------------
# HTML
# --------------------------------------------------------------------------------------------

_CSS = """
body { font-family: sans-serif; margin: 1.5em; max-width: 70em; color: #222 }
table { border-collapse: collapse; margin: 0.6em 0 1.2em 0; font-size: 0.9em }
th, td { border: 1px solid #bbb; padding: 0.2em 0.5em; text-align: right }
th { background: #eee } td.l, th.l { text-align: left }
figure { display: inline-block; margin: 0.4em; vertical-align: top }
figure img { max-width: 34em; border: 1px solid #ddd }
figcaption { font-size: 0.85em; color: #555 }
.note { color: #555; font-size: 0.9em }
"""


def _e(v) -> str:
    return html.escape(str(v))


def _num(v, fmt="{:.3f}") -> str:
    if v is None:
        return ""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return _e(v)
    return fmt.format(f) if math.isfinite(f) else ""


def _img(path, caption) -> str:
    with open(path, "rb") as fh:
        b64 = base64.b64encode(fh.read()).decode("ascii")
    return (f'<figure><img alt="{_e(caption)}" src="data:image/png;base64,{b64}">'
            f"<figcaption>{_e(caption)}</figcaption></figure>")


def _table(header, rows, left=()) -> str:
    h = "".join(f'<th class="{"l" if i in left else ""}">{_e(c)}</th>'
                for i, c in enumerate(header))
    body = "".join("<tr>" + "".join(f'<td class="{"l" if i in left else ""}">{c}</td>'
                                    for i, c in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _flatten(d, prefix="") -> list[tuple[str, object]]:
    out = []
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _flatten(v, name + " / ")
        elif isinstance(v, list | tuple) and v and all(isinstance(x, dict) for x in v):
            for i, x in enumerate(v):
                out += _flatten(x, f"{name} [{i}] / ")
        else:
            out.append((name, v))
    return out


def _budget_html(doc) -> str:
    """The σ budget of a cycle: the systematic terms (``systematic_budget``: term, value,
    σ of Φ and of Λ·cos Φ, source), the statistical / systematic / total σ of the station,
    and the solver's predicted-versus-achieved ``error_budget``."""
    parts = []
    sysb = doc.get("systematic_budget")
    if isinstance(sysb, dict) and sysb.get("terms"):
        rows = [[_e(t.get("term", "")), _e(t.get("description", "")),
                 _num(t.get("value"), "{:.4g}"), _e(t.get("unit", "")),
                 _num(t.get("sigma_lat_arcsec"), "{:.4f}"),
                 _num(t.get("sigma_lon_arcsec"), "{:.4f}"), _e(t.get("source", ""))]
                for t in sysb["terms"]]
        st = doc.get("station") or {}
        for part, what in (("sys", "systematic (quadrature sum)"),
                           ("stat", "statistical (the cycle fit)"), ("total", "total")):
            if st.get(f"sigma_lat_{part}_arcsec") is not None:
                rows.append([f"<b>{_e(what)}</b>", "", "", "",
                             _num(st[f"sigma_lat_{part}_arcsec"], "{:.4f}"),
                             _num(st.get(f"sigma_lon_{part}_arcsec"), "{:.4f}"), ""])
        parts.append(_table(["term", "what", "value", "unit", "σ Φ (″)", "σ Λ·cos Φ (″)",
                             "source"], rows, left=(0, 1, 6)))
    b = doc.get("error_budget")
    if isinstance(b, dict) and b:
        rows = [[_e(k), _num(v, "{:.4g}") if isinstance(v, int | float) else _e(v)]
                for k, v in _flatten(b)]
        parts.append("<p class='note'>predicted against achieved σ of the cycle fit "
                     "(error_budget)</p>" + _table(["quantity", "value"], rows, left=(0,)))
    return "".join(parts)


def _priors_html(doc) -> str:
    """The instrument's calibration carried as priors (fix.json ``priors``): per parameter
    the prior, the fitted value and how far the cycle moved it, in σ of that move."""
    pb = doc.get("priors")
    if not isinstance(pb, dict) or not pb.get("parameters"):
        return ""
    rows = [[_e(p.get("parameter", "")), _e(p.get("unit", "")),
             _num(p.get("prior"), "{:.7g}"), _num(p.get("sigma_prior"), "{:.3g}"),
             _num(p.get("fitted"), "{:.7g}"), _num(p.get("sigma_fitted"), "{:.3g}"),
             _num(p.get("moved"), "{:+.4g}"), _num(p.get("moved_sigma"), "{:+.2f}")]
            for p in pb["parameters"]]
    scale = pb.get("scale")
    head = (f"<p class='note'>priors from {_e(pb.get('source') or '?')}"
            + (f" (σ × {_num(scale, '{:.3g}')})" if scale not in (None, 1, 1.0) else "")
            + f": χ² = {_num(pb.get('chi2'), '{:.2f}')} for {int(pb.get('n') or 0)} "
            "parameter(s) — |moved/σ| ≫ 3 says the instrument changed</p>")
    return head + _table(["parameter", "unit", "prior", "σ prior", "fitted", "σ fitted",
                          "moved", "moved/σ"], rows, left=(0, 1))


def _cycle_rows(entries):
    rows = []
    for e in entries:
        st, d = e.doc["station"], e.dov
        rows.append([_e(e.station), _e(e.name), _e(e.epoch or ""),
                     _num(st["lat_deg"], "{:.7f}"), _num(st["lon_deg"], "{:.7f}"),
                     _num(d.get("xi_arcsec")), _num(d.get("sigma_xi_arcsec")),
                     _num(d.get("eta_arcsec")), _num(d.get("sigma_eta_arcsec")),
                     _num(d.get("sigma_xi_total_arcsec")), _num(d.get("sigma_eta_total_arcsec")),
                     _e(e.doc.get("n_frames", "")), _e(e.doc.get("n_stars", "")),
                     _num(e.doc.get("rms_px"), "{:.4f}")])
    return _table(["station", "cycle", "epoch (UTC)", "Φ (°)", "Λ (°)", "ξ (″)", "σξ (″)",
                   "η (″)", "ση (″)", "σξ total (″)", "ση total (″)", "frames", "stars",
                   "rms (px)"], rows, left=(0, 1, 2))


def _means_html(means) -> str:
    rows = []
    for m in means:
        for comp, sym in (("xi", "ξ"), ("eta", "η")):
            rows.append([_e(m["station"]), sym, _e(m["n_cycles"]), _num(m[f"{comp}_arcsec"]),
                         _num(m[f"sigma_{comp}_internal_arcsec"]),
                         _num(m[f"sigma_{comp}_external_arcsec"]),
                         _num(m.get(f"sigma_{comp}_sys_arcsec")),
                         _num(m.get(f"ref_{comp}_arcsec")), _num(m.get(f"d{comp}_arcsec")),
                         _num(m.get(f"sigma_d{comp}_arcsec")),
                         _num(m.get(f"z_{comp}"), "{:+.2f}")])
    return _table(["station", "", "cycles", "mean (″)", "σ internal (″)", "σ external (″)",
                   "σ systematic (″)", "reference (″)", "mean − reference (″)",
                   "σ of the difference (″)", "difference / σ"], rows, left=(0, 1))


def _dov_plot(entries, tmp) -> str | None:
    from astropy.table import Table

    from zenith_astrometry import plots

    ok = [e for e in entries if e.epoch]
    if not ok:
        return None
    t = Table({
        "status": ["ok"] * len(ok), "station": [e.station for e in ok],
        "time_utc": [e.epoch for e in ok],
        **{k: [float(e.dov.get(k, np.nan)) if e.dov.get(k) is not None else np.nan
               for e in ok]
           for k in ("xi_arcsec", "eta_arcsec", "sigma_xi_arcsec", "sigma_eta_arcsec")},
        "lat_deg": [e.doc["station"]["lat_deg"] for e in ok],
        "lon_deg": [e.doc["station"]["lon_deg"] for e in ok],
        "sigma_lat_arcsec": [e.doc["station"]["sigma_lat_arcsec"] for e in ok],
        "sigma_lon_arcsec": [e.doc["station"]["sigma_lon_arcsec"] for e in ok],
    })
    ref = {e.station: e.reference for e in ok if e.reference}
    path = os.path.join(tmp, "dov.png")
    plots.plot_dov_time_series(t, path, reference=ref or None)
    return path


def write_report(path: str, entries: list[CycleEntry], *, title: str,
                 notes=()) -> str:
    """Write one self-contained HTML report of the given cycles (atomically)."""
    entries = sorted(entries, key=lambda e: (e.station, e.epoch or "", e.name))
    stations = sorted({e.station for e in entries})
    out = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{_e(title)}"
           f"</title><style>{_CSS}</style></head><body>", f"<h1>{_e(title)}</h1>",
           f"<p class='note'>zenith_astrometry {_e(__version__)}; {len(entries)} cycle(s) "
           f"at {len(stations)} station(s): {_e(', '.join(stations))}. ξ = Φ − φ, "
           "η = (Λ − λ)·cos φ; σ are 1σ; Λ east-positive.</p>"]
    for n in notes:
        out.append(f"<p class='note'>{_e(n)}</p>")
    out += ["<h2>Cycles</h2>", _cycle_rows(entries)]
    means = night_means(entries)
    if means:
        out += ["<h2>Night means per station</h2>",
                "<p class='note'>Weighted means of the cycles' ξ, η; internal σ from the "
                "cycles' σ, external σ = internal × √χ²ᵣ of the cycles about the mean (one "
                "cycle: none); σ systematic: the mean of the cycles' systematic budgets, "
                "taken as common to the night (it does not average down over cycles). The "
                "difference from the register's reference has the σ √(max(internal, "
                "external)² + systematic² + σ_ref²).</p>", _means_html(means)]
    with tempfile.TemporaryDirectory(prefix="zenith-report-") as tmp:
        p = _dov_plot(entries, tmp)
        if p is not None:
            out += ["<h2>Deflection of the vertical over the night</h2>",
                    _img(p, "ξ and η per cycle (1σ)")]
        budgets = [(e, _budget_html(e.doc) + _priors_html(e.doc)) for e in entries]
        if any(b for _, b in budgets):
            out.append("<h2>σ budget</h2>")
            for e, b in budgets:
                if b:
                    out += [f"<h3>{_e(e.station)} {_e(e.name)}</h3>", b]
        out.append("<h2>Per cycle</h2>")
        for e in entries:
            out.append(f"<h3>{_e(e.station)} — {_e(e.name)} ({_e(e.epoch or '')})</h3>")
            d = e.dov
            if d.get("xi_arcsec") is not None:
                out.append(f"<p>ξ = {_num(d['xi_arcsec'])}″ ± {_num(d['sigma_xi_arcsec'])}″, "
                           f"η = {_num(d['eta_arcsec'])}″ ± {_num(d['sigma_eta_arcsec'])}″ "
                           f"(geodetic φ = {_num(d.get('geodetic_lat_deg'), '{:.7f}')}°, "
                           f"λ = {_num(d.get('geodetic_lon_deg'), '{:.7f}')}°)</p>")
            if e.reference:
                r = e.reference
                out.append(f"<p>register reference: ξ = {_num(r.get('xi_arcsec'))}″, "
                           f"η = {_num(r.get('eta_arcsec'))}″</p>")
            tan = e.doc.get("tan_fix")
            if tan and tan.get("lat_deg") is not None:
                out.append(f"<p class='note'>TAN-based fix Φ = {_num(tan['lat_deg'], '{:.7f}')}°,"
                           f" Λ = {_num(tan['lon_deg'], '{:.7f}')}° (no tiltmeter, no "
                           "camera model: a comparison, not a result)</p>")
            figs = []
            if e.plot_dir:
                for name, caption in CYCLE_PLOTS:
                    fp = os.path.join(e.plot_dir, name)
                    if os.path.isfile(fp):
                        figs.append(_img(fp, caption))
                if not os.path.isfile(os.path.join(e.plot_dir, "quality_colour.png")):
                    out.append("<p class='note'>residuals against colour: unavailable (the "
                               "catalogue rows carry no B−V or BP−RP)</p>")
            out.append("".join(figs))
            skipped = e.doc.get("skipped") or []
            if skipped:
                out.append("<p class='note'>skipped: " + "; ".join(
                    f"{_e(os.path.basename(str(s.get('file'))))}: {_e(s.get('reason'))}"
                    for s in skipped) + "</p>")
            for n in list(e.doc.get("notes") or []) + e.notes:
                out.append(f"<p class='note'>{_e(n)}</p>")
    out.append("</body></html>")
    atomic.write_text(path, "\n".join(out) + "\n")
    return path


def write_night_reports(out_dir: str, entries: list[CycleEntry], *,
                        prefix: str = "report") -> dict:
    """One report per night (:func:`zenith_astrometry.combine.night_of`: the local evening
    date) in ``out_dir``: ``<prefix>_<YYYY-MM-DD>.html``. Returns ``{night: path}``."""
    from zenith_astrometry.combine import night_of

    nights: dict[str, list[CycleEntry]] = {}
    for e in entries:
        if not e.epoch:
            continue
        nights.setdefault(night_of(e.epoch, _lon_of(e)), []).append(e)
    paths = {}
    for night, es in sorted(nights.items()):
        paths[night] = write_report(os.path.join(out_dir, f"{prefix}_{night}.html"), es,
                                    title=f"zenith_astrometry: night of {night}")
    return paths
