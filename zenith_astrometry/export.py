"""Results per station and cycle for geoid work: the exchange table and GeoJSON points.

Both are documented in docs/deliverables.md ("Exchange table", "GeoJSON"). One row per
cycle (:func:`cycle_row` from a ``fix.json`` document, :func:`campaign_rows` from a
campaign's records); :func:`write_exchange_csv` writes the CSV with a commented header that
gives every column's unit and meaning; :func:`geojson` / :func:`write_geojson` give an RFC 7946
FeatureCollection of Points at the stations' geodetic coordinates ([lon, lat, h] in that
order, WGS84) with ξ, η and their σ as properties.

Conventions: Φ, Λ astronomical, φ, λ, h geodetic (WGS84, λ east-positive in (−180°, 180°]);
ξ = Φ − φ, η = (Λ − λ)·cos φ (arcsec); σ_Λ on the sky (σ_Λ·cos Φ); epochs ISO 8601 UTC.
"""

from __future__ import annotations

import csv
import io
import json
import math

from zenith_astrometry import atomic

__all__ = ["EXCHANGE_COLUMNS", "FORMAT_NAME", "FORMAT_VERSION", "campaign_rows", "cycle_row",
           "geojson", "read_exchange_csv", "write_exchange_csv", "write_geojson"]

FORMAT_NAME = "zenith_astrometry DOV exchange table"
FORMAT_VERSION = "1"

#: (column, unit, meaning) of the exchange table, in order
EXCHANGE_COLUMNS = [
    ("station", "", "station name (register) or the campaign's station key"),
    ("cycle", "", "cycle name"),
    ("epoch_utc", "UTC", "mean mid-exposure epoch of the frames used, ISO 8601"),
    ("Phi_deg", "deg", "astronomical latitude Φ"),
    ("Lambda_deg", "deg", "astronomical longitude Λ, east-positive"),
    ("sigma_Phi_arcsec", "arcsec", "1σ of Φ"),
    ("sigma_Lambda_arcsec", "arcsec", "1σ of Λ on the sky (σ_Λ·cos Φ)"),
    ("corr_Phi_Lambda", "1", "correlation of Φ and Λ"),
    ("phi_deg", "deg", "geodetic latitude φ (WGS84) used for the DOV"),
    ("lambda_deg", "deg", "geodetic longitude λ (WGS84, east-positive)"),
    ("h_m", "m", "ellipsoidal height h"),
    ("xi_arcsec", "arcsec", "ξ = Φ − φ (north–south DOV)"),
    ("eta_arcsec", "arcsec", "η = (Λ − λ)·cos φ (east–west DOV)"),
    ("sigma_xi_arcsec", "arcsec", "1σ of ξ (statistical, within the cycle)"),
    ("sigma_eta_arcsec", "arcsec", "1σ of η (statistical, within the cycle)"),
    ("sigma_total_xi_arcsec", "arcsec", "1σ of ξ, statistical and systematic budget "
     "(empty when the solution carries no budget)"),
    ("sigma_total_eta_arcsec", "arcsec", "1σ of η, statistical and systematic budget"),
    ("n_frames", "1", "frames used in the fit"),
    ("n_stars", "1", "stars used in the fit"),
    ("n_rejected", "1", "stars rejected by the robust step"),
    ("rms_px", "pix", "per-axis RMS of the residuals"),
    ("ref_xi_arcsec", "arcsec", "reference ξ from the station register, empty without one"),
    ("ref_eta_arcsec", "arcsec", "reference η from the station register"),
    ("dxi_arcsec", "arcsec", "ξ − reference ξ"),
    ("deta_arcsec", "arcsec", "η − reference η"),
]
_NAMES = [c for c, _, _ in EXCHANGE_COLUMNS]
_INT = {"n_frames", "n_stars", "n_rejected"}


def _f(v):
    """A finite float or None."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _with_reference(row: dict, reference: dict | None) -> dict:
    ref = reference or {}
    rx, re_ = _f(ref.get("xi_arcsec")), _f(ref.get("eta_arcsec"))
    row["ref_xi_arcsec"], row["ref_eta_arcsec"] = rx, re_
    row["dxi_arcsec"] = (None if rx is None or row.get("xi_arcsec") is None
                         else row["xi_arcsec"] - rx)
    row["deta_arcsec"] = (None if re_ is None or row.get("eta_arcsec") is None
                          else row["eta_arcsec"] - re_)
    return row


def cycle_row(doc: dict, *, station: str | None = None, cycle: str = "cycle",
              height_m: float | None = None, reference: dict | None = None) -> dict:
    """One exchange-table row from a cycle's ``fix.json`` document (docs/cli.md).

    ``station`` defaults to the document's ``register_station`` name; ``height_m`` to the
    register's height; ``reference`` (``xi_arcsec``, ``eta_arcsec``) to the register's
    reference DOV.
    """
    reg = doc.get("register_station") or {}
    st = doc["station"]
    dov = doc.get("dov") or {}
    ts, te = _f(dov.get("sigma_xi_total_arcsec")), _f(dov.get("sigma_eta_total_arcsec"))
    row = {
        "station": station or reg.get("name") or "",
        "cycle": cycle,
        "epoch_utc": (doc.get("time_utc") or {}).get("mean"),
        "Phi_deg": _f(st["lat_deg"]), "Lambda_deg": _f(st["lon_deg"]),
        "sigma_Phi_arcsec": _f(st["sigma_lat_arcsec"]),
        "sigma_Lambda_arcsec": _f(st["sigma_lon_arcsec"]),
        "corr_Phi_Lambda": _f(st.get("corr_lat_lon")),
        "phi_deg": _f(dov.get("geodetic_lat_deg")), "lambda_deg": _f(dov.get("geodetic_lon_deg")),
        "h_m": _f(height_m if height_m is not None else reg.get("height_m")),
        "xi_arcsec": _f(dov.get("xi_arcsec")), "eta_arcsec": _f(dov.get("eta_arcsec")),
        "sigma_xi_arcsec": _f(dov.get("sigma_xi_arcsec")),
        "sigma_eta_arcsec": _f(dov.get("sigma_eta_arcsec")),
        "sigma_total_xi_arcsec": ts, "sigma_total_eta_arcsec": te,
        "n_frames": doc.get("n_frames"), "n_stars": doc.get("n_stars"),
        "n_rejected": len(doc.get("rejected") or []), "rms_px": _f(doc.get("rms_px")),
    }
    return _with_reference(row, reference if reference is not None
                           else reg.get("reference_dov"))


def campaign_rows(cycles: list[dict]) -> list[dict]:
    """Exchange-table rows of a campaign's solved cycles (``campaign.json`` ``cycles``
    entries: ``status`` 'ok' rows only; failed cycles have no result to exchange)."""
    rows = []
    for c in cycles:
        if c.get("status") != "ok":
            continue
        ts, te = _f(c.get("sigma_xi_total_arcsec")), _f(c.get("sigma_eta_total_arcsec"))
        row = {
            "station": c.get("station") or "", "cycle": c.get("cycle"),
            "epoch_utc": c.get("time_utc"),
            "Phi_deg": _f(c.get("lat_deg")), "Lambda_deg": _f(c.get("lon_deg")),
            "sigma_Phi_arcsec": _f(c.get("sigma_lat_arcsec")),
            "sigma_Lambda_arcsec": _f(c.get("sigma_lon_arcsec")),
            "corr_Phi_Lambda": _f(c.get("corr_lat_lon")),
            "phi_deg": _f(c.get("geodetic_lat_deg")),
            "lambda_deg": _f(c.get("geodetic_lon_deg")),
            "h_m": _f(c.get("height_m")),
            "xi_arcsec": _f(c.get("xi_arcsec")), "eta_arcsec": _f(c.get("eta_arcsec")),
            "sigma_xi_arcsec": _f(c.get("sigma_xi_arcsec")),
            "sigma_eta_arcsec": _f(c.get("sigma_eta_arcsec")),
            "sigma_total_xi_arcsec": ts, "sigma_total_eta_arcsec": te,
            "n_frames": c.get("n_used") if c.get("n_used") is not None else c.get("n_frames"),
            "n_stars": c.get("n_stars"), "n_rejected": c.get("n_rejected"),
            "rms_px": _f(c.get("rms_px")),
        }
        rows.append(_with_reference(row, c.get("reference_dov")))
    return rows


def _cell(name, v):
    if v is None:
        return ""
    if name in _INT:
        return str(int(v))
    if isinstance(v, float):
        return repr(round(v, 10)) if name.endswith("_deg") else f"{v:.6g}" if name in (
            "corr_Phi_Lambda", "rms_px") else f"{v:.4f}"
    return str(v)


def exchange_csv(rows: list[dict]) -> str:
    """The exchange table as text: ``#`` header lines (format, conventions, one line per
    column: ``# name [unit]: meaning``), then a CSV header row and one row per cycle; empty
    cells where a value is unknown."""
    buf = io.StringIO()
    buf.write(f"# {FORMAT_NAME}, format {FORMAT_VERSION}\n")
    buf.write("# one row per station and cycle; Phi, Lambda astronomical, phi, lambda, h "
              "geodetic (WGS84), longitudes east-positive in (-180, 180]\n")
    buf.write("# xi = Phi - phi, eta = (Lambda - lambda) cos(phi); sigma 1-sigma; empty = "
              "unknown\n")
    for name, unit, meaning in EXCHANGE_COLUMNS:
        buf.write(f"# {name} [{unit or '-'}]: {meaning}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_NAMES)
    for r in rows:
        w.writerow([_cell(n, r.get(n)) for n in _NAMES])
    return buf.getvalue()


def write_exchange_csv(rows: list[dict], path: str) -> str:
    """Write :func:`exchange_csv` atomically to ``path``; returns the path."""
    atomic.write_text(path, exchange_csv(rows))
    return path


def read_exchange_csv(path: str) -> list[dict]:
    """Read an exchange table back: dicts with floats/ints (None for empty cells)."""
    with open(path, newline="", encoding="utf-8") as fh:
        lines = [ln for ln in fh if not ln.startswith("#")]
    out = []
    for r in csv.DictReader(lines):
        row = {}
        for k, v in r.items():
            if v == "":
                row[k] = None
            elif k in _INT:
                row[k] = int(v)
            elif k in ("station", "cycle", "epoch_utc"):
                row[k] = v
            else:
                row[k] = float(v)
        out.append(row)
    return out


#: exchange-table columns carried into the GeoJSON properties
_PROPERTIES = [n for n in _NAMES if n not in ("phi_deg", "lambda_deg", "h_m")]


def geojson(rows: list[dict]) -> dict:
    """An RFC 7946 FeatureCollection: one Point per row with a geodetic position.

    ``geometry.coordinates`` = [λ, φ, h] (lon, lat in degrees, WGS84; h in metres,
    left out when unknown), ``properties`` the other exchange-table columns (ξ, η and
    their σ in arcsec, Φ, Λ, epoch, counts). Rows without geodetic coordinates are left
    out (they have no DOV either). No ``crs`` member (RFC 7946 §4).
    """
    feats = []
    for r in rows:
        lon, lat = r.get("lambda_deg"), r.get("phi_deg")
        if lon is None or lat is None:
            continue
        lon = (float(lon) + 180.0) % 360.0 - 180.0 if float(lon) != 180.0 else 180.0
        coords = [round(lon, 10), round(float(lat), 10)]
        if r.get("h_m") is not None:
            coords.append(round(float(r["h_m"]), 4))
        props = {k: r.get(k) for k in _PROPERTIES}
        feats.append({"type": "Feature", "id": f"{r.get('station')}/{r.get('cycle')}",
                      "geometry": {"type": "Point", "coordinates": coords},
                      "properties": props})
    return {"type": "FeatureCollection", "features": feats}


def write_geojson(rows: list[dict], path: str) -> str:
    """Write :func:`geojson` (strict JSON: no NaN) atomically; returns the path."""
    atomic.write_text(path, json.dumps(geojson(rows), indent=1, allow_nan=False) + "\n")
    return path
