"""Night (and campaign) means of station fixes: internal and external σ, reference DOV.

Cycles of one station and one night are combined by weighted means of Φ and of Λ·cos Φ (on
the sky), each coordinate separately (their per-cycle errors need not be alike, issue 13):

* **internal σ** = (Σ wᵢ)^−½ with wᵢ = 1/σᵢ²: what the cycles' stated σ promise;
* **external σ** = internal σ·√(χ²/(n − 1)), χ² = Σ wᵢ (xᵢ − x̄)²: the σ the cycles' scatter
  says (Birge ratio √(χ²/(n − 1))); it sees what is common to a cycle but differs between
  cycles (anomalous refraction over hours, re-levelling), which no cycle's own σ can.

The recommended σ is the larger of the two. A night is the local evening date: the UTC
instant shifted by the station's longitude (15°/h) and by −12 h, so that one night's
cycles share a date on either side of midnight. Stations are told apart by their geodetic
coordinates (``dov``) rounded to 0.001° (≈ 100 m), else by the fix rounded to 0.01°.

With reference deflections of the vertical (ξ, η; from the station register when it exists,
or given), each mean's difference from them, its σ and its significance are reported.
Angles in degrees unless a name says ``_arcsec``; longitudes east-positive in (−180, 180].
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from zenith_astrometry.camera import wrap_lon
from zenith_astrometry.exceptions import InputError

__all__ = ["combine_fixes", "load_fix", "night_of", "station_of", "weighted_mean"]


def load_fix(fix) -> dict:
    """A fix dict: a ``fix.json`` path or a dict (``fix.json`` / ``CycleSolution.to_dict``)."""
    if isinstance(fix, dict):
        doc = fix
    else:
        path = os.fspath(fix)
        try:
            with open(path, encoding="utf-8") as fh:
                doc = json.load(fh)
        except FileNotFoundError:
            raise InputError(f"no such fix file: {path}") from None
        except (OSError, ValueError) as exc:
            raise InputError(f"{path} is not a readable fix.json: {exc}") from None
        doc = dict(doc)
        doc.setdefault("_source", path)
    st = doc.get("station")
    if not isinstance(st, dict) or not all(k in st for k in (
            "lat_deg", "lon_deg", "sigma_lat_arcsec", "sigma_lon_arcsec")):
        raise InputError(f"{doc.get('_source', 'a fix')}: no station with lat_deg, lon_deg, "
                         "sigma_lat_arcsec, sigma_lon_arcsec")
    return doc


def _time_of(doc):
    t = doc.get("time_utc")
    if isinstance(t, dict):
        t = t.get("mean")
    return t


def night_of(time_utc, lon_deg) -> str | None:
    """The local evening date (ISO ``YYYY-MM-DD``) of an instant at a longitude."""
    if not time_utc:
        return None
    from astropy.time import Time, TimeDelta

    try:
        t = Time(time_utc, scale="utc")
    except ValueError:
        return None
    local = t + TimeDelta((float(lon_deg) / 15.0 - 12.0) * 3600.0, format="sec")
    return local.isot[:10]


def station_of(doc) -> str:
    """A station key: geodetic coordinates to 0.001°, else the fix to 0.01°."""
    dov = doc.get("dov")
    if isinstance(dov, dict) and dov.get("geodetic_lat_deg") is not None:
        return f"{dov['geodetic_lat_deg']:+.3f},{float(wrap_lon(dov['geodetic_lon_deg'])):+.3f}"
    st = doc["station"]
    return f"{st['lat_deg']:+.2f},{float(wrap_lon(st['lon_deg'])):+.2f}"


def weighted_mean(values, sigmas) -> dict:
    """Weighted mean with internal and external (χ²-scaled) σ.

    Returns ``mean``, ``sigma_internal``, ``sigma_external`` (None for one value),
    ``sigma`` (the larger), ``chi2``, ``dof``, ``birge_ratio`` (√(χ²/dof)).
    """
    x = np.asarray(values, dtype=float)
    s = np.asarray(sigmas, dtype=float)
    if x.size == 0:
        raise InputError("nothing to combine")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(s)) and np.all(s > 0)):
        raise InputError("every value needs a finite value and a positive σ")
    w = 1.0 / s**2
    mean = float(np.sum(w * x) / np.sum(w))
    s_int = float(1.0 / math.sqrt(np.sum(w)))
    dof = x.size - 1
    chi2 = float(np.sum(w * (x - mean) ** 2))
    if dof > 0:
        birge = math.sqrt(chi2 / dof)
        s_ext = s_int * birge
    else:
        birge = s_ext = None
    return {"mean": mean, "sigma_internal": s_int, "sigma_external": s_ext,
            "sigma": max(s_int, s_ext) if s_ext is not None else s_int, "chi2": chi2,
            "dof": dof, "birge_ratio": birge}


def _sig(doc, coord, kind):
    st = doc["station"]
    if kind == "total":
        v = st.get(f"sigma_{coord}_total_arcsec")
        if v is None:
            raise InputError(f"{doc.get('_source', 'a fix')}: no total σ "
                             f"(sigma_{coord}_total_arcsec) in its station")
        return float(v)
    return float(st[f"sigma_{coord}_arcsec"])


def _compare(mean_xi, mean_eta, ref):
    out = {"xi_arcsec": float(ref["xi_arcsec"]), "eta_arcsec": float(ref["eta_arcsec"]),
           "sigma_xi_arcsec": float(ref.get("sigma_xi_arcsec", 0.0) or 0.0),
           "sigma_eta_arcsec": float(ref.get("sigma_eta_arcsec", 0.0) or 0.0),
           "source": ref.get("source", "given")}
    for c, m in (("xi", mean_xi), ("eta", mean_eta)):
        d = m["value"] - out[f"{c}_arcsec"]
        sr = out[f"sigma_{c}_arcsec"]
        si = math.hypot(m["sigma_internal"], sr)
        se = math.hypot(m["sigma_external"], sr) if m["sigma_external"] is not None else None
        s = max(si, se) if se is not None else si
        out[f"d{c}_arcsec"] = d
        out[f"sigma_d{c}_internal_arcsec"] = si
        out[f"sigma_d{c}_external_arcsec"] = se
        out[f"significance_{c}"] = d / s if s > 0 else None
    return out


def combine_fixes(fixes, *, by: str = "night", reference=None, sigma: str = "stat") -> list:
    """Combine cycle fixes into night (or station) means.

    Parameters
    ----------
    fixes : fix dicts or ``fix.json`` paths (``reduce``'s output, or
        ``CycleSolution.to_dict()``).
    by : ``"night"`` (station and local evening date; default) or ``"station"`` (all nights
        of a station: a campaign mean of the cycles).
    reference : reference deflection of the vertical: a dict ``xi_arcsec``, ``eta_arcsec``
        (optional ``sigma_xi_arcsec``, ``sigma_eta_arcsec``, ``source``), or a dict station
        key (:func:`station_of`) → such a dict. Needs the fixes' geodetic coordinates.
    sigma : ``"stat"`` (each cycle's statistical σ, default) or ``"total"`` (statistical +
        systematic budget: ``sigma_*_total_arcsec``).

    Returns
    -------
    list of dicts, one per group (keys in docs/combine.md).
    """
    if by not in ("night", "station"):
        raise InputError(f"by must be 'night' or 'station', not {by!r}")
    if sigma not in ("stat", "total"):
        raise InputError(f"sigma must be 'stat' or 'total', not {sigma!r}")
    docs = [load_fix(f) for f in fixes]
    if not docs:
        raise InputError("no fixes to combine")
    groups: dict[tuple, list] = {}
    for d in docs:
        st = d["station"]
        key = (station_of(d),
               night_of(_time_of(d), st["lon_deg"]) if by == "night" else None)
        groups.setdefault(key, []).append(d)
    out = []
    for (skey, night), items in sorted(groups.items(), key=lambda kv: (kv[0][0],
                                                                       kv[0][1] or "")):
        lat0 = float(items[0]["station"]["lat_deg"])
        lon0 = float(items[0]["station"]["lon_deg"])
        cphi = math.cos(math.radians(lat0))
        dlat = [(float(d["station"]["lat_deg"]) - lat0) * 3600.0 for d in items]
        dlon = [float(wrap_lon(float(d["station"]["lon_deg"]) - lon0)) * 3600.0 * cphi
                for d in items]
        m_lat = weighted_mean(dlat, [_sig(d, "lat", sigma) for d in items])
        m_lon = weighted_mean(dlon, [_sig(d, "lon", sigma) for d in items])
        lat = lat0 + m_lat["mean"] / 3600.0
        lon = float(wrap_lon(lon0 + m_lon["mean"] / 3600.0 / cphi))
        times = sorted(t for t in (_time_of(d) for d in items) if t)
        g = {
            "station": skey, "night": night, "n_cycles": len(items),
            "lat_deg": lat, "lon_deg": lon,
            "lat": {k: v for k, v in m_lat.items() if k != "mean"},
            "lon_sky": {k: v for k, v in m_lon.items() if k != "mean"},
            "sigma_kind": sigma,
            "time_first": times[0] if times else None,
            "time_last": times[-1] if times else None,
            "cycles": [{"source": d.get("_source"), "time_utc": _time_of(d),
                        "lat_deg": float(d["station"]["lat_deg"]),
                        "lon_deg": float(d["station"]["lon_deg"]),
                        "sigma_lat_arcsec": _sig(d, "lat", sigma),
                        "sigma_lon_arcsec": _sig(d, "lon", sigma),
                        "residual_lat_arcsec": dl - m_lat["mean"],
                        "residual_lon_arcsec": dn - m_lon["mean"]}
                       for d, dl, dn in zip(items, dlat, dlon)],
            "dov": None, "comparison": None,
        }
        dov0 = items[0].get("dov")
        if isinstance(dov0, dict) and dov0.get("geodetic_lat_deg") is not None:
            glat, glon = float(dov0["geodetic_lat_deg"]), float(dov0["geodetic_lon_deg"])
            cg = math.cos(math.radians(glat))
            xi = {"value": (lat - glat) * 3600.0, "sigma_internal": m_lat["sigma_internal"],
                  "sigma_external": m_lat["sigma_external"]}
            eta = {"value": float(wrap_lon(lon - glon)) * 3600.0 * cg,
                   "sigma_internal": m_lon["sigma_internal"] * cg / cphi,
                   "sigma_external": (None if m_lon["sigma_external"] is None else
                                      m_lon["sigma_external"] * cg / cphi)}
            g["dov"] = {"xi_arcsec": xi["value"], "eta_arcsec": eta["value"],
                        "sigma_xi_internal_arcsec": xi["sigma_internal"],
                        "sigma_xi_external_arcsec": xi["sigma_external"],
                        "sigma_eta_internal_arcsec": eta["sigma_internal"],
                        "sigma_eta_external_arcsec": eta["sigma_external"],
                        "geodetic_lat_deg": glat, "geodetic_lon_deg": glon}
            ref = reference
            if isinstance(ref, dict) and "xi_arcsec" not in ref:
                ref = ref.get(skey)
            if ref is not None:
                g["comparison"] = _compare(xi, eta, ref)
        elif reference is not None:
            raise InputError(f"station {skey}: a reference DOV needs the fixes' geodetic "
                             "coordinates (dov)")
        out.append(g)
    return out
