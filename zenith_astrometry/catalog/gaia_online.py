"""Fainter stars from the Gaia DR3 archive (TAP/ADQL via astroquery), into the tile store.

A cone or a declination band to a chosen G limit is queried from ``gaiadr3.gaia_source``
and written into the same tile store as the default catalogue, with its provenance (query
text, service, date, row count) in the manifest. Rows of the same ``source_id`` replace
the earlier ones; the default catalogue's other rows stay.

``astroquery`` is an optional dependency (``pip install zenith-astrometry[online]``) and
is imported only inside :func:`run_query`: ``import astroquery.gaia`` contacts the archive
at import time. Every query has a "build the request only" form (:func:`cone_query`,
:func:`band_query`), and :func:`fetch_into_store` accepts a stored response instead of the
network, which is how the offline tests replay ``tests/data/gaia_dr3_cone_response.vot``.

Magnitudes: the store's ``mag`` is V. For Gaia rows it is computed from G and BP−RP with
the polynomial of Riello et al. (2021, A&A 649, A3, table C.2):
G − V = −0.02704 + 0.01424 c − 0.2156 c² + 0.01426 c³ (c = BP−RP, valid −0.5 < c < 2.75);
without a colour V = G + 0.25 (the median offset for these stars); ``gmag`` keeps G.
Sources without a five/six-parameter astrometric solution (no proper motion) are not
fetched: their positions cannot be carried to the epoch.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import numpy as np

from zenith_astrometry.catalog import store as st
from zenith_astrometry.exceptions import CatalogError, InputError

TAP_URL = "https://gea.esac.esa.int/tap-server/tap"
TABLE = "gaiadr3.gaia_source"
COLUMNS = ("source_id", "ra", "dec", "pmra", "pmdec", "parallax", "parallax_error",
           "radial_velocity", "phot_g_mean_mag", "bp_rp")


def _check_g(gmag_limit):
    g = float(gmag_limit)
    if not 3.0 <= g <= 21.0:
        raise InputError(f"G limit {g} is not in [3, 21].")
    return g


def cone_query(ra_deg, dec_deg, radius_deg, gmag_limit) -> str:
    """ADQL for the Gaia DR3 sources within a cone (deg) to a G limit."""
    ra, dec, r = float(ra_deg), float(dec_deg), float(radius_deg)
    if not (-90 <= dec <= 90 and 0 < r <= 10):
        raise InputError(f"Gaia cone ({ra}, {dec}, r={r}) deg is not valid (r ≤ 10°).")
    g = _check_g(gmag_limit)
    return (
        f"SELECT {', '.join(COLUMNS)} FROM {TABLE} "
        f"WHERE 1 = CONTAINS(POINT('ICRS', ra, dec), CIRCLE('ICRS', {ra % 360:.8f}, "
        f"{dec:.8f}, {r:.8f})) AND phot_g_mean_mag <= {g:.3f} AND pmra IS NOT NULL"
    )


def band_query(dec_min, dec_max, gmag_limit) -> str:
    """ADQL for the Gaia DR3 sources of a declination band (deg) to a G limit."""
    lo, hi = float(dec_min), float(dec_max)
    if not -90 <= lo < hi <= 90:
        raise InputError(f"declination band [{lo}, {hi}] deg is not valid.")
    g = _check_g(gmag_limit)
    return (
        f"SELECT {', '.join(COLUMNS)} FROM {TABLE} "
        f"WHERE dec BETWEEN {lo:.8f} AND {hi:.8f} AND phot_g_mean_mag <= {g:.3f} "
        "AND pmra IS NOT NULL"
    )


def run_query(adql: str):
    """Run ADQL on the Gaia archive (asynchronous job, no row limit); needs the network."""
    try:
        from astroquery.gaia import Gaia  # lazy: contacts the archive at import
    except ImportError as exc:
        raise CatalogError(
            "the online Gaia path needs astroquery: pip install 'zenith-astrometry[online]'."
        ) from exc
    try:
        job = Gaia.launch_job_async(adql)
        return job.get_results()
    except Exception as exc:  # network and service errors of any kind
        raise CatalogError(f"the Gaia archive query failed: {exc}") from exc


def v_from_g(g, bp_rp):
    """Johnson V from Gaia G and BP−RP (Riello et al. 2021, table C.2); V = G + 0.25
    where the colour is missing or outside the relation's range."""
    g = np.asarray(g, dtype=float)
    c = np.asarray(bp_rp, dtype=float)
    ok = np.isfinite(c) & (c > -0.5) & (c < 2.75)
    cc = np.where(ok, c, 0.0)
    g_minus_v = -0.02704 + 0.01424 * cc - 0.2156 * cc**2 + 0.01426 * cc**3
    return np.where(ok, g - g_minus_v, g + 0.25)


def _filled(table, name, fill=np.nan):
    col = table[name]
    data = np.ma.filled(np.ma.asarray(col, dtype=float), fill)
    return np.asarray(data, dtype=float)


def table_to_rows(table) -> np.ndarray:
    """A Gaia DR3 result table (``COLUMNS``) as tile-store rows (origin 1)."""
    names = {c.lower(): c for c in table.colnames}
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise CatalogError(f"the Gaia response lacks the columns {', '.join(missing)}.")
    t = table.copy(copy_data=False)
    for low, orig in names.items():
        if low != orig:
            t.rename_column(orig, low)
    n = len(t)
    rows = np.zeros(n, dtype=st.STORE_DTYPE)
    rows["source_id"] = np.asarray(t["source_id"], dtype=np.int64)
    rows["ra"] = _filled(t, "ra")
    rows["dec"] = _filled(t, "dec")
    rows["pmra"] = _filled(t, "pmra", 0.0)
    rows["pmdec"] = _filled(t, "pmdec", 0.0)
    plx = _filled(t, "parallax", 0.0)
    rows["parallax"] = np.where(plx > 0, plx, 0.0)
    rows["parallax_error"] = _filled(t, "parallax_error", 0.0)
    rows["rv"] = _filled(t, "radial_velocity", 0.0)
    g = _filled(t, "phot_g_mean_mag")
    rows["gmag"] = g
    rows["mag"] = v_from_g(g, _filled(t, "bp_rp"))
    rows["b_v"] = np.nan
    rows["origin"] = 1
    bad = ~(np.isfinite(rows["ra"]) & np.isfinite(rows["dec"]) & np.isfinite(g))
    if bad.any():
        rows = rows[~bad]
    return rows


def read_response(path):
    """A stored archive response (VOTable, or ECSV/FITS by extension) as a Table."""
    from astropy.table import Table

    path = Path(path)
    fmt = {".vot": "votable", ".xml": "votable", ".ecsv": "ascii.ecsv",
           ".fits": "fits"}.get(path.suffix.lower())
    try:
        return Table.read(path, format=fmt) if fmt else Table.read(path)
    except (OSError, ValueError) as exc:
        raise CatalogError(f"cannot read the Gaia response {path}: {exc}") from exc


def fetch_into_store(root=None, cone=None, band=None, gmag_limit=14.0, response=None) -> dict:
    """Query Gaia DR3 (or replay ``response``) and merge the stars into the store.

    Parameters
    ----------
    root : path, optional
        The store (default location if None); created if it does not exist yet.
    cone : (ra, dec, radius) in degrees, optional
    band : (dec_min, dec_max) in degrees, optional
        Exactly one of ``cone`` and ``band``.
    gmag_limit : float
        Faintest G.
    response : Table or path, optional
        A stored archive response to use instead of the network (tests, offline replays).

    Returns
    -------
    dict
        The provenance entry written into the manifest.
    """
    if (cone is None) == (band is None):
        raise InputError("give exactly one of a cone and a declination band.")
    from zenith_astrometry.catalog import store as _store

    _store.check_writable(root if root is not None else _store.default_store_path()[0],
                          40 << 20)
    adql = cone_query(*cone, gmag_limit) if cone is not None else band_query(*band, gmag_limit)
    if response is None:
        table, service = run_query(adql), TAP_URL
    else:
        table = response if hasattr(response, "colnames") else read_response(response)
        service = f"replayed response {getattr(response, 'name', None) or str(response)[:80]}"
    rows = table_to_rows(table)
    root = Path(root) if root is not None else st.default_store_path()[0]
    prov = {
        "kind": "gaia-dr3-tap",
        "service": service,
        "table": TABLE,
        "query": adql,
        "region": ({"cone": {"ra": cone[0], "dec": cone[1], "radius": cone[2]}}
                   if cone is not None else {"band": {"dec_min": band[0], "dec_max": band[1]}}),
        "gmag_limit": float(gmag_limit),
        "stars": len(rows),
        "mag_note": "V from G and BP-RP (Riello et al. 2021, table C.2)",
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    with st.write_lock(root):
        old, manifest = st.read_all_rows(root)
        if manifest is None:
            meta = {"source": "Gaia DR3 archive (TAP)", "release": "Gaia DR3", "epoch": 2016.0,
                    "mag_limit": float(gmag_limit) + 0.25,
                    "mag_band": "V (from Gaia G and BP-RP)"}
            provenance = []
        else:
            meta = {k: manifest[k] for k in ("source", "release", "epoch", "mag_limit",
                                             "mag_band", "licence", "credit")}
            if "Gaia DR3 archive" not in meta["source"]:
                meta["source"] += "; fainter stars of queried regions from the Gaia DR3 archive"
            provenance = manifest["provenance"]
            if float(manifest["epoch"]) != 2016.0:
                raise CatalogError("the store's epoch is not J2016.0; cannot add Gaia DR3 rows.")
        st.write_store(root, st.merge_rows(old, rows), meta, [*provenance, prov])
    return prov
