"""The systematic error budget of a cycle: the terms common to all its frames.

The statistical σ of a cycle fit (:mod:`zenith_astrometry.solver`) is a within-cycle
precision: it cannot see an error that every frame of the cycle shares. This module holds
the terms that are common to a cycle, their default sizes with their sources
(``/work/shared/design/error-budget.md``; docs/solver.md, "The systematic budget"), and the
conversion of each into a σ of the astronomical latitude Φ and longitude Λ (on the sky,
Λ·cos Φ):

========================  =====================================================  ===========
term                      effect on the fix                                      default
========================  =====================================================  ===========
``time``                  clock / shutter-latency offset δt: δΛ = 15.041″/s·δt   2 ms
``ut1``                   UT1−UTC of the IERS table: as a time offset            table age
``pole``                  polar motion (x_p, y_p): δΦ ≤ δp, δΛ·cos Φ ≤ δp·sin Φ   table age
``refraction``            anomalous refraction common to the cycle (per axis)    0.04″
``tilt_scale``            tiltmeter scale error × the measured axis tilt         1 %
``tilt_rotation``         tiltmeter orientation error × the measured axis tilt   1°
``catalog``               catalogue frame (orientation) error (per axis)         1 mas
========================  =====================================================  ===========

The Earth-orientation terms follow IERS Bulletin A's prediction accuracy with D the days
from the first predicted value of the table in use to the frame time:
S_x,y = 0.68 mas·D^0.80, S_UT1 = 0.25 ms·D^0.75; for a time covered by observed (rapid)
values 0.10 mas and 19 µs. The tiltmeter terms need the solver (the station's response to a
change of the readings) and are computed there; this module gives their σ.

The instrument file's ``[budget]`` table (docs/frames.md) overrides any default; its keys are
:data:`BUDGET_KEYS`. All σ are 1σ; the terms are independent and add in quadrature.
"""

from __future__ import annotations

import math

from zenith_astrometry.exceptions import InputError

__all__ = ["BUDGET_DEFAULTS", "BUDGET_KEYS", "EARTH_ROTATION_ARCSEC_S", "budget_config",
           "eop_sigmas", "report_lines", "shift_terms"]

#: Earth rotation rate against the stars, arcsec of rotation angle per second (IERS).
EARTH_ROTATION_ARCSEC_S = math.degrees(7.292115146706979e-5) * 3600.0

#: defaults of the ``[budget]`` keys and where each value comes from
BUDGET_DEFAULTS: dict[str, tuple[float | None, str, str]] = {
    "time_offset_ms": (
        2.0, "ms",
        "GNSS-flash timing of video cameras ±3–5 ms (95 %), Camilleri 2024 (JOA 14(3)); internal "
        "time bias in practically all cameras tested, Kamiński et al. 2023 (PASP); no DZC "
        "shutter-latency value published: calibrate and set it"),
    "ut1_sigma_ms": (
        None, "ms",
        "IERS Bulletin A prediction accuracy S_t = 0.25 ms·D^0.75 (D = days after the table's "
        "first predicted value); 19 µs for observed (rapid) values, Bulletin A XIX-020, "
        "XXVI-023"),
    "pole_sigma_mas": (
        None, "mas",
        "IERS Bulletin A prediction accuracy S_x,y = 0.68 mas·D^0.80; 0.10 mas for observed "
        "(rapid) values, Bulletin A XIX-020, XXVI-023"),
    "eop_age_days": (
        None, "d",
        "days of Earth-orientation prediction (default: frame time − the IERS table's first "
        "predicted day, 0 when the time is covered by observed values)"),
    "refraction_arcsec": (
        0.04, "arcsec",
        "anomalous refraction: a lower-frequency offset of ≈ 0.04″ beside 0.05–0.2″ "
        "fluctuations at periods of hours, Hirt 2006 (A&A 459, 283)"),
    "tilt_scale": (
        0.01, "1",
        "tiltmeter scale factor, relative; no published value (Lippmann HRTM specification not "
        "retrieved): 1 % assumed for an uncalibrated tiltmeter (calibrate and set it)"),
    "tilt_rotation_deg": (
        1.0, "deg",
        "tiltmeter axes against the sensor axes (Liu et al. 2016, Opt. Precision Eng. 24(9) "
        "name the term, no value): 1° assumed for an uncalibrated mounting"),
    "catalog_arcsec": (
        0.001, "arcsec",
        "Gaia DR3 frame spin ≤ 80 µas/yr (G = 11–13) over ten years from J2016, "
        "Cantat-Gaudin & Brandt 2021 (A&A 649, A124)"),
    "frame_sigma_arcsec": (
        0.3, "arcsec",
        "per-frame common error used where a cycle cannot estimate it (fewer than 4 frames): "
        "≈ 0.3″ per frame, VESTA (zenith-camera.md §5; single-epoch zenith coordinates "
        "fluctuate by several arcseconds, Varna et al., EGU23-1965)"),
    "pivot_sigma_px": (
        2.5, "px",
        "pivot (image of the rotation axis) held at its prior when a fit cannot locate it "
        "(one frame or one turntable angle): the seed paper's compensated offset "
        "(2.32, −1.09) px on its 4096² sensor, ≈ 20 µm of mechanical centring"),
}
BUDGET_KEYS = frozenset(BUDGET_DEFAULTS)

_RAPID_POLE_MAS = 0.10
_RAPID_UT1_MS = 0.019


def budget_config(cfg=None) -> dict:
    """The ``[budget]`` values with defaults filled in; raises :class:`InputError` for unknown
    keys, non-numbers and negative values. Returns ``{key: value}`` and ``"_given"``: the set
    of keys the caller gave."""
    cfg = dict(cfg or {})
    bad = set(cfg) - BUDGET_KEYS
    if bad:
        raise InputError(f"unknown key(s) {sorted(bad)} in [budget]; known: "
                         f"{', '.join(sorted(BUDGET_KEYS))}")
    out = {}
    for key, (default, _unit, _src) in BUDGET_DEFAULTS.items():
        v = cfg.get(key, default)
        if v is not None:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v < 0:
                raise InputError(f"[budget] {key} must be a non-negative number, not {v!r}")
            v = float(v)
        out[key] = v
    out["_given"] = set(cfg)
    return out


def _iers_predictions_from():
    """MJD of the first predicted row of the Earth-orientation table in use, or None."""
    try:
        from astropy.time import Time

        from zenith_astrometry.apparent import iers_version

        pf = iers_version().get("predictions_from")
        return None if pf is None else float(Time(pf, scale="utc").mjd)
    except Exception:  # the budget must not fail on a missing or odd table
        return None


def eop_sigmas(cfg: dict, times_mjd=None) -> tuple[float, float, str]:
    """σ of UT1−UTC (ms) and of each pole coordinate (mas) for the Earth-orientation values
    used, with a one-line statement of where they come from.

    ``cfg``: output of :func:`budget_config`; ``times_mjd``: the frames' UTC MJD (the latest
    counts). Order of precedence: ``ut1_sigma_ms``/``pole_sigma_mas`` given; ``eop_age_days``
    given; the age from the IERS table in use and the frame times; with neither the rapid
    (observed) level, said so.
    """
    age = cfg.get("eop_age_days")
    how = "given eop_age_days"
    if age is None:
        have_times = times_mjd is not None and len(times_mjd) > 0
        pf = _iers_predictions_from() if have_times else None
        if have_times and pf is not None:
            age = max(0.0, max(float(t) for t in times_mjd) - pf)
            how = ("frame time in the predicted part of the IERS table" if age > 0 else
                   "frame time covered by observed (rapid) IERS values")
        elif not have_times:
            age = 0.0
            how = "no frame times given: observed (rapid) values assumed"
        else:
            age = 0.0
            how = "the IERS table has no predicted part: observed values"
    if age > 0:
        ut1 = 0.25 * age ** 0.75
        pole = 0.68 * age ** 0.80
        how += f" ({age:.1f} d of prediction, Bulletin A accuracy formula)"
    else:
        ut1, pole = _RAPID_UT1_MS, _RAPID_POLE_MAS
    if cfg.get("ut1_sigma_ms") is not None:
        ut1 = cfg["ut1_sigma_ms"]
        how += "; UT1 σ given"
    if cfg.get("pole_sigma_mas") is not None:
        pole = cfg["pole_sigma_mas"]
        how += "; pole σ given"
    return float(ut1), float(pole), how


def shift_terms(cfg: dict, lat_deg: float, times_mjd=None) -> list[dict]:
    """The budget rows that act as a pure station shift (time, UT1, pole, refraction,
    catalogue): ``term``, ``value``, ``unit``, ``sigma_lat_arcsec``, ``sigma_lon_arcsec``
    (on the sky, Λ·cos Φ), ``source``."""
    cphi = math.cos(math.radians(lat_deg))
    sphi = abs(math.sin(math.radians(lat_deg)))
    ut1, pole, how = eop_sigmas(cfg, times_mjd)
    src = {k: v[2] for k, v in BUDGET_DEFAULTS.items()}
    given = cfg.get("_given", set())

    def s(key):
        return "instrument file [budget]" if key in given else src[key]

    w = EARTH_ROTATION_ARCSEC_S * 1e-3   # arcsec of longitude per ms
    rows = [
        {"term": "time", "description": "clock / shutter-latency offset",
         "value": cfg["time_offset_ms"], "unit": "ms", "sigma_lat_arcsec": 0.0,
         "sigma_lon_arcsec": w * cfg["time_offset_ms"] * cphi, "source": s("time_offset_ms")},
        {"term": "ut1", "description": "UT1−UTC of the IERS values used", "value": ut1,
         "unit": "ms", "sigma_lat_arcsec": 0.0, "sigma_lon_arcsec": w * ut1 * cphi,
         "source": how + "; " + src["ut1_sigma_ms"]},
        {"term": "pole", "description": "polar motion of the IERS values used (per axis)",
         "value": pole, "unit": "mas", "sigma_lat_arcsec": pole * 1e-3,
         "sigma_lon_arcsec": pole * 1e-3 * sphi, "source": how + "; " + src["pole_sigma_mas"]},
        {"term": "refraction", "description": "anomalous refraction common to the cycle",
         "value": cfg["refraction_arcsec"], "unit": "arcsec",
         "sigma_lat_arcsec": cfg["refraction_arcsec"],
         "sigma_lon_arcsec": cfg["refraction_arcsec"], "source": s("refraction_arcsec")},
        {"term": "catalog", "description": "catalogue frame orientation",
         "value": cfg["catalog_arcsec"], "unit": "arcsec",
         "sigma_lat_arcsec": cfg["catalog_arcsec"], "sigma_lon_arcsec": cfg["catalog_arcsec"],
         "source": s("catalog_arcsec")},
    ]
    for r in rows:
        r["corr_lat_lon"] = 0.0
    return rows


def report_lines(solution, tan_fix=None) -> list[str]:
    """Markdown lines for a report: the σ in two parts with the budget table, the held
    pivot's prior (one frame), and what the TAN-based fix's difference is made of
    (``tan_fix``: ``TanComparison.fix`` or None)."""
    st = solution.station()
    lines = ["", "## σ in two parts", "",
             "The **statistical** σ is what the cycle itself shows (its stars and the "
             "per-frame error, east–west "
             f"{solution.frame_sigma_east_arcsec:.3f}″ and north–south "
             f"{solution.frame_sigma_north_arcsec:.3f}″ per frame, "
             f"{solution.frame_components}). The **systematic** σ is the budget of the terms "
             "every frame of the cycle shares, which no cycle fit can see (docs/solver.md, "
             "\"The systematic budget\"); the **total** is both in quadrature.", "",
             "| term | σ of the term | σ_Φ (″) | σ_Λ cos Φ (″) | source |",
             "|---|---|---|---|---|"]
    for r in solution.systematic.get("terms", []):
        val = (f"{100 * r['value']:.3g} %" if r["unit"] == "1" else
               f"{r['value']:.3g} {r['unit']}")
        lines.append(f"| {r['term']} | {val} | "
                     f"{r['sigma_lat_arcsec']:.4f} | {r['sigma_lon_arcsec']:.4f} | "
                     f"{r['source']} |")
    for part, name in (("sys", "systematic"), ("stat", "statistical"), ("total", "total")):
        lines.append(f"| **{name}** | | {st[f'sigma_lat_{part}_arcsec']:.4f} | "
                     f"{st[f'sigma_lon_{part}_arcsec']:.4f} | |")
    prior = solution.systematic.get("pivot_prior_px")
    if prior:
        lines += ["", f"The pivot was held (one frame or one turntable angle cannot locate "
                  f"it): its prior uncertainty of {prior:.3g} px per axis is part of the "
                  "statistical σ above."]
    if tan_fix:
        from zenith_astrometry.tanfit import explain_tan_fix

        ex = explain_tan_fix(tan_fix, solution)
        lines += ["", "## The TAN-based fix", "", ex["summary"]]
    return lines
