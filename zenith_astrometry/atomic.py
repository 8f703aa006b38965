"""Atomic output: files (temporary file + ``os.replace``) and folders (transactions).

Files: a reader (or a crash) never sees a half-written file; on any error the temporary
file is removed and the target is left as it was. Used for every output the package writes.

Folders (:func:`output_folder`): a run checks its output folder before computing anything
(:func:`check_output_folder`), takes an ``flock`` beside it (a second writer is refused),
writes into a temporary folder beside it and moves the results in at the end, replacing an
earlier run's folder as a whole; an interrupted or failed run leaves the folder exactly as it
was. A marker file (:data:`MARKER`) says which run wrote a folder; a folder holding another
run's results is replaced only with ``overwrite``, one holding files of anything else never.
Interrupt points for tests: :func:`checkpoint`. docs/reliability.md.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

from zenith_astrometry.exceptions import InputError

__all__ = [
    "MARKER",
    "Interrupted",
    "OutputTransaction",
    "atomic_path",
    "check_output_file",
    "check_output_folder",
    "check_writable",
    "checkpoint",
    "folder_lock",
    "json_text",
    "jsonable",
    "output_folder",
    "read_marker",
    "savefig",
    "write_bytes",
    "write_json",
    "write_table",
    "write_text",
]


@contextlib.contextmanager
def atomic_path(path, suffix: str = ".tmp", mode: int = 0o644, fsync: bool = False):
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    The folder is created if needed. ``mode`` is the permission of the final file (mkstemp
    makes 0600 files); ``fsync`` flushes the data to disk before the rename.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path)) or "."
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=suffix,
                                   dir=folder)
    except OSError as exc:  # name the file asked for, not a temporary name
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, mode)
        if fsync:
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def write_bytes(path, data: bytes, fsync: bool = False) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path, fsync=fsync) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)


def savefig(fig, path, dpi: int = 110, close: bool = True) -> None:
    """Save a matplotlib figure as PNG atomically (and close it)."""
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    finally:
        if close:
            import matplotlib.pyplot as plt

            plt.close(fig)


# --------------------------------------------------------------------------------------------
# output folders as transactions
# --------------------------------------------------------------------------------------------
#: the marker file saying which run wrote a folder (command, run id, times, version)
MARKER = ".zenith-run.json"
#: suffix of the lock file beside an output folder (``.<name>.zenith-lock``)
LOCK_SUFFIX = ".zenith-lock"
#: infix of the temporary folder beside an output folder (``.<name>.zenith-tmp-XXXX``)
TMP_INFIX = ".zenith-tmp-"
#: the environment variable naming a step at which to interrupt (tests: deterministic
#: interrupts, ``STEP`` or ``STEP:SIGNAL``, e.g. ``write:SIGTERM``; see :func:`checkpoint`)
INTERRUPT_ENV = "ZENITH_ASTROMETRY_INTERRUPT"
#: bytes kept free beyond the expected output
FREE_MARGIN = 1 << 20


class Interrupted(KeyboardInterrupt):
    """SIGTERM (or SIGINT) received inside an output transaction: raised so that the
    transaction's clean-up runs (the previous results stay as they were)."""

    def __init__(self, signum=signal.SIGINT):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum


def checkpoint(step: str) -> None:
    """A named point where a test can interrupt the run deterministically.

    With ``ZENITH_ASTROMETRY_INTERRUPT=STEP`` (or ``STEP:SIGINT``, ``STEP:SIGTERM``,
    ``STEP:SIGKILL``) in the environment, reaching ``STEP`` raises KeyboardInterrupt (or
    sends the signal to this process). Steps of an output transaction: ``compute`` (the
    folder is checked and locked, nothing computed yet), ``write`` (the first outputs are
    in the temporary folder), ``commit`` (all outputs written, before the move); writers
    may add their own (``campaign``: ``extract``, after each frame's extraction).
    """
    want = os.environ.get(INTERRUPT_ENV)
    if not want:
        return
    name, _, sig = want.partition(":")
    if name != step:
        return
    if not sig:
        raise KeyboardInterrupt(f"{INTERRUPT_ENV}={want}")
    os.kill(os.getpid(), getattr(signal, sig.upper()))
    if sig.upper() != "SIGKILL":
        time.sleep(0.05)  # let the handler run before the next statement


def _error(msg):
    return InputError(msg)


def _nearest_existing(p: Path) -> Path:
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def read_marker(folder) -> dict | None:
    """The marker of an output folder (which run wrote it), or None."""
    try:
        with open(os.path.join(folder, MARKER), encoding="utf-8") as fh:
            doc = json.load(fh)
        return doc if isinstance(doc, dict) else None
    except (OSError, ValueError):
        return None


def check_writable(folder, *, expected_bytes: int = 0, beside: bool = False,
                   what: str = "the output folder") -> Path:
    """A folder that exists or can be created, where a file can be created (``beside``:
    in its parent, where a transaction's temporary folder goes) and ``expected_bytes``
    (+ 1 MiB) are free. Cheap: call it before any computation. Returns the absolute path;
    raises a one-line InputError."""
    p = Path(os.path.abspath(os.fspath(folder)))
    if p.exists() and not p.is_dir():
        raise _error(f"{what} {p} exists and is not a folder")
    if beside and p == p.parent:
        raise _error(f"{what} {p} is a file-system root; choose a sub-folder")
    base = _nearest_existing(p.parent if beside or not p.exists() else p)
    if not base.is_dir():
        raise _error(f"{what} {p} cannot be created: {base} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{p.name}.zenith-probe-", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise _error(f"cannot write {what} {p}: {exc.strerror or exc} ({base})") from None
    free = shutil.disk_usage(base).free
    need = int(expected_bytes) + FREE_MARGIN
    if free < need:
        raise _error(f"not enough space for {what} {p}: about {need / 1e6:.1f} MB needed, "
                     f"{free / 1e6:.1f} MB free")
    return p


def check_output_file(path, *, what: str = "the output file", inputs=(),
                      expected_bytes: int = 0) -> Path:
    """Check an output file's path before any computation (cheap; one-line InputError):
    not a folder, its parent folder exists, a file can be created there (and
    ``expected_bytes`` + 1 MiB are free: :func:`check_writable`), and it is none of
    ``inputs`` (writing it would replace an input). Returns the absolute path."""
    p = Path(os.path.abspath(os.fspath(path)))
    if p.is_dir():
        raise _error(f"{what} {p} is a folder, not a file")
    if not p.parent.is_dir():
        raise _error(f"{what} {p} cannot be written: its folder {p.parent} does not exist")
    for i in inputs:
        if i is None:
            continue
        try:  # the same file by any name (a link, another path)
            same = os.path.exists(i) and p.exists() and os.path.samefile(p, i)
        except OSError:
            same = False
        if same or os.path.realpath(p) == os.path.realpath(os.fspath(i)):
            raise _error(f"{what} {p} is an input; choose another name (inputs are never "
                         "overwritten)")
    check_writable(p.parent, expected_bytes=expected_bytes, what=what)
    if p.exists() and not os.access(p, os.W_OK):
        raise _error(f"cannot write {what} {p}: permission denied")
    return p


def check_output_folder(out_dir, *, expected_bytes: int = 0, overwrite: bool = False,
                        owner: str = "zenith-astrometry", inputs=(),
                        _holding_lock: bool = False) -> Path:
    """Check an output folder before any computation (cheap; raises one-line InputError).

    - it is a folder or can be created (its nearest existing ancestor is a folder);
    - a file can be created beside it (where the transaction's temporary folder goes);
    - the file system has ``expected_bytes`` (+ 1 MiB) free;
    - no input lies inside it (replacing it would delete the input);
    - no other run holds its lock (:func:`folder_lock`);
    - if it holds files, a marker says zenith-astrometry wrote them and ``overwrite`` is
      given (files written by anything else are never replaced).

    Returns the absolute path.
    """
    link = Path(os.path.abspath(os.fspath(out_dir)))
    if link.is_symlink():
        # a link to the output folder: the transaction is the target's (replacing the
        # link by a folder would leave the target's old results and a stray link behind)
        out_dir = os.path.realpath(link)
    p = check_writable(out_dir, expected_bytes=expected_bytes, beside=True)
    real = Path(os.path.realpath(p))
    for f in inputs:
        fa = Path(os.path.abspath(os.fspath(f)))
        far = Path(os.path.realpath(fa))
        if fa == p or p in fa.parents or far == real or real in far.parents:
            raise _error(f"the input {f} lies inside the output folder {p}; choose another "
                         "output folder")
    if not _holding_lock:
        _probe_lock(p)
    if p.is_dir():
        entries = [e for e in os.listdir(p)]
        if entries:
            marker = read_marker(p)
            if marker is None:
                raise _error(f"the output folder {p} holds {len(entries)} file(s) not written "
                             "by zenith-astrometry; choose a new or empty folder")
            if not overwrite:
                raise _error(f"the output folder {p} holds the results of "
                             f"`{marker.get('command', '?')}` (run {marker.get('run_id', '?')}"
                             f", {marker.get('finished', '?')}); give --overwrite to replace "
                             "them")
    return p


def _lock_path(p: Path) -> Path:
    return p.parent / f".{p.name}{LOCK_SUFFIX}"


def _busy(p: Path, who: str):
    return _error(f"another run ({who or 'zenith-astrometry'}) is writing the output folder "
                  f"{p}; wait for it or choose another folder")


def _probe_lock(p: Path) -> None:
    """Refuse at once if another process holds the folder's lock (without taking it)."""
    lp = _lock_path(p)
    try:
        fd = os.open(lp, os.O_RDONLY)
    except OSError:
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _busy(p, os.pread(fd, 200, 0).decode("utf-8", "replace").strip()) from None
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


@contextlib.contextmanager
def folder_lock(out_dir, owner: str = "zenith-astrometry"):
    """Exclusive non-blocking ``flock`` on ``.<name>.zenith-lock`` beside ``out_dir``: a
    second writer is refused with one line. The kernel releases it when the process ends
    (even by SIGKILL), so nothing stale is left."""
    p = Path(os.path.abspath(os.fspath(out_dir)))
    p.parent.mkdir(parents=True, exist_ok=True)
    lp = _lock_path(p)
    for _ in range(10):
        fd = os.open(lp, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                who = os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
            except OSError:
                who = ""
            os.close(fd)
            raise _busy(p, who) from None
        except BaseException:
            os.close(fd)
            raise
        # the file may have been removed by the run that held it just before we locked
        # it: then the lock is on a name nobody else sees, and we take the new file
        try:
            same = os.stat(lp).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    else:  # pragma: no cover - ten races in a row
        raise _busy(p, "")
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{owner}, pid {os.getpid()}".encode(), 0)
        yield lp
    finally:
        # nothing left beside the folder: the lock file is removed while still held (a
        # run waiting on the old file sees it gone and retries on a new one, above)
        with contextlib.suppress(OSError):
            if os.stat(lp).st_ino == os.fstat(fd).st_ino:
                os.unlink(lp)
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        os.close(fd)


@contextlib.contextmanager
def _signals_as_interrupt():
    """SIGTERM raises :class:`Interrupted` (main thread only), so clean-up code runs."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Interrupted(signum)

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two folders atomically (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    if sys.platform != "linux":
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    if rc != 0:
        err = ctypes.get_errno()
        if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
            return False
        raise OSError(err, os.strerror(err), str(b))
    return True


def _relocate_json(tmp: Path, final: Path) -> None:
    """JSON files written in the temporary folder that name it get the final folder."""
    old, new = str(tmp), str(final)
    pairs = [(old, new), (json.dumps(old)[1:-1], json.dumps(new)[1:-1])]
    for dirpath, _, names in os.walk(tmp):
        for n in names:
            if not n.endswith(".json"):
                continue
            fp = os.path.join(dirpath, n)
            with open(fp, encoding="utf-8") as fh:
                text = fh.read()
            changed = text
            for a, b in pairs:
                changed = changed.replace(a, b)
            if changed != text:
                write_text(fp, changed)


class OutputTransaction:
    """An output folder being written: write into :attr:`path`; committed at the end.

    Attributes
    ----------
    path : the temporary folder (beside the final one) to write into.
    final : the output folder the results will be moved to.
    owner : the command that writes (for the marker and the lock).
    run_id : a random id of this run (in the marker).
    """

    def __init__(self, path: Path, final: Path, owner: str, run_id: str):
        self.path, self.final, self.owner, self.run_id = path, final, owner, run_id
        self.started = _now()

    def final_path(self, p) -> str:
        """Where a file written at ``p`` (inside :attr:`path`) will be after the commit."""
        rel = os.path.relpath(os.path.abspath(os.fspath(p)), self.path)
        return str(self.final / rel) if rel != "." else str(self.final)

    def checkpoint(self, step: str) -> None:
        """:func:`checkpoint` (interrupt points for tests)."""
        checkpoint(step)

    def _marker(self) -> dict:
        from zenith_astrometry._version import __version__

        return {"command": self.owner, "run_id": self.run_id, "started": self.started,
                "finished": _now(), "software": f"zenith_astrometry {__version__}",
                "pid": os.getpid()}


def _now() -> str:
    import datetime as dt

    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def _remove_stale(p: Path) -> None:
    """Temporary folders of killed runs of this output folder (only under its lock)."""
    prefix = f".{p.name}{TMP_INFIX}"
    with contextlib.suppress(OSError):
        for e in os.scandir(p.parent):
            if e.name.startswith(prefix) and e.is_dir(follow_symlinks=False):
                shutil.rmtree(e.path, ignore_errors=True)


@contextlib.contextmanager
def output_folder(out_dir, *, overwrite: bool = False, expected_bytes: int = 0,
                  owner: str = "zenith-astrometry", inputs=(), lock: bool = True):
    """An output folder written as one transaction.

    ``with output_folder(out, overwrite=False, expected_bytes=N, owner="reduce") as tx:``
    checks the folder (:func:`check_output_folder`), takes its lock (:func:`folder_lock`;
    ``lock=False`` inside a folder a caller already holds), yields an
    :class:`OutputTransaction` whose ``path`` is a fresh temporary folder beside ``out``,
    and on success writes the marker (:data:`MARKER`) and moves the temporary folder to
    ``out``, replacing an earlier folder as a whole (an atomic exchange on Linux). On any
    error or interrupt (SIGINT; SIGTERM is turned into :class:`Interrupted` meanwhile) the
    temporary folder is removed and ``out`` is exactly as it was. A SIGKILL leaves only the
    temporary folder, removed by the next run.
    """
    p = check_output_folder(out_dir, expected_bytes=expected_bytes, overwrite=overwrite,
                            owner=owner, inputs=inputs)
    import secrets

    with contextlib.ExitStack() as stack:
        if lock:
            stack.enter_context(folder_lock(p, owner))
            # re-checked under the lock: another run may have finished meanwhile
            p = check_output_folder(p, expected_bytes=expected_bytes, overwrite=overwrite,
                                    owner=owner, inputs=inputs, _holding_lock=True)
            _remove_stale(p)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{p.name}{TMP_INFIX}", dir=p.parent))
        tx = OutputTransaction(tmp, p, owner, secrets.token_hex(6))
        try:
            with _signals_as_interrupt():
                checkpoint("compute")
                yield tx
                checkpoint("commit")
                _relocate_json(tmp, p)
                write_text(tmp / MARKER, json.dumps(tx._marker(), indent=1) + "\n")
                os.chmod(tmp, 0o755)
                if p.is_dir() and os.listdir(p):
                    if _exchange(tmp, p):
                        shutil.rmtree(tmp, ignore_errors=True)
                    else:
                        old = tmp.with_name(tmp.name + "-old")
                        os.rename(p, old)
                        os.rename(tmp, p)
                        shutil.rmtree(old, ignore_errors=True)
                else:
                    if p.is_dir():
                        os.rmdir(p)
                    os.rename(tmp, p)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# strict JSON and tables
# --------------------------------------------------------------------------------------------

def jsonable(obj):
    """``obj`` with numpy scalars/arrays turned into Python values and non-finite floats
    into None, so that it serialises as strict JSON (RFC 8259: no NaN, no Infinity)."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    return obj


def json_text(doc, indent: int | None = 1) -> str:
    """One strict JSON document (see :func:`jsonable`), newline-terminated."""
    return json.dumps(jsonable(doc), allow_nan=False, indent=indent) + "\n"


def write_json(path, doc, indent: int | None = 1) -> None:
    """Write ``doc`` as strict JSON to ``path`` atomically."""
    write_text(path, json_text(doc, indent=indent))


def write_table(table, path, format: str) -> None:
    """Write an astropy Table to ``path`` atomically in ``format`` (e.g. ``"ascii.ecsv"``)."""
    ext = os.path.splitext(os.fspath(path))[1] or ".tmp"
    with atomic_path(path, suffix=ext) as tmp:
        table.write(tmp, format=format, overwrite=True)
