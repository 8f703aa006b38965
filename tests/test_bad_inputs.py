"""The corpus of bad inputs (docs/reliability.md): every case runs the command line
in-process and must give exactly one error line on stderr (no traceback), exit status 2,
its input files unchanged (checksums) and no file written or deleted anywhere in its folder.

Each case is ``(id, builder, expected)``: the builder writes the inputs into a fresh folder
and returns the command line; ``expected`` is a piece of the error line (case-insensitive).
The frames are tiny (32 × 32) and every case fails before any heavy work, so the corpus runs
in seconds. docs/reliability.md lists the same ids (checked below).
"""

import gzip
import hashlib
import json
import os
import re
import subprocess

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table

from zenith_astrometry import atomic
from zenith_astrometry.catalog import store as st
from zenith_astrometry.cli import main

HERE = os.path.dirname(os.path.abspath(__file__))

GOOD_HEADER = {
    "DATE-OBS": "2025-07-15T20:00:00.000", "EXPTIME": 1.0, "TIMESYS": "UTC",
    "OBSGEO-B": 52.38, "OBSGEO-L": 9.71, "OBSGEO-H": 50.0, "FOCALLEN": 1000.0,
    "XPIXSZ": 9.0, "YPIXSZ": 9.0, "ROTANGLE": 0.0, "TILTX": 1.5, "TILTY": -0.5,
    "PRESSURE": 1010.0, "AMBTEMP": 12.0, "RELHUM": 60.0,
}


def frame(folder, name="f.fits", data=None, **changes):
    """A tiny FITS frame with a complete, plausible header; ``KEY=None`` removes KEY."""
    rng = np.random.default_rng(1)
    data = (100 + rng.normal(0, 3, (32, 32))).astype(np.int16) if data is None else data
    hdr = fits.Header()
    for k, v in {**GOOD_HEADER, **changes}.items():
        if v is not None:
            hdr[k] = v
    p = folder / name
    fits.PrimaryHDU(data, header=hdr).writeto(p)
    return p


def identify(**changes):
    def build(d):
        return ["identify", str(frame(d, **changes))]
    return build


def raw_file(name, content):
    def build(d):
        p = d / name
        if isinstance(content, str):
            p.write_text(content)
        else:
            p.write_bytes(content)
        return ["identify", str(p)]
    return build


def _png_bytes():
    from io import BytesIO

    from PIL import Image

    buf = BytesIO()
    Image.fromarray(np.zeros((16, 16), np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _fits_bytes(**changes):
    from io import BytesIO

    buf = BytesIO()
    hdr = fits.Header()
    for k, v in {**GOOD_HEADER, **changes}.items():
        hdr[k] = v
    fits.PrimaryHDU(np.zeros((32, 32), np.int16), header=hdr).writeto(buf)
    return buf.getvalue()


def truncated(d):
    p = d / "t.fits"
    p.write_bytes(_fits_bytes()[:2880 + 1000])
    return ["identify", str(p)]


def truncated_gz(d):
    p = d / "t.fits.gz"
    frame(d, "n.fits")
    whole = gzip.compress((d / "n.fits").read_bytes())
    (d / "n.fits").unlink()
    p.write_bytes(whole[: len(whole) // 2])
    return ["identify", str(p)]


def huge_naxis(d):
    hdr = fits.Header()
    hdr["SIMPLE"], hdr["BITPIX"], hdr["NAXIS"] = True, 16, 2
    hdr["NAXIS1"] = hdr["NAXIS2"] = 100_000
    p = d / "huge.fits"
    p.write_bytes(hdr.tostring().encode() + b"\0" * 2880)
    return ["identify", str(p)]


def table_only(d, ldac=True):
    p = d / ("cat.ldac" if ldac else "cat.fits")
    t = Table({"X_IMAGE": [1.0, 2.0], "Y_IMAGE": [3.0, 4.0]})
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU(
        t, name="LDAC_OBJECTS" if ldac else None)]).writeto(p, output_verify="silentfix")
    return ["identify", str(p)]


def _header_only(d, name):
    """A header-only FITS file (as astrometry.net's .wcs)."""
    hdr = fits.Header()
    for k, v in (("CTYPE1", "RA---TAN"), ("CTYPE2", "DEC--TAN"), ("CRVAL1", 10.0),
                 ("CRVAL2", 20.0), ("CRPIX1", 16.0), ("CRPIX2", 16.0), ("CD1_1", 1e-4),
                 ("CD2_2", 1e-4), ("CD1_2", 0.0), ("CD2_1", 0.0)):
        hdr[k] = v
    fits.PrimaryHDU(header=hdr).writeto(d / name)
    return d / name


def one_d(d):
    p = d / "spec.fits"
    fits.PrimaryHDU(np.zeros(100, np.float32)).writeto(p)
    return ["identify", str(p)]


def cube(d):
    p = d / "cube.fits"
    fits.PrimaryHDU(np.zeros((5, 16, 16), np.float32)).writeto(p)
    return ["identify", str(p)]


def all_nan(d):
    return ["identify", str(frame(d, data=np.full((32, 32), np.nan, np.float32)))]


def folder_as_frame(d):
    (d / "frames.fits").mkdir()
    return ["identify", str(d / "frames.fits")]


def missing_frame(d):
    return ["identify", str(d / "nope.fits")]


def with_config(text, **changes):
    def build(d):
        cfg = d / "instrument.toml"
        cfg.write_text(text)
        return ["identify", str(frame(d, **changes)), "--config", str(cfg)]
    return build


def missing_config(d):
    return ["identify", str(frame(d)), "--config", str(d / "none.toml")]


# ------------------------------------------------------------------------ star tables
GOOD_STARS = "x,y,lon,lat\n10.5,20.25,9.7,52.4\n30.0,40.0,9.72,52.41\n50.0,60.0,9.69,52.39\n"


def fit_stars(name, content, *extra):
    def build(d):
        p = d / name
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)
        return ["fit-stars", str(p), "--width", "64", "--height", "64", *extra]
    return build


def ecsv(cols, units=None, rows=3):
    def build(d):
        rng = np.random.default_rng(2)
        t = Table()
        for c, kind in cols.items():
            if kind == "text":
                t[c] = ["a"] * rows
            elif kind == "bool":
                t[c] = [True] * rows
            else:
                t[c] = rng.uniform(0, 60, rows) if c in "xy" else 52.0 + rng.uniform(0, .1, rows)
        for c, u in (units or {}).items():
            t[c].unit = u
        p = d / "stars.ecsv"
        t.write(p, format="ascii.ecsv")
        return ["fit-stars", str(p), "--width", "64", "--height", "64"]
    return build


def axy_as_stars(d):
    p = d / "field.axy"
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU(Table(
        {"X": [1.0, 5.0, 9.0], "Y": [2.0, 6.0, 7.0], "FLUX": [10.0, 9.0, 8.0]}))]).writeto(p)
    return ["fit-stars", str(p), "--width", "64", "--height", "64"]


SEX_ASCII = ("#   1 NUMBER                 Running object number\n"
             "#   2 X_IMAGE                Object position along x                    [pixel]\n"
             "#   3 Y_IMAGE                Object position along y                    [pixel]\n"
             "#   4 FLUX_AUTO              Flux within a Kron-like elliptical aperture [count]\n"
             "         1    10.000    12.000    1000.0\n"
             "         2    20.000    22.000     900.0\n")


def _corr(d):
    """An astrometry.net .corr file: field_x/field_y, index_ra/index_dec, no lon/lat."""
    p = d / "field.corr"
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU(Table(
        {"field_x": [1.0, 5.0], "field_y": [2.0, 6.0], "index_ra": [10.0, 10.1],
         "index_dec": [20.0, 20.1]}))]).writeto(p)
    return p


def sources(name, content):
    def build(d):
        p = d / name
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)
        return ["identify", str(frame(d)), "--sources", str(p)]
    return build


def axy_wrong_columns(d):
    p = d / "field.axy"
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU(Table(
        {"RA": [1.0, 5.0], "DEC": [2.0, 6.0]}))]).writeto(p)
    return ["identify", str(frame(d)), "--sources", str(p)]


# ------------------------------------------------------------------------ manifests
def campaign_manifest(name, content):
    def build(d):
        frame(d, "a.fits")
        p = d / name
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content if isinstance(content, str) else json.dumps(content))
        return ["campaign", str(d), "--manifest", str(p), "--out", str(d / "out"),
                "--workers", "0", "--no-progress"]
    return build


def manifest_folder(d):
    (d / "m.json").mkdir()
    return ["campaign", str(d), "--manifest", str(d / "m.json"), "--out", str(d / "out"),
            "--workers", "0"]


def manifest_missing(d):
    return ["campaign", str(d), "--manifest", str(d / "m.json"), "--out", str(d / "out"),
            "--workers", "0"]


def campaign_all_bad(d):
    (d / "a.fits").write_bytes(b"")
    (d / "b.fits").write_bytes(_png_bytes())
    (d / "c.fits").mkdir()
    (d / "d.fits").write_bytes(_fits_bytes()[:1000])
    return ["campaign", str(d), "--out", str(d / "out"), "--workers", "0", "--no-progress"]


def campaign_no_frames(d):
    (d / "readme.txt").write_text("no frames here")
    return ["campaign", str(d), "--out", str(d / "out"), "--workers", "0"]


def campaign_workers(d):
    frame(d)
    return ["campaign", str(d), "--out", str(d / "out"), "--workers", "-1"]


# ------------------------------------------------------------------------ output folders
def out_is_file(d):
    frame(d)
    (d / "out").write_text("a file")
    return ["campaign", str(d / "f.fits"), "--out", str(d / "out"), "--workers", "0"]


def out_under_file(d):
    frame(d)
    (d / "out").write_text("a file")
    return ["campaign", str(d / "f.fits"), "--out", str(d / "out" / "sub"), "--workers", "0"]


def out_foreign(d):
    frame(d)
    (d / "out").mkdir()
    (d / "out" / "notes.txt").write_text("mine")
    return ["campaign", str(d / "f.fits"), "--out", str(d / "out"), "--workers", "0"]


def out_is_input_folder(d):
    frame(d)
    return ["campaign", str(d), "--out", str(d), "--workers", "0"]


def out_previous_run(d):
    frame(d)
    with atomic.output_folder(d / "out", owner="campaign") as tx:
        (tx.path / "cycles.ecsv").write_text("# earlier\n")
    return ["campaign", str(d / "f.fits"), "--out", str(d / "out"), "--workers", "0"]


def out_locked(d):
    """Another process holds the folder's lock (a concurrent writer)."""
    frame(d)
    import fcntl
    lp = d / ".out.zenith-lock"
    fd = os.open(lp, os.O_RDWR | os.O_CREAT)
    # a second open file description, as another process would have: flock conflicts
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.pwrite(fd, b"campaign, pid 1", 0)
    _HELD.append(fd)
    return ["simulate-lock", str(d / "out")]


_HELD: list = []


def out_read_only(d):
    frame(d)
    ro = d / "ro"
    ro.mkdir()
    if os.geteuid() == 0:
        if subprocess.run(["chattr", "+i", str(ro)], capture_output=True).returncode:
            pytest.skip("cannot make a read-only folder here (chattr +i refused)")
        _UNDO.append(lambda: subprocess.run(["chattr", "-i", str(ro)], check=True))
    else:
        os.chmod(ro, 0o555)
        _UNDO.append(lambda: os.chmod(ro, 0o755))
    return ["campaign", str(d / "f.fits"), "--out", str(ro / "out"), "--workers", "0"]


_UNDO: list = []


# ------------------------------------------------------------------------ stores
def _store(d):
    root = d / "store"
    rows = np.zeros(50, dtype=st.STORE_DTYPE)
    rng = np.random.default_rng(4)
    rows["source_id"] = np.arange(1, 51) + 2**60
    rows["ra"], rows["dec"] = rng.uniform(0, 360, 50), rng.uniform(-80, 80, 50)
    rows["mag"], rows["gmag"], rows["b_v"] = 8.0, np.nan, np.nan
    with st.write_lock(root):
        st.write_store(root, rows, {"source": "t", "release": "Gaia DR3", "epoch": 2016.0,
                                    "mag_limit": 12.0, "mag_band": "V"}, [{"kind": "test"}])
    return root


def store_case(mutate, action="info"):
    def build(d):
        root = _store(d)
        mutate(root)
        if action == "info":
            return ["catalog", "info", "--store", str(root)]
        return ["catalog", "info", "--verify", "--store", str(root)]
    return build


def _manifest_edit(fn):
    def mutate(root):
        m = json.loads((root / st.MANIFEST).read_text())
        fn(m)
        (root / st.MANIFEST).write_text(json.dumps(m))
    return mutate


def _data_file(root, kind):
    return next(root.glob(f"{kind}-*.npy"))


def _truncate_stars(root):
    p = _data_file(root, "stars")
    p.write_bytes(p.read_bytes()[:-100])


def _corrupt_tiles(root):
    p = _data_file(root, "tiles")
    b = bytearray(p.read_bytes())
    b[-1] ^= 0xFF
    p.write_bytes(bytes(b))


def _corrupt_star_rows(root):
    p = _data_file(root, "stars")
    b = bytearray(p.read_bytes())
    b[-5] ^= 0xFF
    p.write_bytes(bytes(b))


def _nonempty_store(d):
    (d / "store").mkdir()
    return ["catalog", "info", "--store", str(d / "store")]


# ------------------------------------------------------------------------ new kinds (other
# tools' files, odd headers and paths): docs/reliability.md, "Bad inputs not seen before"
def _ldac(d, **cols):
    """A FITS_LDAC catalogue (SExtractor) with the given columns, optionally with units
    (``X_IMAGE=(values, "deg")``)."""
    t = Table()
    for k, v in cols.items():
        values, unit = v if isinstance(v, tuple) else (v, None)
        t[k] = values
        if unit:
            t[k].unit = unit
    p = d / "c.ldac"
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU(t, name="LDAC_OBJECTS")]).writeto(p)
    return ["identify", str(frame(d)), "--sources", str(p)]


def ldac(**cols):
    return lambda d: _ldac(d, **cols)


def axy(**cols):
    def build(d):
        p = d / "field.axy"
        fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU(Table(cols))]).writeto(p)
        return ["identify", str(frame(d)), "--sources", str(p)]
    return build


def _fz(d, cut, img=None):
    p = d / "f.fits.fz"
    img = (100 + np.random.default_rng(0).normal(0, 3, (64, 64))).astype(np.float32) \
        if img is None else img
    hdr = fits.Header()
    for k, v in GOOD_HEADER.items():
        hdr[k] = v
    fits.HDUList([fits.PrimaryHDU(), fits.CompImageHDU(img, header=hdr)]).writeto(p)
    b = p.read_bytes()
    p.write_bytes(cut(b))
    return ["identify", str(p)]


def _zeroed_tail(b):
    return b[:-2000] + b"\0" * 2000


def zero_size(d):
    hdr = fits.Header()
    hdr["SIMPLE"], hdr["BITPIX"], hdr["NAXIS"], hdr["NAXIS1"], hdr["NAXIS2"] = True, 16, 2, 0, 32
    p = d / "z.fits"
    p.write_bytes(hdr.tostring().encode())
    return ["identify", str(p)]


def symlink(kind):
    def build(d):
        if kind == "folder":
            (d / "real").mkdir()
            os.symlink(d / "real", d / "f.fits")
        elif kind == "dangling":
            os.symlink(d / "gone.fits", d / "f.fits")
        else:  # a loop
            os.symlink(d / "g.fits", d / "f.fits")
            os.symlink(d / "f.fits", d / "g.fits")
        return ["identify", str(d / "f.fits")]
    return build


def unicode_path(d):
    q = d / "Ünïcödé dir ☃"
    q.mkdir()
    return ["identify", str(frame(q, "frame one.fits", EXPTIME=-1.0))]


def long_out(d):
    return ["reduce", str(frame(d)), "--out", str(d / ("o" * 300))]


def raw_card(old, new):
    """A frame whose header card ``old`` is replaced byte for byte (values astropy would
    not write, e.g. NaN)."""
    def build(d):
        p = frame(d)
        b = p.read_bytes()
        assert old.encode() in b
        p.write_bytes(b.replace(old.encode(), new.encode().ljust(len(old))))
        return ["identify", str(p)]
    return build


def duplicated(key, value):
    def build(d):
        p = frame(d)
        with fits.open(p) as hdul:
            data, hdr = hdul[0].data.copy(), hdul[0].header.copy()
        hdr.append((key, value), bottom=True)
        fits.PrimaryHDU(data, header=hdr).writeto(p, overwrite=True)
        return ["identify", str(p)]
    return build


def with_reduce_config(text):
    def build(d):
        cfg = d / "instrument.toml"
        cfg.write_text(text)
        return ["reduce", str(frame(d)), "--out", str(d / "out"), "--config", str(cfg)]
    return build


def reduce_with(option, name, content):
    def build(d):
        p = d / name
        p.write_text(content)
        return ["reduce", str(frame(d)), "--out", str(d / "out"), option, str(p)]
    return build


def output_is_input(option):
    def build(d):
        p = frame(d)
        return ["identify", str(p), option, str(p)]
    return build


def calibrate_out_is_input(d):
    p = d / "s.csv"
    p.write_text(GOOD_STARS)
    return ["calibrate-tilt", str(p), "--out", str(p)]


def out_read_only_for(command):
    def build(d):
        argv = out_read_only(d)
        return [command, argv[1], "--out", argv[3]]
    return build


def annotate_out_holds_input(d):
    (d / "out").mkdir()
    return ["annotate", str(frame(d / "out")), "--out", str(d / "out")]


def watch_read_only(d):
    argv = out_read_only(d)
    return ["watch", str(d), "--out", argv[3], "--idle-timeout", "0"]


def wcs_out_read_only(d):
    argv = out_read_only(d)
    return ["identify", argv[1], "--wcs-out", os.path.join(os.path.dirname(argv[3]), "w.fits")]


def watch_case(kind):
    def build(d):
        p = frame(d)
        if kind == "file":
            return ["watch", str(p), "--out", str(d / "out"), "--idle-timeout", "0"]
        return ["watch", str(d), "--out", str(d), "--idle-timeout", "0"]
    return build


def store_is_list(d):
    (d / "store").mkdir()
    (d / "store" / st.MANIFEST).write_text("[1, 2]")
    return ["catalog", "cone", "10", "20", "1", "--store", str(d / "store")]


SEX_TEXT_X = SEX_ASCII.replace("    10.000    12.000", "       abc    12.000")
SEX_NAN_X = SEX_ASCII.replace("    10.000    12.000", "       nan    12.000")
SEX_FLAGS = SEX_ASCII.replace("#   4 FLUX_AUTO  ", "#   4 FLAGS      ").replace(
    "1000.0", "   1.5")


CASES = [
    # --- frame headers (range, type) ---------------------------------------------------
    ("exptime-negative", identify(EXPTIME=-1.0), "EXPTIME"),
    ("exptime-text", identify(EXPTIME="long"), "not a number"),
    ("exptime-boolean", identify(EXPTIME=True), "boolean"),
    ("exptime-huge", identify(EXPTIME=1e6), "physical range"),
    ("obsgeo-l-500", identify(**{"OBSGEO-L": 500.0}), "OBSGEO-L"),
    ("obsgeo-l-minus-180", identify(**{"OBSGEO-L": -180.0}), "OBSGEO-L"),
    ("obsgeo-b-95", identify(**{"OBSGEO-B": 95.0}), "OBSGEO-B"),
    ("obsgeo-b-text", identify(**{"OBSGEO-B": "north"}), "not an angle"),
    ("obsgeo-b-boolean", identify(**{"OBSGEO-B": True}), "boolean"),
    ("sitelat-sexagesimal-91", identify(**{"OBSGEO-B": None, "OBSGEO-L": None,
                                           "SITELAT": "91:00:00", "SITELONG": "9:42:00"}),
     "SITELAT"),
    ("obsgeo-h-1000km", identify(**{"OBSGEO-H": 1e6}), "OBSGEO-H"),
    ("obsgeo-xyz-in-km", identify(**{"OBSGEO-B": None, "OBSGEO-L": None, "OBSGEO-H": None,
                                     "OBSGEO-X": 3900.0, "OBSGEO-Y": 660.0,
                                     "OBSGEO-Z": 5000.0}), "geocentre"),
    ("pressure-negative", identify(PRESSURE=-5.0), "PRESSURE"),
    ("pressure-5000", identify(PRESSURE=5000.0), "PRESSURE"),
    ("ambtemp-below-absolute-zero", identify(AMBTEMP=-300.0), "AMBTEMP"),
    ("ambtemp-minus-150", identify(AMBTEMP=-150.0), "AMBTEMP"),
    ("relhum-150", identify(RELHUM=150.0), "RELHUM"),
    ("tiltx-boolean", identify(TILTX=True), "boolean"),
    ("tiltx-text", identify(TILTX="level"), "not a number"),
    ("tiltx-2deg", identify(TILTX=7200.0), "TILTX"),
    ("focallen-zero", identify(FOCALLEN=0.0), "FOCALLEN"),
    ("focallen-negative", identify(FOCALLEN=-600.0), "FOCALLEN"),
    ("xpixsz-zero", identify(XPIXSZ=0.0), "XPIXSZ"),
    ("ypixsz-negative", identify(YPIXSZ=-9.0), "YPIXSZ"),
    ("rotangle-huge", identify(ROTANGLE=1e6), "ROTANGLE"),
    ("gain-negative", identify(GAIN=-2.0), "GAIN"),
    ("date-obs-garbage", identify(**{"DATE-OBS": "yesterday"}), "not a valid time"),
    ("date-obs-1850", identify(**{"DATE-OBS": "1850-01-01T00:00:00"}), "outside"),
    ("date-obs-2500", identify(**{"DATE-OBS": "2500-01-01T00:00:00"}), "outside"),
    ("timesys-local", identify(TIMESYS="LOCAL"), "TIMESYS"),
    # --- frame files -------------------------------------------------------------------
    ("naxis-too-large", huge_naxis, "pixels, more than"),
    ("truncated-data", truncated, "truncated"),
    ("truncated-gzip", truncated_gz, "t.fits.gz"),
    ("empty-file", raw_file("e.fits", b""), "empty"),
    ("png-named-fits", raw_file("p.fits", _png_bytes()), "not a readable fits"),
    ("text-named-fits", raw_file("t.fits", "hello\n"), "not a readable fits"),
    ("random-bytes-png", raw_file("r.png", os.urandom(64)), "not a readable image"),
    ("truncated-png", raw_file("t.png", _png_bytes()[:40]), "not a readable image"),
    ("folder-as-frame", folder_as_frame, "is a folder"),
    ("missing-frame", missing_frame, "does not exist"),
    ("table-only-fits", lambda d: table_only(d, ldac=False), "no image"),
    ("one-dimensional-image", one_d, "no image"),
    ("cube-of-5", cube, "cube"),
    ("all-nan-image", all_nan, "no pixel"),
    ("ds9-region-as-frame", raw_file("f.reg", "# Region file format: DS9\ncircle(10,10,3)\n"),
     "not a readable image"),
    ("anet-wcs-as-frame", lambda d: ["identify", str(_header_only(d, "field.wcs"))],
     "no image"),
    ("sextractor-ldac-as-frame", table_only, "no image"),
    # --- instrument files --------------------------------------------------------------
    ("instrument-not-toml", with_config("this is = = not toml"), "not valid TOML"),
    ("instrument-unknown-table", with_config("[optics]\nf = 1\n"), "unknown table"),
    ("instrument-sign-2", with_config("[tiltmeter]\nsign_x = 2\n"), "sign_x"),
    ("instrument-scale-negative", with_config("[tiltmeter]\nscale_x = -1.0\n"), "scale_x"),
    ("instrument-default-text", with_config('[defaults]\nfocal_mm = "long"\n', FOCALLEN=None),
     "not a number"),
    ("instrument-default-zero-focal", with_config("[defaults]\nfocal_mm = 0\n", FOCALLEN=None),
     "physical range"),
    ("instrument-missing", missing_config, "does not exist"),
    ("instrument-keyword-number", with_config("[keywords]\nexptime = 5\n"), "exptime"),
    ("instrument-keyword-list", with_config('[keywords]\nexptime = ["A"]\n'), "exptime"),
    ("instrument-hdu-float", with_config("[image]\nhdu = 1.5\n"), "hdu"),
    ("instrument-channel-red", with_config('[image]\nchannel = "red"\n'), "channel"),
    ("instrument-lon-sign-west", with_config('[defaults]\nsite_lon_sign = "west"\n'),
     "site_lon_sign"),
    ("instrument-time-offset-text", with_config('[defaults]\ntime_offset_s = "x"\n'),
     "time_offset_s"),
    ("instrument-table-is-value", with_config("keywords = 5\n"), "must be a table"),
    # --- star tables (fit-stars) -------------------------------------------------------
    ("stars-text-value", fit_stars("s.csv", GOOD_STARS.replace("30.0,40.0", "30.0,abc")),
     "row 2"),
    ("stars-missing-lat", fit_stars("s.csv", "x,y,lon\n1,2,3\n4,5,6\n"), "lat"),
    ("stars-empty-cell", fit_stars("s.csv", GOOD_STARS.replace("9.72", "")), "empty"),
    ("stars-nan", fit_stars("s.csv", GOOD_STARS.replace("9.72", "nan")), "finite"),
    ("stars-duplicated-rows", fit_stars("s.csv", GOOD_STARS + "30.0,40.0,9.72,52.41\n"),
     "counted twice"),
    ("stars-header-only", fit_stars("s.csv", "x,y,lon,lat\n"), "no rows"),
    ("stars-lon-in-metres", ecsv({"x": "n", "y": "n", "lon": "n", "lat": "n"},
                                 {"lon": "m"}), "not an angle"),
    ("stars-x-in-degrees", ecsv({"x": "n", "y": "n", "lon": "n", "lat": "n"},
                                {"x": "deg"}), "pixel"),
    ("stars-text-column", ecsv({"x": "n", "y": "text", "lon": "n", "lat": "n"}), "not a number"),
    ("stars-boolean-column", ecsv({"x": "n", "y": "bool", "lon": "n", "lat": "n"}),
     "boolean"),
    ("stars-sextractor-ascii", fit_stars("s.cat", SEX_ASCII), "cannot read"),
    ("stars-sextractor-as-csv", fit_stars("s.csv", SEX_ASCII), "lacks"),
    ("stars-astrometry-net-axy", axy_as_stars, "lacks the column"),
    ("stars-json", fit_stars("s.json", '{"x": [1, 2]}'), "cannot read"),
    ("stars-binary-ecsv", fit_stars("s.ecsv", os.urandom(200)), "cannot read"),
    ("stars-missing-file", lambda d: ["fit-stars", str(d / "none.csv")], "no such"),
    ("stars-scamp-head", fit_stars("f.head", "CTYPE1  = 'RA---TPV'\nEND\n"), "cannot read"),
    ("stars-anet-corr", lambda d: ["fit-stars", str(_corr(d))], "lacks the column"),
    ("stars-fits-image", lambda d: ["fit-stars", str(frame(d))], "cannot read"),
    # --- other tools' source lists (identify --sources) ----------------------------------
    ("sources-sextractor-no-xy", sources("s.cat", SEX_ASCII.replace("X_IMAGE", "A_WORLD")
                                         .replace("Y_IMAGE", "B_WORLD")), "X_IMAGE"),
    ("sources-axy-wrong-columns", axy_wrong_columns, "x"),
    ("sources-missing", lambda d: ["identify", str(frame(d)), "--sources", str(d / "n.axy")],
     "does not exist"),
    # --- campaign manifests ------------------------------------------------------------
    ("manifest-cycle-is-string", campaign_manifest("m.json", {"cycles": {"c": "a.fits"}}),
     "list of file names"),
    ("manifest-no-cycles", campaign_manifest("m.json", {"files": ["a.fits"]}), "cycles"),
    ("manifest-a-list", campaign_manifest("m.json", [["a.fits"]]), "cycles"),
    ("manifest-invalid-json", campaign_manifest("m.json", "{cycles: "), "not valid JSON"),
    ("manifest-binary-json", campaign_manifest("m.json", b"\xff\xfe\x00garbage"), "JSON"),
    ("manifest-csv-no-file-column", campaign_manifest("m.csv", "name,cycle\na.fits,1\n"),
     "no column 'file'"),
    ("manifest-csv-sextractor", campaign_manifest("m.csv", SEX_ASCII), "m.csv"),
    ("manifest-csv-empty-cell", campaign_manifest("m.csv", "file,cycle\na.fits,\n"), "empty"),
    ("manifest-absolute-path", campaign_manifest("m.json", {"cycles": {"c": ["/etc/hostname"]}}),
     "absolute"),
    ("manifest-dotdot-path", campaign_manifest("m.json", {"cycles": {"c": ["../a.fits"]}}),
     "outside"),
    ("manifest-file-not-string", campaign_manifest("m.json", {"cycles": {"c": [1, 2]}}),
     "not a file name"),
    ("manifest-cycle-null", campaign_manifest("m.json", {"cycles": {"c": None}}),
     "list of file names"),
    ("manifest-empty-cycle", campaign_manifest("m.json", {"cycles": {"c": []}}),
     "names no file"),
    ("manifest-station-list", campaign_manifest("m.json", {"cycles": {"c": ["a.fits"]},
                                                           "station": [1]}), "station"),
    ("manifest-is-folder", manifest_folder, "not a file"),
    ("manifest-missing", manifest_missing, "does not exist"),
    # --- campaigns ---------------------------------------------------------------------
    ("campaign-every-frame-bad", campaign_all_bad, "no cycle found"),
    ("campaign-no-frames", campaign_no_frames, "no FITS frames"),
    ("campaign-negative-workers", campaign_workers, "--workers"),
    # --- output folders ----------------------------------------------------------------
    ("out-is-a-file", out_is_file, "not a folder"),
    ("out-under-a-file", out_under_file, "cannot be created"),
    ("out-holds-foreign-files", out_foreign, "not written by zenith-astrometry"),
    ("out-is-the-input-folder", out_is_input_folder, "not written by zenith-astrometry"),
    ("out-holds-previous-run", out_previous_run, "--overwrite"),
    ("out-read-only", out_read_only, "cannot write"),
    ("out-locked-by-another-run", out_locked, "another run (campaign, pid 1)"),
    # --- catalogue stores --------------------------------------------------------------
    ("store-missing", lambda d: ["catalog", "info", "--store", str(d / "none")], "no catalogue"),
    ("store-empty-folder", _nonempty_store, "no catalogue"),
    ("store-manifest-not-json", store_case(lambda r: (r / st.MANIFEST).write_text("{")),
     "unreadable"),
    ("store-manifest-without-files", store_case(_manifest_edit(lambda m: m.pop("files"))),
     "files"),
    ("store-index-dotdot", store_case(_manifest_edit(
        lambda m: m["files"]["stars"].update(name="../../x.npy"))), "outside the store"),
    ("store-index-absolute", store_case(_manifest_edit(
        lambda m: m["files"]["tiles"].update(name="/etc/hostname"))), "outside the store"),
    ("store-wrong-version", store_case(_manifest_edit(
        lambda m: m.update(format_version=99))), "version"),
    ("store-files-a-list", store_case(_manifest_edit(lambda m: m.update(files=[]))), "files"),
    ("store-bytes-text", store_case(_manifest_edit(
        lambda m: m["files"]["stars"].update(bytes="many"))), "files"),
    ("store-truncated-stars", store_case(_truncate_stars), "truncated"),
    ("store-corrupted-tiles", store_case(_corrupt_tiles), "SHA-256"),
    ("store-corrupted-rows", store_case(_corrupt_star_rows, action="verify"), "SHA-256"),
    ("store-data-missing", store_case(lambda r: _data_file(r, "stars").unlink()),
     "do not exist"),
    # === bad inputs of new kinds (other tools' files, odd headers and paths) ===========
    # --- SExtractor catalogues as source lists (the one validation layer) ---------------
    ("sources-sextractor-text-position", sources("s.cat", SEX_TEXT_X), "'X_IMAGE' row 1"),
    ("sources-sextractor-nan-position", sources("s.cat", SEX_NAN_X), "not a finite"),
    ("sources-sextractor-duplicated-rows",
     sources("s.cat", SEX_ASCII + "         3    20.000    22.000     900.0\n"), "twice"),
    ("sources-sextractor-header-only",
     sources("s.cat", "".join(ln + "\n" for ln in SEX_ASCII.splitlines()[:4])), "no rows"),
    ("sources-sextractor-ragged-row", sources("s.cat", SEX_ASCII + "  4 5\n"),
     "not a SExtractor"),
    ("sources-sextractor-fractional-flags", sources("s.cat", SEX_FLAGS), "whole number"),
    ("sources-ldac-text-position", ldac(X_IMAGE=["a", "b"], Y_IMAGE=[3.0, 4.0]),
     "'X_IMAGE' row 1 holds 'a'"),
    ("sources-ldac-inf-position", ldac(X_IMAGE=[1.0, 2.0], Y_IMAGE=[np.inf, 4.0]),
     "'Y_IMAGE' row 1 is inf"),
    ("sources-ldac-vector-position", ldac(X_IMAGE=np.ones((2, 3)), Y_IMAGE=[3.0, 4.0]),
     "vectors"),
    ("sources-ldac-no-rows", ldac(X_IMAGE=np.zeros(0), Y_IMAGE=np.zeros(0)), "no rows"),
    ("sources-ldac-position-in-degrees",
     ldac(X_IMAGE=([1.0, 2.0], "deg"), Y_IMAGE=[3.0, 4.0]), "unit 'deg'"),
    # --- astrometry.net and SCAMP files where they do not belong ------------------------
    ("sources-axy-nan-position", axy(X=[np.nan, 5.0], Y=[2.0, 6.0]), "'X' row 1 is nan"),
    ("sources-axy-duplicated-rows", axy(X=[1.0, 1.0], Y=[2.0, 2.0]), "twice"),
    ("sources-anet-wcs", lambda d: ["identify", str(frame(d)), "--sources",
                                    str(_header_only(d, "field.wcs"))], "no table"),
    ("sources-scamp-head", sources("f.head", "CTYPE1  = 'RA---TPV'\nEND\n"),
     "not a SExtractor"),
    ("anet-axy-as-frame", lambda d: ["identify", axy(X=[1.0], Y=[2.0])(d)[-1]], "no image"),
    ("anet-corr-as-frame", lambda d: ["identify", str(_corr(d))], "no image"),
    ("stars-anet-wcs", lambda d: ["fit-stars", str(_header_only(d, "field.wcs"))],
     "no table"),
    ("scamp-head-as-frame", raw_file("f.head", "CTYPE1  = 'RA---TPV'\nEND\n"),
     "not a readable image"),
    # --- frame files ---------------------------------------------------------------------
    ("fz-corrupted-tiles", lambda d: _fz(d, _zeroed_tail, np.ones((32, 32), np.float32)),
     "cannot be read"),
    ("fz-truncated", lambda d: _fz(d, lambda b: b[:-3000]), "f.fits.fz"),
    ("zero-size-image", zero_size, "too small"),
    ("one-row-image", lambda d: ["identify", str(frame(d, data=np.ones((1, 32), np.int16)))],
     "32 × 1 pixels"),
    ("four-dimensional-image",
     lambda d: ["identify", str(frame(d, data=np.zeros((2, 2, 16, 16), np.float32)))],
     "4 dimensions"),
    ("empty-gzip", raw_file("e.fits.gz", gzip.compress(b"")), "not a readable fits"),
    ("symlink-to-a-folder", symlink("folder"), "is a folder"),
    ("symlink-dangling", symlink("dangling"), "does not exist"),
    ("symlink-loop", symlink("loop"), "does not exist"),
    ("unicode-and-spaces-in-path", unicode_path, "Ünïcödé dir ☃/frame one.fits: EXPTIME"),
    ("name-too-long", lambda d: ["identify", str(d / ("x" * 300 + ".fits"))],
     "does not exist"),
    ("out-name-too-long", long_out, "File name too long"),
    # --- headers ---------------------------------------------------------------------------
    ("header-nan-value", raw_card("EXPTIME =                  1.0",
                                  "EXPTIME =                  NaN"), "not a finite"),
    ("header-complex-exptime", identify(EXPTIME=complex(1, 2)), "not a number"),
    ("header-complex-latitude", identify(**{"OBSGEO-B": complex(52, 1)}), "not an angle"),
    ("header-duplicated-exptime", duplicated("EXPTIME", 30.0), "appears 2 times"),
    ("header-duplicated-date-obs", duplicated("DATE-OBS", "2025-07-16T20:00:00"),
     "appears 2 times"),
    ("date-obs-slashes", identify(**{"DATE-OBS": "2025/07/15 20:00:00"}), "not a valid time"),
    ("date-obs-dd-mm-yy", identify(**{"DATE-OBS": "15/07/25"}), "not a valid time"),
    ("date-obs-hour-24", identify(**{"DATE-OBS": "2025-07-15T24:00:01"}), "not a valid time"),
    ("date-obs-date-only", identify(**{"DATE-OBS": "2025-07-15"}), "no time of day"),
    ("mjd-obs-text", identify(**{"DATE-OBS": None, "MJD-OBS": "soon"}), "not a valid time"),
    ("timesys-tdb", identify(TIMESYS="TDB"), "TIMESYS"),
    ("timesys-ut1", identify(TIMESYS="UT1"), "TIMESYS"),
    # --- instrument files: misspelt keys, wrong types, ranges -----------------------------
    ("instrument-misspelt-default", with_config("[defaults]\nfocal_mn = 1000\n"),
     "did you mean 'focal_mm'"),
    ("instrument-misspelt-keyword", with_config("[keywords]\nexptme = 'EXPOSURE'\n"),
     "did you mean 'exptime'"),
    ("instrument-reduce-order-text", with_reduce_config("[reduce]\nsip_order = 'three'\n"),
     "not an integer"),
    ("instrument-solver-unknown-key", with_reduce_config("[solver]\nclipp = 3\n"),
     "did you mean 'clip'"),
    ("instrument-solver-clip-text", with_reduce_config("[solver]\nclip = 'x'\n"),
     "not a number"),
    ("instrument-tiltmeter-boolean", with_config("[tiltmeter]\nscale_x = true\n"),
     "scale_x = True"),
    ("instrument-negative-threshold", with_config("[extraction]\nthreshold = -3\n"),
     "outside (0, 1000]"),
    ("instrument-reduce-workers-zero", with_reduce_config("[reduce]\nworkers = 0\n"),
     "workers"),
    # --- ancillary tables of reduce -------------------------------------------------------
    ("catalog-table-text-ra", reduce_with("--catalog", "cat.csv", "ra,dec,mag,id\nabc,2,3,x\n"),
     "'ra' row 1"),
    ("catalog-table-bad-ecsv", reduce_with("--catalog", "cat.ecsv", "# %ECSV 1.0\nbad"),
     "cannot read the catalogue table"),
    ("catalog-table-dec-100", reduce_with("--catalog", "cat.csv", "ra,dec,mag\n10,100,3\n"),
     "outside [-90, 90]"),
    ("stations-register-without-units",
     reduce_with("--stations", "st.csv", "name,lat,lon,height\nH,0.9142,0.1695,50\n"),
     "lat_deg"),
    ("events-bad-time", reduce_with("--events", "ev.csv", "file,utc\nf.fits,notatime\n"),
     "notatime"),
    ("tilts-text-value",
     reduce_with("--tilts", "t.csv", "utc,tilt_x,tilt_y\n2025-07-15T20:00:00,abc,1\n"),
     "must be numbers"),
    # --- outputs that are inputs, unwritable or odd ----------------------------------------
    ("wcs-out-is-the-frame", output_is_input("--wcs-out"), "is an input"),
    ("plot-is-the-frame", output_is_input("--plot"), "is an input"),
    ("calibrate-out-is-its-input", calibrate_out_is_input, "is an input"),
    ("reduce-out-read-only", out_read_only_for("reduce"), "cannot write"),
    ("annotate-out-read-only", out_read_only_for("annotate"), "cannot write"),
    ("reduce-out-is-the-input-folder",
     lambda d: ["reduce", str(frame(d)), "--out", str(d)], "lies inside the output folder"),
    ("annotate-out-holds-its-input", annotate_out_holds_input, "lies inside the output folder"),
    ("stars-plot-is-a-folder",
     lambda d: ["stars", "--site", "52,9,50", "--time", "2025-01-01T00:00:00", "--radius", "1",
                "--plot", str(d)], "is a folder"),
    ("watch-out-read-only", watch_read_only, "cannot write"),
    ("wcs-out-in-a-read-only-folder", wcs_out_read_only, "cannot write"),
    ("plot-is-a-folder", lambda d: ["identify", str(frame(d)), "--plot", str(d)],
     "is a folder"),
    ("watch-folder-is-a-file", watch_case("file"), "is not a folder"),
    ("watch-out-is-the-watched-folder", watch_case("same"), "must not be the watched"),
    ("store-manifest-a-list", store_is_list, "not a version-1"),
    # --- numeric options (argparse types, docs/reliability.md "Options") ------------------
    ("campaign-max-gap-negative",
     lambda d: ["campaign", str(frame(d)), "--out", str(d / "out"), "--max-gap", "-1"],
     "--max-gap"),
    ("reduce-workers-nan",
     lambda d: ["reduce", str(frame(d)), "--out", str(d / "out"), "--workers", "nan"],
     "--workers"),
    ("identify-scale-zero", lambda d: ["identify", str(frame(d)), "--scale", "0"], "--scale"),
    ("watch-target-sigma-nan",
     lambda d: ["watch", str(d), "--out", str(d / "out"), "--target-sigma", "nan"],
     "--target-sigma"),
]


def _tree(root):
    """Every path under ``root``: files with their checksum, folders as such, symbolic
    links with their target (not followed)."""
    out = {}
    for d, dirs, names in os.walk(root):
        for n in dirs + names:
            p = os.path.join(d, n)
            rel = os.path.relpath(p, root)
            if os.path.islink(p):
                out[rel] = "link:" + os.readlink(p)
            elif os.path.isdir(p):
                out[rel] = "dir"
            else:
                with open(p, "rb") as fh:
                    out[rel] = hashlib.sha256(fh.read()).hexdigest()
    return out


@pytest.mark.parametrize("json_out", [False, True], ids=["text", "json"])
@pytest.mark.parametrize("case,build,expected", CASES, ids=[c[0] for c in CASES])
def test_bad_input(tmp_path, capsys, case, build, expected, json_out):
    d = tmp_path / "case"
    d.mkdir()
    try:
        argv = build(d)
        before = _tree(tmp_path)
        if argv[0] == "simulate-lock":  # a concurrent writer holds the lock
            argv = ["campaign", str(d / "f.fits"), "--out", argv[1], "--workers", "0"]
        if json_out:
            argv = [*argv, "--json"]
        try:
            rc = main(argv)
        except SystemExit as exc:  # an option refused by argparse: the same one-line rule
            rc = exc.code
        out, err = capsys.readouterr()
        after = _tree(tmp_path)
    finally:
        while _UNDO:
            _UNDO.pop()()
        while _HELD:
            os.close(_HELD.pop())
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (case, err)
    assert "Traceback" not in err and "site-packages" not in err, err
    errors = [ln for ln in lines if ln.startswith("zenith-astrometry ")]
    assert len(errors) == 1 and errors[0] == lines[-1], lines
    # anything else is our own log (e.g. the frames a batch skipped, with their reasons)
    assert all(ln.startswith(("INFO: ", "WARNING: ")) for ln in lines[:-1]), lines
    assert expected.lower() in lines[-1].lower(), lines[-1]
    assert after == before  # inputs unchanged, nothing written or deleted
    if json_out:
        assert json.loads(out) == {"error": lines[-1], "command": argv[0]}
    else:
        assert out == ""


def test_corpus_is_large_and_documented():
    assert len(CASES) >= 180
    assert len({c[0] for c in CASES}) == len(CASES)
    with open(os.path.join(HERE, "..", "docs", "reliability.md"), encoding="utf-8") as fh:
        doc = fh.read()
    documented = set(re.findall(r"^\| `([a-z0-9-]+)` \|", doc, flags=re.M))
    assert documented == {c[0] for c in CASES}


@pytest.mark.parametrize("changes,field", [({"EXPTIME": 900.0}, "EXPTIME"),
                                           ({"AMBTEMP": -70.0}, "AMBTEMP"),
                                           ({"PRESSURE": 250.0}, "PRESSURE"),
                                           ({"FOCALLEN": 5.0}, "FOCALLEN")])
def test_legal_but_unusual_values_warn_and_are_used(tmp_path, changes, field):
    from zenith_astrometry.exceptions import ZenithWarning
    from zenith_astrometry.frames import read_frame

    with pytest.warns(ZenithWarning, match=f"{field} = .* is unusual"):
        fd = read_frame(frame(tmp_path, **changes))
    value = {"EXPTIME": fd.exptime, "AMBTEMP": fd.temperature_c, "PRESSURE": fd.pressure_hpa,
             "FOCALLEN": fd.focal_mm}[field]
    assert value == next(iter(changes.values()))


def test_pressure_zero_is_refraction_off_without_warning(tmp_path):
    from zenith_astrometry.frames import read_frame

    fd = read_frame(frame(tmp_path, PRESSURE=0.0))  # warnings are errors here
    assert not fd.refraction_on
