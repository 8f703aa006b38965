"""The HEALPix (nested) tile store of catalogue stars.

One store is a folder holding

- ``manifest.json``: source, release, epoch, magnitude limit, columns, licence and credit,
  counts, provenance of every addition, and the names, sizes, row counts and SHA-256 sums
  of the two data files;
- ``stars-<tag>.npy``: all stars, one numpy structured array (``STORE_DTYPE``) sorted by
  their level-5 nested HEALPix pixel (at the catalogue epoch, ICRS) and, within a pixel, by
  magnitude;
- ``tiles-<tag>.npy``: per pixel the first row, the row count and the CRC-32 of that
  tile's bytes in the stars file;
- ``store.lock``: the writers' lock (``fcntl.flock``).

Safe formats only (``np.load(..., allow_pickle=False)``). Writers take the lock, write new
data files under a fresh tag, fsync them, then atomically replace the manifest
(``os.replace``) and finally remove the old data files, so a reader always sees one
consistent version. On open the data files' sizes and row counts are checked against the
manifest and the tile index against its SHA-256; every tile read is checked against its
CRC-32 the first time it is touched. A missing or corrupted store raises
:class:`~zenith_astrometry.exceptions.CatalogError`, never an empty answer.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import hashlib
import json
import os
import re
import secrets
import zlib
from pathlib import Path

import numpy as np
from astropy.table import Table

from zenith_astrometry import atomic, validate
from zenith_astrometry.exceptions import CatalogError, InputError

FORMAT = "zenith_astrometry.catalog tile store"
FORMAT_VERSION = 1
LEVEL = 5
NSIDE = 2**LEVEL
NPIX = 12 * NSIDE**2
MANIFEST = "manifest.json"
LOCK = "store.lock"
ENV_VAR = "ZENITH_ASTROMETRY_CATALOG"

#: origin codes of the ``origin`` column
ORIGINS = {0: "stellarium-hip_gaia3", 1: "gaia-dr3-tap"}

STORE_DTYPE = np.dtype(
    [
        ("source_id", "<i8"),
        ("hip", "<i4"),
        ("ra", "<f8"),
        ("dec", "<f8"),
        ("pmra", "<f4"),
        ("pmdec", "<f4"),
        ("parallax", "<f4"),
        ("parallax_error", "<f4"),
        ("rv", "<f4"),
        ("mag", "<f4"),
        ("gmag", "<f4"),
        ("b_v", "<f4"),
        ("origin", "u1"),
    ]
)

TILE_DTYPE = np.dtype([("start", "<i8"), ("count", "<i8"), ("crc32", "<u4")])

#: column descriptions written into the manifest
COLUMNS = {
    "source_id": ("", "Gaia DR3 source_id (0 for the few bright stars without one)"),
    "hip": ("", "Hipparcos number (0 = none)"),
    "ra": ("deg", "right ascension, ICRS, at the catalogue epoch"),
    "dec": ("deg", "declination, ICRS, at the catalogue epoch"),
    "pmra": ("mas/yr", "proper motion in right ascension, mu_alpha*cos(dec)"),
    "pmdec": ("mas/yr", "proper motion in declination"),
    "parallax": ("mas", "parallax (0 = unknown)"),
    "parallax_error": ("mas", "parallax standard error"),
    "rv": ("km/s", "radial velocity (0 = unknown)"),
    "mag": ("mag", "V magnitude (Johnson; from G and BP-RP for rows fetched from Gaia)"),
    "gmag": ("mag", "Gaia G magnitude (NaN where the source did not give it)"),
    "b_v": ("mag", "B-V colour (NaN where unknown)"),
    "origin": ("", "0 = Stellarium hip_gaia3 files, 1 = Gaia DR3 archive (TAP)"),
}

GAIA_CREDIT = (
    "This work has made use of data from the European Space Agency (ESA) mission Gaia "
    "(https://www.cosmos.esa.int/gaia), processed by the Gaia Data Processing and Analysis "
    "Consortium (DPAC). Gaia DR3: Gaia Collaboration, Vallenari et al. (2023), A&A 674, A1."
)
GAIA_LICENCE = "Gaia DR3 data: CC BY-SA 3.0 IGO (ESA/Gaia/DPAC)"


# --------------------------------------------------------------------------- location
def default_store_path() -> tuple[Path, str]:
    """Where the catalogue store lives and why.

    Returns
    -------
    path : pathlib.Path
    reason : str
        One sentence: the environment variable ``ZENITH_ASTROMETRY_CATALOG`` (highest
        priority), the ``catalog_cache/`` folder of a source checkout (the package's parent
        folder holds ``pyproject.toml`` and ``catalog_cache/``), or the per-user cache folder
        (``$XDG_CACHE_HOME`` or ``~/.cache``, then ``zenith_astrometry/catalog``).
    """
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser().resolve(), f"environment variable {ENV_VAR}"
    checkout = Path(__file__).resolve().parents[2]
    if (checkout / "pyproject.toml").is_file() and (checkout / "catalog_cache").is_dir():
        return checkout / "catalog_cache", f"catalog_cache/ of the source checkout {checkout}"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return (Path(base) / "zenith_astrometry" / "catalog").resolve(), "per-user cache folder"


# --------------------------------------------------------------------------- helpers
def _healpix():
    from astropy_healpix import HEALPix

    return HEALPix(nside=NSIDE, order="nested")


def pixels_of(ra_deg, dec_deg) -> np.ndarray:
    """Level-5 nested HEALPix pixel of each (ra, dec) in degrees."""
    import astropy.units as u

    hp = _healpix()
    return np.asarray(
        hp.lonlat_to_healpix(np.asarray(ra_deg) * u.deg, np.asarray(dec_deg) * u.deg),
        dtype=np.int64,
    )


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def angular_distance_deg(ra1, dec1, ra2, dec2):
    """Great-circle distance in degrees (Vincenty form, stable at all separations)."""
    ra1, dec1, ra2, dec2 = (np.radians(np.asarray(v, dtype=float)) for v in (ra1, dec1, ra2, dec2))
    dra = ra2 - ra1
    num = np.hypot(
        np.cos(dec2) * np.sin(dra),
        np.cos(dec1) * np.sin(dec2) - np.sin(dec1) * np.cos(dec2) * np.cos(dra),
    )
    den = np.sin(dec1) * np.sin(dec2) + np.cos(dec1) * np.cos(dec2) * np.cos(dra)
    return np.degrees(np.arctan2(num, den))


@contextlib.contextmanager
def write_lock(root: Path):
    """Exclusive writer lock on ``root/store.lock`` (blocks until free)."""
    root.mkdir(parents=True, exist_ok=True)
    fd = os.open(root / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic.write_bytes(path, data, fsync=True)


def _atomic_save_npy(path: Path, arr: np.ndarray) -> None:
    with atomic.atomic_path(path, fsync=True) as tmp, open(tmp, "wb") as fh:
        np.save(fh, arr, allow_pickle=False)


#: names of the data files a writer creates (and the only files it ever deletes)
DATA_NAME = re.compile(r"^(stars|tiles)-[0-9A-Za-z]+T[0-9]+-[0-9a-f]+\.npy$")


def _manifest_files(m: dict, mpath: Path) -> dict:
    """The manifest's ``files`` entry, checked for the keys and types readers rely on."""
    files = m.get("files")
    ok = isinstance(files, dict)
    for key in ("stars", "tiles"):
        f = files.get(key) if ok else None
        ok = ok and isinstance(f, dict) and isinstance(f.get("name"), str) and all(
            isinstance(f.get(k), int) and not isinstance(f.get(k), bool)
            for k in ("bytes", "rows")) and isinstance(f.get("sha256"), str)
    if not ok:
        raise CatalogError(f"{mpath} lacks a valid \"files\" entry (stars and tiles: name, "
                           "bytes, rows, sha256); rebuild the store.")
    return files


def _data_path(root: Path, name: str, mpath: Path) -> Path:
    """A data file named by the manifest: a plain file name inside the store, else refused
    (nothing outside the store is ever read or deleted)."""
    try:
        if os.path.basename(name) != name:
            raise validate.ConfinementError(f"{name!r} is not a plain file name")
        return validate.inside(root, name, "catalogue data file")
    except validate.ConfinementError as exc:
        raise CatalogError(f"{mpath} names a data file outside the store ({exc}); refused: "
                           "rebuild the store.") from None


# --------------------------------------------------------------------------- the store
class TileStore:
    """A read-only view of one version of a tile store.

    Parameters
    ----------
    root : str or pathlib.Path, optional
        The store folder (default: :func:`default_store_path`).

    Raises
    ------
    CatalogError
        If the store is missing, incomplete or corrupted.
    """

    def __init__(self, root=None):
        if root is None:
            root, self.reason = default_store_path()
        else:
            self.reason = "given explicitly"
        self.root = Path(root)
        last_exc = None
        for _ in range(3):  # a writer may replace the version between manifest and data
            try:
                self._open()
                return
            except FileNotFoundError as exc:
                last_exc = exc
        raise CatalogError(
            f"the catalogue store {self.root} names data files that do not exist "
            f"({last_exc.filename}); rebuild it with `zenith-astrometry catalog build --default`."
        )

    # .......................................................................... opening
    def _open(self):
        mpath = self.root / MANIFEST
        if not mpath.is_file():
            raise CatalogError(
                f"no catalogue store at {self.root} (no {MANIFEST}); build it with "
                "`zenith-astrometry catalog build --default`."
            )
        st = mpath.stat()
        self._manifest_stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
        try:
            self.manifest = json.loads(mpath.read_text())
        except (OSError, ValueError) as exc:
            raise CatalogError(f"the catalogue manifest {mpath} is unreadable: {exc}.") from exc
        m = self.manifest
        if not isinstance(m, dict) or m.get("format") != FORMAT or \
                m.get("format_version") != FORMAT_VERSION:
            raise CatalogError(f"{mpath} is not a version-{FORMAT_VERSION} tile-store manifest.")
        files = _manifest_files(m, mpath)
        spath = _data_path(self.root, files["stars"]["name"], mpath)
        tpath = _data_path(self.root, files["tiles"]["name"], mpath)
        for key, path in (("stars", spath), ("tiles", tpath)):
            size = path.stat().st_size  # FileNotFoundError -> retry / CatalogError
            if size != files[key]["bytes"]:
                raise CatalogError(
                    f"catalogue file {path} has {size} bytes, the manifest says "
                    f"{files[key]['bytes']}: the store is truncated or corrupted; rebuild it."
                )
        if _sha256(tpath) != files["tiles"]["sha256"]:
            raise CatalogError(f"catalogue tile index {tpath} fails its SHA-256 check; rebuild it.")
        try:
            tiles = np.load(tpath, allow_pickle=False)
            stars = np.load(spath, mmap_mode="r", allow_pickle=False)
        except ValueError as exc:
            raise CatalogError(f"catalogue store {self.root} is unreadable: {exc}.") from exc
        if tiles.dtype != TILE_DTYPE or tiles.shape != (NPIX,):
            raise CatalogError(f"catalogue tile index {tpath} has the wrong layout.")
        if stars.dtype != STORE_DTYPE or stars.shape != (files["stars"]["rows"],):
            raise CatalogError(
                f"catalogue file {spath} holds {stars.shape} rows of {stars.dtype}, the manifest "
                f"says {files['stars']['rows']} rows: the store is corrupted; rebuild it."
            )
        ends = tiles["start"] + tiles["count"]
        if (
            tiles["start"][0] != 0
            or np.any(tiles["start"][1:] != ends[:-1])
            or ends[-1] != stars.shape[0]
        ):
            raise CatalogError(f"catalogue tile index {tpath} is inconsistent with {spath}.")
        self.tiles = tiles
        self.stars = stars
        self._stars_path = spath
        self._verified = np.zeros(NPIX, dtype=bool)

    def __reduce__(self):
        # pickled by location (e.g. to dask workers), never with the memory-mapped data
        return (_reopen, (str(self.root), self.reason))

    def is_current(self) -> bool:
        """Whether the manifest on disk is still the one this view was opened on."""
        try:
            st = (self.root / MANIFEST).stat()
        except OSError:
            return False
        return (st.st_mtime_ns, st.st_size, st.st_ino) == self._manifest_stamp

    # .......................................................................... reading
    def _tile_rows(self, pix: np.ndarray) -> np.ndarray:
        pix = np.unique(np.asarray(pix, dtype=np.int64))
        parts = []
        for p in pix:
            s, n = int(self.tiles["start"][p]), int(self.tiles["count"][p])
            if n == 0:
                continue
            block = self.stars[s : s + n]
            if not self._verified[p]:
                crc = zlib.crc32(np.ascontiguousarray(block).view(np.uint8))
                if crc != int(self.tiles["crc32"][p]):
                    raise CatalogError(
                        f"catalogue tile {p} (level {LEVEL}) of {self._stars_path} fails its "
                        "CRC-32 check: the store is corrupted; rebuild it with "
                        "`zenith-astrometry catalog build --default`."
                    )
                self._verified[p] = True
            parts.append(block)
        if not parts:
            return np.empty(0, dtype=STORE_DTYPE)
        return np.concatenate(parts)

    def cone_rows(self, ra_deg, dec_deg, radius_deg, mag_limit=None) -> np.ndarray:
        """Rows (``STORE_DTYPE``) within ``radius_deg`` of (ra, dec), ICRS at the catalogue
        epoch, brighter than or equal to ``mag_limit``; sorted by magnitude."""
        import astropy.units as u

        ra_deg, dec_deg, radius_deg = float(ra_deg), float(dec_deg), float(radius_deg)
        if not (np.isfinite(ra_deg) and -90.0 <= dec_deg <= 90.0):
            raise InputError(f"cone centre ({ra_deg}, {dec_deg}) deg is not a sky position.")
        if not (0.0 < radius_deg <= 180.0):
            raise InputError(f"cone radius {radius_deg} deg is not in (0, 180].")
        pix = _healpix().cone_search_lonlat(
            (ra_deg % 360.0) * u.deg, dec_deg * u.deg, radius_deg * u.deg
        )
        rows = self._tile_rows(pix)
        keep = angular_distance_deg(ra_deg, dec_deg, rows["ra"], rows["dec"]) <= radius_deg
        if mag_limit is not None:
            keep &= rows["mag"] <= mag_limit
        rows = rows[keep]
        return rows[np.argsort(rows["mag"], kind="stable")]

    def band_rows(self, dec_min, dec_max, mag_limit=None) -> np.ndarray:
        """Rows with ``dec_min <= dec <= dec_max`` (deg, catalogue epoch), by magnitude."""
        dec_min, dec_max = float(dec_min), float(dec_max)
        if not (-90.0 <= dec_min < dec_max <= 90.0):
            raise InputError(f"declination band [{dec_min}, {dec_max}] deg is not valid.")
        pix = band_pixels(dec_min, dec_max)
        rows = self._tile_rows(pix)
        keep = (rows["dec"] >= dec_min) & (rows["dec"] <= dec_max)
        if mag_limit is not None:
            keep &= rows["mag"] <= mag_limit
        rows = rows[keep]
        return rows[np.argsort(rows["mag"], kind="stable")]

    def to_table(self, rows: np.ndarray) -> Table:
        """The catalogue-star Table of docs/architecture.md from store rows."""
        return rows_to_table(rows, self.manifest, self.root)

    def cone(self, ra_deg, dec_deg, radius_deg, mag_limit=None) -> Table:
        """Catalogue stars within a cone, see :func:`zenith_astrometry.catalog.cone`."""
        t = self.to_table(self.cone_rows(ra_deg, dec_deg, radius_deg, mag_limit))
        t.meta["query"] = {
            "kind": "cone", "ra": float(ra_deg), "dec": float(dec_deg),
            "radius": float(radius_deg), "mag_limit": mag_limit,
        }
        return t

    def band(self, dec_min, dec_max, mag_limit=None) -> Table:
        """Catalogue stars in a declination band (catalogue epoch)."""
        t = self.to_table(self.band_rows(dec_min, dec_max, mag_limit))
        t.meta["query"] = {
            "kind": "band", "dec_min": float(dec_min), "dec_max": float(dec_max),
            "mag_limit": mag_limit,
        }
        return t

    def verify(self) -> None:
        """Full check: SHA-256 of the stars file and CRC-32 of every tile."""
        f = self.manifest["files"]["stars"]
        if _sha256(self._stars_path) != f["sha256"]:
            raise CatalogError(f"catalogue file {self._stars_path} fails its SHA-256 check.")
        self._tile_rows(np.flatnonzero(self.tiles["count"]))

    def info(self) -> dict:
        """Summary for ``catalog info``: location and why, provenance, counts."""
        m = self.manifest
        return {
            "path": str(self.root),
            "location_reason": self.reason,
            "source": m["source"],
            "release": m["release"],
            "epoch": m["epoch"],
            "mag_limit": m["mag_limit"],
            "mag_band": m["mag_band"],
            "healpix": m["healpix"],
            "counts": m["counts"],
            "columns": list(m["columns"]),
            "licence": m["licence"],
            "credit": m["credit"],
            "provenance": m["provenance"],
            "created": m["created"],
            "files": m["files"],
        }


def _reopen(root, reason):
    st = TileStore(root)
    st.reason = reason
    return st


def band_pixels(dec_min: float, dec_max: float) -> np.ndarray:
    """Level-5 pixels that may hold stars with dec in [dec_min, dec_max] (deg).

    Uses the declination range of each pixel's corners and edge midpoints, widened by a
    margin (0.1°) larger than the curvature of the pixel edges at level 5.
    """
    import astropy.units as u

    hp = _healpix()
    pix = np.arange(NPIX)
    decs = []
    for dx, dy in ((0, 0), (0, 1), (1, 0), (1, 1), (0.5, 0), (0, 0.5), (1, 0.5), (0.5, 1),
                   (0.5, 0.5)):
        _, lat = hp.healpix_to_lonlat(pix, dx=dx, dy=dy)
        decs.append(lat.to_value(u.deg))
    decs = np.array(decs)
    lo, hi = decs.min(axis=0) - 0.1, decs.max(axis=0) + 0.1
    # pixels touching a pole reach it
    hi[np.any(decs > 89.0, axis=0)] = 90.0
    lo[np.any(decs < -89.0, axis=0)] = -90.0
    return pix[(hi >= dec_min) & (lo <= dec_max)]


def rows_to_table(rows: np.ndarray, manifest: dict, root=None) -> Table:
    """Store rows as the catalogue-star Table (ids as strings; see docs/architecture.md)."""
    sid = rows["source_id"]
    ids = np.where(
        sid > 0,
        sid.astype(str),
        np.char.add("HIP ", rows["hip"].astype(str)),
    ).astype(str)
    t = Table()
    t["id"] = ids
    t["ra"] = np.asarray(rows["ra"], dtype=float)
    t["dec"] = np.asarray(rows["dec"], dtype=float)
    for name in ("pmra", "pmdec", "parallax", "rv", "mag"):
        t[name] = np.asarray(rows[name], dtype=float)
    t["hip"] = np.asarray(rows["hip"], dtype=np.int32)
    t["gmag"] = np.asarray(rows["gmag"], dtype=float)
    t["origin"] = np.asarray(rows["origin"], dtype=np.uint8)
    for name in t.colnames:
        unit = COLUMNS.get(name, ("", ""))[0]
        if unit:
            t[name].unit = unit
    t.meta["epoch"] = float(manifest["epoch"])
    t.meta["epoch_scale"] = manifest.get("epoch_scale", "tcb")
    t.meta["source"] = manifest["source"]
    t.meta["release"] = manifest["release"]
    t.meta["mag_band"] = manifest["mag_band"]
    t.meta["mag_limit"] = manifest["mag_limit"]
    if root is not None:
        t.meta["store"] = str(root)
    return t


# --------------------------------------------------------------------------- writing
def _sorted_with_tiles(stars: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pix = pixels_of(stars["ra"], stars["dec"])
    order = np.lexsort((stars["mag"], pix))
    stars = np.ascontiguousarray(stars[order])
    pix = pix[order]
    counts = np.bincount(pix, minlength=NPIX).astype(np.int64)
    tiles = np.zeros(NPIX, dtype=TILE_DTYPE)
    tiles["count"] = counts
    tiles["start"][1:] = np.cumsum(counts)[:-1]
    raw = stars.view(np.uint8).reshape(len(stars), STORE_DTYPE.itemsize) if len(stars) else None
    for p in np.flatnonzero(counts):
        s, n = tiles["start"][p], counts[p]
        tiles["crc32"][p] = zlib.crc32(raw[s : s + n])
    return stars, tiles


def write_store(root, stars: np.ndarray, meta: dict, provenance: list, progress=None) -> Path:
    """Write a complete new version of the store (caller holds :func:`write_lock`).

    Parameters
    ----------
    root : path
        Store folder (created if needed).
    stars : numpy.ndarray
        ``STORE_DTYPE`` rows, any order.
    meta : dict
        ``source``, ``release``, ``epoch`` (Julian year), ``mag_limit``, ``mag_band``.
    provenance : list of dict
        One entry per contribution (files with checksums, queries, dates).
    progress : callable, optional
        Called with a short status string.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if stars.dtype != STORE_DTYPE:
        raise CatalogError("internal: rows to store have the wrong dtype.")
    if progress:
        progress(f"sorting {len(stars)} stars into level-{LEVEL} HEALPix tiles")
    stars, tiles = _sorted_with_tiles(stars)
    tag = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S") + "-" + secrets.token_hex(3)
    spath, tpath = root / f"stars-{tag}.npy", root / f"tiles-{tag}.npy"
    _atomic_save_npy(spath, stars)
    _atomic_save_npy(tpath, tiles)
    atomic.checkpoint("write")  # tests: an interrupt here leaves the old version readable
    mpath = root / MANIFEST
    by_origin = {ORIGINS[int(k)]: int(v) for k, v in zip(*np.unique(stars["origin"],
                                                                     return_counts=True))}
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "software": _software(),
        "source": meta["source"],
        "release": meta["release"],
        "epoch": float(meta["epoch"]),
        "epoch_scale": "tcb",
        "mag_limit": float(meta["mag_limit"]),
        "mag_band": meta["mag_band"],
        "healpix": {"level": LEVEL, "nside": NSIDE, "order": "nested", "frame": "icrs",
                    "npix": NPIX, "at": "catalogue epoch"},
        "columns": {k: {"unit": u, "description": d} for k, (u, d) in COLUMNS.items()},
        "licence": meta.get("licence", GAIA_LICENCE),
        "credit": meta.get("credit", GAIA_CREDIT),
        "counts": {
            "stars": len(stars),
            "tiles_nonempty": int(np.count_nonzero(tiles["count"])),
            "tiles_total": NPIX,
            "by_origin": by_origin,
            "with_hip": int(np.count_nonzero(stars["hip"])),
            "with_rv": int(np.count_nonzero(stars["rv"])),
            "mag_min": float(stars["mag"].min()) if len(stars) else None,
            "mag_max": float(stars["mag"].max()) if len(stars) else None,
        },
        "provenance": provenance,
        "files": {
            "stars": {"name": spath.name, "bytes": spath.stat().st_size,
                      "rows": len(stars), "sha256": _sha256(spath)},
            "tiles": {"name": tpath.name, "bytes": tpath.stat().st_size,
                      "rows": NPIX, "sha256": _sha256(tpath)},
        },
    }
    _atomic_write_bytes(mpath, (json.dumps(manifest, indent=1) + "\n").encode())
    _remove_old_data(root, keep=(spath.name, tpath.name))
    if progress:
        progress(f"wrote {len(stars)} stars to {root}")
    return root


def _remove_old_data(root: Path, keep) -> None:
    """Remove the store's earlier data files: regular files directly inside ``root`` whose
    names a writer gives (:data:`DATA_NAME`). No name is taken from the old manifest, so a
    corrupted or hostile manifest can make nothing outside the store disappear."""
    real = Path(os.path.realpath(root))
    for entry in os.scandir(real):
        # the data files of earlier versions, and the temporary files of a killed writer
        # (``.stars-<tag>.npy.XXXX.tmp``; the caller holds the writers' lock)
        name = entry.name
        if name.startswith(".") and name.endswith(".tmp"):
            name = name[1:].rsplit(".", 2)[0]
        if entry.name in keep or not DATA_NAME.match(name):
            continue
        if entry.is_file(follow_symlinks=False):
            with contextlib.suppress(OSError):
                os.unlink(entry.path)


def check_writable(root, expected_bytes: int) -> Path:
    """Before a build: the store folder can be created and written and has room for a new
    version (the old one stays until the new one is complete). One-line InputError."""
    return atomic.check_writable(root, expected_bytes=expected_bytes,
                                 what="the catalogue store")


def read_all_rows(root) -> tuple[np.ndarray, dict] | tuple[None, None]:
    """All rows and the manifest of an existing store, or (None, None) if there is none."""
    root = Path(root)
    if not (root / MANIFEST).is_file():
        return None, None
    st = TileStore(root)
    st.verify()
    return np.array(st.stars), st.manifest


def merge_rows(old: np.ndarray | None, new: np.ndarray) -> np.ndarray:
    """Union of two row sets; a row of ``new`` replaces an ``old`` row of the same
    non-zero source_id."""
    if old is None or len(old) == 0:
        return new
    new_ids = new["source_id"][new["source_id"] > 0]
    keep = ~np.isin(old["source_id"], new_ids) | (old["source_id"] == 0)
    return np.concatenate([old[keep], new])


def _software() -> str:
    from zenith_astrometry._version import __version__

    return f"zenith_astrometry {__version__}"
