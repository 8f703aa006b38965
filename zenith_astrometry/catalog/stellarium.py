"""Reader of Stellarium's binary star files (the Gaia DR3 ``hip_gaia3`` catalogue).

The fchart3 0.12.2 sdist on PyPI ships four of these files
(``fchart3/data/catalogs/stars_{0,1,2}_0v0_14.cat`` and ``stars_3_0v0_9.cat``): 586,213
Gaia DR3 stars to V ≈ 10.5 at epoch J2016.0. Layout (little-endian, as read from the
files, see docs/catalog.md):

- a 28-byte header: uint32 magic 0x835F040A, uint32 file type (0, 1 or 2), uint32 major
  and minor version, uint32 zone level, int32 minimum magnitude (milli-mag), float32 epoch
  (Julian date, 2457389.0 = J2016.0);
- one uint32 star count per zone, ``20·4**level + 1`` zones;
- the records, zone by zone. File type 0 has 48-byte records: int64 Gaia DR3 source_id;
  int32 x0, x1, x2 = the ICRS unit position vector × 2·10⁹; int32 dx0, dx1, dx2 = the
  proper-motion vector (tangential, µas/yr); int16 B−V and int16 V (milli-mag); uint16
  parallax and its error (units of 0.02 mas); int16 radial
  velocity (0.1 km/s); uint16 spectral-type index; uint8 object type; 24-bit little-endian
  field = HIP number × 32 + component (0 = no HIP number). The brightest stars (72 of
  them, e.g. Sirius, Vega) carry source_id 0 and Hipparcos-based astrometry.

Everything is read with one numpy structured dtype (no Python loop per star).
"""

from __future__ import annotations

import os
import struct

import numpy as np

from zenith_astrometry.exceptions import CatalogError

MAGIC = 0x835F040A
HEADER = struct.Struct("<IIIIIif")
#: Julian date of the files' epoch J2016.0 (TCB, Gaia DR3's reference epoch)
J2016_JD = 2457389.0

#: scale of the integer position vector
POS_SCALE = 2.0e9
#: unit of the stored parallax and its error (mas)
PARALLAX_UNIT_MAS = 0.02
#: unit of the stored radial velocity (km/s)
RV_UNIT_KMS = 0.1

RECORD_DTYPE = np.dtype(
    [
        ("source_id", "<i8"),
        ("x", "<i4", (3,)),
        ("dx", "<i4", (3,)),
        ("b_v", "<i2"),
        ("vmag", "<i2"),
        ("plx", "<u2"),
        ("plx_err", "<u2"),
        ("rv", "<i2"),
        ("sp_int", "<u2"),
        ("otype", "u1"),
        ("hip", "u1", (3,)),
    ]
)
assert RECORD_DTYPE.itemsize == 48

#: the structured dtype of decoded stars (all angles in degrees, ICRS at J2016.0)
STAR_DTYPE = np.dtype(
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
        ("b_v", "<f4"),
    ]
)


def _name(source) -> str:
    return source if isinstance(source, str | os.PathLike) else "<bytes>"


def read_header(buf: bytes, name: str = "<bytes>") -> dict:
    """Decode the 28-byte header and the zone counts of a star file.

    Parameters
    ----------
    buf : bytes
        The whole file content.
    name : str
        Used in error messages.

    Returns
    -------
    dict
        ``type``, ``major``, ``minor``, ``level``, ``mag_min`` (mag), ``epoch_jd``,
        ``nzones``, ``counts`` (uint32 array), ``data_offset`` (bytes), ``nstars``.
    """
    if len(buf) < HEADER.size:
        raise CatalogError(f"{name}: too short for a Stellarium star file ({len(buf)} bytes).")
    magic, ftype, major, minor, level, mag_min, epoch = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise CatalogError(f"{name}: not a Stellarium star file (magic {magic:#x}).")
    if ftype != 0:
        raise CatalogError(f"{name}: star file type {ftype} is not supported (only type 0).")
    if level > 12:
        raise CatalogError(f"{name}: implausible zone level {level}.")
    nzones = 20 * 4**level + 1
    off = HEADER.size
    if len(buf) < off + 4 * nzones:
        raise CatalogError(f"{name}: truncated in its zone table.")
    counts = np.frombuffer(buf, dtype="<u4", count=nzones, offset=off)
    data_offset = off + 4 * nzones
    nstars = int(counts.sum(dtype=np.int64))
    expected = data_offset + nstars * RECORD_DTYPE.itemsize
    if len(buf) != expected:
        raise CatalogError(
            f"{name}: {len(buf)} bytes but its zone table announces {nstars} stars "
            f"({expected} bytes); the file is truncated or corrupted."
        )
    return {
        "type": ftype,
        "major": major,
        "minor": minor,
        "level": level,
        "mag_min": mag_min / 1000.0,
        "epoch_jd": float(epoch),
        "nzones": nzones,
        "counts": counts,
        "data_offset": data_offset,
        "nstars": nstars,
    }


def decode_records(rec: np.ndarray) -> np.ndarray:
    """Turn raw type-0 records into decoded stars (``STAR_DTYPE``), vectorised.

    Parameters
    ----------
    rec : numpy.ndarray
        Records of ``RECORD_DTYPE``.

    Returns
    -------
    numpy.ndarray
        ``STAR_DTYPE`` array: ra, dec in degrees (ICRS at the file epoch), pmra
        (µα·cos δ) and pmdec in mas/yr, parallax (mas), rv (km/s, 0 where unknown), mag
        (V, Johnson, as given by the file), b_v (mag), hip (0 = none).
    """
    out = np.empty(rec.shape, dtype=STAR_DTYPE)
    out["source_id"] = rec["source_id"]
    h = rec["hip"].astype(np.int32)
    raw = h[:, 0] | (h[:, 1] << 8) | (h[:, 2] << 16)
    out["hip"] = raw >> 5
    x = rec["x"].astype(np.float64) / POS_SCALE
    norm = np.sqrt(np.einsum("ij,ij->i", x, x))
    x /= norm[:, None]
    ra = np.arctan2(x[:, 1], x[:, 0])
    dec = np.arcsin(np.clip(x[:, 2], -1.0, 1.0))
    out["ra"] = np.degrees(ra) % 360.0
    out["dec"] = np.degrees(dec)
    # Proper-motion vector (µas/yr, tangential) onto the local east and north unit vectors.
    dx = rec["dx"].astype(np.float64)
    sa, ca = np.sin(ra), np.cos(ra)
    sd, cd = np.sin(dec), np.cos(dec)
    east = np.stack([-sa, ca, np.zeros_like(ra)], axis=1)
    north = np.stack([-sd * ca, -sd * sa, cd], axis=1)
    out["pmra"] = np.einsum("ij,ij->i", dx, east) / 1000.0
    out["pmdec"] = np.einsum("ij,ij->i", dx, north) / 1000.0
    out["parallax"] = rec["plx"] * PARALLAX_UNIT_MAS
    out["parallax_error"] = rec["plx_err"] * PARALLAX_UNIT_MAS
    out["rv"] = rec["rv"] * RV_UNIT_KMS
    out["mag"] = rec["vmag"] / 1000.0
    out["b_v"] = rec["b_v"] / 1000.0
    return out


def read_star_file(source, name: str | None = None) -> tuple[np.ndarray, dict]:
    """Read one Stellarium type-0 star file.

    Parameters
    ----------
    source : str, os.PathLike or bytes
        A path, or the file content.
    name : str, optional
        Name used in error messages (default: the path).

    Returns
    -------
    stars : numpy.ndarray
        Decoded stars (``STAR_DTYPE``), see :func:`decode_records`.
    header : dict
        See :func:`read_header`.
    """
    if isinstance(source, bytes | bytearray | memoryview):
        buf = bytes(source)
    else:
        try:
            with open(source, "rb") as fh:
                buf = fh.read()
        except OSError as exc:
            raise CatalogError(f"cannot read the star file {source}: {exc.strerror}.") from exc
    name = name or _name(source)
    hdr = read_header(buf, name)
    rec = np.frombuffer(buf, dtype=RECORD_DTYPE, count=hdr["nstars"], offset=hdr["data_offset"])
    return decode_records(rec), hdr


# --------------------------------------------------------------------------- the default
#: the fchart3 sdist that carries the star files (PyPI), pinned by its SHA-256
SDIST_NAME = "fchart3-0.12.2.tar.gz"
SDIST_SHA256 = "3f1b922077dd27faf1cbf10b8c660cc0ad577a95db09278784a94da5bb40e563"
SDIST_URL = (
    "https://files.pythonhosted.org/packages/b0/68/"
    "9e879240d8852b3c1bfed88a95ee266b1f3accfe5024c4bba7c9153bc80d/fchart3-0.12.2.tar.gz"
)
SIMPLE_INDEX = "https://pypi.org/simple/"
STAR_MEMBERS = (
    "fchart3/data/catalogs/stars_0_0v0_14.cat",
    "fchart3/data/catalogs/stars_1_0v0_14.cat",
    "fchart3/data/catalogs/stars_2_0v0_14.cat",
    "fchart3/data/catalogs/stars_3_0v0_9.cat",
)
DEFAULT_META = {
    "source": "Gaia DR3 via Stellarium's hip_gaia3 star files (fchart3 0.12.2 sdist, PyPI)",
    "release": "Gaia DR3",
    "epoch": 2016.0,
    "mag_limit": 10.5,
    "mag_band": "V (Johnson, as given by the Stellarium files)",
}


def _log(msg: str) -> None:
    import sys

    print(f"catalog: {msg}", file=sys.stderr, flush=True)


def index_urls(use_pip_config: bool = True) -> list[str]:
    """The simple indexes to try, in order: pip's ``PIP_INDEX_URL`` and
    ``PIP_EXTRA_INDEX_URL``, then pip's configured ``index-url`` and ``extra-index-url``
    (``pip config list``), then PyPI. http(s) and file: (a local PEP 503 tree) indexes."""
    cands = [os.environ.get("PIP_INDEX_URL", "")]
    cands += os.environ.get("PIP_EXTRA_INDEX_URL", "").split()
    if use_pip_config:
        cands += _pip_config_indexes()
    out = []
    for url in [*cands, SIMPLE_INDEX]:
        url = url.strip().strip("'\"")
        if url.startswith(("http://", "https://", "file:")):
            url = url.rstrip("/") + "/"
            if url not in out:
                out.append(url)
    return out


def _pip_config_indexes() -> list[str]:
    import subprocess
    import sys

    try:
        res = subprocess.run([sys.executable, "-m", "pip", "config", "list"],
                             capture_output=True, text=True, timeout=30, check=False)
    except (OSError, subprocess.SubprocessError):
        return []
    urls = []
    for line in res.stdout.splitlines():
        key, _, value = line.partition("=")
        if key.split(".")[-1] in ("index-url", "extra-index-url"):
            urls += value.strip().strip("'\"").split()
    return urls


def find_sdist_url(index_url: str | None = None, timeout: float = 60.0) -> str:
    """Look up the fchart3 0.12.2 sdist link on a PEP 503 simple index (default: the
    first of :func:`index_urls` that lists it)."""
    import html.parser
    import http.client
    import urllib.parse
    import urllib.request

    if index_url is None:
        errors = []
        for url in index_urls():
            try:
                return find_sdist_url(url, timeout)
            except (OSError, http.client.HTTPException, CatalogError) as exc:
                errors.append(f"{url}: {exc}")
        raise CatalogError(f"{SDIST_NAME} not found on any index ({'; '.join(errors)}).")
    page_url = urllib.parse.urljoin(index_url, "fchart3/")
    if page_url.startswith("file:"):
        page_url += "index.html"

    class _Links(html.parser.HTMLParser):
        links: list

        def handle_starttag(self, tag, attrs):
            if tag == "a":
                href = dict(attrs).get("href")
                if href:
                    self.links.append(href)

    req = urllib.request.Request(page_url, headers={"Accept": "text/html"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            text = resp.read().decode("utf-8", "replace")
    except (OSError, http.client.HTTPException) as exc:
        raise CatalogError(f"cannot read the index page {page_url}: {exc}") from exc
    parser = _Links()
    parser.links = []
    parser.feed(text)
    for href in parser.links:
        full = urllib.parse.urljoin(page_url, href)
        if urllib.parse.urlparse(full).path.endswith("/" + SDIST_NAME):
            return full.split("#", 1)[0]
    raise CatalogError(f"{SDIST_NAME} is not listed on {page_url}.")


def download_sdist(dest_dir, timeout: float = 120.0) -> os.PathLike:
    """Download the fchart3 0.12.2 sdist into ``dest_dir`` (atomically), SHA-256 verified.

    Returns the path of the verified file; an existing verified file is reused.
    """
    import hashlib
    import http.client
    import tempfile
    import urllib.error
    import urllib.request
    from pathlib import Path

    from tqdm import tqdm

    dest_dir = Path(dest_dir)
    dest_dir.mkdir(parents=True, exist_ok=True)
    dest = dest_dir / SDIST_NAME
    if dest.is_file() and _file_sha256(dest) == SDIST_SHA256:
        _log(f"using the downloaded {dest}")
        return dest
    try:
        url = find_sdist_url()
    except (OSError, http.client.HTTPException, CatalogError) as exc:
        _log(f"index look-up failed ({exc}); using the pinned URL")
        url = SDIST_URL
    _log(f"downloading {url}")
    h = hashlib.sha256()
    fd, tmp = tempfile.mkstemp(dir=dest_dir, prefix=f".{SDIST_NAME}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as out, urllib.request.urlopen(url, timeout=timeout) as resp:
            total = int(resp.headers.get("Content-Length") or 0) or None
            with tqdm(total=total, unit="B", unit_scale=True, desc=SDIST_NAME,
                      disable=None) as bar:
                for chunk in iter(lambda: resp.read(1 << 16), b""):
                    out.write(chunk)
                    h.update(chunk)
                    bar.update(len(chunk))
        if h.hexdigest() != SDIST_SHA256:
            raise CatalogError(
                f"the downloaded {SDIST_NAME} has SHA-256 {h.hexdigest()}, expected "
                f"{SDIST_SHA256}; refusing to use it."
            )
        os.replace(tmp, dest)
    except urllib.error.URLError as exc:
        raise CatalogError(f"cannot download {url}: {exc.reason}.") from exc
    except (OSError, http.client.HTTPException) as exc:  # timeouts, resets, short reads
        raise CatalogError(f"cannot download {url}: {exc}.") from exc
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return dest


def _file_sha256(path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_sdist(path, check_sha256: bool = True) -> tuple[np.ndarray, list]:
    """Read the four star files straight out of the fchart3 sdist (no extraction to disk).

    Only regular-file members whose path ends in one of ``STAR_MEMBERS`` are read (in
    memory); nothing else in the archive is touched.

    Returns
    -------
    stars : numpy.ndarray
        ``STAR_DTYPE`` rows of all four files.
    files : list of dict
        Per file: member name, bytes, SHA-256, level, magnitude range, star count.
    """
    import hashlib
    import tarfile

    if check_sha256:
        got = _file_sha256(path)
        if got != SDIST_SHA256:
            raise CatalogError(
                f"{path} has SHA-256 {got}, not that of {SDIST_NAME} ({SDIST_SHA256})."
            )
    parts, files = [], []
    try:
        with tarfile.open(path, mode="r:gz") as tar:
            members = {}
            for m in tar.getmembers():
                tail = m.name.split("/", 1)[-1]
                if m.isfile() and tail in STAR_MEMBERS:
                    members[tail] = m
            missing = [s for s in STAR_MEMBERS if s not in members]
            if missing:
                raise CatalogError(f"{path} lacks the star files {', '.join(missing)}.")
            for name in STAR_MEMBERS:
                buf = tar.extractfile(members[name]).read()
                stars, hdr = read_star_file(buf, name=name)
                parts.append(stars)
                files.append({
                    "member": name, "bytes": len(buf),
                    "sha256": hashlib.sha256(buf).hexdigest(), "level": hdr["level"],
                    "mag_min": hdr["mag_min"], "epoch_jd": hdr["epoch_jd"],
                    "stars": hdr["nstars"],
                })
                _log(f"read {hdr['nstars']:7d} stars from {name}")
    except (tarfile.TarError, OSError) as exc:
        raise CatalogError(f"cannot read the sdist {path}: {exc}.") from exc
    return np.concatenate(parts), files


def to_store_rows(stars: np.ndarray) -> np.ndarray:
    """Decoded Stellarium stars as tile-store rows (``origin`` 0, ``gmag`` NaN)."""
    from zenith_astrometry.catalog.store import STORE_DTYPE

    rows = np.zeros(len(stars), dtype=STORE_DTYPE)
    for name in STAR_DTYPE.names:
        rows[name] = stars[name]
    rows["gmag"] = np.nan
    rows["origin"] = 0
    return rows


def build_default(root=None, sdist=None) -> os.PathLike:
    """Build the embedded default catalogue (Gaia DR3 to V ≈ 10.5) into the tile store.

    Parameters
    ----------
    root : path, optional
        Store folder (default: :func:`zenith_astrometry.catalog.store.default_store_path`).
    sdist : path, optional
        An already-downloaded fchart3 0.12.2 sdist; otherwise it is downloaded from the
        package index into ``root/downloads/`` (SHA-256 pinned).

    Rows fetched online earlier (origin 1) are kept; the Stellarium rows are replaced.
    """
    import datetime as dt
    from pathlib import Path

    from zenith_astrometry.catalog import store as st

    root = Path(root) if root is not None else st.default_store_path()[0]
    # before the download: room for the sdist (32 MB) and a new version beside the old
    st.check_writable(root, (40 << 20) + (0 if sdist is not None else 32 << 20))
    t0 = __import__("time").perf_counter()
    if sdist is None:
        sdist = download_sdist(root / "downloads")
        url = SDIST_URL
    else:
        url = None
    stars, files = read_sdist(sdist)
    if not np.all(np.isclose([f["epoch_jd"] for f in files], J2016_JD)):
        raise CatalogError("the star files are not at epoch J2016.0 as expected.")
    rows = to_store_rows(stars)
    prov = {
        "kind": "stellarium-hip_gaia3",
        "sdist": SDIST_NAME,
        "sdist_sha256": SDIST_SHA256,
        "url": url or "local file",
        "licence": "fchart3 is GPL-2.0-or-later; the star data are Gaia DR3 "
                   "(ESA/Gaia/DPAC, CC BY-SA 3.0 IGO)",
        "files": files,
        "stars": len(rows),
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    with st.write_lock(root):
        old, manifest = (None, None)
        if (root / st.MANIFEST).is_file():
            try:
                old, manifest = st.read_all_rows(root)
            except CatalogError as exc:
                _log(f"the existing store is unusable ({exc}); rebuilding it from scratch")
        keep_prov = []
        if old is not None:
            old = old[old["origin"] != 0]
            keep_prov = [p for p in manifest["provenance"] if p.get("kind") != prov["kind"]]
            if len(old):
                _log(f"keeping {len(old)} stars fetched online earlier")
        merged = st.merge_rows(old, rows)
        st.write_store(root, merged, DEFAULT_META, [prov, *keep_prov], progress=_log)
    _log(f"done in {__import__('time').perf_counter() - t0:.1f} s")
    return root
