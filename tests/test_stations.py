"""The station register, GNSS event logs and tiltmeter series applied to frames."""

import logging
import math

import numpy as np
import pytest
from astropy import units as u
from astropy.coordinates import EarthLocation
from astropy.io import fits
from astropy.time import Time

from zenith_astrometry import ancillary, stations
from zenith_astrometry.exceptions import InputError
from zenith_astrometry.frames import FrameData, Tiltmeter

CSV = """# a register
name, lat_deg, lon_deg, height_m, xi_arcsec, eta_arcsec, sigma_xi_arcsec, sigma_eta_arcsec
XIAN-1, 34.0, 108.9, 420.0, 3.21, -1.05, 0.05, 0.05
XIAN-2, 34.001, 108.9, 421.0, , , ,
HANNOVER, 52.3866, 9.7124, 100.0, , , ,
"""

TOML = """
[stations.XIAN-1]
lat_deg = 34.0
lon_deg = 108.9
height_m = 420.0
xi_arcsec = 3.21
eta_arcsec = -1.05

[stations.HANNOVER]
lat_deg = 52.3866
lon_deg = 9.7124
height_m = 100.0
"""


@pytest.fixture
def register(tmp_path):
    p = tmp_path / "stations.csv"
    p.write_text(CSV)
    return stations.load_register(str(p))


def _offset(lat, lon, h, north_m=0.0, east_m=0.0, up_m=0.0):
    """A location displaced by metres along the local geodetic north, east, up (exact in
    ECEF: the distance to the origin is the norm of the displacement)."""
    base = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, h * u.m)
    la, lo = math.radians(lat), math.radians(lon)
    east = np.array([-math.sin(lo), math.cos(lo), 0.0])
    north = np.array([-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)])
    up = np.array([math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)])
    xyz = np.array([base.x.to_value(u.m), base.y.to_value(u.m), base.z.to_value(u.m)])
    xyz = xyz + north_m * north + east_m * east + up_m * up
    return EarthLocation.from_geocentric(*xyz, unit=u.m)


def _frame(site=None, header=None, path="f1.fits", time="2024-03-01T18:30:00", exptime=0.5):
    return FrameData(data=np.zeros((2, 2)), header=header or fits.Header(), path=path,
                     time=Time(time, scale="utc") if time else None, exptime=exptime,
                     site=site)


def test_csv_and_toml_registers(register, tmp_path):
    assert register.names == ["XIAN-1", "XIAN-2", "HANNOVER"]
    s = register["XIAN-1"]
    assert (s.lat_deg, s.lon_deg, s.height_m) == (34.0, 108.9, 420.0)
    assert s.reference() == {"xi_arcsec": 3.21, "eta_arcsec": -1.05, "sigma_xi_arcsec": 0.05,
                             "sigma_eta_arcsec": 0.05}
    assert register["XIAN-2"].reference() is None
    p = tmp_path / "st.toml"
    p.write_text(TOML)
    t = stations.load_register(str(p))
    assert t.names == ["XIAN-1", "HANNOVER"]
    assert t["XIAN-1"].xi_arcsec == 3.21 and t["XIAN-1"].sigma_xi_arcsec is None
    # the location is WGS84 geodetic: astropy gives the coordinates back
    loc = t["HANNOVER"].location
    assert loc.lat.deg == pytest.approx(52.3866, abs=1e-12)
    assert loc.height.to_value(u.m) == pytest.approx(100.0, abs=1e-6)


def test_distance_is_metres():
    a = _offset(34.0, 108.9, 420.0)
    b = _offset(34.0, 108.9, 420.0, north_m=30.0, east_m=40.0)
    assert stations.distance_m(a, b) == pytest.approx(50.0, abs=1e-6)
    c = _offset(34.0, 108.9, 420.0, up_m=12.0)
    assert stations.distance_m(a, c) == pytest.approx(12.0, abs=1e-6)


@pytest.mark.parametrize("text, message", [
    ("name,lat_deg,lon_deg\nA,1,2\n", "needs the column(s) ['height_m']"),
    ("name,lat_deg,lon_deg,height_m\nA,91,2,0\n", "row 2 (A): lat_deg 91 is outside"),
    ("name,lat_deg,lon_deg,height_m\nA,1,200,0\n", "lon_deg 200 is outside (-180, 180]"),
    ("name,lat_deg,lon_deg,height_m\nA,1,-180,0\n", "lon_deg -180 is outside"),
    ("name,lat_deg,lon_deg,height_m\nA,1,x,0\n", "lon_deg must be a number, not 'x'"),
    ("name,lat_deg,lon_deg,height_m\nA,1,2,0\nA,1,3,0\n", "station 'A' is listed twice"),
    ("name,lat_deg,lon_deg,height_m\n,1,2,0\n", "row 2: name is missing"),
    ("name,lat_deg,lon_deg,height_m,xi_arcsec\nA,1,2,0,3\n", "give both xi_arcsec and "
     "eta_arcsec"),
    ("name,lat_deg,lon_deg,height_m,xi_arcsec,eta_arcsec,sigma_xi_arcsec\nA,1,2,0,3,1,-1\n",
     "sigma_xi_arcsec must be positive"),
    ("name,lat_deg,lon_deg,height_m,heigth\nA,1,2,0,3\n", "unknown key(s) ['heigth']"),
    ("name,lat_deg,lon_deg,height_m\nA,1,2,0,5\n", "row 2: more values than columns"),
    ("name,lat_deg,lon_deg,height_m\n", "lists no station"),
])
def test_register_validation_is_one_line(tmp_path, text, message):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        stations.load_register(str(p))
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)
    assert str(p) in str(exc.value)


def test_toml_validation(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[station.A]\nlat_deg = 1\n")
    with pytest.raises(InputError, match=r"unknown table\(s\) \['station'\]"):
        stations.load_register(str(p))
    p.write_text("[stations.A]\nlat_deg = 1\nlon_deg = 2\n")
    with pytest.raises(InputError, match=r"\[stations.A\] \(A\): height_m is missing"):
        stations.load_register(str(p))
    with pytest.raises(InputError, match="does not exist"):
        stations.load_register(str(tmp_path / "none.csv"))


def test_find_by_name_keyword_then_position(register):
    near1 = _offset(34.0, 108.9, 420.0, north_m=-30.0)            # 30 m from XIAN-1
    hdr = fits.Header()
    # 1. the user's name wins over everything
    hdr["STATION"] = "HANNOVER"
    assert register.find(name="XIAN-2", header=hdr, location=near1)[0].name == "XIAN-2"
    # 2. then the STATION keyword
    s, how = register.find(header=hdr, location=near1)
    assert (s.name, how) == ("HANNOVER", "header")
    # 3. then the position: within 100 m
    s, how = register.find(header=fits.Header(), location=near1)
    assert (s.name, how) == ("XIAN-1", "position")
    far = _offset(34.0, 108.9, 420.0, north_m=-150.0)
    s, why = register.find(location=far)
    assert s is None and "no register station within 100 m" in why and "150 m" in why
    # XIAN-1 and XIAN-2 are 111 m apart: a site between them is within 100 m of both
    mid = _offset(34.0, 108.9, 420.0, north_m=55.0)
    with pytest.raises(InputError, match=r"within 100 m of stations 'XIAN-1'.*name it"):
        register.find(location=mid)
    with pytest.raises(InputError, match="'NOWHERE' is not in the register"):
        register.find(name="NOWHERE")
    hdr["STATION"] = "NOWHERE"
    with pytest.raises(InputError, match="STATION = 'NOWHERE' is not in the register"):
        register.find(header=hdr)


def test_register_coordinates_win_with_a_warning(register, caplog):
    fr = _frame(site=_offset(34.0, 108.9, 420.0, east_m=25.0))
    with caplog.at_level(logging.WARNING):
        s = register.apply(fr)
    assert s.name == "XIAN-1"
    assert fr.site.lat.deg == pytest.approx(34.0, abs=1e-12)
    assert fr.site.lon.deg == pytest.approx(108.9, abs=1e-12)
    assert "25.0 m from station XIAN-1" in caplog.text
    assert any("from the register (by position)" in n for n in fr.notes)
    caplog.clear()
    fr = _frame(site=_offset(34.0, 108.9, 420.0, east_m=4.0))
    with caplog.at_level(logging.WARNING):
        register.apply(fr)
    assert caplog.text == ""                                 # within 10 m: no warning
    fr = _frame(site=_offset(10.0, 10.0, 0.0))
    with caplog.at_level(logging.WARNING):
        assert register.apply(fr) is None
    assert fr.site.lat.deg == pytest.approx(10.0)          # the header's site stays
    assert "the header's site is used" in caplog.text


def test_event_log_and_tilt_series(tmp_path, caplog):
    ev = tmp_path / "events.csv"
    ev.write_text("# GNSS shutter events\nfile,utc\n/data/f1.fits,2024-03-01T18:30:00.250\n"
                  "f2.fits,2024-03-01T18:30:20.000\n")
    log_ = ancillary.read_event_log(str(ev))
    fr = _frame(path="/elsewhere/f1.fits")
    assert log_.mid_exposure(fr).isot == "2024-03-01T18:30:00.250"
    # an exposure-start log: mid = start + EXPTIME/2
    ev.write_text("file,utc,instant\nf1.fits,2024-03-01T18:30:00.000,start\n")
    t = ancillary.read_event_log(str(ev)).mid_exposure(fr)
    assert t.isot == "2024-03-01T18:30:00.250"
    # GPS time: UTC + 18 s in 2024
    ev.write_text("# scale: gps\nfile,utc\nf1.fits,2024-03-01T18:30:18.250\n")
    t = ancillary.read_event_log(str(ev)).mid_exposure(fr)
    assert abs((t - Time("2024-03-01T18:30:00.250", scale="utc")).to_value("s")) < 1e-6
    ts = tmp_path / "tilt.csv"
    ts.write_text("utc,tilt_x,tilt_y\n2024-03-01T18:29:50,1.0,-2.0\n"
                  "2024-03-01T18:30:10,3.0,-1.0\n")
    series = ancillary.read_tilt_series(str(ts))
    # 10.25 s into a 20 s interval: linear interpolation
    f = 10.25 / 20.0
    assert series.at(Time("2024-03-01T18:30:00.250", scale="utc")) == pytest.approx(
        (1.0 + 2.0 * f, -2.0 + 1.0 * f), abs=1e-6)
    with pytest.raises(InputError, match="outside the tilt series"):
        series.at(Time("2024-03-01T18:31:00", scale="utc"))
    # everything applied to a frame: time first, tilt at the new time, instrument correction
    ev.write_text("file,utc\nf1.fits,2024-03-01T18:30:00.250\n")
    tm = Tiltmeter.from_table({"sign_x": -1, "zero_y_arcsec": 0.5})
    inputs = ancillary.FrameInputs(events=str(ev), tilts=str(ts), tiltmeter=tm)
    fr = _frame(path="f1.fits", time="2024-03-01T18:29:58")
    with caplog.at_level(logging.WARNING):
        inputs.apply(fr)
    assert fr.time.isot == "2024-03-01T18:30:00.250"
    assert "+2.250 s from the header's" in caplog.text
    rx, ry = 1.0 + 2.0 * f, -2.0 + 1.0 * f
    assert fr.tilt_x_arcsec == pytest.approx(-rx, abs=1e-6)
    assert fr.tilt_y_arcsec == pytest.approx(ry - 0.5, abs=1e-6)
    other = _frame(path="f9.fits", time="2024-03-01T18:30:05")
    inputs.apply(other)
    assert any("not in the GNSS event log" in n for n in other.notes)


@pytest.mark.parametrize("name, text, message", [
    ("events.csv", "file,time\nf1,2024-01-01T00:00:00\n", "needs the column(s) ['utc']"),
    ("events.csv", "file,utc\nf1,yesterday\n",
     "cannot read the time 'yesterday' (data row 1) as ISO 8601"),
    ("events.csv", "file,utc\nf1,2024-01-01T00:00:00\nf1,2024-01-01T00:00:01\n",
     "'f1' is listed twice"),
    ("events.csv", "file,utc,instant\nf1,2024-01-01T00:00:00,end\n", "instant must be"),
    ("tilt.csv", "utc,tilt_x,tilt_y\n2024-01-01T00:00:00,a,1\n", "row 2: tilt_x, tilt_y "
     "must be numbers"),
    ("tilt.csv", "utc,tilt_x,tilt_y\n2024-01-01T00:00:10,1,1\n2024-01-01T00:00:00,1,1\n",
     "times must increase strictly"),
    ("tilt.csv", "# scale: local\nutc,tilt_x,tilt_y\n2024-01-01T00:00:10,1,1\n",
     "unknown time scale 'local'"),
])
def test_ancillary_validation(tmp_path, name, text, message):
    p = tmp_path / name
    p.write_text(text)
    reader = ancillary.read_event_log if name == "events.csv" else ancillary.read_tilt_series
    with pytest.raises(InputError) as exc:
        reader(str(p))
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_tilt_series_gap(tmp_path):
    p = tmp_path / "tilt.csv"
    p.write_text("utc,tilt_x,tilt_y\n2024-01-01T00:00:00,1,1\n2024-01-01T00:05:00,2,2\n")
    s = ancillary.read_tilt_series(str(p))
    with pytest.raises(InputError, match="gap of 300 s"):
        s.at(Time("2024-01-01T00:02:00", scale="utc"))
    s = ancillary.read_tilt_series(str(p), max_gap_s=None)
    assert s.at(Time("2024-01-01T00:02:30", scale="utc")) == pytest.approx((1.5, 1.5))


def test_station_without_register_is_an_error():
    with pytest.raises(InputError, match="--station needs a station register"):
        ancillary.FrameInputs(station="XIAN-1")


def test_frame_inputs_travel_to_workers(register, tmp_path):
    # campaign tasks run on Dask workers: the inputs are pickled with the task
    import pickle

    ev = tmp_path / "events.csv"
    ev.write_text("file,utc\nf1.fits,2024-03-01T18:30:00.250\n")
    inputs = ancillary.FrameInputs(register=register, events=str(ev))
    copy = pickle.loads(pickle.dumps(inputs))
    a = _frame(site=_offset(34.0, 108.9, 420.0, east_m=3.0))
    b = _frame(site=_offset(34.0, 108.9, 420.0, east_m=3.0))
    assert inputs.apply(a).name == copy.apply(b).name == "XIAN-1"
    assert a.time.isot == b.time.isot == "2024-03-01T18:30:00.250"
    assert a.site.lat.deg == b.site.lat.deg
