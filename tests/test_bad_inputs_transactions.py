"""Output folders as transactions (zenith_astrometry.atomic.output_folder): checked before any
computation, previous results intact after an interrupt or a failure at every step, a second
writer refused, a full disk reported in one line (docs/reliability.md)."""

import hashlib
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from zenith_astrometry import atomic
from zenith_astrometry.exceptions import InputError


def _tree(root):
    out = {}
    for d, _, names in os.walk(root):
        for n in names:
            p = os.path.join(d, n)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def _write_run(out, text, overwrite=False, n=3):
    with atomic.output_folder(out, overwrite=overwrite, owner="test") as tx:
        for i in range(n):
            atomic.write_text(tx.path / f"f{i}.txt", f"{text} {i}")
            tx.checkpoint("write")
    return out


@pytest.fixture
def previous(tmp_path):
    """An output folder holding a previous run's results."""
    out = tmp_path / "out"
    _write_run(out, "first")
    return out, _tree(tmp_path)


def test_a_run_writes_its_marker_and_only_its_folder(tmp_path):
    out = _write_run(tmp_path / "new" / "out", "first")
    assert sorted(os.listdir(out)) == [atomic.MARKER, "f0.txt", "f1.txt", "f2.txt"]
    assert atomic.read_marker(out)["command"] == "test"
    # beside it: nothing (the lock file is removed with the lock), no temporary folder
    assert sorted(os.listdir(out.parent)) == ["out"]


def test_occupied_folder_needs_overwrite_then_is_replaced_as_a_whole(previous):
    out, _ = previous
    with pytest.raises(InputError, match="--overwrite") as exc:
        _write_run(out, "second")
    assert "\n" not in str(exc.value)
    _write_run(out, "second", overwrite=True, n=2)
    # replaced as a whole: the first run's f2.txt does not linger
    assert sorted(os.listdir(out)) == [atomic.MARKER, "f0.txt", "f1.txt"]
    assert (out / "f0.txt").read_text() == "second 0"


def test_foreign_files_are_never_replaced(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    for overwrite in (False, True):
        with pytest.raises(InputError, match="not written by zenith-astrometry"):
            _write_run(out, "x", overwrite=overwrite)
    assert (out / "thesis.tex").read_text() == "years of work"


def test_input_inside_the_output_is_refused(tmp_path):
    out = tmp_path / "o"
    with pytest.raises(InputError, match="inside the output folder"):
        atomic.check_output_folder(out, inputs=[out / "frame.fits"])


@pytest.mark.parametrize("step", ["compute", "write", "commit"])
@pytest.mark.parametrize("how", ["", ":SIGINT", ":SIGTERM"])
def test_interrupt_at_every_step_keeps_the_previous_results(previous, monkeypatch, step, how):
    out, before = previous
    monkeypatch.setenv(atomic.INTERRUPT_ENV, step + how)
    with pytest.raises(KeyboardInterrupt):
        _write_run(out, "second", overwrite=True)
    monkeypatch.delenv(atomic.INTERRUPT_ENV)
    assert _tree(out.parent) == before
    assert sorted(os.listdir(out.parent)) == ["out"]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handler restored


def test_failure_while_writing_keeps_the_previous_results(previous):
    out, before = previous
    with pytest.raises(ZeroDivisionError):
        with atomic.output_folder(out, overwrite=True, owner="test") as tx:
            atomic.write_text(tx.path / "f0.txt", "half")
            1 / 0  # noqa: B018
    assert _tree(out.parent) == before


def test_second_concurrent_writer_is_refused(previous):
    out, _ = previous
    with atomic.output_folder(out, overwrite=True, owner="first-writer") as tx:
        atomic.write_text(tx.path / "a.txt", "a")
        with pytest.raises(InputError, match=r"another run .*first-writer") as exc:
            _write_run(out, "intruder", overwrite=True)
        assert "\n" not in str(exc.value)
    assert sorted(os.listdir(out)) == [atomic.MARKER, "a.txt"]


_KILLED = textwrap.dedent("""
    import os, sys
    from zenith_astrometry import atomic
    out = sys.argv[1]
    with atomic.output_folder(out, overwrite=True, owner="killed") as tx:
        atomic.write_text(tx.path / "half.txt", "half")
        atomic.checkpoint("write")
""")


def test_sigkill_leaves_nothing_stale(previous):
    """A process killed (SIGKILL) while writing: the previous results are intact, the lock
    is free at once, and the next run removes the killed run's temporary folder."""
    out, _ = previous
    before = _tree(out)
    env = dict(os.environ, **{atomic.INTERRUPT_ENV: "write:SIGKILL"})
    r = subprocess.run([sys.executable, "-c", _KILLED, str(out)], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == -signal.SIGKILL
    assert _tree(out) == before  # the folder itself untouched
    assert any(".zenith-tmp-" in n for n in os.listdir(out.parent))  # the killed run's
    _write_run(out, "next", overwrite=True)  # lock free; leftovers removed under it
    assert sorted(os.listdir(out.parent)) == ["out"]


def test_checks_before_any_work(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        atomic.check_output_folder(f)
    with pytest.raises(InputError, match="cannot be created"):
        atomic.check_output_folder(f / "sub")
    with pytest.raises(InputError, match="not enough space"):
        atomic.check_output_folder(tmp_path / "o", expected_bytes=1 << 62)


def _immutable(path):
    """A folder nobody (not even root) can write: chattr +i, where the platform allows."""
    if os.geteuid() != 0:
        os.chmod(path, 0o555)
        return lambda: os.chmod(path, 0o755)
    r = subprocess.run(["chattr", "+i", str(path)], capture_output=True)
    if r.returncode != 0:
        pytest.skip("cannot make a read-only folder here (chattr +i refused)")
    return lambda: subprocess.run(["chattr", "-i", str(path)], check=True)


def test_read_only_location_is_refused_before_work(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    undo = _immutable(ro)
    try:
        with pytest.raises(InputError, match="cannot write") as exc:
            atomic.check_output_folder(ro / "out")
        assert "\n" not in str(exc.value)
    finally:
        undo()


@pytest.fixture
def tiny_disk(tmp_path):
    """A 2 MB tmpfs (root on Linux only): a real full disk."""
    if sys.platform != "linux" or os.geteuid() != 0:
        pytest.skip("a small file system can only be mounted by root on Linux")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)],
                       capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"mount refused here: {r.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_full_disk_check_and_enospc_while_writing(tiny_disk):
    out = tiny_disk / "out"
    _write_run(out, "first")
    before = _tree(out)
    with pytest.raises(InputError, match="not enough space"):
        atomic.check_output_folder(out, expected_bytes=10 << 20, overwrite=True)
    # the estimate was too small: the disk fills up while writing
    with pytest.raises(OSError) as exc:
        with atomic.output_folder(out, overwrite=True, owner="test") as tx:
            for i in range(100):
                atomic.write_bytes(tx.path / f"big{i}", b"\0" * 65536)
    assert exc.value.errno == 28  # ENOSPC
    assert _tree(out) == before
    assert sorted(os.listdir(tiny_disk)) == ["out"]


def test_unwritable_file_names_the_file_not_a_temporary(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match=r"cannot write .*file/out\.png") as exc:
        atomic.write_bytes(f / "out.png", b"png")
    assert ".tmp" not in str(exc.value)


def test_out_given_as_a_link_writes_the_linked_folder(tmp_path):
    """--out LINK (a symbolic link to the output folder): the transaction replaces the
    target's contents; the link stays a link, nothing is left beside either."""
    real = _write_run(tmp_path / "real", "first")
    (tmp_path / "link").symlink_to(real)
    _write_run(tmp_path / "link", "second", overwrite=True)
    assert (tmp_path / "link").is_symlink() and os.readlink(tmp_path / "link") == str(real)
    assert (real / "f0.txt").read_text() == "second 0"
    assert sorted(os.listdir(tmp_path)) == ["link", "real"]
