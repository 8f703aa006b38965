"""One instrument file for every command: the schema, its errors, its docs, the examples."""

import math
import os
import re

import astropy.units as u
import numpy as np
import pytest
from astropy.io import fits
from astropy.time import Time

from zenith_astrometry import frames, instrument
from zenith_astrometry.camera import CameraModel
from zenith_astrometry.cli import main
from zenith_astrometry.exceptions import InputError

ROOT = os.path.join(os.path.dirname(__file__), "..")
EXAMPLES = os.path.join(ROOT, "examples")


def _write(tmp_path, text, name="cam.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_the_schema_covers_what_the_code_reads():
    sch = instrument.schema()
    assert set(sch["keywords"]) == set(frames.FIELDS)
    assert set(sch["defaults"]) == set(frames.FIELDS) | {"time_offset_s", "site_lon_sign"}
    assert set(sch["tiltmeter"]) == frames._TILT_KEYS
    # [camera]: the nominal CameraModel's constants (not the frame's own optics and size)
    import dataclasses

    own = {"lon_deg", "lat_deg", "focal_mm", "pixel_um", "width", "height", "extra"}
    assert set(sch["camera"]) == {f.name for f in dataclasses.fields(CameraModel)} - own
    # [solver] and [reduce]: at least what the reduction accepts today
    from zenith_astrometry import reduce

    assert reduce.SOLVER_KEYS <= set(sch["solver"])
    assert reduce.REDUCE_KEYS <= set(sch["reduce"])
    # [extraction] / [identify]: keyword arguments of the functions they are passed to
    import inspect

    from zenith_astrometry.extraction import extract
    from zenith_astrometry.identify import identify_frame

    assert set(sch["extraction"]) <= set(inspect.signature(extract).parameters)
    assert set(sch["identify"]) <= set(inspect.signature(identify_frame).parameters)


def test_every_key_is_documented_in_frames_md():
    with open(os.path.join(ROOT, "docs", "frames.md")) as fh:
        doc = fh.read()
    for table, keys in instrument.schema().items():
        label = f"`[{table}]`" if table else "top level"
        for key, spec in keys.items():
            row = re.search(rf"^\| {re.escape(label)} \| `{re.escape(key)}` \| (.*)$", doc,
                            re.M)
            assert row, f"[{table}] {key} is not documented in docs/frames.md"
            assert spec.unit in row.group(1)
    # regenerate with: python -m zenith_astrometry.instrument
    assert instrument.markdown_table() in doc


@pytest.mark.parametrize("text, words", [
    ("[camera]\ntheta0 = 3.0\n", ["unknown key 'theta0' in [camera]", "theta0_deg"]),
    ("[camra]\ntheta0_deg = 3.0\n", ["unknown table [camra]", "camera"]),
    ("[image]\ngain = \"high\"\n", ["[image] gain = 'high' is not a number"]),
    ("[camera]\nparity = 2\n", ["[camera] parity = 2 is not +1 or -1"]),
    ("[solver]\nmode = \"fast\"\n", ["[solver] mode = 'fast' is not one of 'lm', 'paper'"]),
    ("[reduce]\ntan = \"yes\"\n", ["[reduce] tan = 'yes' is not true or false"]),
    ("[defaults]\ntimesys = \"UT1\"\n", ["[defaults] timesys = 'UT1'"]),
    ("camera = 3\n", ["camera must be a table"]),
    ("nmae = \"x\"\n", ["unknown top-level key 'nmae'", "name"]),
])
def test_a_bad_key_is_one_line_naming_it(tmp_path, text, words):
    path = _write(tmp_path, text)
    with pytest.raises(InputError) as exc:
        frames.load_instrument(path)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(f"instrument file {path}: ")
    for w in words:
        assert w in msg


def test_a_camera_typo_at_the_command_line_is_one_line(tmp_path, capsys):
    """Was a TypeError traceback from CameraModel(**camera)."""
    cfg = _write(tmp_path, "[camera]\ntheta_0_deg = 1.0\n")
    frame = tmp_path / "f.fits"
    fits.PrimaryHDU(np.zeros((16, 16), np.float32)).writeto(frame)
    for argv in (["identify", str(frame), "--config", cfg],
                 ["annotate", str(frame), "--out", str(tmp_path / "o"), "--config", cfg],
                 ["reduce", str(frame), "--out", str(tmp_path / "r"), "--config", cfg]):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2, argv
        line = err.strip().splitlines()[-1]
        assert "Traceback" not in err
        assert "unknown key 'theta_0_deg' in [camera]" in line, (argv, err)


def test_solver_and_reduce_tables_are_accepted_by_every_reader(tmp_path):
    path = os.path.join(EXAMPLES, "paper-dzc.toml")
    cfg = frames.load_instrument(path)                  # identify, annotate, stage, campaign
    assert cfg["solver"]["mode"] == "lm" and cfg["reduce"]["tan"] is True
    from zenith_astrometry import reduce

    inst, solver, red = reduce.load_config(path)        # reduce
    assert solver == cfg["solver"] and red == cfg["reduce"]
    assert "solver" not in inst and inst["camera"] == cfg["camera"]


def test_paper_example_gives_the_papers_camera():
    cfg = frames.load_instrument(os.path.join(EXAMPLES, "paper-dzc.toml"))
    d = cfg["defaults"]
    cam = CameraModel(focal_mm=d["focal_mm"], pixel_um=d["pixel_x_um"], width=4096,
                      height=4096, **cfg["camera"])
    # F = f / pixel = 600 mm / 9 µm; scale = 206264.806″ / F
    assert cam.focal_px == pytest.approx(600e-3 / 9e-6, rel=1e-12)
    assert cam.scale_arcsec == pytest.approx(206264.806 * 9e-6 / 600e-3, rel=1e-6)


def test_small_field_example_reads_its_capture_programs_header(tmp_path):
    path = os.path.join(EXAMPLES, "small-field-dzc.toml")
    hdr = fits.Header()
    hdr["DATE-BEG"] = "2026-06-01T20:00:00.000"
    hdr["EXPOSURE"] = 2.0
    hdr["TURNTABL"] = 180.0
    hdr["INCL_X"] = 1.5
    hdr["INCL_Y"] = 2.5
    hdr["SITELAT"] = 52.38
    hdr["SITELONG"] = 9.71
    hdr["SITEELEV"] = 50.0
    f = tmp_path / "small.fits"
    fits.PrimaryHDU(np.zeros((32, 32), np.uint16), header=hdr).writeto(f)
    fr = frames.read_frame(str(f), path)
    # GPS tag + half the exposure; UTC = GPS − 18 s in 2026 (independently: TAI − 19 s)
    tai = Time("2026-06-01T20:00:00", scale="tai") + 19.0 * u.s      # TAI = GPS + 19 s
    expect = (tai + 1.0 * u.s).utc
    assert abs((fr.time - expect).sec) < 1e-6
    assert fr.rotation_deg == 180.0
    assert fr.tilt_x_arcsec == pytest.approx(1.5) and fr.tilt_y_arcsec == pytest.approx(-2.5)
    assert fr.focal_mm == 500.0 and fr.pixel_um == (5.86, 5.86)
    assert fr.scale_arcsec == pytest.approx(math.degrees(5.86e-6 / 0.5) * 3600, rel=1e-9)
    assert fr.gain == 0.25 and fr.saturation == 4095.0
    cfg = frames.load_instrument(path)
    cam = CameraModel(focal_mm=fr.focal_mm, pixel_um=5.86, width=1024, height=1024,
                      **cfg["camera"])
    assert cam.theta0_deg == 90.0
    assert 1024 * cam.scale_arcsec / 3600 == pytest.approx(0.69, abs=0.005)   # the field
