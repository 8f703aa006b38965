"""write_cycle in forked worker processes: the same files as the serial writer, and a
failing job leaves none of the cycle's files behind."""

import glob
import json
import os

import numpy as np
import pytest
from astropy.io import fits

from zenith_astrometry import chain
from zenith_astrometry.simulate import scenario, simulate_cycle, synthetic_star_field


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    root = tmp_path_factory.mktemp("wsim")
    sc = scenario("paper", size=400, keep="scale", positions=8, direction="cw")
    cat = synthetic_star_field(sc, seed=2, density_deg2=1500, mag_min=7)
    simulate_cycle(sc, str(root / "frames"), seed=5, stars=cat, workers=1, progress=False)
    frames = sorted(glob.glob(str(root / "frames" / "frame_*.fits")))[0:7:2]
    opts = chain.ChainOptions(catalog=cat, workers=1)
    good, skipped = chain.reduce_frames(frames, opts)
    assert not skipped
    return root, chain.solve_cycle(good, opts), opts


def _content(path):
    if path.endswith(".fits"):
        with fits.open(path) as h:
            return [({k: v for k, v in x.header.items() if k not in ("DATE", "COMMENT")},
                     None if x.data is None else
                     [np.asarray(x.data[c]).tolist() for c in x.data.names]
                     if hasattr(x.data, "names") else np.asarray(x.data).tobytes())
                    for x in h]
    if path.endswith(".json"):
        with open(path) as fh:
            doc = json.load(fh)
        return json.dumps(doc, sort_keys=True).replace(str(path).rsplit(os.sep, 1)[0], "OUT")
    if path.endswith(".png"):
        return os.path.getsize(path) > 0
    with open(path, "rb") as fh:
        return fh.read().replace(os.path.dirname(path).encode(), b"OUT")


def test_parallel_writer_writes_what_the_serial_one_does(solved, tmp_path):
    _root, result, opts = solved
    serial = chain.write_cycle(result, tmp_path / "serial", opts.but(workers=1))
    forked = chain.write_cycle(result, tmp_path / "forked", opts.but(workers=2))
    names = sorted(os.path.relpath(p, tmp_path / "serial") for p in serial)
    assert names == sorted(os.path.relpath(p, tmp_path / "forked") for p in forked)
    assert {"residuals.png", "fix_per_frame.png", "fix.json", "frame_02.fits",
            "frame_02.head", "frame_02.wcs"} <= set(names)
    assert result.written == forked
    for n in names:
        if n == "report.html":
            continue
        assert _content(str(tmp_path / "serial" / n)) == _content(
            str(tmp_path / "forked" / n)), n
    # the workers' TAN-SIP is the frame's (sip_max_error_px in the sidecar records)
    for fr in result.frames:
        assert result.outputs["sidecars"][fr.key]["sip_max_error_px"] == fr.sip.max_error_px


def test_a_failing_write_job_leaves_no_file(solved, tmp_path, monkeypatch):
    from zenith_astrometry import sidecars

    _root, result, opts = solved
    real = sidecars.write_anet_wcs

    def fail_on_frame_04(path, *a, **k):
        if os.path.basename(str(path)).startswith("frame_04"):
            raise OSError("disk full (test)")
        return real(path, *a, **k)

    monkeypatch.setattr(sidecars, "write_anet_wcs", fail_on_frame_04)
    out = tmp_path / "out"
    with pytest.raises(OSError, match="disk full"):
        chain.write_cycle(result, out, opts.but(workers=2))
    assert [f for _d, _s, files in os.walk(out) for f in files] == []


def _blas_threads():
    import threadpoolctl

    return max(i["num_threads"] for i in threadpoolctl.threadpool_info())


def _blas_job(job):
    """A frame job that reports its process's BLAS threads (module level: picklable)."""
    return job[0], _blas_threads(), None


def test_chain_workers_run_one_blas_thread(tmp_path, monkeypatch):
    """A library caller (BLAS pools of two threads) keeps its pools; the chain's worker
    processes run one BLAS thread each."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    if not threadpoolctl.threadpool_info():
        pytest.skip("numpy has no BLAS thread pool to pin")
    blas_threads = _blas_threads
    monkeypatch.setattr(chain, "_reduce_job", _blas_job)
    paths = []
    for k in range(2):
        paths.append(str(tmp_path / f"f{k}.fits"))
        fits.PrimaryHDU(np.full((8, 8), k, np.int16)).writeto(paths[-1])
    with threadpoolctl.threadpool_limits(limits=2):
        assert blas_threads() == 2
        good, skipped = chain.reduce_frames(paths, chain.ChainOptions(workers=2))
        assert not skipped and good == [1, 1]
        assert blas_threads() == 2


def _advice_job(job):
    """A frame job that reports its process's huge-page advice (module level: picklable)."""
    set_advice = chain._huge_page_advice_setter()
    state = set_advice(True)        # returns the state before
    set_advice(state)
    return job[0], state, None


def test_chain_workers_give_no_huge_page_advice(tmp_path, monkeypatch):
    """The chain's workers turn numpy's huge-page advice off (a caller's process keeps its
    own), unless NUMPY_MADVISE_HUGEPAGE says otherwise; a command's process sets that
    variable before numpy loads."""
    set_advice = chain._huge_page_advice_setter()
    if set_advice is None:
        pytest.skip("this numpy has no huge-page advice switch")
    monkeypatch.setattr(chain, "_reduce_job", _advice_job)
    paths = []
    for k in range(2):
        paths.append(str(tmp_path / f"f{k}.fits"))
        fits.PrimaryHDU(np.full((8, 8), k, np.int16)).writeto(paths[-1])
    before = set_advice(True)
    try:
        monkeypatch.delenv("NUMPY_MADVISE_HUGEPAGE", raising=False)
        good, skipped = chain.reduce_frames(paths, chain.ChainOptions(workers=2))
        assert not skipped and good == [False, False]
        assert set_advice(True) is True             # the caller's own setting is kept
        monkeypatch.setenv("NUMPY_MADVISE_HUGEPAGE", "1")   # the environment wins
        good, _ = chain.reduce_frames(paths, chain.ChainOptions(workers=2))
        assert good == [True, True]
    finally:
        set_advice(before)
    code = ("import os, sys\nfrom zenith_astrometry import cli\ncli._no_huge_page_advice()\n"
            "from zenith_astrometry import chain\ns = chain._huge_page_advice_setter()\n"
            "print(os.environ['NUMPY_MADVISE_HUGEPAGE'], s(True))\n")
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env).stdout.split()
    assert out == ["0", "False"]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**env, "NUMPY_MADVISE_HUGEPAGE": "1"}).stdout.split()
    assert out == ["1", "True"]


def test_screening_fits_come_from_the_frame_work(solved, monkeypatch):
    """Each frame's screening fit is done with its per-frame work (in the workers) from the
    cycle's own nominal model; the cycle takes it instead of fitting again, and the fix is
    the one of screening in the cycle."""
    _root, result, opts = solved
    frames = [fr.prepared for fr in result.frames]
    model0, _, _ = chain._nominal_model(frames, opts)
    assert all(fs.screen is not None and fs.screen["model"] == model0
               and fs.screen["skip"] is None for fs in frames)
    calls = []
    real = chain._screen_frame
    monkeypatch.setattr(chain, "_screen_frame", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = chain.solve_cycle(frames, opts)
    assert calls == []
    for fs in frames:
        fs.screen = None
    fresh = chain.solve_cycle(frames, opts)
    assert len(calls) == len(frames)
    a, b = again.solution.station(), fresh.solution.station()
    assert a["lat_deg"] == b["lat_deg"] and a["lon_deg"] == b["lon_deg"]


#: the log file and the real job of :func:`_logged_write_job` (set by the test; the forked
#: workers inherit it)
_JOB_LOG: dict = {}


def _logged_write_job(job):
    """A write job that logs its start and end (module level: picklable)."""
    with open(_JOB_LOG["path"], "a") as fh:
        fh.write(f"start {job[0]} {job[1]}\n")
    got = _JOB_LOG["real"](job)
    with open(_JOB_LOG["path"], "a") as fh:
        fh.write(f"end {job[0]} {job[1]}\n")
    return got


def test_deliverables_start_when_the_plots_are_done(solved, tmp_path, monkeypatch):
    """The writer's jobs: the two plot jobs first, the deliverables as soon as both are
    done (before the frames' copies still waiting, never behind them), every job once."""
    _root, result, opts = solved
    log = tmp_path / "jobs.log"
    monkeypatch.setitem(_JOB_LOG, "path", str(log))
    monkeypatch.setitem(_JOB_LOG, "real", chain._write_job)
    monkeypatch.setattr(chain, "_write_job", _logged_write_job)
    chain.write_cycle(result, tmp_path / "out", opts.but(workers=2))
    lines = log.read_text().splitlines()
    starts = [ln.split(" ", 1)[1] for ln in lines if ln.startswith("start")]
    n = len(result.frames)
    assert n >= 2
    assert sorted(starts) == sorted(["plots fit", "plots quality", "deliverables None",
                                     *[f"frame {j}" for j in range(n)]])
    assert starts[:2] == ["plots fit", "plots quality"]
    # it starts after both plots ended, and the frames' copies waiting are not handed out
    # before it: between the plots' end and its start at most the one frame job that the
    # other worker may have taken while the plot job's result was on its way
    last_plot = max(lines.index("end plots fit"), lines.index("end plots quality"))
    between = lines[last_plot:lines.index("start deliverables None")]
    assert sum(ln.startswith("start frame") for ln in between) <= 1
    page = (tmp_path / "out" / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 5     # it embedded the cycle's plots


def test_writing_is_warmed_while_the_last_frames_finish(tmp_path, monkeypatch):
    """reduce_frames calls ``when_idle`` once, in this process, when fewer frames are left
    than workers; warm_writing loads pyplot only where plots or the report will be drawn."""
    monkeypatch.setattr(chain, "_reduce_job", _blas_job)
    paths = []
    for k in range(3):
        paths.append(str(tmp_path / f"f{k}.fits"))
        fits.PrimaryHDU(np.full((8, 8), k, np.int16)).writeto(paths[-1])
    calls = []
    good, _ = chain.reduce_frames(paths, chain.ChainOptions(workers=2),
                                  when_idle=lambda: calls.append(os.getpid()))
    assert calls == [os.getpid()] and len(good) == 3
    import subprocess
    import sys

    code = ("import sys\nfrom zenith_astrometry import chain\n"
            "chain.warm_writing(chain.ChainOptions(plots={p}, fix_json={p}))\n"
            "print('matplotlib.pyplot' in sys.modules, 'zenith_astrometry.annotate' in "
            "sys.modules)\n")
    for p, want in ((True, "True True"), (False, "False True")):
        out = subprocess.run([sys.executable, "-c", code.format(p=p)], capture_output=True,
                             text=True, check=True).stdout.strip()
        assert out == want


def test_a_frames_work_is_timed_step_by_step(solved):
    """Every frame reduced carries the wall and CPU seconds of each step of its work
    (chain.FRAME_STEPS, the screening fit with it), none of it in the outputs."""
    _root, result, _opts = solved
    for fr in result.frames:
        t = fr.prepared.timings
        assert set(t) == set(chain.FRAME_STEPS), t
        assert all(v["wall_s"] >= 0 and v["cpu_s"] >= 0 for v in t.values())
        assert t["extraction"]["wall_s"] > 0 and t["read"]["wall_s"] > 0
    assert "timings" not in json.dumps(result.document())


def test_star_tables_written_beside_the_solve_are_the_same(solved, tmp_path, monkeypatch):
    """reduce_cycle writes the star tables in a forked process while it solves the cycle:
    the same files as the serial run's, byte for byte (folder names aside); a frame left
    out of the fit gets its table written again (its position and mark change)."""
    root, _result, opts = solved
    frames = sorted(glob.glob(str(root / "frames" / "frame_*.fits")))[0:7:2]
    serial = chain.reduce_cycle(frames, tmp_path / "serial", opts.but(workers=1))
    assert serial.prewritten == {}
    forked = chain.reduce_cycle(frames, tmp_path / "forked", opts.but(workers=2))
    assert sorted(forked.prewritten) == sorted(fr.key for fr in forked.frames)
    for name in sorted(os.listdir(tmp_path / "serial" / "stars")):
        a = (tmp_path / "serial" / "stars" / name).read_text()
        b = (tmp_path / "forked" / "stars" / name).read_text()
        assert a.replace(str(tmp_path / "serial"), "OUT") == \
            b.replace(str(tmp_path / "forked"), "OUT"), name
    # the first frame left out by its screening fit: written early at position 0, then
    # again as a left-out frame
    real = chain._screen_frame

    def refuse_first(fs, o, model0=None):
        got = real(fs, o, model0)
        if fs.path == frames[0]:
            got = {**got, "skip": {"file": fs.path, "reason": "cannot be fitted (test)"}}
        return got

    monkeypatch.setattr(chain, "_screen_frame", refuse_first)
    left = chain.reduce_cycle(frames, tmp_path / "left", opts.but(workers=2))
    assert [fs.path for fs, _ in left.left_out] == [frames[0]]
    from zenith_astrometry import starcache

    tables = starcache._tables(tmp_path / "left")
    stems = [os.path.basename(p) for p, _ in tables]
    assert stems[-1] == os.path.basename(frames[0]).replace(".fits", ".ecsv")
    assert [int(t.meta["frame"]["position"]) for _, t in tables] == list(range(len(frames)))
    assert tables[-1][1].meta["left_out"]["reason"].endswith("(test)")
    assert all(t.meta.get("left_out") is None for _, t in tables[:-1])
