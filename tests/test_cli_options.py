"""The command line's global options, log policy, error edge and version (docs/cli.md)."""

import glob
import io
import json
import logging
import math
import os
import re
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from astropy.io import fits

from zenith_astrometry import cli
from zenith_astrometry._version import __version__
from zenith_astrometry.cli import COMMANDS, main

ROOT = os.path.join(os.path.dirname(__file__), "..")
LOG_LINE = re.compile(r"^(DEBUG|INFO|WARNING|ERROR|CRITICAL) (\S+): ")


def test_version_has_one_source(capsys):
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as fh:
        pp = tomllib.load(fh)
    assert "version" not in pp["project"] and "version" in pp["project"]["dynamic"]
    assert pp["tool"]["setuptools"]["dynamic"]["version"] == {
        "attr": "zenith_astrometry._version.__version__"}
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"zenith-astrometry {__version__}"


def test_help_imports_no_command_module():
    """The top-level --help builds the parser without importing any sub-command module (nor
    numpy): the property behind a fast --help (timed in benchmarks, never here)."""
    code = ("import sys, zenith_astrometry.cli as c\n"
            "c.build_parser(c._command_in(['--help'])).format_help()\n"
            "mods = [m for m in sys.modules if m.startswith('zenith_astrometry.commands.')"
            " or m.split('.')[0] in ('numpy', 'astropy', 'scipy', 'matplotlib')]\n"
            "print(mods)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout
    assert out.strip() == "[]"


def test_global_options_before_and_after_the_command():
    p = cli.build_parser("reduce")
    a = p.parse_args(["-v", "reduce", "f.fits", "--out", "o", "-v", "--log-level",
                      "numcodecs=debug", "-q"])
    cli._merge_globals(a)
    assert a.verbose == 2 and a.quiet and a.no_progress
    assert a.log_level == ["numcodecs=DEBUG"]
    a = p.parse_args(["--log-level", "warning", "reduce", "f.fits", "--out", "o"])
    cli._merge_globals(a)
    assert a.verbose == 0 and not a.quiet and not a.no_progress and a.log_level == ["WARNING"]
    assert cli._command_in(["--log-level", "DEBUG", "-v", "annotate", "x"]) == "annotate"


def _failing_argv(name, tmp_path):
    """An invocation of each command that fails with a user error."""
    missing = str(tmp_path / "missing.fits")
    bad_table = tmp_path / "bad.csv"
    bad_table.write_text("not\na star table\n")
    out = str(tmp_path / "out")
    return {
        "errors": ["errors", "--cases", "no_such_case"],
        "catalog": ["catalog", "info", "--store", str(tmp_path / "no-store")],
        "stars": ["stars", "--site", "1,2", "--time", "2024-01-01T00:00:00", "--radius", "1"],
        "identify": ["identify", missing],
        "fit-stars": ["fit-stars", str(bad_table)],
        "reduce": ["reduce", missing, "--out", out],
        "simulate": ["simulate", "--out", out, "--seed", "-1"],
        "demo": ["demo", "--out", out, "--size", "-5"],
        "annotate": ["annotate", missing, "--out", out, "--radec", "nonsense"],
        "campaign": ["campaign", str(tmp_path / "no-such-folder"), "--out", out,
                     "--workers", "0"],
        "calibrate-tilt": ["calibrate-tilt", str(bad_table)],
        "watch": ["watch", str(tmp_path / "no-such-folder"), "--out", out],
        "resolve": ["resolve", str(tmp_path / "no-such-folder"), "--out", out],
        "combine": ["combine", str(tmp_path / "no-such-folder")],
    }[name]


def _status(argv):
    """main's exit status; an option refused by argparse (e.g. ``--seed -1``, checked by
    its type) exits through SystemExit with the same one-line rule."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_command_failure_is_one_line_and_a_json_error(name, tmp_path, capsys):
    argv = _failing_argv(name, tmp_path)
    assert _status(argv) == 2
    cap = capsys.readouterr()
    assert cap.out == ""                                    # text mode: nothing on stdout
    # the error is the last line, and the only one (warnings and progress may come before)
    lines = [ln for ln in re.split(r"[\r\n]", cap.err) if ": error:" in ln]
    assert len(lines) == 1 and lines[0].startswith(f"zenith-astrometry {name}: error: ")
    assert cap.err.endswith(lines[0] + "\n")
    assert "Traceback" not in cap.err
    assert _status([*argv, "--json"]) == 2
    cap = capsys.readouterr()
    assert json.loads(cap.out) == {"error": lines[0], "command": name}
    assert cap.err.endswith(lines[0] + "\n")


def test_usage_error_is_one_line_and_a_json_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reduce", "--json"])                           # --out is missing
    assert exc.value.code == 2
    cap = capsys.readouterr()
    line = cap.err.strip()
    assert "\n" not in line and line.startswith("zenith-astrometry reduce: error: ")
    assert "--out" in line
    assert json.loads(cap.out) == {"error": line, "command": "reduce"}


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device", "/data/out"),
                                 ValueError("a library's complaint\nover two lines")])
def test_os_and_value_errors_are_caught_at_the_edge(exc, monkeypatch, capsys):
    from zenith_astrometry.commands import stars

    def boom(args):
        raise exc

    monkeypatch.setattr(stars, "run", boom)
    argv = ["stars", "--site", "1,2,3", "--time", "2024-01-01", "--radius", "1"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    expected = ("No space left on device: /data/out" if isinstance(exc, OSError)
                else "a library's complaint")
    assert err.strip() == f"zenith-astrometry stars: error: {expected}"
    assert main([*argv, "-v"]) == 2                        # -v: the traceback as well
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().endswith(f"stars: error: {expected}")


def test_log_lines_go_above_an_active_progress_bar(capsys):
    """A warning logged while a tqdm bar is shown gets a line of its own, not the bar's."""
    from tqdm import tqdm

    args = cli.build_parser("stars").parse_args(["stars", "--site", "1,2,3", "--time", "x",
                                                 "--radius", "1"])
    cli._merge_globals(args)
    with cli._logging(args):
        with tqdm(total=3, desc="frames", file=sys.stderr) as bar:
            bar.update(1)
            logging.getLogger("zenith_astrometry.test").warning("frame 2 skipped")
            bar.update(2)
    err = capsys.readouterr().err
    assert "WARNING: frame 2 skipped" in re.split(r"[\r\n]", err)


def test_third_party_loggers_stay_at_warning(capsys):
    args = cli.build_parser("stars").parse_args(["stars", "--site", "1,2,3", "--time", "x",
                                                 "--radius", "1", "-v"])
    cli._merge_globals(args)
    with cli._logging(args):
        logging.getLogger("numcodecs").debug("third-party debug")
        logging.getLogger("matplotlib.font_manager").info("third-party info")
        logging.getLogger("distributed").warning("third-party warning")
        logging.getLogger("zenith_astrometry.reduce").debug("our debug")
    err = capsys.readouterr().err.splitlines()
    assert err == ["WARNING distributed: third-party warning",
                   "DEBUG zenith_astrometry.reduce: our debug"]
    args.log_level, args.verbose = ["numcodecs=DEBUG", "ERROR"], 0
    with cli._logging(args):
        logging.getLogger("numcodecs").debug("asked for")
        logging.getLogger("zenith_astrometry.reduce").warning("below ERROR")
    assert capsys.readouterr().err.splitlines() == ["DEBUG: asked for"]
    assert logging.getLogger("numcodecs").level == logging.NOTSET     # restored


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    """Four frames (0°, 90°, 180°, 270°) of a small paper-like cycle with its star field."""
    from zenith_astrometry.simulate import scenario, simulate_cycle, synthetic_star_field

    root = tmp_path_factory.mktemp("cycle")
    sc = scenario("paper", size=400, keep="scale", positions=8, direction="cw")
    cat = synthetic_star_field(sc, seed=1, density_deg2=1500, mag_min=7)
    simulate_cycle(sc, str(root / "frames"), seed=3, stars=cat, workers=1, progress=False)
    cat.write(str(root / "cat.ecsv"))
    return root, sorted(glob.glob(str(root / "frames" / "frame_*.fits")))[0:7:2]


def test_reduce_quiet_prints_nothing_but_errors(cycle, capsys):
    root, frames = cycle
    bad = root / "broken.fits"
    bad.write_bytes(b"this is not FITS")                     # a warning without -q
    argv = ["reduce", *frames, str(bad), "--out", str(root / "q"), "--catalog",
            str(root / "cat.ecsv"), "--config", os.path.join(ROOT, "examples", "paper-dzc.toml")]
    assert main([*argv, "-q"]) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
    assert os.path.isfile(root / "q" / "fix.json")
    assert main(["-q", "reduce", str(bad), "--out", str(root / "q2")]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and len(cap.err.strip().splitlines()) == 1
    assert cap.err.startswith("zenith-astrometry reduce: error: ")


def test_reduce_verbose_shows_only_our_lines(cycle):
    """-v in a fresh process (where matplotlib and the others would log at DEBUG): every
    log line below WARNING is ours."""
    root, frames = cycle
    env = {**os.environ, "PYTHONPATH": os.path.abspath(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-m", "zenith_astrometry", "reduce", *frames, "--out",
         str(root / "v"), "--catalog", str(root / "cat.ecsv"), "--no-progress", "-v"],
        capture_output=True, text=True, env=env, cwd=str(root))
    assert proc.returncode == 0, proc.stderr
    logs = [LOG_LINE.match(line) for line in proc.stderr.splitlines()]
    ours = [m for m in logs if m and m.group(2).startswith("zenith_astrometry")]
    theirs = [m.string for m in logs
              if m and not m.group(2).startswith("zenith_astrometry")
              and m.group(1) in ("DEBUG", "INFO")]
    assert theirs == []
    assert any(m.group(1) == "DEBUG" for m in ours)
    assert "frame(s) fitted" in proc.stdout


def test_readme_python_example_runs(tmp_path, monkeypatch):
    """The README's Python example, run as it stands, recovers the simulated station."""
    with open(os.path.join(ROOT, "README.md")) as fh:
        text = fh.read()
    section = text.split("## From Python", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(tmp_path)
    ns = {}
    with io.StringIO() as buf:
        monkeypatch.setattr(sys, "stdout", buf)
        exec(compile(code, "README.md", "exec"), ns)
        printed = buf.getvalue()
    assert "Φ = " in printed and "ξ = " in printed
    st, truth = ns["st"], ns["cycle"].truth["station"]
    assert abs(st["lat_deg"] - truth["lat_deg"]) * 3600 < 4 * st["sigma_lat_arcsec"]
    dlon = (st["lon_deg"] - truth["lon_deg"]) * 3600 * math.cos(math.radians(truth["lat_deg"]))
    assert abs(dlon) < 4 * st["sigma_lon_arcsec"]
    assert np.isfinite(ns["dov"]["xi_arcsec"])
    assert fits.getheader(ns["res"].doc["frames"][0]["annotated"])["NAXIS"] == 2
