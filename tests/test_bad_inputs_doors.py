"""Inputs of new kinds read correctly, and the doors other than the command line (the stage
API, the BANZAI stage) refuse bad ones with the same one-line error (docs/reliability.md,
"Bad inputs not seen before"): other tools' and cameras' files (tile-compressed, several
HDUs, BZERO/BSCALE), time scales honoured, paths with odd characters and links."""

import os

import erfa
import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table
from astropy.time import Time
from test_bad_inputs import GOOD_HEADER

from zenith_astrometry import campaign, stage
from zenith_astrometry.exceptions import InputError, ZenithWarning
from zenith_astrometry.frames import read_frame


def _header(**changes):
    h = fits.Header()
    for k, v in {**GOOD_HEADER, **changes}.items():
        if v is not None:
            h[k] = v
    return h


def _pixels(shape=(32, 40), seed=3):
    return (1000 + np.random.default_rng(seed).normal(0, 30, shape)).astype(np.int16)


def _mid_exposure_utc(fd_time_utc, written, scale, exptime=1.0):
    """Seconds between the frame's mid-exposure UTC and the header's string read as UTC."""
    return (fd_time_utc - Time(written, scale="utc")).to_value("s") - exptime / 2


@pytest.mark.parametrize("timesys,offset", [("UTC", 0.0), ("TAI", None), ("TT", None),
                                            ("GPS", None)])
def test_timesys_is_honoured(tmp_path, timesys, offset):
    """DATE-OBS in TAI, TT or GPS time is converted to UTC with the leap seconds of the
    date (TAI − UTC from ERFA's table, an independent route: erfa.dat)."""
    written = "2025-07-15T20:00:00.000"
    p = tmp_path / "f.fits"
    fits.PrimaryHDU(_pixels(), header=_header(TIMESYS=timesys)).writeto(p)
    fd = read_frame(p)
    tai_utc = erfa.dat(2025, 7, 15, 20 / 24)
    want = {"UTC": 0.0, "TAI": -tai_utc, "TT": -(tai_utc + 32.184),
            "GPS": -(tai_utc - 19.0)}[timesys]
    assert fd.timesys == timesys
    assert _mid_exposure_utc(fd.time, written, timesys) == pytest.approx(want, abs=1e-6)
    assert tai_utc == 37.0  # the leap seconds of 2025 (sanity of the reference)


def test_tile_compressed_frame_reads_as_the_uncompressed_one(tmp_path):
    data = _pixels((48, 64))
    plain, packed = tmp_path / "f.fits", tmp_path / "f.fits.fz"
    fits.PrimaryHDU(data, header=_header()).writeto(plain)
    fits.HDUList([fits.PrimaryHDU(), fits.CompImageHDU(data, header=_header(),
                                                       compression_type="RICE_1")]
                 ).writeto(packed)
    a, b = read_frame(plain), read_frame(packed)
    assert b.data.shape == (48, 64)
    assert np.array_equal(a.data, b.data)  # RICE on integers is lossless
    assert a.time == b.time and a.exptime == b.exptime and a.focal_mm == b.focal_mm


@pytest.mark.parametrize("where", [1, 2])
def test_image_in_a_later_hdu_with_the_primary_keywords(tmp_path, where):
    """A multi-extension file: an empty primary with the keywords, a table before the image
    (HDU 2) or not (HDU 1); the image is found and inherits the primary's keywords."""
    data = _pixels()
    hdus = [fits.PrimaryHDU(header=_header())]
    if where == 2:
        hdus.append(fits.BinTableHDU(Table({"a": [1, 2]}), name="LOG"))
    hdus.append(fits.ImageHDU(data, name="SCI"))
    p = tmp_path / "m.fits"
    fits.HDUList(hdus).writeto(p)
    fd = read_frame(p)
    assert np.array_equal(fd.data, data.astype(float))
    assert fd.exptime == 1.0 and fd.time is not None and fd.focal_mm == 1000.0


@pytest.mark.parametrize("bzero,bscale", [(32768, 1), (0, 2.5), (100, 0.5)])
def test_integers_with_bzero_bscale_give_physical_values(tmp_path, bzero, bscale):
    """The file written byte by byte (BITPIX 16, the stored integers, BZERO/BSCALE), the
    expected values computed from the standard's formula, not by astropy."""
    stored = np.random.default_rng(5).integers(-3000, 3000, (32, 24)).astype(np.int16)
    h = fits.Header()
    h["SIMPLE"], h["BITPIX"], h["NAXIS"], h["NAXIS1"], h["NAXIS2"] = True, 16, 2, 24, 32
    h["BZERO"], h["BSCALE"] = bzero, bscale
    for k, v in GOOD_HEADER.items():
        h[k] = v
    body = stored.astype(">i2").tobytes()
    p = tmp_path / "f.fits"
    p.write_bytes(h.tostring().encode() + body + b"\0" * (-len(body) % 2880))
    fd = read_frame(p)
    assert np.allclose(fd.data, stored.astype(float) * bscale + bzero, rtol=0, atol=1e-9)


def test_a_few_non_finite_pixels_are_filled_and_named(tmp_path, caplog):
    data = _pixels().astype(np.float32)
    data[3, 4], data[10, 11] = np.nan, np.inf
    p = tmp_path / "f.fits"
    fits.PrimaryHDU(data, header=_header()).writeto(p)
    fd = read_frame(p)
    assert np.all(np.isfinite(fd.data))
    assert "2 non-finite pixels" in caplog.text


def test_one_plane_cube_is_its_plane(tmp_path):
    data = _pixels()
    p = tmp_path / "c.fits"
    fits.PrimaryHDU(data[None], header=_header()).writeto(p)
    assert np.array_equal(read_frame(p).data, data.astype(float))


def test_odd_paths_and_links_read_the_same_frame(tmp_path):
    q = tmp_path / "Ünïcödé dir ☃"
    q.mkdir()
    p = q / "frame one (1).fits"
    fits.PrimaryHDU(_pixels(), header=_header()).writeto(p)
    link = tmp_path / "link.fits"
    link.symlink_to(p)
    a, b = read_frame(p), read_frame(link)
    assert np.array_equal(a.data, b.data) and a.time == b.time


def test_repeated_keyword_with_the_same_value_passes(tmp_path):
    h = _header()
    h.append(("EXPTIME", 1.0), bottom=True)
    p = tmp_path / "f.fits"
    fits.PrimaryHDU(_pixels(), header=h).writeto(p)
    assert read_frame(p).exptime == 1.0


def test_date_with_time_obs_is_read(tmp_path):
    p = tmp_path / "f.fits"
    fits.PrimaryHDU(_pixels(), header=_header(**{"DATE-OBS": "2025-07-15",
                                                 "TIME-OBS": "20:00:00"})).writeto(p)
    assert _mid_exposure_utc(read_frame(p).time, "2025-07-15T20:00:00", "UTC") == \
        pytest.approx(0.0, abs=1e-6)


def test_campaign_out_inside_the_input_folder_is_not_scanned(tmp_path):
    """campaign DIR --out DIR/out: the folder scan is not recursive, so the annotated frames
    of an earlier run in DIR/out are never taken for new frames."""
    fits.PrimaryHDU(_pixels(), header=_header()).writeto(tmp_path / "a.fits")
    (tmp_path / "out" / "c1").mkdir(parents=True)
    fits.PrimaryHDU(_pixels(), header=_header()).writeto(tmp_path / "out" / "c1" / "a.fits")
    assert campaign.find_frames([str(tmp_path)]) == [str(tmp_path / "a.fits")]


# --- the stage API's door: in-memory source tables through the one validation layer ---
_GOOD = {"x": [10.0, 20.0, 30.0], "y": [5.0, 15.0, 25.0], "flux": [3.0, 2.0, 1.0],
         "fluxerr": [0.1, 0.1, 0.1], "flag": [0, 0, 4]}


@pytest.mark.parametrize("change,needle", [
    ({"x": [np.nan, 20.0, 30.0]}, "column 'x' row 1 is nan"),
    ({"y": ["a", "b", "c"]}, "column 'y' row 1 holds 'a'"),
    ({"x": [10.0, 10.0, 30.0], "y": [5.0, 5.0, 25.0]}, "counted twice"),
    ({"flag": [0, 1.5, 0]}, "row 2 is 1.5, not a whole number"),
    ({"x": [True, False, True]}, "booleans"),
])
def test_stage_source_tables_are_validated(change, needle):
    t = Table({**_GOOD, **change})
    with pytest.raises(InputError, match=needle) as exc:
        stage.detections_from_table(t, one_based=True)
    assert "\n" not in str(exc.value)


def test_stage_source_table_units_and_rows():
    t = Table(_GOOD)
    t["x"].unit = "deg"
    with pytest.raises(InputError, match="pixel columns take none or 'pix'"):
        stage.detections_from_table(t, one_based=True)
    with pytest.raises(InputError, match="has no rows"):
        stage.detections_from_table(Table(_GOOD)[:0], one_based=True)
    t = Table(_GOOD)
    t["x"].unit, t["flux"] = "pix", [3.0, np.nan, 1.0]  # a missing flux is allowed
    det = stage.detections_from_table(t, one_based=True)
    assert list(det["x"]) == [9.0, 19.0, 29.0] and np.isnan(det["flux"][1])


def test_stage_frame_with_bad_sources_is_one_line(tmp_path):
    p = tmp_path / "f.fits"
    fits.PrimaryHDU(_pixels(), header=_header()).writeto(p)
    with pytest.raises(InputError, match="column 'x' row 1 is inf"):
        stage.prepare_frame(str(p), sources=Table({**_GOOD, "x": [np.inf, 2.0, 3.0]}),
                            one_based=True)


def test_unusual_header_values_still_warn_not_fail(tmp_path):
    p = tmp_path / "f.fits"
    fits.PrimaryHDU(_pixels(), header=_header(EXPTIME=900.0)).writeto(p)
    with pytest.warns(ZenithWarning, match="EXPTIME"):
        read_frame(p)


def test_banzai_stage_refuses_a_bad_cat_and_hands_the_frame_on(tmp_path, caplog):
    """The BANZAI stage: a CAT whose positions are not finite marks the frame failed
    (WCSERR), names the column, and hands the frame on (no exception in the pipeline)."""
    import logging
    import sys

    pytest.importorskip("banzai.lco", reason="lco-banzai is not installed (docs/plugins.md)")
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "plugins",
                                    "banzai"))
    import zenith_astrometry_banzai as zb
    from banzai.astrometry import FAILED_WCS
    from test_banzai_stage import _blank_header
    from zenith_astrometry_banzai import offline

    db = f"sqlite:///{tmp_path}/banzai.db"
    offline.register_instrument(db, site="zen", camera="dzc01", nx=256, ny=256)
    cat = Table({"x": [np.nan, 20.0, 30.0], "y": [5.0, 15.0, 25.0], "flux": [3.0, 2.0, 1.0],
                 "fluxerr": [0.1, 0.1, 0.1], "x2": [1.7] * 3, "y2": [1.7] * 3,
                 "flag": [0, 0, 0]})
    rng = np.random.default_rng(0)
    frame = offline.frame_from_hdus(100.0 + rng.normal(0.0, 3.0, (256, 256)),
                                    _blank_header(), db_address=db, catalog=cat,
                                    file_path="zen-dzc01-20261213-0001-e00.fits")
    with caplog.at_level(logging.ERROR):
        out = zb.ZenithWCSSolver(offline.runtime_context(str(tmp_path / "o"), db)).run([frame])
    assert len(out) == 1 and out[0].meta["WCSERR"] == FAILED_WCS[0]
    assert any("column 'x' row 1 is nan" in r.getMessage() for r in caplog.records)


def test_a_dask_cluster_that_cannot_start_is_one_line(tmp_path, monkeypatch, capsys):
    """campaign --workers N when the LocalCluster cannot start (a worker failing, an
    address in use): one line naming the cause and the serial way, exit 2, nothing
    written."""
    distributed = pytest.importorskip("dask.distributed")
    from test_bad_inputs import frame

    from zenith_astrometry.cli import main

    def fail(*a, **kw):
        raise RuntimeError("Nanny failed to start.")

    monkeypatch.setattr(distributed, "LocalCluster", fail)
    frame(tmp_path, "a.fits")
    rc = main(["campaign", str(tmp_path / "a.fits"), "--out", str(tmp_path / "out"),
               "--workers", "2", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "Traceback" not in "\n".join(err)
    assert err[-1].startswith("zenith-astrometry campaign: error: cannot start the local "
                              "Dask cluster of 2 worker(s) (RuntimeError: Nanny failed")
    assert "--workers 0" in err[-1] and not (tmp_path / "out").exists()
