"""Grouping frames into cycles: station, time gaps, turntable-angle sequence, manifests."""

import json

import numpy as np
import pytest
from astropy.io import fits
from astropy.time import Time, TimeDelta

from zenith_astrometry import campaign
from zenith_astrometry.exceptions import InputError

CW_CCW = [0, 45, 90, 135, 180, 225, 270, 315, 315, 270, 225, 180, 135, 90, 45, 0]


def _write(folder, name, t, rot, lat=52.38, lon=9.71, exptime=0.5, date_avg=False):
    hdr = fits.Header()
    if date_avg:
        hdr["DATE-AVG"] = t.isot
    else:
        hdr["DATE-OBS"] = (t - TimeDelta(exptime / 2, format="sec")).isot
        hdr["EXPTIME"] = exptime
    hdr["ROTANGLE"] = rot
    hdr["OBSGEO-B"] = lat
    hdr["OBSGEO-L"] = lon
    path = folder / name
    fits.PrimaryHDU(np.zeros((4, 4), np.float32), header=hdr).writeto(path)
    return str(path)


def test_turntable_period():
    assert campaign.turntable_period(CW_CCW * 3) == 16
    # one complete CW+CCW cycle ends on its first angle: still one cycle of 16
    assert campaign.turntable_period(CW_CCW) == 16
    assert campaign.turntable_period(CW_CCW + CW_CCW[:8]) == 16
    assert campaign.turntable_period([0, 180]) == 2
    assert campaign.turntable_period([0, 180, 0, 180]) == 2
    assert campaign.turntable_period([0, 180] * 4) == 2
    assert campaign.turntable_period([0, 90, 180, 270] * 2 + [0, 90]) == 4
    assert campaign.turntable_period([10, 20, 30]) == 3
    # one angle throughout: no cycle to cut, one group
    assert campaign.turntable_period([0, 0, 0, 0]) == 4
    # angles compared modulo 360 within the tolerance
    assert campaign.turntable_period([359.8, 180.1, 0.2, 179.9]) == 2
    # missing ROTANGLE (NaN) never matches
    assert campaign.turntable_period([np.nan, np.nan, np.nan]) == 3


def test_group_by_angle_sequence_gap_and_station(tmp_path):
    t0 = Time("2026-07-01T21:00:00", scale="utc")
    files = []
    # station A: two back-to-back 16-frame cycles (no time gap between them), 20 s cadence,
    # then after a 30-minute pause a 2-position cycle pair.
    k = 0
    for _c in range(2):
        for rot in CW_CCW:
            files.append(_write(tmp_path, f"a{k:03d}.fits", t0 + TimeDelta(20 * k, format="sec"),
                                rot))
            k += 1
    t1 = t0 + TimeDelta(20 * k + 1800, format="sec")
    for j, rot in enumerate([0, 180, 0, 180, 0]):
        files.append(_write(tmp_path, f"b{j:03d}.fits", t1 + TimeDelta(20 * j, format="sec"),
                            rot, date_avg=True))
    # station B at the same time
    for j, rot in enumerate([0, 180, 0, 180]):
        files.append(_write(tmp_path, f"z{j:03d}.fits", t0 + TimeDelta(15 * j, format="sec"),
                            rot, lat=47.0, lon=-8.5))
    found = campaign.find_frames([tmp_path])
    assert sorted(found) == sorted(files)
    cycles = campaign.group_cycles([campaign.header_info(f) for f in found])
    sizes = {c.name: len(c.files) for c in cycles}
    stations = sorted({c.station for c in cycles})
    assert len(stations) == 2
    a = [c for c in cycles if c.station == "+52.380,+9.710"]
    b = [c for c in cycles if c.station == "+47.000,-8.500"]
    assert [len(c.files) for c in a] == [16, 16, 2, 2, 1]
    assert "incomplete" in a[-1].notes[0]
    assert [len(c.files) for c in b] == [2, 2]
    # cycles keep time order and the CW/CCW sequence of the frames
    first = a[0]
    rots = [fits.getheader(f)["ROTANGLE"] for f in first.files]
    assert rots == CW_CCW
    assert len(sizes) == len(cycles)


def test_explicit_gap(tmp_path):
    t0 = Time("2026-07-01T21:00:00", scale="utc")
    files = [_write(tmp_path, f"f{k}.fits", t0 + TimeDelta(s, format="sec"), 0)
             for k, s in enumerate([0, 10, 20, 200, 210])]
    infos = [campaign.header_info(f) for f in files]
    assert [len(c.files) for c in campaign.group_cycles(infos, max_gap_s=100)] == [3, 2]
    assert [len(c.files) for c in campaign.group_cycles(infos, max_gap_s=1000)] == [5]


def test_manifest_csv_and_json(tmp_path):
    (tmp_path / "m.csv").write_text("file,cycle\nx1.fits,c1\nx2.fits,c1\nx3.fits,c2\n")
    cyc = campaign.read_manifest(str(tmp_path / "m.csv"))
    assert [c.name for c in cyc] == ["c1", "c2"]
    assert cyc[0].files == [str(tmp_path / "x1.fits"), str(tmp_path / "x2.fits")]
    (tmp_path / "m.json").write_text(json.dumps({"cycles": {"n1": ["sub/a.fits", "b.fits"]}}))
    cyc = campaign.read_manifest(str(tmp_path / "m.json"))
    assert cyc[0].files == [str(tmp_path / "sub" / "a.fits"), str(tmp_path / "b.fits")]
    # names outside the manifest's folder are refused (docs/reliability.md)
    (tmp_path / "m.json").write_text(json.dumps({"cycles": {"n1": ["/abs/a.fits", "b.fits"]}}))
    with pytest.raises(InputError, match="absolute"):
        campaign.read_manifest(str(tmp_path / "m.json"))
    (tmp_path / "bad.csv").write_text("name,cycle\na,1\n")
    with pytest.raises(InputError, match="no column 'file'"):
        campaign.read_manifest(str(tmp_path / "bad.csv"))
    with pytest.raises(InputError, match="does not exist"):
        campaign.read_manifest(str(tmp_path / "missing.csv"))


def test_find_frames_errors(tmp_path):
    with pytest.raises(InputError, match="no FITS frames"):
        campaign.find_frames([tmp_path])
    with pytest.raises(InputError, match="neither a folder nor a file"):
        campaign.find_frames([tmp_path / "nope"])


def test_instrument_keyword_mapping_and_sexagesimal_site(tmp_path):
    t0 = Time("2026-07-01T21:00:00", scale="utc")
    paths = []
    for k, rot in enumerate([0, 180, 0, 180]):
        hdr = fits.Header()
        hdr["DATE-AVG"] = (t0 + TimeDelta(20 * k, format="sec")).isot
        hdr["TURNTBL"] = rot  # the station's own keyword for the turntable angle
        hdr["SITELAT"] = "52:22:48"
        hdr["SITELONG"] = "9:42:36"
        path = tmp_path / f"f{k}.fits"
        fits.PrimaryHDU(np.zeros((4, 4), np.float32), header=hdr).writeto(path)
        paths.append(str(path))
    inst = {"keywords": {"rotation_deg": "TURNTBL"}}
    infos = [campaign.header_info(p, inst) for p in paths]
    assert [i.rotation_deg for i in infos] == [0, 180, 0, 180]
    assert infos[0].station == "+52.380,+9.710"
    assert [len(c.files) for c in campaign.group_cycles(infos)] == [2, 2]
    # without the mapping there is no turntable angle: one run, one cycle
    infos = [campaign.header_info(p) for p in paths]
    assert [len(c.files) for c in campaign.group_cycles(infos)] == [4]
