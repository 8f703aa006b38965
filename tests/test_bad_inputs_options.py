"""Numeric command-line options (docs/reliability.md, "Options"): every numeric option of
every command is typed by :func:`zenith_astrometry.commands.number` (a finite value inside
its range), so that nonsense (``--max-gap -1``, ``--workers nan``, ``--scale 0``) is refused
by argparse with one line and exit status 2 before any work, never silently used.
"""

import argparse
import json

import pytest

from zenith_astrometry.cli import COMMANDS, build_parser, main


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                for sname, ssub in _subparsers(sub):
                    yield f"{name} {sname}", ssub


def _numeric_actions():
    parser = build_parser("*")
    out = []
    for name, sub in _subparsers(parser):
        for a in sub._actions:
            if a.type is not None and getattr(a.type, "__name__", "") in ("number", "integer"):
                out.append((name, a))
    return out


def test_no_numeric_option_is_an_unchecked_float_or_int():
    parser = build_parser("*")
    bare = [(name, a.option_strings or a.dest) for name, sub in _subparsers(parser)
            for a in sub._actions if a.type in (float, int) and not a.choices]
    assert bare == []
    assert len(_numeric_actions()) >= 50  # the sweep covers every command's options


def _argv(command, action, value):
    """A command line with ``value`` for the option (positional arguments filled in)."""
    words = command.split()
    parser = build_parser(words[0])
    sub = dict(_subparsers(parser))[command]
    action = next(a for a in sub._actions if a.dest == action.dest)
    argv = list(words)
    for a in sub._actions:
        if a.option_strings or a.dest == "help":
            continue
        if isinstance(a, argparse._SubParsersAction):
            continue
        n = a.nargs if isinstance(a.nargs, int) else 1
        argv += ["1"] * n
    for a in sub._actions:  # required options other than the one tested
        if a.required and a.option_strings and a is not action:
            argv += [a.option_strings[0], "1"]
    n = action.nargs if isinstance(action.nargs, int) else 1
    if action.option_strings:
        argv += [f"{action.option_strings[0]}={value}"] if n == 1 else \
            [action.option_strings[0], *([value] * n)]
    else:
        # a positional number: replace one of the fillers
        pos = [a for a in sub._actions if not a.option_strings
               and not isinstance(a, argparse._SubParsersAction) and a.dest != "help"]
        i = len(words) + pos.index(action)
        argv[i] = value
    return argv


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "-1e300", "1e300", "many"])
def test_every_numeric_option_refuses_nonsense_with_one_line(value, capsys):
    seen = 0
    for command, action in _numeric_actions():
        if not action.option_strings and value.startswith("-"):
            continue  # a positional "-inf" is an option for argparse
        argv = _argv(command, action, value)
        with pytest.raises(SystemExit) as exc:
            main([*argv, "--json"])
        assert exc.value.code == 2, argv
        cap = capsys.readouterr()
        lines = [ln for ln in cap.err.splitlines() if ln.strip()]
        assert len(lines) == 1, (argv, lines)
        name = action.option_strings[0] if action.option_strings else action.dest
        assert f"argument {name}" in lines[0] and "Traceback" not in cap.err, lines
        assert json.loads(cap.out)["error"] == lines[0]
        seen += 1
    assert seen >= 45


@pytest.mark.parametrize("argv,needle", [
    (["campaign", "d", "--out", "o", "--max-gap", "-1"], "'-1' is not a number in (0, 1e+07] s"),
    (["campaign", "d", "--out", "o", "--max-gap", "0"], "--max-gap"),
    (["campaign", "d", "--out", "o", "--workers", "-1"], "'-1' is not an integer in [0, 1024]"),
    (["campaign", "d", "--out", "o", "--workers", "1.5"], "--workers"),
    (["reduce", "f", "--out", "o", "--workers", "0"], "'0' is not an integer in [1, 1024]"),
    (["identify", "f", "--scale", "0"], "--scale: '0' is not a number in (0, 3600]"),
    (["identify", "f", "--scale-tolerance", "1"], "--scale-tolerance"),
    (["identify", "f", "--radius", "-2"], "--radius"),
    (["identify", "f", "--focal-mm", "0"], "(0, 100000] mm"),  # the header's own range
    (["identify", "f", "--sip-order", "0"], "--sip-order"),
    (["identify", "f", "--threshold", "-5"], "--threshold"),
    (["identify", "f", "--mag-limit", "99"], "--mag-limit"),
    (["annotate", "f", "--out", "o", "--tpv-order", "8"], "--tpv-order"),
    (["fit-stars", "t", "--clip", "0"], "--clip"),
    (["fit-stars", "t", "--lat", "91"], "--lat"),
    (["fit-stars", "t", "--prior-scale", "-1"], "--prior-scale"),
    (["fit-stars", "t", "--frame-sigma", "-0.1"], "--frame-sigma"),
    (["watch", "d", "--out", "o", "--target-sigma", "0"], "--target-sigma"),
    (["watch", "d", "--out", "o", "--poll", "0"], "--poll"),
    (["watch", "d", "--out", "o", "--max-frames", "0"], "--max-frames"),
    (["calibrate-tilt", "t", "--reading-sigma", "0"], "--reading-sigma"),
    (["stars", "--site", "1,2,3", "--time", "2024-01-01", "--radius", "0"], "--radius"),
    (["catalog", "cone", "10", "95", "1"], "argument dec"),
    (["simulate", "--out", "o", "--size", "8"], "--size"),
    (["demo", "--out", "o", "--seed", "-1"], "--seed"),
    (["errors", "--n-synthetic", "0"], "--n-synthetic"),
])
def test_nonsensical_options_named(argv, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err, err


@pytest.mark.parametrize("argv,needle", [
    (["stars", "--site", "nan,9,50", "--time", "2024-01-01", "--radius", "1"], "finite"),
    (["stars", "--site", "52,9", "--time", "2024-01-01", "--radius", "1"], "LAT,LON,HEIGHT"),
    (["stars", "--site", "52,9,1e9", "--time", "2024-01-01", "--radius", "1"], "height"),
    (["stars", "--site", "52,9,50", "--time", "2024-01-01", "--radius", "1",
      "--refraction", "1010,10,60,0.55"], "humidity = 60 is not in [0, 1]"),
    (["stars", "--site", "52,9,50", "--time", "2024-01-01", "--radius", "1",
      "--refraction=-5,10,0.5,0.55"], "--refraction pressure"),
])
def test_comma_separated_options_are_checked(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err, err


def test_the_helper_gives_typed_values():
    from zenith_astrometry.commands import number

    assert number(0, integer=True)("3") == 3 and isinstance(number(0, integer=True)("3"), int)
    assert number(0, 1, open_low=True)("0.5") == 0.5
    with pytest.raises(argparse.ArgumentTypeError, match="not a number > 0"):
        number(0, open_low=True)("0")
    with pytest.raises(argparse.ArgumentTypeError, match=r"in \(0, 100000\] mm"):
        number(field="focal_mm")("0")
    assert len(COMMANDS) >= 12
