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

__all__ = ["ROW_COLUMNS", "combine_fixes", "fix_files", "flat_rows", "load_fix", "night_of",
           "register_references", "station_of", "weighted_mean", "write_means"]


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
    """A station key: the station register's name (``register_station``), else the
    geodetic coordinates to 0.001°, else the fix to 0.01°."""
    reg = doc.get("register_station")
    if isinstance(reg, dict) and reg.get("name"):
        return str(reg["name"])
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
        key (:func:`station_of`) → such a dict (:func:`register_references` makes one from
        a station register). Needs the fixes' geodetic coordinates. Without it, a fix whose
        ``register_station`` carries a ``reference_dov`` (``--stations`` of the reducing
        commands) gives its station's reference.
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
            if ref is None:
                ref = _register_reference(items)
            if ref is not None:
                g["comparison"] = _compare(xi, eta, ref)
        elif reference is not None:
            raise InputError(f"station {skey}: a reference DOV needs the fixes' geodetic "
                             "coordinates (dov)")
        out.append(g)
    return out


def _register_reference(items):
    """The reference DOV the fixes' register station gives (``register_station``), or
    None."""
    for d in items:
        reg = d.get("register_station")
        ref = reg.get("reference_dov") if isinstance(reg, dict) else None
        if isinstance(ref, dict) and ref.get("xi_arcsec") is not None and \
                ref.get("eta_arcsec") is not None:
            return {**ref, "source": f"station register ({reg.get('name')})"}
    return None


def register_references(register, fixes, radius_m: float = 100.0) -> dict:
    """Station key (:func:`station_of`) → reference DOV, from a station register
    (:func:`zenith_astrometry.stations.load_register`: a path or a Register): a fix takes the
    register entry of its ``register_station`` name, else the one within ``radius_m``
    (horizontal distance) of its geodetic coordinates. Entries without a reference DOV are
    left out."""
    from zenith_astrometry.stations import load_register

    reg = load_register(register)
    out = {}
    for f in fixes:
        d = load_fix(f)
        key = station_of(d)
        if key in out:
            continue
        st = None
        named = d.get("register_station")
        if isinstance(named, dict) and named.get("name") in reg:
            st = reg[named["name"]]
        else:
            dov = d.get("dov")
            if isinstance(dov, dict) and dov.get("geodetic_lat_deg") is not None:
                st = _nearest(reg, float(dov["geodetic_lat_deg"]),
                              float(dov["geodetic_lon_deg"]), radius_m)
        if st is not None and st.has_reference:
            out[key] = {**st.reference(), "source": f"station register {reg.path} "
                        f"({st.name})"}
    return out


def _nearest(reg, lat, lon, radius_m):
    best, dist = None, math.inf
    for s in reg:
        dlat = math.radians(s.lat_deg - lat)
        dlon = math.radians(float(wrap_lon(s.lon_deg - lon))) * math.cos(math.radians(lat))
        d = 6371000.0 * math.hypot(dlat, dlon)
        if d < dist:
            best, dist = s, d
    return best if dist <= radius_m else None


def fix_files(paths) -> list[str]:
    """``fix.json`` files of the given files and folders: a cycle's output folder (its
    ``fix.json``), a campaign's (the ``fix.json`` of every solved cycle in
    ``campaign.json``), or a folder of cycle folders (``*/fix.json``)."""
    import glob

    out = []
    for p in paths:
        p = os.fspath(p)
        if os.path.isfile(p):
            out.append(p)
            continue
        if not os.path.isdir(p):
            raise InputError(f"{p} is neither a fix.json file nor a folder")
        if os.path.isfile(os.path.join(p, "fix.json")):
            out.append(os.path.join(p, "fix.json"))
            continue
        found = []
        camp = os.path.join(p, "campaign.json")
        if os.path.isfile(camp):
            try:
                with open(camp, encoding="utf-8") as fh:
                    cycles = json.load(fh).get("cycles") or []
            except (OSError, ValueError, AttributeError) as exc:
                raise InputError(f"{camp} is not a campaign summary: {exc}") from None
            for c in cycles:
                if isinstance(c, dict) and c.get("status") == "ok" and c.get("out_dir"):
                    f = os.path.join(p, os.path.basename(os.path.normpath(c["out_dir"])),
                                     "fix.json")
                    if os.path.isfile(f):
                        found.append(f)
        else:
            found = sorted(glob.glob(os.path.join(p, "*", "fix.json")))
        if not found:
            raise InputError(f"{p} holds no fix.json (neither a cycle's nor a campaign's "
                             "output folder)")
        out.extend(found)
    return out


#: columns of the flat table of group means (``nights.csv``), with units
ROW_COLUMNS = [
    ("station", None), ("night", None), ("n_cycles", None), ("sigma_kind", None),
    ("time_first", None), ("time_last", None),
    ("lat_deg", "deg"), ("sigma_lat_internal_arcsec", "arcsec"),
    ("sigma_lat_external_arcsec", "arcsec"), ("sigma_lat_arcsec", "arcsec"),
    ("chi2_lat", None), ("birge_ratio_lat", None),
    ("lon_deg", "deg"), ("sigma_lon_internal_arcsec", "arcsec"),
    ("sigma_lon_external_arcsec", "arcsec"), ("sigma_lon_arcsec", "arcsec"),
    ("chi2_lon", None), ("birge_ratio_lon", None), ("dof", None),
    ("xi_arcsec", "arcsec"), ("sigma_xi_internal_arcsec", "arcsec"),
    ("sigma_xi_external_arcsec", "arcsec"),
    ("eta_arcsec", "arcsec"), ("sigma_eta_internal_arcsec", "arcsec"),
    ("sigma_eta_external_arcsec", "arcsec"),
    ("ref_xi_arcsec", "arcsec"), ("ref_eta_arcsec", "arcsec"),
    ("dxi_arcsec", "arcsec"), ("sigma_dxi_arcsec", "arcsec"), ("significance_xi", None),
    ("deta_arcsec", "arcsec"), ("sigma_deta_arcsec", "arcsec"), ("significance_eta", None),
    ("reference_source", None),
]


def flat_rows(groups) -> list[dict]:
    """One flat dict per group (:data:`ROW_COLUMNS`; σ of Λ on the sky; None where a
    value does not exist)."""
    rows = []
    for g in groups:
        la, lo = g["lat"], g["lon_sky"]
        dov = g.get("dov") or {}
        cmp_ = g.get("comparison") or {}
        r = {"station": g["station"], "night": g["night"], "n_cycles": g["n_cycles"],
             "sigma_kind": g["sigma_kind"], "time_first": g["time_first"],
             "time_last": g["time_last"], "lat_deg": g["lat_deg"],
             "sigma_lat_internal_arcsec": la["sigma_internal"],
             "sigma_lat_external_arcsec": la["sigma_external"], "sigma_lat_arcsec": la["sigma"],
             "chi2_lat": la["chi2"], "birge_ratio_lat": la["birge_ratio"],
             "lon_deg": g["lon_deg"], "sigma_lon_internal_arcsec": lo["sigma_internal"],
             "sigma_lon_external_arcsec": lo["sigma_external"], "sigma_lon_arcsec": lo["sigma"],
             "chi2_lon": lo["chi2"], "birge_ratio_lon": lo["birge_ratio"], "dof": la["dof"]}
        for k in ("xi_arcsec", "sigma_xi_internal_arcsec", "sigma_xi_external_arcsec",
                  "eta_arcsec", "sigma_eta_internal_arcsec", "sigma_eta_external_arcsec"):
            r[k] = dov.get(k)
        r["ref_xi_arcsec"] = cmp_.get("xi_arcsec")
        r["ref_eta_arcsec"] = cmp_.get("eta_arcsec")
        for c in ("xi", "eta"):
            r[f"d{c}_arcsec"] = cmp_.get(f"d{c}_arcsec")
            sig = [v for v in (cmp_.get(f"sigma_d{c}_internal_arcsec"),
                               cmp_.get(f"sigma_d{c}_external_arcsec")) if v is not None]
            r[f"sigma_d{c}_arcsec"] = max(sig) if sig else None
            r[f"significance_{c}"] = cmp_.get(f"significance_{c}")
        r["reference_source"] = cmp_.get("source")
        rows.append(r)
    return rows


def write_means(groups, out_dir, *, name: str = "nights", by: str = "night",
                sigma: str = "stat") -> dict:
    """Write the group means: ``<name>.json`` (``by``, ``sigma_kind``, ``n_groups``,
    ``groups``: :func:`combine_fixes`' dicts) and ``<name>.csv`` (:func:`flat_rows`, units
    in the header comment), each atomically. Returns ``{"json": path, "csv": path}``."""
    from astropy.table import Table

    from zenith_astrometry import atomic

    os.makedirs(out_dir, exist_ok=True)
    jpath = os.path.join(out_dir, f"{name}.json")
    cpath = os.path.join(out_dir, f"{name}.csv")
    atomic.write_json(jpath, {"by": by, "sigma_kind": sigma, "n_groups": len(groups),
                              "groups": list(groups)})
    rows = flat_rows(groups)
    cols = {}
    for key, unit in ROW_COLUMNS:
        vals = [r.get(key) for r in rows]
        if unit is not None or key in ("chi2_lat", "chi2_lon", "birge_ratio_lat",
                                       "birge_ratio_lon", "significance_xi",
                                       "significance_eta"):
            cols[key] = np.array([np.nan if v is None else float(v) for v in vals])
        elif key in ("n_cycles", "dof"):
            cols[key] = np.array([-1 if v is None else int(v) for v in vals], dtype=int)
        else:
            cols[key] = np.array(["" if v is None else str(v) for v in vals], dtype=str)
    t = Table(cols)
    t.meta["comments"] = [
        f"zenith_astrometry {by} means of cycle fixes ({sigma} sigma of the cycles)",
        "units: " + ", ".join(f"{k} [{u}]" for k, u in ROW_COLUMNS if u),
        "sigma_lon_* on the sky (x cos(lat)); nan where a value does not exist "
        "(external sigma of one cycle, no reference)"]
    atomic.write_table(t, cpath, "ascii.csv")
    return {"json": jpath, "csv": cpath}
