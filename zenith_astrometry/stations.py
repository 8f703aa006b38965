"""The station register: named stations with geodetic coordinates and reference DOV.

A register is a CSV or TOML file (docs/deliverables.md, "Station register"). Each station
has a name, geodetic (ellipsoidal, WGS84) latitude φ, longitude λ (east-positive,
(−180°, 180°]) and height h (m), and optionally a reference deflection of the vertical
ξ, η (arcsec, e.g. from a geoid model or an earlier campaign) with their 1σ.

A frame finds its station (:meth:`Register.find`) by, in this order:

1. the name given by the user (``--station NAME``);
2. the frame's ``STATION`` header keyword;
3. the register entry within 100 m (ECEF distance) of the frame's own site (``OBSGEO-*`` or
   ``SITELAT``/``SITELONG``); two entries within 100 m make the choice ambiguous (an error:
   name the station).

The register's coordinates then win over the header's (:meth:`Register.apply`), with a
warning when they differ by more than 10 m.
"""

from __future__ import annotations

import csv
import logging
import math
import os
import tomllib
from dataclasses import dataclass

import numpy as np

from zenith_astrometry.exceptions import InputError

log = logging.getLogger(__name__)

__all__ = ["MATCH_RADIUS_M", "WARN_DISTANCE_M", "Register", "Station", "distance_m",
           "load_register"]

#: a frame's site within this distance (m) of a register entry belongs to it
MATCH_RADIUS_M = 100.0
#: register and header coordinates further apart than this (m) give a warning
WARN_DISTANCE_M = 10.0
#: the header keyword naming a frame's station
STATION_KEYWORD = "STATION"

_REQUIRED = ("name", "lat_deg", "lon_deg", "height_m")
_OPTIONAL = ("xi_arcsec", "eta_arcsec", "sigma_xi_arcsec", "sigma_eta_arcsec", "note")


@dataclass(frozen=True)
class Station:
    """One register entry.

    Attributes
    ----------
    name : the station's name (the key of the register, compared exactly).
    lat_deg, lon_deg, height_m : geodetic (WGS84) φ, λ (east-positive), h.
    xi_arcsec, eta_arcsec : reference DOV ξ = Φ − φ, η = (Λ − λ)·cos φ, or None.
    sigma_xi_arcsec, sigma_eta_arcsec : their 1σ, or None (unknown).
    note : free text.
    """

    name: str
    lat_deg: float
    lon_deg: float
    height_m: float
    xi_arcsec: float | None = None
    eta_arcsec: float | None = None
    sigma_xi_arcsec: float | None = None
    sigma_eta_arcsec: float | None = None
    note: str = ""

    @property
    def location(self):
        """The station as an astropy ``EarthLocation`` (WGS84)."""
        from astropy import units as u
        from astropy.coordinates import EarthLocation

        return EarthLocation.from_geodetic(self.lon_deg * u.deg, self.lat_deg * u.deg,
                                           self.height_m * u.m, ellipsoid="WGS84")

    @property
    def has_reference(self) -> bool:
        """True when the register gives a reference DOV for this station."""
        return self.xi_arcsec is not None and self.eta_arcsec is not None

    def reference(self) -> dict | None:
        """The reference DOV as a dict (``xi_arcsec``, ``eta_arcsec``, their σ) or None."""
        if not self.has_reference:
            return None
        return {"xi_arcsec": self.xi_arcsec, "eta_arcsec": self.eta_arcsec,
                "sigma_xi_arcsec": self.sigma_xi_arcsec,
                "sigma_eta_arcsec": self.sigma_eta_arcsec}

    def to_dict(self) -> dict:
        return {"name": self.name, "lat_deg": self.lat_deg, "lon_deg": self.lon_deg,
                "height_m": self.height_m, "reference_dov": self.reference()}


def _ecef(location) -> np.ndarray:
    return np.array([location.x.to_value("m"), location.y.to_value("m"),
                     location.z.to_value("m")], dtype=float)


def distance_m(a, b) -> float:
    """Straight-line (ECEF) distance in metres between two ``EarthLocation`` objects (or
    Stations). Below 100 km it differs from the geodesic by less than 1 part in 10⁴."""
    a = a.location if isinstance(a, Station) else a
    b = b.location if isinstance(b, Station) else b
    return float(np.linalg.norm(_ecef(a) - _ecef(b)))


def _number(src, where, key, value, *, required):
    if value is None or (isinstance(value, str) and not value.strip()):
        if required:
            raise InputError(f"{src}: {where}: {key} is missing")
        return None
    if isinstance(value, bool):
        raise InputError(f"{src}: {where}: {key} must be a number, not {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{src}: {where}: {key} must be a number, not {value!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{src}: {where}: {key} must be finite, not {value!r}")
    return v


def _station(src, where, entry: dict) -> Station:
    unknown = set(entry) - set(_REQUIRED) - set(_OPTIONAL)
    if unknown:
        raise InputError(f"{src}: {where}: unknown key(s) {sorted(unknown)} (known: "
                         f"{', '.join(_REQUIRED + _OPTIONAL)})")
    name = str(entry.get("name") or "").strip()
    if not name:
        raise InputError(f"{src}: {where}: name is missing")
    where = f"{where} ({name})"
    lat = _number(src, where, "lat_deg", entry.get("lat_deg"), required=True)
    lon = _number(src, where, "lon_deg", entry.get("lon_deg"), required=True)
    h = _number(src, where, "height_m", entry.get("height_m"), required=True)
    if not -90.0 <= lat <= 90.0:
        raise InputError(f"{src}: {where}: lat_deg {lat:g} is outside [-90, 90]")
    if not -180.0 < lon <= 180.0:
        raise InputError(f"{src}: {where}: lon_deg {lon:g} is outside (-180, 180] "
                         "(east-positive; for a 0-360 value subtract 360)")
    if not -1000.0 <= h <= 10000.0:
        raise InputError(f"{src}: {where}: height_m {h:g} is outside [-1000, 10000] "
                         "(ellipsoidal height in metres)")
    ref = {k: _number(src, where, k, entry.get(k), required=False)
           for k in ("xi_arcsec", "eta_arcsec", "sigma_xi_arcsec", "sigma_eta_arcsec")}
    if (ref["xi_arcsec"] is None) != (ref["eta_arcsec"] is None):
        raise InputError(f"{src}: {where}: give both xi_arcsec and eta_arcsec, or neither")
    for k in ("sigma_xi_arcsec", "sigma_eta_arcsec"):
        if ref[k] is not None:
            if ref["xi_arcsec"] is None:
                raise InputError(f"{src}: {where}: {k} without a reference xi/eta")
            if ref[k] <= 0:
                raise InputError(f"{src}: {where}: {k} must be positive, not {ref[k]:g}")
    return Station(name=name, lat_deg=lat, lon_deg=lon, height_m=h,
                   note=str(entry.get("note") or ""), **ref)


def _read_csv(path) -> list[tuple[str, dict]]:
    with open(path, newline="", encoding="utf-8") as fh:
        lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    reader = csv.DictReader(lines, skipinitialspace=True)
    if reader.fieldnames is None:
        raise InputError(f"{path}: empty station register")
    cols = [c.strip() for c in reader.fieldnames]
    missing = [c for c in _REQUIRED if c not in cols]
    if missing:
        raise InputError(f"{path}: station register needs the column(s) {missing} "
                         f"(has {cols})")
    rows = []
    for i, row in enumerate(reader, start=2):
        if None in row:
            raise InputError(f"{path}: row {i}: more values than columns")
        rows.append((f"row {i}", {k.strip(): (v.strip() if isinstance(v, str) else v)
                                  for k, v in row.items() if v is not None and v != ""}
                     | {"name": (row.get("name") or "").strip()}))
    return rows


def _read_toml(path) -> list[tuple[str, dict]]:
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML: {exc}") from None
    extra = set(doc) - {"stations"}
    if extra:
        raise InputError(f"{path}: unknown table(s) {sorted(extra)}; stations go in "
                         "[stations.NAME] tables")
    st = doc.get("stations")
    if not isinstance(st, dict) or not st:
        raise InputError(f"{path}: no [stations.NAME] table")
    rows = []
    for name, entry in st.items():
        if not isinstance(entry, dict):
            raise InputError(f"{path}: stations.{name} must be a table")
        if "name" in entry and str(entry["name"]) != name:
            raise InputError(f"{path}: stations.{name}: name {entry['name']!r} differs from "
                             "the table's name")
        rows.append((f"[stations.{name}]", {**entry, "name": name}))
    return rows


class Register:
    """Stations by name (``register[name]``, ``name in register``, iteration in file order).

    Build with :func:`load_register` or ``Register(stations, path=...)``.
    """

    def __init__(self, stations, path: str = "station register"):
        self.path = str(path)
        self._by_name: dict[str, Station] = {}
        for s in stations:
            if s.name in self._by_name:
                raise InputError(f"{self.path}: station {s.name!r} is listed twice")
            self._by_name[s.name] = s

    def __getitem__(self, name) -> Station:
        try:
            return self._by_name[str(name)]
        except KeyError:
            known = ", ".join(self._by_name) or "none"
            raise InputError(f"station {name!r} is not in the register {self.path} "
                             f"(known: {known})") from None

    def __contains__(self, name) -> bool:
        return str(name) in self._by_name

    def __iter__(self):
        return iter(self._by_name.values())

    def __len__(self) -> int:
        return len(self._by_name)

    @property
    def names(self) -> list[str]:
        return list(self._by_name)

    def nearest(self, location) -> tuple[Station | None, float]:
        """The register entry nearest to ``location`` and its distance (m)."""
        best, dist = None, math.inf
        for s in self:
            d = distance_m(s, location)
            if d < dist:
                best, dist = s, d
        return best, dist

    def find(self, *, name=None, header=None, location=None,
             radius_m: float = MATCH_RADIUS_M) -> tuple[Station | None, str]:
        """The station of a frame and how it was found.

        ``name`` (the user's ``--station``) first, then the ``STATION`` keyword of
        ``header``, then the entry within ``radius_m`` of ``location`` (the frame's own
        site). Returns (Station, ``"name"`` | ``"header"`` | ``"position"``) or
        (None, reason) when no entry is within ``radius_m``.

        Raises
        ------
        InputError : the name or the keyword names no register entry, or two entries are
            within ``radius_m`` of the site.
        """
        if name:
            return self[name], "name"
        kw = None
        if header is not None and STATION_KEYWORD in header:
            kw = str(header[STATION_KEYWORD]).strip()
        if kw:
            if kw not in self:
                raise InputError(f"the frame's {STATION_KEYWORD} = {kw!r} is not in the "
                                 f"register {self.path} (known: {', '.join(self.names)})")
            return self[kw], "header"
        if location is None:
            return None, "the frame has neither a STATION keyword nor a site"
        near = sorted((distance_m(s, location), s.name) for s in self)
        near = [(d, n) for d, n in near if d <= radius_m]
        if len(near) > 1:
            raise InputError(f"the frame's site is within {radius_m:g} m of stations "
                             f"{near[0][1]!r} ({near[0][0]:.1f} m) and {near[1][1]!r} "
                             f"({near[1][0]:.1f} m) of {self.path}: name it (--station or "
                             f"{STATION_KEYWORD})")
        if near:
            return self[near[0][1]], "position"
        s, d = self.nearest(location)
        return None, (f"no register station within {radius_m:g} m of the frame's site "
                      f"(nearest {s.name!r} at {d:.0f} m)" if s is not None else
                      "the register is empty")

    def apply(self, frame, *, name=None, radius_m: float = MATCH_RADIUS_M) -> Station | None:
        """Give a :class:`~zenith_astrometry.frames.FrameData` its register station.

        Finds the station (:meth:`find`), sets ``frame.site`` to the register's coordinates
        (they win over the header's) and adds a note; logs a warning when the header's site
        is more than :data:`WARN_DISTANCE_M` away from them. Returns the station, or None
        (with a warning; the header's site stays) when no entry matches.
        """
        station, how = self.find(name=name, header=frame.header, location=frame.site,
                                 radius_m=radius_m)
        label = os.path.basename(str(frame.path))
        if station is None:
            log.warning("%s: %s; the header's site is used", label, how)
            frame.notes.append(f"station register: {how}; the header's site is used")
            return None
        note = f"station {station.name} from the register ({'by ' + how})"
        if frame.site is not None:
            d = distance_m(station, frame.site)
            note += f"; header site {d:.1f} m from it"
            if d > WARN_DISTANCE_M:
                log.warning("%s: the header's site is %.1f m from station %s of the "
                            "register; the register's coordinates are used", label, d,
                            station.name)
        frame.site = station.location
        frame.notes.append(note)
        return station


def load_register(path) -> Register:
    """Read a station register: ``.toml`` ([stations.NAME] tables) or CSV (any other
    extension; ``#`` lines are comments). Validation errors are one line naming the file,
    the row or table, and the key (:class:`~zenith_astrometry.exceptions.InputError`)."""
    if isinstance(path, Register):
        return path
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(f"station register {path} does not exist")
    rows = _read_toml(path) if path.lower().endswith(".toml") else _read_csv(path)
    if not rows:
        raise InputError(f"{path}: the station register lists no station")
    return Register([_station(path, where, entry) for where, entry in rows], path=path)
