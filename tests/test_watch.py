"""The watch command: a folder fed frame by frame (each file written in pieces, as a camera
does) from a small simulated cycle; the final fix is reduce's over the same frames."""

import json
import os
import shutil
import threading
import time

import pytest

from zenith_astrometry import chain
from zenith_astrometry.simulate import scenario, simulate_cycle, synthetic_star_field
from zenith_astrometry.watch import frame_is_complete, watch


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    """Four frames (0°, 90°, 180°, 270°) of a small paper-like cycle with a dense synthetic
    catalogue (no catalogue store needed)."""
    root = tmp_path_factory.mktemp("watchsim")
    sc = scenario("paper", size=400, keep="scale", positions=8, direction="cw")
    cat = synthetic_star_field(sc, seed=1, density_deg2=1500, mag_min=7)
    simulate_cycle(sc, str(root / "frames"), seed=3, stars=cat, workers=1, progress=False)
    frames = sorted(str(p) for p in (root / "frames").glob("frame_*.fits"))[0:7:2]
    return frames, cat


def open_bytes(path):
    with open(path, "rb") as fh:
        return fh.read()


def _feed(frames, folder, pause=0.3, pieces=4):
    """Copy the frames into ``folder`` one by one, each written in ``pieces`` with pauses
    (a half-written file sits in the folder for a while)."""
    for f in frames:
        data = open_bytes(f)
        target = os.path.join(folder, os.path.basename(f))
        step = len(data) // pieces + 1
        with open(target, "wb") as fh:
            for k in range(0, len(data), step):
                fh.write(data[k:k + step])
                fh.flush()
                time.sleep(pause)
        time.sleep(pause)


def test_frame_is_complete(cycle, tmp_path):
    frames, _ = cycle
    data = open_bytes(frames[0])
    part = tmp_path / "part.fits"
    part.write_bytes(data[: len(data) // 2])
    assert not frame_is_complete(part)
    part.write_bytes(data[:2880])          # the header only
    assert not frame_is_complete(part)
    part.write_bytes(data)
    assert frame_is_complete(part)
    (tmp_path / "junk.fits").write_bytes(b"not FITS at all")
    assert not frame_is_complete(tmp_path / "junk.fits")


def test_watch_fed_frame_by_frame_equals_reduce(cycle, tmp_path):
    frames, cat = cycle
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    opts = chain.ChainOptions(catalog=cat, workers=1, sidecars=False)
    feeder = threading.Thread(target=_feed, args=(frames, str(inbox)))
    feeder.start()
    try:
        # the size-stable rule for every file (the writer's close is the next test's)
        res = watch(inbox, tmp_path / "out", opts, target_sigma_arcsec=1e3,
                    max_frames=len(frames), poll_s=0.05, stable_s=0.15, close_events=False)
    finally:
        feeder.join()
    # every frame taken whole (a half-read frame would fail or differ), in order
    assert [os.path.basename(r["file"]) for r in res.frames] == [os.path.basename(f)
                                                                 for f in frames]
    assert all(r["status"] == "reduced" for r in res.frames)
    # from the camera's last write: at least the completeness wait (the size unchanged for
    # stable_s) plus the frame's own work (10 ms for the two clocks, wall and monotonic)
    for r in res.frames:
        assert r["complete_by"] == "stable"
        assert r["arrival_latency_s"] >= r["frame_latency_s"] + 0.15 - 0.01, r
        assert r["wait_s"] >= 0.15 - 0.01 and r["arrival_latency_s"] == pytest.approx(
            r["wait_s"] + r["frame_latency_s"])
        # the frame's work step by step: every step of the watch's path, none nested, so
        # their sum is within the frame's latency (the screening fit is after it)
        steps = r["steps"]
        assert set(steps) == set(chain.FRAME_STEPS) - {"screening"}, steps
        assert all(v["wall_s"] >= 0 and v["cpu_s"] >= 0 for v in steps.values())
        assert sum(v["wall_s"] for v in steps.values()) <= r["frame_latency_s"] + 1e-3
        assert 0 <= r["complete_check_s"] and r["frame_cpu_s"] > 0
        assert isinstance(r["refit_running"], bool)
    ref = chain.reduce_cycle(frames, None, opts, write=False)
    a, b = res.result.solution.station(), ref.solution.station()
    assert a["lat_deg"] == pytest.approx(b["lat_deg"], abs=1e-12)
    assert a["lon_deg"] == pytest.approx(b["lon_deg"], abs=1e-12)
    assert a["sigma_lat_arcsec"] == pytest.approx(b["sigma_lat_arcsec"], rel=1e-9)
    doc = json.loads((tmp_path / "out" / "fix.json").read_text())
    assert doc["station"]["lat_deg"] == pytest.approx(b["lat_deg"], abs=1e-12)
    w = doc["watch"]
    assert w["target_reached"] and w["target_reached_at_frame"] == 1
    assert w["n_seen"] == len(frames)
    assert (tmp_path / "out" / "fix_per_frame.png").exists()
    for f in frames:
        assert (tmp_path / "out" / os.path.basename(f)).exists()
    # nothing half-written is left behind
    assert not [n for n in os.listdir(tmp_path / "out") if n.endswith(".tmp")]
    # the star tables are kept: the cycle solved again from them gives watch's fix
    from zenith_astrometry.starcache import resolve

    again = resolve(tmp_path / "out", tmp_path / "again", annotate=False)["document"]
    assert again["station"]["lat_deg"] == doc["station"]["lat_deg"]
    assert again["station"]["lon_deg"] == doc["station"]["lon_deg"]


def test_closed_frame_taken_without_the_stable_wait_never_half(cycle, tmp_path):
    """With the writer's close seen (inotify), a frame is taken without waiting for a
    stable size — but only whole: a writer that closes the file half-written and appends
    the rest later leaves a file whose FITS structure is not whole, which is not read."""
    from zenith_astrometry.watch import _CloseEvents

    probe = _CloseEvents(tmp_path)
    if not probe.active:
        pytest.skip("no inotify on this system (the stable rule is the test above)")
    probe.close()
    frames, cat = cycle
    frames = frames[:2]
    inbox = tmp_path / "inbox"
    inbox.mkdir()

    def write_in_two_opens():
        for f in frames:
            data = open_bytes(f)
            target = inbox / os.path.basename(f)
            time.sleep(0.3)
            with open(target, "wb") as fh:       # half, then closed: a close event
                fh.write(data[: len(data) // 2])
            time.sleep(0.6)                     # several looks at the half file
            with open(target, "ab") as fh:
                fh.write(data[len(data) // 2:])

    feeder = threading.Thread(target=write_in_two_opens)
    feeder.start()
    opts = chain.ChainOptions(catalog=cat, workers=1, sidecars=False, plots=False)
    t0 = time.monotonic()
    try:
        # stable_s far beyond the test's length: only the close can let a frame in
        res = watch(inbox, tmp_path / "out", opts, max_frames=len(frames), poll_s=0.05,
                    stable_s=600.0, idle_timeout_s=60.0)
    finally:
        feeder.join()
    assert time.monotonic() - t0 < 60.0
    assert [os.path.basename(r["file"]) for r in res.frames] == [os.path.basename(f)
                                                                 for f in frames]
    assert all(r["status"] == "reduced" and r["complete_by"] == "close" for r in res.frames)
    ref = chain.reduce_cycle(frames, None, opts, write=False)
    a, b = res.result.solution.station(), ref.solution.station()
    assert a["lat_deg"] == pytest.approx(b["lat_deg"], abs=1e-12)
    assert a["lon_deg"] == pytest.approx(b["lon_deg"], abs=1e-12)
    assert [r["n_used"] for r in res.frames] == [len(f.prepared.stars) for f in ref.frames]


def test_close_events_inactive_elsewhere(tmp_path, monkeypatch):
    """Off Linux no close event is reported (the size-stable rule takes every file)."""
    from zenith_astrometry import watch as watch_mod

    monkeypatch.setattr(watch_mod.sys, "platform", "win32")
    ev = watch_mod._CloseEvents(tmp_path)
    (tmp_path / "a.fits").write_bytes(b"x")
    assert not ev.active and ev.drain() == []
    ev.wait(0.0)
    ev.close()


def test_watch_bad_input(tmp_path):
    from zenith_astrometry.exceptions import InputError, SolveError

    with pytest.raises(InputError):
        watch(tmp_path / "missing", tmp_path / "out")
    (tmp_path / "in").mkdir()
    with pytest.raises(InputError):
        watch(tmp_path / "in", tmp_path / "in")
    with pytest.raises(SolveError):
        watch(tmp_path / "in", tmp_path / "out", idle_timeout_s=0.2, poll_s=0.05)


def test_watch_command_json(cycle, tmp_path, capsys):
    from zenith_astrometry.cli import main

    frames, cat = cycle
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    for f in frames[:2]:
        shutil.copy(f, inbox)
    cat_path = tmp_path / "cat.ecsv"
    cat.write(cat_path)
    assert main(["watch", str(inbox), "--out", str(tmp_path / "out"), "--catalog",
                 str(cat_path), "--max-frames", "2", "--stable", "0", "--poll", "0.05",
                 "--target-sigma", "0.000001", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["n_frames"] == 2 and doc["watch"]["target_reached"] is False
    assert main(["watch", str(tmp_path / "nope"), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1


def test_watch_command_no_inotify_reaches_watch(tmp_path, monkeypatch):
    """``--no-inotify`` is the size-stable rule for every file (``close_events=False``)."""
    from zenith_astrometry import watch as watch_mod
    from zenith_astrometry.cli import main

    got = []

    def fake(*args, **kw):
        got.append(kw["close_events"])
        raise watch_mod.SolveError("no frame could be reduced")

    monkeypatch.setattr(watch_mod, "watch", fake)
    (tmp_path / "in").mkdir()
    for extra in ([], ["--no-inotify"]):
        assert main(["watch", str(tmp_path / "in"), "--out", str(tmp_path / "o"),
                     *extra]) == 2
    assert got == [True, False]


def test_watch_takes_the_station_register(cycle, tmp_path, capsys):
    """`watch --stations` reaches the chain: the frames find their register station (by
    position), and the fix document names it."""
    import csv

    from zenith_astrometry import frames as frames_mod
    from zenith_astrometry.cli import main

    frames, cat = cycle
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    for f in frames[:2]:
        shutil.copy(f, inbox)
    cat_path = tmp_path / "cat.ecsv"
    cat.write(cat_path)
    site = frames_mod.read_frame(frames[0]).site
    reg = tmp_path / "stations.csv"
    with open(reg, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "lat_deg", "lon_deg", "height_m"])
        w.writerow(["ZEN-1", float(site.lat.deg), float(site.lon.deg),
                    float(site.height.to_value("m"))])
    assert main(["watch", str(inbox), "--out", str(tmp_path / "out"), "--catalog",
                 str(cat_path), "--max-frames", "2", "--stable", "0", "--poll", "0.05",
                 "--stations", str(reg), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["register_station"]["name"] == "ZEN-1"
    bad = tmp_path / "bad.csv"
    bad.write_text("name,lat_deg\nX,95\n")
    assert main(["watch", str(inbox), "--out", str(tmp_path / "o2"), "--catalog",
                 str(cat_path), "--max-frames", "2", "--stable", "0", "--poll", "0.05",
                 "--stations", str(bad)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_watch_takes_priors_as_reduce_does(cycle, tmp_path, capsys):
    """``watch --priors`` fits with the same priors as ``reduce --priors``: one fix, one
    ``priors`` block (a weak pivot prior at the sensor centre)."""
    from zenith_astrometry.cli import main

    frames, cat = cycle
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    for f in frames[:2]:
        shutil.copy(f, inbox)
    cat_path = tmp_path / "cat.ecsv"
    cat.write(cat_path)
    pri = tmp_path / "priors.toml"
    pri.write_text("[priors]\nxc = { value = 199.5, sigma = 20.0 }\n"
                   "yc = { value = 199.5, sigma = 20.0 }\n")
    assert main(["watch", str(inbox), "--out", str(tmp_path / "w"), "--catalog",
                 str(cat_path), "--max-frames", "2", "--stable", "0", "--poll", "0.05",
                 "--priors", str(pri), "--json"]) == 0
    w = json.loads(capsys.readouterr().out)
    assert main(["reduce", *(str(inbox / os.path.basename(f)) for f in frames[:2]),
                 "--out", str(tmp_path / "r"), "--catalog", str(cat_path), "--priors",
                 str(pri), "--no-progress", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    for doc in (w, r):
        assert doc["priors"]["source"] == str(pri) and doc["priors"]["n"] == 2
    assert [q["moved_sigma"] for q in w["priors"]["parameters"]] == pytest.approx(
        [q["moved_sigma"] for q in r["priors"]["parameters"]], abs=1e-6)
    for k in ("lat_deg", "lon_deg"):
        assert w["station"][k] == pytest.approx(r["station"][k], abs=1e-9)


def test_refit_runs_off_the_frame_path(cycle, tmp_path, monkeypatch):
    """The running re-fit is forked off: the next frame is reduced while it runs, and the
    final fit (in the watching process) covers every frame."""
    frames, cat = cycle
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    for f in frames[:3]:
        shutil.copy(f, inbox)
    events = tmp_path / "events.txt"
    real_solve, real_reduce = chain.solve_cycle, chain.reduce_frame

    def note(kind):
        with open(events, "a") as fh:
            fh.write(f"{kind} {os.getpid()} {time.monotonic_ns()}\n")

    def slow_solve(good, *a, **k):
        note("fit_start")
        time.sleep(1.0)          # a re-fit long enough for the next frame to start inside it
        out = real_solve(good, *a, **k)
        note("fit_end")
        return out

    def reduce(path, *a, **k):
        note("frame_start")
        return real_reduce(path, *a, **k)

    monkeypatch.setattr(chain, "solve_cycle", slow_solve)
    monkeypatch.setattr(chain, "reduce_frame", reduce)
    opts = chain.ChainOptions(catalog=cat, workers=1, sidecars=False, plots=False)
    res = watch(inbox, tmp_path / "out", opts, max_frames=3, poll_s=0.05, stable_s=0.0)
    rows = [ln.split() for ln in events.read_text().splitlines()]
    me = str(os.getpid())
    frame_t = [int(t) for k, pid, t in rows if k == "frame_start"]
    assert len(frame_t) == 3 and all(pid == me for k, pid, _ in rows if k == "frame_start")
    bg = [(pid, int(t)) for k, pid, t in rows if k == "fit_start" and pid != me]
    assert bg, "no re-fit ran in a forked process"
    pid, t0 = bg[0]
    t1 = min(int(t) for k, p, t in rows if k == "fit_end" and p == pid and int(t) > t0)
    assert any(t0 < t < t1 for t in frame_t), "no frame was reduced during the re-fit"
    # the final fit is this process's, over all three frames; the running ones wrote fix.json
    assert any(k == "fit_start" and p == me for k, p, _ in rows)
    assert len(res.result.frames) == 3 and res.document["n_frames"] == 3
    assert all(r["update_latency_s"] > 0 for r in res.frames)
    assert not [n for n in os.listdir(tmp_path / "out") if n.endswith(".tmp")]
