"""Apparent topocentric Earth-fixed directions (L, B) of catalogue stars at an instant.

The chain (erfa, IAU 2006/2000A, CIO based; see docs/apparent-places.md):

1. space motion from the catalogue epoch to the instant (``erfa.pmsafe``: proper motion,
   parallax and radial velocity, rigorous; the result is the ICRS/BCRS direction at the
   instant, reported as ``ra``, ``dec``);
2. parallax for the observer's barycentric position (``erfa.pmpx``);
3. light deflection by the Sun (``erfa.ldsun``);
4. aberration for the observer's barycentric velocity: Earth's orbital velocity (annual)
   plus the station's rotation velocity (diurnal) (``erfa.ab``);
5. bias-precession-nutation to the CIRS (the matrix of ``erfa.apco13``);
6. Earth rotation angle from UT1 (UT1−UTC from the IERS table) and polar motion (xp, yp,
   s′) to the ITRS (``erfa.c2tcio``);
7. optionally normal refraction about the geodetic zenith (``erfa.refco`` constants,
   A·tan z + B·tan³ z).

L = atan2(y, x) (east positive, wrapped into (−180°, 180°]) and B = asin(z) of the unit
vector in the ITRS: the topocentric direction as the station sees it, the frame of
astropy's ``ITRS(location=site, obstime=t)``.

Each effect can be switched off through ``effects={"name": False}`` (names in
:data:`EFFECTS`); how each switch works is documented in :data:`EFFECTS` and
docs/apparent-places.md.
"""

from __future__ import annotations

import copy
import warnings

import erfa
import numpy as np
from astropy.table import Table
from astropy.time import Time

from zenith_astrometry.camera import wrap_lon
from zenith_astrometry.exceptions import IERSRangeWarning, InputError

AS2R = np.pi / (180.0 * 3600.0)
MAS2R = AS2R / 1000.0

#: switchable effects and how switching each off is implemented
EFFECTS = {
    "space_motion": "pmsafe skipped: the catalogue-epoch position is used at the instant",
    "parallax": "parallax set to 0 in the observer-parallax step (pmpx)",
    "deflection": "the Sun's light deflection (ldsun) skipped",
    "annual_aberration": "the Earth's barycentric velocity removed from the aberration "
                         "velocity (diurnal part kept)",
    "diurnal_aberration": "the station's rotation velocity removed from the aberration "
                          "velocity (Earth's barycentric velocity kept)",
    "precession_nutation": "the bias-precession-nutation matrix replaced by the identity "
                           "(GCRS axes taken as CIRS)",
    "ut1_utc": "UT1−UTC taken as 0 (Earth rotation angle from UTC)",
    "polar_motion": "xp = yp = s′ = 0 (TIRS taken as ITRS)",
}

#: predictions older than this (days before the instant) get a warning
PREDICTION_WARN_DAYS = 30.0

#: refraction defaults (used for keys a caller leaves out)
REFRACTION_DEFAULTS = {"pressure": 1013.25, "temperature": 10.0, "humidity": 0.5,
                       "wavelength": 0.55}


# --------------------------------------------------------------------------- IERS
#: environment variable: the folder of the parsed Earth-orientation table
#: (:func:`parsed_iers_table`; default astropy's cache folder), or ``off``
IERS_CACHE_ENV = "ZENITH_ASTROMETRY_IERS_CACHE"


def _iers_table():
    from astropy.utils import iers

    if iers.IERS_Auto.iers_table is None:
        parsed_iers_table()
    return iers.earth_orientation_table.get()


def _iers_cache_path():
    """The cache file of astropy's default Earth-orientation table (IERS_Auto: the
    IERS-A and IERS-B files of astropy-iers-data), named by a digest of the astropy
    version and the files' names, sizes and times; None when switched off or when
    astropy would read another file (a ``finals2000A.all`` in the working folder)."""
    import hashlib
    import os

    import astropy
    from astropy.utils import iers

    where = os.environ.get(IERS_CACHE_ENV, "")
    if where.lower() == "off" or os.path.exists("finals2000A.all"):
        return None
    stamp = [astropy.__version__, np.__version__]
    for f in (iers.IERS_A_FILE, iers.IERS_A_README, iers.IERS_B_FILE, iers.IERS_B_README):
        try:
            st = os.stat(f)
        except OSError:
            return None
        stamp.append((os.fspath(f), st.st_size, st.st_mtime_ns))
    key = hashlib.sha256(repr(stamp).encode()).hexdigest()[:20]
    if not where:
        from astropy.config import get_cache_dir

        where = os.path.join(get_cache_dir(), "zenith_astrometry")
    return os.path.join(where, f"iers_auto_{key}.npz")


def parsed_iers_table():
    """astropy's default Earth-orientation table (``IERS_Auto``), read from a pre-parsed
    copy when there is one.

    Parsing the IERS files with astropy's CDS reader takes 1–4 s in every process; the
    parsed columns are kept (numpy ``.npz``, no pickle) in astropy's cache folder — or
    the folder of ``$ZENITH_ASTROMETRY_IERS_CACHE``; ``off`` switches the copy off — under
    a name that changes with astropy and with the files, and loaded in ≈ 0.05 s. The
    table is the one astropy would read (same columns, values, units and meta); it becomes
    ``IERS_Auto``'s table, so astropy's own look-ups (``Time.ut1``, ``ITRS``) use it.
    """
    import json
    import os

    from astropy.utils import iers

    if iers.IERS_Auto.iers_table is not None:
        return iers.IERS_Auto.iers_table
    path = _iers_cache_path()
    if path is not None and os.path.isfile(path):
        try:
            table = _table_from_npz(path, iers.IERS_Auto)
        except Exception:  # a damaged or foreign file: parsed again below
            table = None
        if table is not None:
            iers.IERS_Auto.iers_table = table
            return table
    table = iers.IERS_Auto.open()
    if path is not None:
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            cols = {f"c{i}": np.asarray(table[c].value if hasattr(table[c], "unit")
                                        else table[c]) for i, c in enumerate(table.colnames)}
            meta = {"names": list(table.colnames),
                    "units": [str(table[c].unit) if getattr(table[c], "unit", None)
                              is not None else None for c in table.colnames],
                    "meta": {k: (v.item() if isinstance(v, np.generic) else v)
                             for k, v in table.meta.items()}}
            tmp = f"{path}.{os.getpid()}.tmp.npz"
            np.savez(tmp, _meta=np.array(json.dumps(meta)), **cols)
            os.replace(tmp, path)
        except (OSError, TypeError, ValueError):  # an unwritable cache: parse every time
            pass
    return table


def _table_from_npz(path, cls):
    import json

    import astropy.units as u

    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["_meta"]))
        cols = [z[f"c{i}"] for i in range(len(meta["names"]))]
    data = [c if unit is None else u.Quantity(c, unit) for c, unit in
            zip(cols, meta["units"], strict=True)]
    table = cls(data, names=meta["names"], meta=meta["meta"])
    return table


def load_eop_file(path):
    """Read a user's IERS Earth-orientation file (offline), as an astropy IERS table.

    Formats: IERS ``finals2000A`` (``finals2000A.all``/``.data``/``.daily``: the Bulletin A
    rapid service and predictions, with Bulletin B values where given; read with
    ``astropy.utils.iers.IERS_A.open``) or IERS EOP C04 / Bulletin B (``eopc04…``; read with
    ``IERS_B.open``). Raises :class:`InputError` when the file is missing or neither.
    """
    import os

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(f"no such Earth-orientation file: {path}")
    st = os.stat(path)
    key = (os.path.abspath(path), st.st_mtime_ns, st.st_size)
    if key not in _EOP_FILES:       # read once per process (and again when it changed)
        if len(_EOP_FILES) > 4:
            _EOP_FILES.clear()
        _EOP_FILES[key] = _read_eop_file(path)
    return _EOP_FILES[key]


#: the user's IERS files read so far: (path, mtime, size) → table
_EOP_FILES: dict = {}


def _read_eop_file(path):
    from astropy.utils import iers

    errors = []
    for cls in (iers.IERS_A, iers.IERS_B):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                table = cls.open(path, cache=False)
        except Exception as exc:       # astropy raises various errors for a wrong format
            errors.append(f"{cls.__name__}: {str(exc).splitlines()[0] if str(exc) else exc}")
            continue
        mjd = np.asarray(table["MJD"].value if hasattr(table["MJD"], "value") else
                         table["MJD"], dtype=float)
        dut = np.asarray(table["UT1_UTC"].value if hasattr(table["UT1_UTC"], "value") else
                         table["UT1_UTC"], dtype=float)
        if len(table) and np.all(np.isfinite(mjd)) and np.any(np.isfinite(dut)):
            table.meta.setdefault("data_path", path)
            return table
        errors.append(f"{cls.__name__}: no UT1−UTC values")
    raise InputError(f"{path} is not an IERS finals2000A (Bulletin A) or EOP C04 "
                     f"(Bulletin B) file ({'; '.join(errors)})")


class use_eop_file:
    """Use a user's IERS file for UT1−UTC and polar motion (``--eop FILE``; offline).

    ``with apparent.use_eop_file(path): ...`` makes every Earth-orientation look-up of the
    package (:func:`earth_orientation`, :func:`apparent_places`, :func:`icrs_to_earth_fixed`,
    …) and of astropy (``Time.ut1``, ``ITRS`` transforms) use the file's values inside the
    block, through astropy's ``iers.earth_orientation_table`` science state; the previous
    table is restored on exit. ``path=None`` changes nothing (so callers can pass an
    optional option straight through). :func:`iers_version` then names the file, and
    ``fix.json``'s provenance with it. The state is per process: parallel workers must
    enter the context themselves. Formats: :func:`load_eop_file`.
    """

    def __init__(self, path):
        self.path = None if path is None else str(path)
        self.table = None if path is None else load_eop_file(path)
        self._ctx = None

    def __enter__(self):
        if self.table is not None:
            from astropy.utils import iers

            self._ctx = iers.earth_orientation_table.set(self.table)
            self._ctx.__enter__()
        return self.table

    def __exit__(self, *exc):
        if self._ctx is not None:
            self._ctx.__exit__(*exc)
            self._ctx = None
        return False


_VERSION_CACHE: dict = {}


def iers_version(table=None) -> dict:
    """Name, version and range of the Earth-orientation table in use (astropy's
    ``iers.earth_orientation_table``; offline: the IERS-A ``finals2000A.all`` of
    astropy-iers-data, with Bulletin B values where available)."""
    table = _iers_table() if table is None else table
    key = (id(table), len(table))
    if key not in _VERSION_CACHE:
        _VERSION_CACHE.clear()
        _VERSION_CACHE[key] = _iers_version(table)
    return dict(_VERSION_CACHE[key])


def _iers_version(table) -> dict:
    try:
        import astropy_iers_data

        pkg = f"astropy-iers-data {astropy_iers_data.__version__}"
    except ImportError:  # pragma: no cover
        pkg = "astropy-iers-data (not installed)"
    mjd = np.asarray(table["MJD"].value if hasattr(table["MJD"], "value") else table["MJD"])
    meta = getattr(table, "meta", {})
    src = meta.get("data_url") or meta.get("data_path")
    meta_name = str(src).replace("\\", "/").rsplit("/", 1)[-1] if src else "in memory"
    if src and "astropy_iers_data" not in str(src) and "astropy" not in str(src):
        pkg = f"user file {src}"           # apparent.use_eop_file / --eop
    first = Time(mjd[0], format="mjd", scale="utc").iso[:10]
    last = Time(mjd[-1], format="mjd", scale="utc").iso[:10]
    out = {"table": f"{type(table).__name__} ({meta_name})", "package": pkg,
           "first": first, "last": last}
    try:
        from astropy.utils import iers

        if isinstance(table, iers.IERS_A):
            pred = np.asarray(table["UT1Flag"]) == "P"
            if pred.any():
                out["predictions_from"] = Time(mjd[np.argmax(pred)], format="mjd",
                                               scale="utc").iso[:10]
    except (KeyError, ImportError):  # pragma: no cover
        pass
    return out


def earth_orientation(time, table=None, warn=True) -> dict:
    """UT1−UTC (s) and polar motion xp, yp (arcsec) at ``time`` from the IERS table.

    Returns a dict with ``ut1_utc``, ``xp``, ``yp``, ``status`` (``"final"``,
    ``"bulletin A"``, ``"prediction"`` or ``"beyond tables"``), ``warning`` (None or a
    sentence) and the table's description (:func:`iers_version`). Beyond the tables the
    values are held at the tables' edge (astropy's behaviour) and an
    :class:`~zenith_astrometry.exceptions.IERSRangeWarning` is raised as a warning.
    """
    from astropy.utils import iers

    t = Time(time)
    # offline by design: never let astropy try to fetch a newer table here
    # (no download, and no refusal of old predictions: our own status and warnings below)
    with iers.conf.set_temp("auto_download", False), iers.conf.set_temp("auto_max_age", None):
        table = _iers_table() if table is None else table
        dut, st1 = table.ut1_utc(t, return_status=True)
        xp, yp, st2 = table.pm_xy(t, return_status=True)
    st = int(np.min([st1, st2]) if (st1 < 0 or st2 < 0) else np.max([st1, st2]))
    status = {
        iers.FROM_IERS_B: "final (Bulletin B)",
        iers.FROM_IERS_A: "Bulletin A",
        iers.FROM_IERS_A_PREDICTION: "prediction (Bulletin A)",
        iers.TIME_BEFORE_IERS_RANGE: "before tables",
        iers.TIME_BEYOND_IERS_RANGE: "beyond tables",
    }.get(st, f"status {st}")
    info = {"ut1_utc": float(dut.to_value("s")), "xp": float(xp.to_value("arcsec")),
            "yp": float(yp.to_value("arcsec")), "status": status, "warning": None,
            **iers_version(table)}
    pred_from = info.get("predictions_from")
    if st == iers.FROM_IERS_A_PREDICTION and pred_from:
        age = t.utc.mjd - Time(pred_from, scale="utc").mjd
        if age > PREDICTION_WARN_DAYS:
            msg = (
                f"UT1−UTC and polar motion at {t.utc.isot} come from IERS predictions made "
                f"{age:.0f} days earlier ({info['package']}); their errors can reach tens of "
                "ms in UT1 (0.1–1″ in longitude) after months. Update astropy-iers-data."
            )
            info["warning"] = msg
            if warn:
                warnings.warn(msg, IERSRangeWarning, stacklevel=3)
    if st < 0:
        msg = (
            f"{t.utc.isot} is {status.split()[0]} the IERS tables available offline "
            f"({info['first']} to {info['last']}, {info['package']}): UT1−UTC and polar "
            "motion are held at the tables' edge values, not extrapolated; longitudes may "
            "be wrong by up to 15″ per second of UT1 drift. Update astropy-iers-data."
        )
        info["warning"] = msg
        if warn:
            warnings.warn(msg, IERSRangeWarning, stacklevel=3)
    return info


# --------------------------------------------------------------------------- helpers
def _site_geodetic(site):
    from astropy.coordinates import EarthLocation

    if not isinstance(site, EarthLocation):
        raise InputError("site must be an astropy EarthLocation.")
    g = site.to_geodetic("WGS84")
    return (float(g.lon.to_value("rad")), float(g.lat.to_value("rad")),
            float(g.height.to_value("m")))


def _check_time(time) -> Time:
    if not isinstance(time, Time):
        try:
            time = Time(time, scale="utc")
        except ValueError as exc:
            raise InputError(f"cannot read the time {time!r}: {exc}") from exc
    if not time.isscalar:
        raise InputError("apparent places take one instant (a scalar Time).")
    return time


def geodetic_zenith(site) -> tuple[float, float]:
    """Earth-fixed (ITRS) direction of the site's geodetic zenith, the ellipsoid normal.

    Returns
    -------
    lon_deg, lat_deg : float
        The direction as (L, B) in degrees: the geodetic longitude (east positive, in
        (−180, 180]) and geodetic latitude of the site (WGS84).
    """
    lon, lat, _ = _site_geodetic(site)
    return float(wrap_lon(np.degrees(lon))), float(np.degrees(lat))


def _unit(lon, lat):
    cl = np.cos(lat)
    return np.stack([cl * np.cos(lon), cl * np.sin(lon), np.sin(lat)], axis=-1)


def _lonlat(v):
    lon = np.arctan2(v[..., 1], v[..., 0])
    lat = np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))
    return lon, lat


class _Instant:
    """Star-independent quantities at one instant for one site (erfa ASTROM etc.)."""

    def __init__(self, site, time, eff, refraction, iers_table=None, eop=None):
        self.elong, self.phi, self.hm = _site_geodetic(site)
        self.time = time
        full = bool(eop) and {"ut1_utc", "xp", "yp"} <= set(eop)
        self.eop = earth_orientation(time, iers_table, warn=not full)
        if eop:
            bad = set(eop) - {"ut1_utc", "xp", "yp"}
            if bad:
                raise InputError(f"unknown Earth-orientation keys {sorted(bad)}.")
            self.eop.update({k: float(v) for k, v in eop.items()})
            self.eop["status"] = "given by the caller"
            self.eop["warning"] = None
        dut1 = self.eop["ut1_utc"] if eff["ut1_utc"] else 0.0
        xp = self.eop["xp"] * AS2R if eff["polar_motion"] else 0.0
        yp = self.eop["yp"] * AS2R if eff["polar_motion"] else 0.0
        utc = time.utc
        self.astrom, self.eo = erfa.apco13(utc.jd1, utc.jd2, dut1, self.elong, self.phi,
                                           self.hm, xp, yp, 0.0, 0.0, 0.0, 0.0)
        tdb = time.tdb
        self.tdb = (tdb.jd1, tdb.jd2)
        tt = time.tt
        self.astrom_geo, self.eo_geo = erfa.apci13(tdb.jd1, tdb.jd2)
        ut1a, ut1b = erfa.utcut1(utc.jd1, utc.jd2, dut1)
        self.ut1 = (ut1a, ut1b)
        self.era = erfa.era00(ut1a, ut1b)
        sp = erfa.sp00(tt.jd1, tt.jd2) if eff["polar_motion"] else 0.0
        self.rpom = erfa.pom00(xp, yp, sp)
        self.bpn = self.astrom["bpn"] if eff["precession_nutation"] else np.eye(3)
        self.rc2t = erfa.c2tcio(self.bpn, self.era, self.rpom)  # GCRS-ish -> ITRS
        self.rc2ti = erfa.c2tcio(np.eye(3), self.era, self.rpom)  # CIRS -> ITRS
        # aberration velocity (units of c)
        v_all = self.astrom["v"]
        v_geo = self.astrom_geo["v"]
        if eff["annual_aberration"] and eff["diurnal_aberration"]:
            v = v_all
        elif eff["annual_aberration"]:
            v = v_geo
        elif eff["diurnal_aberration"]:
            v = v_all - v_geo
        else:
            v = None
        self.v = v
        self.bm1 = None if v is None else np.sqrt(1.0 - np.dot(v, v))
        self.refraction = _refraction_constants(refraction)
        self.normal = _unit(self.elong, self.phi)

    def refracted(self, refraction):
        """The same instant with another refraction (the star-independent quantities are
        shared: refraction enters only :func:`_refract`)."""
        other = copy.copy(self)
        other.refraction = _refraction_constants(refraction)
        return other


def _refraction_constants(refraction):
    """The refraction dict with erfa's ``refa``/``refb`` (None for no refraction)."""
    if not refraction:
        return None
    given = {} if refraction is True else dict(refraction)
    bad = set(given) - set(REFRACTION_DEFAULTS)
    if bad:
        raise InputError(f"unknown refraction keys {sorted(bad)}; known: "
                         f"{', '.join(REFRACTION_DEFAULTS)}.")
    r = {**REFRACTION_DEFAULTS, **{k: float(v) for k, v in given.items()}}
    if not (0 <= r["humidity"] <= 1 and r["pressure"] >= 0 and r["wavelength"] > 0):
        raise InputError("refraction needs pressure ≥ 0 hPa, humidity in [0, 1] and "
                         "a wavelength > 0 µm.")
    refa, refb = erfa.refco(r["pressure"], r["temperature"], r["humidity"], r["wavelength"])
    return {**r, "refa": float(refa), "refb": float(refb)}


def _space_motion(stars, inst, eff):
    ra = np.radians(np.asarray(stars["ra"], dtype=float))
    dec = np.radians(np.asarray(stars["dec"], dtype=float))
    n = len(ra)
    pmra = _col(stars, "pmra", n)
    pmdec = _col(stars, "pmdec", n)
    px = _col(stars, "parallax", n)
    rv = _col(stars, "rv", n)
    known = px > 0
    if not eff["space_motion"]:
        return ra, dec, np.where(known, px, 0.0)
    epoch = float(stars.meta.get("epoch", 2016.0)) if hasattr(stars, "meta") else 2016.0
    # Gaia's reference epoch J2016.0 is in TCB; pmsafe wants TDB (they differ by ≈ 19 s)
    scale = str(stars.meta.get("epoch_scale", "tcb")) if hasattr(stars, "meta") else "tcb"
    ep1 = Time(epoch, format="jyear", scale=scale).tdb
    ep1a, ep1b = ep1.jd1, ep1.jd2
    # Unknown parallax: a distant placeholder (0.01 mas = 100 kpc) keeps pmsafe's
    # rigorous path finite; the radial velocity is then meaningless and set to 0.
    px_eff = np.where(known, px, 0.01)
    rv_eff = np.where(known, rv, 0.0)
    with warnings.catch_warnings():
        # pmsafe reports distance overrides for tiny parallaxes; handled above.
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        ra2, dec2, _, _, px2, _ = erfa.pmsafe(
            ra, dec, pmra * MAS2R / np.cos(dec), pmdec * MAS2R, px_eff / 1000.0, rv_eff,
            ep1a, ep1b, inst.tdb[0], inst.tdb[1],
        )
    return ra2, dec2, np.where(known, px2 * 1000.0, 0.0)


def _col(stars, name, n):
    if name in stars.colnames:
        v = np.asarray(stars[name], dtype=float)
        return np.where(np.isfinite(v), v, 0.0)
    return np.zeros(n)


def _natural_to_itrs(ra, dec, px_mas, inst, eff, astrom):
    """Steps 2–6: ICRS direction at the instant → unit vectors in the ITRS (no refraction)."""
    pco = erfa.pmpx(ra, dec, 0.0, 0.0, px_mas / 1000.0 if eff["parallax"] else 0.0, 0.0,
                    0.0, astrom["eb"])
    if eff["deflection"]:
        pco = erfa.ldsun(pco, astrom["eh"], astrom["em"])
    if inst.v is not None:
        pco = erfa.ab(pco, inst.v, astrom["em"], inst.bm1)
    return pco @ inst.rc2t.T


def _refract(u, inst):
    """Normal refraction: move each direction toward the geodetic zenith by
    A·tan z + B·tan³ z (with the Newton correction used by erfa's atioq)."""
    if inst.refraction is None:
        return u
    n = inst.normal
    z = u @ n
    h = u - z[:, None] * n
    r = np.linalg.norm(h, axis=1)
    r = np.where(r > 0, r, 1e-6)
    zz = np.maximum(z, 0.05)  # below ~3° altitude the model is meaningless: clamp
    tz = r / zz
    refa, refb = inst.refraction["refa"], inst.refraction["refb"]
    w = refb * tz * tz
    delta = (refa + w) * tz / (1.0 + (refa + 3.0 * w) / (zz * zz))
    cosd = 1.0 - delta * delta / 2.0
    f = cosd - delta * z / r
    out = h * f[:, None] + ((cosd * z + delta * r)[:, None]) * n
    return out / np.linalg.norm(out, axis=1)[:, None]


def resolve_effects(effects=None) -> dict:
    """The effect switches with defaults (all on); unknown names are an InputError."""
    eff = dict.fromkeys(EFFECTS, True)
    for k, v in (effects or {}).items():
        if k not in EFFECTS:
            raise InputError(f"unknown effect {k!r}; known: {', '.join(EFFECTS)}.")
        eff[k] = bool(v)
    return eff


# --------------------------------------------------------------------------- main API
def apparent_places(stars, site, time, frame="itrs", refraction=None, effects=None,
                    iers_table=None, eop=None) -> Table:
    """Apparent topocentric Earth-fixed directions of catalogue stars at one instant.

    Parameters
    ----------
    stars : astropy.table.Table
        Catalogue stars (docs/architecture.md): ``ra``, ``dec`` (deg, ICRS at
        ``meta["epoch"]``, Julian year, default 2016.0, in the scale ``meta["epoch_scale"]``,
        default TCB as Gaia's), ``pmra`` (µα·cos δ) and
        ``pmdec`` (mas/yr), ``parallax`` (mas, ≤ 0 = unknown), ``rv`` (km/s); an ``id``
        column is carried over. Missing motion columns count as 0.
    site : astropy.coordinates.EarthLocation
        The station (geodetic latitude, longitude, height on WGS84).
    time : astropy.time.Time
        One instant (mid-exposure), any scale (converted to UTC/TT/TDB/UT1).
    frame : {"itrs", "gast"}
        ``"itrs"`` (default): topocentric ITRS with the station as location, as astropy's
        ``ITRS(location=site, obstime=time)``: includes diurnal aberration and polar motion.
        ``"gast"``: the classical sub-star point L = α_app − GAST, B = δ_app from the
        geocentric apparent place (true equator and equinox of date): no diurnal
        aberration, no polar motion, geocentric parallax.
    refraction : dict, True or None
        None/False: no refraction; True: refraction for :data:`REFRACTION_DEFAULTS`. A dict
        switches on normal refraction with keys
        ``pressure`` (hPa), ``temperature`` (°C), ``humidity`` (0–1), ``wavelength`` (µm);
        missing keys default to :data:`REFRACTION_DEFAULTS`. ITRS frame only.
    effects : dict, optional
        ``{name: False}`` switches an effect off (names and implementation:
        :data:`EFFECTS`).
    iers_table : astropy IERS table, optional
        Default: astropy's ``iers.earth_orientation_table`` (offline bundled data).
    eop : dict, optional
        Override Earth orientation: ``ut1_utc`` (s), ``xp``, ``yp`` (arcsec), e.g. for
        analysis or for values from a newer bulletin.

    Returns
    -------
    astropy.table.Table
        ``id`` (if given), ``ra``, ``dec`` (deg, ICRS at the instant, space motion
        applied), ``lon`` (L, deg, east positive, in (−180, 180]), ``lat`` (B, deg), ``zd``
        (deg, angle from the geodetic zenith), ``mag`` (if given). ``meta``: ``frame``,
        ``time_utc``, ``site`` (lon, lat, height), ``iers`` (table, version, status,
        ut1_utc, xp, yp, warning), ``effects``, ``refraction``, ``catalog_epoch``,
        ``warnings`` (list of sentences).

    Warns
    -----
    IERSRangeWarning
        The instant is beyond the offline IERS tables (also listed in ``meta``).
    """
    return FieldPlaces(stars, site, time, frame=frame, effects=effects,
                       iers_table=iers_table, eop=eop).table(refraction=refraction)


class FieldPlaces:
    """The apparent places of a frame's catalogue stars, computed once.

    A frame needs the places of its catalogue cone twice: unrefracted for identification
    (the predicted pixels), then for the identified stars with the frame's refraction
    (the solver's table). Everything up to refraction — the instant's quantities (ERFA
    ``apco13``, Earth orientation), space motion, parallax, light deflection, aberration,
    the rotation to the ITRS — does not depend on the refraction, so it is computed once
    here for all the stars and :meth:`table` gives any subset with any refraction, the
    same numbers as :func:`apparent_places` on that subset (it is what
    :func:`apparent_places` runs).

    Parameters
    ----------
    stars, site, time, frame, effects, iers_table, eop : as :func:`apparent_places`.
    """

    def __init__(self, stars, site, time, frame="itrs", effects=None, iers_table=None,
                 eop=None):
        time = _check_time(time)
        if frame not in ("itrs", "gast"):
            raise InputError(f"frame must be 'itrs' or 'gast', not {frame!r}.")
        eff = resolve_effects(effects)
        if frame == "gast":
            eff["diurnal_aberration"] = False
            eff["polar_motion"] = False
        self.stars, self.site, self.time, self.frame, self.effects = (stars, site, time,
                                                                      frame, eff)
        self.instant = _Instant(site, time, eff, None, iers_table, eop)
        self.ra, self.dec, px = _space_motion(stars, self.instant, eff)
        if frame == "itrs":
            self.u = _natural_to_itrs(self.ra, self.dec, px, self.instant, eff,
                                      self.instant.astrom)
        else:
            self.lon, self.lat = _gast_lonlat(self.ra, self.dec, px, self.instant, eff)

    def __len__(self):
        return len(self.ra)

    def table(self, rows=None, refraction=None) -> Table:
        """The places of ``stars[rows]`` (all stars without ``rows``) with ``refraction``
        (as :func:`apparent_places`; its Table, columns and ``meta``)."""
        stars = self.stars if rows is None else self.stars[rows]
        sel = slice(None) if rows is None else rows
        inst = self.instant
        if self.frame == "itrs":
            if refraction:
                inst = inst.refracted(refraction)
            u = _refract(self.u[sel], inst)
            lon, lat = _lonlat(u)
            frame_name = ("ITRS, topocentric (station as location), "
                          + ("refracted" if inst.refraction else "unrefracted"))
        else:
            if refraction:
                raise InputError("refraction is only available in the 'itrs' frame.")
            lon, lat = self.lon[sel], self.lat[sel]
            frame_name = ("GAST: L = α_app − GAST, B = δ_app (geocentric, true equator "
                          "and equinox)")
        return _places_table(stars, self.ra[sel], self.dec[sel], lon, lat, inst,
                             self.time, self.frame, frame_name, self.effects)


def _places_table(stars, ra2, dec2, lon, lat, inst, time, frame, frame_name, eff):
    zd = np.degrees(np.arccos(np.clip(_unit(lon, lat) @ inst.normal, -1.0, 1.0)))
    out = Table()
    if "id" in stars.colnames:
        out["id"] = stars["id"]
    out["ra"] = np.degrees(ra2) % 360.0
    out["dec"] = np.degrees(dec2)
    out["lon"] = wrap_lon(np.degrees(lon))
    out["lat"] = np.degrees(lat)
    out["zd"] = zd
    if "mag" in stars.colnames:
        out["mag"] = stars["mag"]
    for c in ("ra", "dec", "lon", "lat", "zd"):
        out[c].unit = "deg"
    warn = [inst.eop["warning"]] if inst.eop["warning"] else []
    out.meta.update({
        "frame": frame_name,
        "frame_key": frame,
        "time_utc": time.utc.isot,
        "site": {"lon": float(np.degrees(inst.elong)), "lat": float(np.degrees(inst.phi)),
                 "height": inst.hm},
        "iers": inst.eop,
        "effects": eff,
        "refraction": inst.refraction,
        "catalog_epoch": float(stars.meta.get("epoch", 2016.0)),
        "warnings": warn,
    })
    return out


def _gast_lonlat(ra, dec, px_mas, inst, eff):
    """Classical sub-star point from the geocentric apparent place."""
    ag = inst.astrom_geo
    pco = erfa.pmpx(ra, dec, 0.0, 0.0, px_mas / 1000.0 if eff["parallax"] else 0.0, 0.0,
                    0.0, ag["eb"])
    if eff["deflection"]:
        pco = erfa.ldsun(pco, ag["eh"], ag["em"])
    if eff["annual_aberration"]:
        v = ag["v"]
        pco = erfa.ab(pco, v, ag["em"], np.sqrt(1.0 - np.dot(v, v)))
    bpn = ag["bpn"] if eff["precession_nutation"] else np.eye(3)
    ri, di = _lonlat(pco @ bpn.T)  # CIRS right ascension, declination
    # apparent RA (equinox based) = CIRS RA − equation of the origins
    eo = inst.eo_geo if eff["precession_nutation"] else 0.0
    alpha_app = ri - eo
    tt = inst.time.tt
    gast = erfa.gst06a(inst.ut1[0], inst.ut1[1], tt.jd1, tt.jd2) if eff[
        "precession_nutation"] else inst.era
    return alpha_app - gast, di


# --------------------------------------------------------------------------- directions
#: the last :class:`_Instant` objects of :func:`_cached_instant` (key → instance)
_INSTANTS: dict = {}


def _cached_instant(site, time, refraction, iers_table=None):
    """The :class:`_Instant` (all effects on) of a site, instant, refraction and IERS
    table, kept for the next call with the same inputs: a frame's WCS fits
    (:mod:`zenith_astrometry.wcs`) turn grids of directions into ICRS several times for
    one instant, and the instant's quantities (ERFA ``apco13``, Earth orientation) cost
    ≈ 10 ms each time. Falls back to a new one for inputs that cannot be keyed."""
    table = _iers_table() if iers_table is None else iers_table
    try:
        utc = time.utc
        g = site.geocentric
        key = (tuple(float(v.to_value("m")) for v in g), float(utc.jd1), float(utc.jd2),
               None if not refraction or refraction is True else
               tuple(sorted((k, float(v)) for k, v in dict(refraction).items())),
               refraction is True, id(table), len(table))
    except (AttributeError, TypeError, ValueError):
        return _Instant(site, time, resolve_effects(), refraction, iers_table)
    inst = _INSTANTS.get(key)
    if inst is None:
        inst = _Instant(site, time, resolve_effects(), refraction, iers_table)
        if len(_INSTANTS) >= 64:
            _INSTANTS.pop(next(iter(_INSTANTS)))
        _INSTANTS[key] = inst
    return inst


def _refraction_inputs(refraction):
    """The caller's refraction dict without the derived constants (``refa``/``refb``)."""
    if not refraction or refraction is True:
        return refraction
    return {k: v for k, v in dict(refraction).items() if k not in ("refa", "refb")}


def _unrefract(u, inst, iterations=4):
    """Inverse of :func:`_refract` by fixed-point iteration (refraction is < 1′ near the
    zenith and smooth: 4 iterations reach < 1 µas)."""
    t = u.copy()
    for _ in range(iterations):
        t = t + (u - _refract(t, inst))
        t /= np.linalg.norm(t, axis=1)[:, None]
    return t


def icrs_to_earth_fixed(ra, dec, site, time, iers_table=None, refraction=None):
    """Apparent Earth-fixed direction (topocentric ITRS) of ICRS directions.

    For directions at infinity without motion (e.g. a WCS's world coordinates): Sun
    deflection, annual + diurnal aberration, precession-nutation, Earth rotation and polar
    motion, the chain of :func:`apparent_places`.

    Parameters
    ----------
    ra, dec : array_like
        ICRS (deg).
    site : EarthLocation
    time : Time
        One instant.
    refraction : dict, True or None
        As in :func:`apparent_places`: with it the directions are refracted (observed);
        without, unrefracted.

    Returns
    -------
    lon, lat : numpy.ndarray
        L (east positive, in (−180, 180]) and B in degrees.
    """
    time = _check_time(time)
    inst = _Instant(site, time, resolve_effects(), _refraction_inputs(refraction), iers_table)
    ra_r = np.radians(np.asarray(ra, dtype=float))
    dec_r = np.radians(np.asarray(dec, dtype=float))
    shape = np.broadcast(ra_r, dec_r).shape
    ri, di = erfa.atciq(ra_r.ravel(), dec_r.ravel(), 0.0, 0.0, 0.0, 0.0, inst.astrom)
    u = _refract(_unit(ri, di) @ inst.rc2ti.T, inst)
    lon, lat = _lonlat(u)
    return wrap_lon(np.degrees(lon)).reshape(shape), np.degrees(lat).reshape(shape)


def earth_fixed_to_icrs(lon, lat, site, time, iers_table=None, refraction=None):
    """ICRS direction of apparent Earth-fixed directions (inverse of
    :func:`icrs_to_earth_fixed`; erfa's iterative ``aticq``, round trip < 0.1 mas).

    Parameters
    ----------
    lon, lat : array_like
        L (east positive) and B in degrees, topocentric ITRS (refracted when
        ``refraction`` is given, which is then undone).
    site : EarthLocation
    time : Time
    refraction : dict, True or None
        The refraction the directions carry (as in :func:`apparent_places`).

    Returns
    -------
    ra, dec : numpy.ndarray
        ICRS, degrees (ra in [0, 360)).
    """
    time = _check_time(time)
    inst = _cached_instant(site, time, _refraction_inputs(refraction), iers_table)
    lon_r = np.radians(np.asarray(lon, dtype=float))
    lat_r = np.radians(np.asarray(lat, dtype=float))
    shape = np.broadcast(lon_r, lat_r).shape
    u = _unit(lon_r.ravel(), lat_r.ravel())
    if inst.refraction is not None:
        u = _unrefract(u, inst)
    u = u @ inst.rc2ti  # ITRS -> CIRS (transpose)
    ri, di = _lonlat(u)
    rc, dc = erfa.aticq(ri, di, inst.astrom)
    return (np.degrees(rc) % 360.0).reshape(shape), np.degrees(dc).reshape(shape)


def zenith_icrs(site, time, iers_table=None) -> tuple[float, float]:
    """ICRS (ra, dec) in degrees of the site's geodetic zenith at ``time``."""
    lon, lat = geodetic_zenith(site)
    ra, dec = earth_fixed_to_icrs(lon, lat, site, time, iers_table)
    return float(ra), float(dec)


def zenith_stars(site, time, radius, mag_limit=None, frame="itrs", refraction=None,
                 store=None) -> Table:
    """Catalogue stars within ``radius`` (deg) of the geodetic zenith at ``time``, with
    their apparent places.

    The catalogue cone (:func:`zenith_astrometry.catalog.cone`) about the zenith's ICRS
    direction is padded by 0.05° (aberration, deflection, refraction and proper motion
    since J2016); the final cut uses the apparent direction's angle from the geodetic
    zenith (``zd``; in the ``gast`` frame the angle from the zenith's (L, B)).

    Returns
    -------
    astropy.table.Table
        As :func:`apparent_places`, brightest first, plus ``meta["catalog"]`` (the
        catalogue Table's meta) and ``meta["zenith"]`` (``lon_deg``, ``lat_deg``,
        ``ra_deg``, ``dec_deg``).
    """
    from zenith_astrometry.catalog import cone
    from zenith_astrometry.catalog.store import angular_distance_deg

    radius = float(radius)
    if not 0.0 < radius <= 30.0:
        raise InputError(f"radius {radius} deg is not in (0, 30].")
    time = _check_time(time)
    ra0, dec0 = zenith_icrs(site, time)
    zlon, zlat = geodetic_zenith(site)
    cat = cone(ra0, dec0, radius + 0.05, mag_limit, store=store)
    ap = apparent_places(cat, site, time, frame=frame, refraction=refraction)
    if frame == "gast":
        d = angular_distance_deg(ap["lon"], ap["lat"], zlon, zlat)
    else:
        d = np.asarray(ap["zd"])
    out = ap[d <= radius]
    out.meta["catalog"] = {k: v for k, v in cat.meta.items() if k != "query"}
    out.meta["zenith"] = {"lon_deg": zlon, "lat_deg": zlat, "ra_deg": ra0, "dec_deg": dec0}
    out.meta["radius_deg"] = radius
    return out
