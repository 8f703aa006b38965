"""The ``zenith-astrometry`` command line.

Each sub-command lives in ``zenith_astrometry/commands/<name>.py`` with two functions,
``add_arguments(parser)`` and ``run(args) -> int``. Only the module of the sub-command being
run is imported (``zenith-astrometry --help`` imports none), and the modules import the heavy
core lazily, so that ``--help`` stays fast.

Output rules (docs/cli.md): ``--json`` prints exactly one JSON document on stdout; progress
bars, logs and warnings go to stderr (log lines are written above an active progress bar,
never into it); a user error is one line ``zenith-astrometry COMMAND: error: ...`` on stderr
and exit status 2 (under ``--json`` also ``{"error": ..., "command": ...}`` on stdout).

Global options (``-q``, ``-v``, ``--log-level``) are accepted before or after the
sub-command. Our own loggers (``zenith_astrometry.*``) log at INFO by default; every other
logger (numcodecs, matplotlib, dask, ...) at WARNING unless ``-vv`` or
``--log-level NAME=LEVEL`` asks for it.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import sys
import warnings

from zenith_astrometry._version import __version__
from zenith_astrometry.exceptions import ZenithError

#: sub-command name -> (module in zenith_astrometry.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "errors": ("errors", "the paper's error analysis: image-coordinate changes per error factor"),
    "catalog": ("catalog", "the star catalogue tile store: build, info, cone"),
    "stars": ("stars", "stars around a site's geodetic zenith with apparent places"),
    "identify": ("identify", "extract and identify the stars of one frame against the catalogue"),
    "fit-stars": ("fit_stars", "fit the camera model to a star table: station fix, parameters, "
                  "TAN comparison"),
    "reduce": ("reduce", "reduce a cycle of frames: station fix, annotated frames, fix.json"),
    "simulate": ("simulate", "simulated DZC cycles with a known truth (FITS frames + truth.json)"),
    "demo": ("demo", "the main job: simulate a paper-like cycle and reduce it end to end"),
    "annotate": ("annotate", "generic pipeline stage: annotated FITS + SCAMP .head (TPV) and "
                 "astrometry.net .wcs (TAN-SIP) sidecars"),
    "campaign": ("campaign", "many cycles on dask.distributed: per-cycle fixes, table, plot"),
    "calibrate-tilt": ("calibrate_tilt", "tiltmeter scale factors and orientations from a run"),
    "watch": ("watch", "reduce frames as the camera completes them: the running fix and its σ"),
    "combine": ("combine", "night (or station) means of cycle fixes: internal and external "
                "σ, comparison with reference DOV"),
    "resolve": ("resolve", "solve a cycle or campaign again from its stored star tables "
                "(other solver options, --eop final IERS values; no pixels read)"),
}

#: the loggers that are "ours": INFO by default, DEBUG with -v, ERROR with -q
OWN_LOGGERS = ("zenith_astrometry", "zenith_astrometry_banzai")
_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
PROG = "zenith-astrometry"


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error rule: one line on stderr, exit status 2, and under
    ``--json`` the JSON error object on stdout."""

    json_requested = False

    def error(self, message):
        line = f"{self.prog}: error: {message} (see {self.prog} --help)"
        _report(line, self.prog.removeprefix(PROG).strip() or None, _Parser.json_requested)
        raise SystemExit(2)


def _report(line: str, command: str | None, as_json: bool) -> None:
    print(line, file=sys.stderr)
    if as_json:
        from zenith_astrometry.commands import emit_json

        emit_json({"error": line, "command": command})


def _log_level(text: str) -> str:
    name, _, level = text.rpartition("=")
    if level.upper() not in _LEVELS:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected LEVEL or LOGGER=LEVEL, LEVEL one of {', '.join(_LEVELS)}")
    return f"{name}={level.upper()}" if name else level.upper()


def _global_options(parser, prefix: str) -> None:
    """The options every sub-command also accepts (``prefix`` keeps the sub-command's values
    apart from the top level's; they are merged after parsing)."""
    g = parser.add_argument_group("global options (before or after the command)")
    kw = {} if not prefix else {"default": argparse.SUPPRESS}
    g.add_argument("-q", "--quiet", dest=f"{prefix}quiet", action="store_true",
                   help="errors only: no progress bars, no log lines, no text summary "
                        "(the --json document is still printed)", **kw)
    g.add_argument("-v", "--verbose", dest=f"{prefix}verbose", action="count",
                   help="our debug log lines (-vv: every library's too); with -v an error "
                        "also prints its traceback", **({"default": 0} if not prefix else kw))
    g.add_argument("--log-level", dest=f"{prefix}log_level", action="append", type=_log_level,
                   metavar="[LOGGER=]LEVEL",
                   help="level of our log lines (DEBUG, INFO, WARNING, ERROR), or of a named "
                        "library logger, e.g. --log-level distributed=INFO (repeatable)",
                   **({"default": []} if not prefix else kw))


def _command_in(argv: list[str]) -> str | None:
    """The sub-command named in ``argv`` (its first positional word), if any."""
    it = iter(argv)
    for tok in it:
        if tok == "--log-level":
            next(it, None)
        elif tok.startswith("-"):
            continue
        else:
            return tok if tok in COMMANDS else None
    return None


def build_parser(command: str | None = "*") -> argparse.ArgumentParser:
    """The argument parser. ``command`` names the one sub-command whose module is imported
    and whose options are added (``"*"``: all of them; ``None``: none, for the top-level
    ``--help``)."""
    parser = _Parser(
        prog=PROG,
        description="Reduction of digital zenith camera frames to astronomical latitude and "
        "longitude and the deflection of the vertical.",
        epilog=f"'{PROG} COMMAND --help' for the options of a command; docs/cli.md for "
        "every command and JSON key.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    _global_options(parser, "")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        if command not in ("*", name):
            sub.add_parser(name, help=help_text)
            continue
        mod = importlib.import_module(f"zenith_astrometry.commands.{module}")
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        _global_options(p, "sub_")
        p.set_defaults(_module=mod)
    return parser


def _merge_globals(args) -> None:
    args.quiet = bool(args.quiet or getattr(args, "sub_quiet", False))
    args.verbose = int(args.verbose or 0) + int(getattr(args, "sub_verbose", 0) or 0)
    args.log_level = list(args.log_level or []) + list(getattr(args, "sub_log_level", []) or [])
    for k in ("sub_quiet", "sub_verbose", "sub_log_level"):
        if hasattr(args, k):
            delattr(args, k)
    if args.quiet and hasattr(args, "no_progress"):
        args.no_progress = True


class _StderrHandler(logging.Handler):
    """Log records to the current ``sys.stderr``; while a tqdm bar is active, through
    ``tqdm.write`` so that the line goes above the bar instead of into it."""

    def emit(self, record):
        try:
            msg = self.format(record)
            tqdm_mod = sys.modules.get("tqdm")
            if tqdm_mod is not None and getattr(tqdm_mod.tqdm, "_instances", None):
                tqdm_mod.tqdm.write(msg, file=sys.stderr)
            else:
                sys.stderr.write(msg + "\n")
                sys.stderr.flush()
        except Exception:  # pragma: no cover - logging must never raise
            self.handleError(record)


@contextlib.contextmanager
def _logging(args):
    """Our loggers at INFO (DEBUG with -v, ERROR with -q, or --log-level), every other one
    at WARNING (DEBUG with -vv, ERROR with -q, or --log-level NAME=LEVEL); restored after."""
    own = "ERROR" if args.quiet else ("DEBUG" if args.verbose else "INFO")
    other = "ERROR" if args.quiet else ("DEBUG" if args.verbose >= 2 else "WARNING")
    named = {}
    for spec in args.log_level:
        name, _, level = spec.rpartition("=")
        if name:
            named[name] = level
        else:
            own = level
    levels = {"": other, "py.warnings": "ERROR" if args.quiet else "WARNING"}
    levels.update(dict.fromkeys(OWN_LOGGERS, own))
    levels.update(named)
    root = logging.getLogger()
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter(
        "%(levelname)s %(name)s: %(message)s" if args.verbose else "%(levelname)s: %(message)s"))
    saved = {name: logging.getLogger(name or None).level for name in levels}
    for name, level in levels.items():
        logging.getLogger(name or None).setLevel(level)
    root.addHandler(handler)
    try:
        yield
    finally:
        root.removeHandler(handler)
        for name, level in saved.items():
            logging.getLogger(name or None).setLevel(level)


def main(argv: list[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit
    status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    _one_blas_thread()
    _no_huge_page_advice()
    _Parser.json_requested = "--json" in argv
    parser = build_parser(_command_in(argv))
    args = parser.parse_args(argv)
    _merge_globals(args)
    # Warnings go to stderr through logging, never to stdout; the filters and the hook are
    # restored on return, so that a caller's (e.g. pytest's) warning policy is untouched.
    with warnings.catch_warnings(), _logging(args):
        logging.captureWarnings(True)
        if not sys.warnoptions:
            warnings.simplefilter("default")
        saved_format = warnings.formatwarning
        if not args.verbose:  # one line per warning (with -v: where it came from, too)
            warnings.formatwarning = _one_line_warning
        try:
            return _run(args)
        finally:
            warnings.formatwarning = saved_format
            logging.captureWarnings(False)


def process_main(argv: list[str] | None = None):
    """The process entry of ``python -m zenith_astrometry``: :func:`main`, then the end of
    the process without the interpreter's teardown of its modules (0.2–0.3 s after a
    ``reduce``: astropy, scipy, matplotlib freed object by object, for a process that ends
    anyway). The exit handlers run as at any exit (``atexit``: logging's flush, the
    temporary files' clean-up, multiprocessing's children) and stdout/stderr are flushed
    first; a library caller of :func:`main` is untouched."""
    import atexit
    import threading

    rc = main(argv)
    if any(t is not threading.main_thread() and not t.daemon and t.is_alive()
           for t in threading.enumerate()):   # a thread the exit would wait for: as usual
        return rc
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(int(rc or 0))


#: BLAS / OpenMP thread variables set to 1 for a command's process (:func:`_one_blas_thread`)
BLAS_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                    "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def _one_blas_thread() -> None:
    """One BLAS / OpenMP thread per process unless the environment says otherwise.

    The commands parallelise over processes (frames and writing: one per core; Dask
    workers); BLAS threads on top oversubscribe the cores, and the chain's small
    least-squares problems then take tens of times longer on a busy machine (a 1089 × 20
    ``lstsq``: 0.4 ms with one thread, 17 ms with two under load). Only in a fresh process
    (before numpy is loaded: the thread pools are sized then), so a caller's process
    (tests, a notebook) keeps its settings; worker processes inherit the variables."""
    if "numpy" in sys.modules:
        return
    for name in BLAS_THREAD_VARS:
        os.environ.setdefault(name, "1")


def _no_huge_page_advice() -> None:
    """numpy's advice to the kernel to back large arrays by transparent huge pages off
    (``NUMPY_MADVISE_HUGEPAGE=0``) unless the environment says otherwise.

    With the kernel's ``defrag`` set to ``madvise`` (a common default), a fault in an
    advised region compacts memory on the spot: the first touch of a frame's 64 MiB arrays
    then takes from 0.04 s to more than 2 s, in system time (docs/benchmarks.md: an 8-frame
    ``reduce`` 9.0–10.2 s with the advice, 7.7 s without; system time 3.9–5.7 → 1.7 s).
    Only in a fresh process (numpy reads the variable when it loads); worker processes
    inherit it, and :func:`zenith_astrometry.chain.worker_init` turns the advice off in the
    chain's workers of a library caller."""
    if "numpy" in sys.modules:
        return
    os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """A warning as one log line: its category and the first line of its message (a
    library's warning would otherwise bring its file, line and source text along)."""
    text = str(message).strip().splitlines()
    return f"{category.__name__}: {text[0] if text else ''}"


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        text = f"{exc.strerror}: {where}" if where else exc.strerror
    else:
        text = str(exc)
    # One line: a wrapped library message may span several (e.g. astropy's format list).
    lines = text.strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def _run(args) -> int:
    import time

    json_out = bool(getattr(args, "json", False))
    log = logging.getLogger("zenith_astrometry.cli")
    log.debug("%s %s %s; Python %s", PROG, __version__, args.command, sys.version.split()[0])
    t0 = time.perf_counter()
    try:
        if getattr(args, "config", None):  # the instrument file, checked once before any frame
            from zenith_astrometry.frames import load_instrument

            load_instrument(args.config)
        if args.quiet and not json_out:
            with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):
                rc = int(args._module.run(args) or 0)
        else:
            rc = int(args._module.run(args) or 0)
    except (ZenithError, OSError, ValueError) as exc:
        if args.verbose:
            log.debug("traceback of the error below", exc_info=exc)
        _report(f"{PROG} {args.command}: error: {_one_line(exc)}", args.command, json_out)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    log.debug("%s finished after %.2f s with status %d", args.command,
              time.perf_counter() - t0, rc)
    return rc

if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
