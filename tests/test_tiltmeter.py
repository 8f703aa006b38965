"""The instrument file's [tiltmeter] table: signs, scale factors, axis orientations.

Conventions (design note section 4, docs/frames.md): the corrected TILTX, TILTY are the
components of the rotation-axis tilt along the sensor's +x, +y, positive when the axis leans
toward +x / +y, so that the zenith is imaged at pivot − F·tilt. The tests build raw readings
from the physical definition (a tiltmeter reads the projection of the tilt on its sensitive
axis, divided by its scale factor, with its sign and zero offset) independently of
``Tiltmeter.matrix``.
"""

import dataclasses
import math

import numpy as np
import pytest
from astropy.io import fits

from zenith_astrometry import simulate as S
from zenith_astrometry.camera import ARCSEC, FrameState, enu_matrix
from zenith_astrometry.exceptions import InputError
from zenith_astrometry.frames import Tiltmeter, load_instrument, read_frame


def _raw(t, sign, scale, axis_deg, zero):
    """What one tiltmeter reads: its sensitive axis at ``axis_deg`` from +x toward +y."""
    a = np.array([math.cos(math.radians(axis_deg)), math.sin(math.radians(axis_deg))])
    return sign * float(a @ t) / scale + zero


def test_defaults_pass_readings_through():
    tm = Tiltmeter()
    assert tm.cross_angle_deg == 90.0
    np.testing.assert_allclose(tm.correct(1.5, -2.0), (1.5, -2.0))
    np.testing.assert_allclose(tm.matrix(), np.eye(2))


@pytest.mark.parametrize("cfg", [
    {"scale_x": 1.01},
    {"scale_x": 0.995, "scale_y": 1.02, "sign_y": -1},
    {"rotation_deg": 90.0, "sign_x": -1},
    {"rotation_deg": 30.0, "rotation_x_deg": 0.7, "rotation_y_deg": -0.4, "scale_y": 1.003,
     "zero_x_arcsec": 2.0, "zero_y_arcsec": -1.0},
    {"rotation_deg": -135.0, "rotation_y_deg": 3.0, "sign_x": -1, "sign_y": -1},
])
def test_correct_inverts_the_physical_readings(cfg):
    tm = Tiltmeter.from_table(cfg)
    rng = np.random.default_rng(3)
    for t in rng.normal(0, 20, (6, 2)):
        # X's axis at rotation + rotation_x from +x; Y's at 90° + rotation + rotation_y
        rx = _raw(t, tm.sign_x, tm.scale_x, tm.rotation_deg + tm.rotation_x_deg,
                  tm.zero_x_arcsec)
        ry = _raw(t, tm.sign_y, tm.scale_y, 90.0 + tm.rotation_deg + tm.rotation_y_deg,
                  tm.zero_y_arcsec)
        np.testing.assert_allclose(tm.correct(rx, ry), t, atol=1e-10)
        np.testing.assert_allclose(tm.readings(*t), (rx, ry), atol=1e-10)


def test_rotation_sense_and_cross_angle():
    # the X tiltmeter turned 90° from +x toward +y reads a lean toward +y
    tm = Tiltmeter(rotation_deg=90.0)
    np.testing.assert_allclose(tm.correct(5.0, 0.0), (0.0, 5.0), atol=1e-12)
    np.testing.assert_allclose(tm.correct(0.0, 5.0), (-5.0, 0.0), atol=1e-12)
    # equal per-axis rotations are one common rotation (orthogonal axes)
    a = Tiltmeter(rotation_x_deg=2.0, rotation_y_deg=2.0)
    b = Tiltmeter(rotation_deg=2.0)
    np.testing.assert_allclose(a.matrix(), b.matrix(), atol=1e-15)
    assert a.cross_angle_deg == 90.0
    c = Tiltmeter(rotation_x_deg=0.5, rotation_y_deg=-0.3)
    assert c.cross_angle_deg == pytest.approx(89.2)
    # a non-orthogonal pair: a lean perpendicular to Y's sensitive axis (at 90° − 0.3° from
    # +x) is read by X alone, as its projection on X's axis (0.5° from +x)
    perp = np.array([math.cos(math.radians(-0.3)), math.sin(math.radians(-0.3))])
    rx = 4.0 * math.cos(math.radians(0.5 + 0.3))
    np.testing.assert_allclose(c.readings(*(4.0 * perp)), (rx, 0.0), atol=1e-12)
    np.testing.assert_allclose(c.correct(rx, 0.0), 4.0 * perp, atol=1e-12)


def test_bad_tiltmeter_tables():
    for bad, match in (({"scale_x": 0.0}, "positive"), ({"scale_y": -1.0}, "positive"),
                       ({"sign_x": 2}, r"\+1 or -1"), ({"rotation_y_deg": -85.0}, "parallel"),
                       ({"scal_x": 1.0}, "unknown key"), ({"rotation_deg": "ten"}, "number")):
        with pytest.raises(InputError, match=match):
            Tiltmeter.from_table(bad)
        with pytest.raises(InputError, match=match):
            load_instrument({"tiltmeter": bad})


def test_read_frame_applies_scale_and_orientation(tmp_path):
    """A misaligned, mis-scaled tiltmeter pair, described in the instrument file, gives back
    the true axis tilt along the sensor axes; the zenith is then imaged at pivot − F·tilt."""
    sc = S.scenario("paper", axis_x_arcsec=0.0, axis_y_arcsec=0.0)
    cam = sc.camera()
    enu = enu_matrix(cam.lon_deg, cam.lat_deg)
    te, tn = 2.0, 2.3   # a ground-fixed lean, east / north
    cfg = {"sign_y": -1, "scale_x": 1.012, "scale_y": 0.991, "rotation_deg": 15.0,
           "rotation_x_deg": 0.8, "rotation_y_deg": -0.5, "zero_x_arcsec": 0.7}
    toml = tmp_path / "inst.toml"
    toml.write_text("[tiltmeter]\n" + "".join(f"{k} = {v}\n" for k, v in cfg.items()))
    tm = Tiltmeter.from_table(cfg)
    for rot in (0.0, 135.0, 270.0):
        st = FrameState(rotation_deg=rot)
        tx, ty = S.axis_tilt_components(cam, st, te, tn)
        rx = _raw(np.array([tx, ty]), 1, 1.012, 15.8, 0.7)
        ry = _raw(np.array([tx, ty]), -1, 0.991, 90.0 + 14.5, 0.0)
        path = tmp_path / f"f{int(rot)}.fits"
        hdu = fits.PrimaryHDU(np.zeros((16, 16), dtype=np.float32))
        hdu.header["TILTX"], hdu.header["TILTY"] = rx, ry
        hdu.writeto(path)
        fr = read_frame(path, toml)
        assert (fr.tilt_x_arcsec, fr.tilt_y_arcsec) == pytest.approx((tx, ty), abs=1e-9)
        assert tm.correct(rx, ry) == pytest.approx((tx, ty), abs=1e-9)
        st = dataclasses.replace(st, tilt_x_arcsec=fr.tilt_x_arcsec,
                                 tilt_y_arcsec=fr.tilt_y_arcsec)
        # the rotation axis (camera z) leans by (te, tn) on the ground
        axis = cam.rotation_matrix(st)[2]
        want = enu[2] + (te * enu[0] + tn * enu[1]) * ARCSEC
        np.testing.assert_allclose(axis, want / np.linalg.norm(want), atol=1e-4 * ARCSEC)
        zx, zy = cam.zenith_pixel(st)
        np.testing.assert_allclose([zx, zy], [cam.xc - cam.focal_px * tx * ARCSEC,
                                              cam.yc - cam.focal_px * ty * ARCSEC], atol=1e-3)
        # the readings taken as they are (no instrument file) miss the true tilt
        raw_only = read_frame(path)
        assert math.hypot(raw_only.tilt_x_arcsec - tx, raw_only.tilt_y_arcsec - ty) > 0.5


def test_to_table_round_trip():
    tm = Tiltmeter(sign_y=-1, scale_x=1.01, rotation_deg=12.0, rotation_y_deg=0.3,
                   zero_y_arcsec=-0.4)
    assert Tiltmeter.from_table(tm.to_table()) == tm
