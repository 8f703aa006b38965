"""Batches go on, nothing lands outside --out, interrupts keep earlier results: campaigns over
small simulated cycles with bad frames, duplicated frames and hostile cycle names; star tables
in radians give the fix of the same table in degrees (docs/reliability.md)."""

import hashlib
import json
import os
import shutil

import numpy as np
import pytest
from astropy.table import Table
from helpers import need_catalogue

from zenith_astrometry import atomic, campaign, simulate, validate
from zenith_astrometry.camera import CameraModel
from zenith_astrometry.cli import main
from zenith_astrometry.simstars import cycle_rotations, simulate_star_table

# small frames, few bright stars, a light identification (as tests/test_campaign.py)
OPTIONS = {"prepare": {"keep_data": False, "identify_options": {"n_det": 15}},
           "solve": {"compare_tan": False}}


@pytest.fixture(scope="module")
def night(tmp_path_factory):
    need_catalogue()
    folder = tmp_path_factory.mktemp("night")
    for k, start in enumerate(["2025-07-15T20:00:00", "2025-07-15T20:10:00"]):
        sc = simulate.scenario("two-position", size=256, mag_limit=9.0, start_utc=start)
        simulate.simulate_cycle(sc, str(folder), seed=10 + k, workers=1, progress=False,
                                prefix=f"c{k}")
    return folder


def _tree(root, skip=()):
    out = {}
    for d, dirs, names in os.walk(root):
        dirs[:] = [x for x in dirs if os.path.join(d, x) not in skip]
        for n in dirs:
            out[os.path.relpath(os.path.join(d, n), root)] = "dir"
        for n in names:
            p = os.path.join(d, n)
            if p in skip:
                continue
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
    return out


@pytest.fixture
def hostile(night, tmp_path):
    """A manifest (in its own folder, frames linked in) with two cycles named ``../../x``
    and an absolute path; the first also holds a bad frame, a copy of a good frame under
    another name and a folder named like a frame."""
    d = tmp_path / "night"
    d.mkdir()
    for p in night.glob("c*_0*.fits"):
        (d / p.name).symlink_to(p)
    shutil.copyfile(night / "c0_00.fits", d / "c0_00_copy.fits")
    (d / "bad.fits").write_bytes(b"\x89PNG\r\n\x1a\n not a frame")
    (d / "folder.fits").mkdir()
    absolute = str(tmp_path / "ABS" / "x")
    doc = {"cycles": {
        "../../x": ["c0_00.fits", "c0_01.fits", "c0_00_copy.fits", "bad.fits", "folder.fits"],
        absolute: ["c1_00.fits", "c1_01.fits"]}}
    (d / "m.json").write_text(json.dumps(doc))
    return d, absolute


def test_bad_frames_skipped_duplicates_once_names_confined(hostile, tmp_path):
    d, absolute = hostile
    out = tmp_path / "out"
    before = _tree(tmp_path)
    cycles = campaign.read_manifest(str(d / "m.json"))
    s = campaign.run_campaign(cycles, str(out), workers=0, progress=False, options=OPTIONS)
    assert [c["status"] for c in s["cycles"]] == ["ok", "ok"]
    first = s["cycles"][0]
    assert first["cycle"] == "../../x" and first["n_used"] == 2
    reasons = {os.path.basename(k["file"]): k["reason"] for k in first["skipped"]}
    assert set(reasons) == {"c0_00_copy.fits", "bad.fits", "folder.fits"}
    assert "same frame as c0_00.fits" in reasons["c0_00_copy.fits"]
    assert "is a folder" in reasons["folder.fits"]
    # every cycle folder is inside --out, and nothing else changed anywhere
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert folders == sorted(["_.._.._x", validate.safe_name(absolute)])
    for c in s["cycles"]:
        assert os.path.dirname(c["out_dir"]) == str(out)
        with open(os.path.join(c["out_dir"], "fix.json")) as fh:
            fix = json.load(fh)
        assert str(tmp_path / "out") in json.dumps(fix) and ".zenith-tmp-" not in json.dumps(fix)
    assert not (tmp_path / "ABS").exists() and not (tmp_path.parent / "x").exists()
    assert _tree(tmp_path, skip={str(out)}) == before  # nothing else, no lock file left
    assert json.loads((out / "campaign.json").read_text())["n_ok"] == 2


def test_scanned_folder_with_bad_frames_goes_on(night, tmp_path, capsys):
    """Folders scanned (no manifest), --workers 0: a truncated frame, an empty file and a PNG
    named .fits are skipped with their reasons and the two cycles are solved."""
    d = tmp_path / "in"
    d.mkdir()
    for p in night.glob("c*_0*.fits"):
        (d / p.name).symlink_to(p)
    (d / "empty.fits").write_bytes(b"")
    (d / "png.fits").write_bytes(b"\x89PNG\r\n\x1a\n")
    whole = (night / "c0_00.fits").read_bytes()
    (d / "z_truncated.fits").write_bytes(whole[: len(whole) // 2])
    out = tmp_path / "out"
    files = campaign.find_frames([d])
    infos, skipped = campaign.scan_frames(files)
    assert {os.path.basename(k["file"]) for k in skipped} == {"empty.fits", "png.fits"}
    cycles = campaign.group_cycles(infos)
    s = campaign.run_campaign(cycles, str(out), workers=0, progress=False, options=OPTIONS,
                              skipped_files=skipped)
    assert s["n_ok"] == 2
    bad = [k for c in s["cycles"] for k in c["skipped"]]
    assert any("truncated" in k["reason"] for k in bad), bad
    assert len(s["skipped_files"]) == 2


@pytest.fixture(scope="module")
def earlier(night, tmp_path_factory):
    """A one-cycle manifest and the results of an earlier campaign over it."""
    d = tmp_path_factory.mktemp("earlier")
    (d / "in").mkdir()
    for p in night.glob("c0_0*.fits"):
        (d / "in" / p.name).symlink_to(p)
    (d / "in" / "m.csv").write_text("file,cycle\nc0_00.fits,a\nc0_01.fits,a\n")
    cycles = campaign.read_manifest(str(d / "in" / "m.csv"))
    campaign.run_campaign(cycles, str(d / "out"), workers=0, progress=False, options=OPTIONS)
    return d


@pytest.mark.parametrize("step,via_cli", [("extract:SIGTERM", True),
                                          ("write:SIGTERM", False), ("commit:SIGINT", False)])
def test_interrupted_campaign_keeps_the_earlier_results(earlier, tmp_path, monkeypatch, step,
                                                        via_cli, capsys):
    """SIGTERM/SIGINT while the campaign computes (after a frame's extraction) and while it
    writes (after a cycle folder is written; before the move): --out stays as it was."""
    shutil.copytree(earlier, tmp_path / "w", symlinks=True)
    d, out = tmp_path / "w" / "in", tmp_path / "w" / "out"
    before = _tree(tmp_path)
    monkeypatch.setenv(atomic.INTERRUPT_ENV, step)
    if via_cli:
        rc = main(["campaign", str(d), "--manifest", str(d / "m.csv"), "--out", str(out),
                   "--workers", "0", "--no-progress", "--overwrite"])
        err = capsys.readouterr().err
        assert rc == 130 and "interrupted" in err and "Traceback" not in err
    else:
        cycles = campaign.read_manifest(str(d / "m.csv"))
        with pytest.raises(KeyboardInterrupt):
            campaign.run_campaign(cycles, str(out), workers=0, progress=False,
                                  options=OPTIONS, overwrite=True)
    monkeypatch.delenv(atomic.INTERRUPT_ENV)
    assert _tree(tmp_path) == before


def test_star_table_in_radians_gives_the_fix_in_degrees(tmp_path, capsys):
    nominal = CameraModel(lon_deg=108.0, lat_deg=33.0, width=512, height=512)
    truth = nominal.replace(lon_deg=108.0 + 1.2 / 3600, lat_deg=33.0 - 0.8 / 3600)
    t = simulate_star_table(truth, cycle_rotations(2, both_senses=False), n_per_frame=25,
                            sigma_px=0.1, seed=3)
    t.write(tmp_path / "deg.ecsv", format="ascii.ecsv")
    rad = Table(t, copy=True)
    for c in ("lon", "lat"):
        rad[c] = np.radians(np.asarray(t[c], dtype=float))
        rad[c].unit = "rad"
    rad.write(tmp_path / "rad.ecsv", format="ascii.ecsv")
    docs = []
    for name in ("deg.ecsv", "rad.ecsv"):
        assert main(["fit-stars", str(tmp_path / name), "--width", "512", "--height", "512",
                     "--no-tan", "--json"]) == 0
        docs.append(json.loads(capsys.readouterr().out))
    a, b = (doc["station"] for doc in docs)
    assert abs(a["lat_deg"] - b["lat_deg"]) * 3600 < 1e-6
    assert abs(a["lon_deg"] - b["lon_deg"]) * 3600 < 1e-6
    # and the fix is the truth's within its 3 sigma (the radians were not read as degrees)
    assert abs(b["lat_deg"] - truth.lat_deg) * 3600 < 3 * b["sigma_lat_arcsec"] + 1e-6


@pytest.mark.filterwarnings("ignore:unclosed <socket.socket:ResourceWarning")
@pytest.mark.filterwarnings(
    "ignore:Exception ignored in. <socket.socket:pytest.PytestUnraisableExceptionWarning")
def test_on_dask_a_bad_frame_fails_only_itself(hostile, tmp_path):
    """On workers (before: any error but a ZenithError failed the frame's whole cycle):
    the same skips and the same fix as serially."""
    pytest.importorskip("dask.distributed")
    d, _ = hostile
    cycles = campaign.read_manifest(str(d / "m.json"))[:1]
    serial = campaign.run_campaign(cycles, str(tmp_path / "serial"), workers=0,
                                   progress=False, options=OPTIONS)
    cycles = campaign.read_manifest(str(d / "m.json"))[:1]
    dask = campaign.run_campaign(cycles, str(tmp_path / "dask"), workers=1, progress=False,
                                 options=OPTIONS)
    a, b = serial["cycles"][0], dask["cycles"][0]
    assert a["status"] == b["status"] == "ok"
    assert [k["file"] for k in a["skipped"]] == [k["file"] for k in b["skipped"]]
    assert a["lat_deg"] == b["lat_deg"] and a["lon_deg"] == b["lon_deg"]


def test_reduce_uses_a_duplicated_frame_once(hostile):
    """The chain behind reduce/annotate: the same frame under two names is skipped with its
    reason (counted twice it would shrink the σ)."""
    from zenith_astrometry import chain

    d, _ = hostile
    opts = chain.ChainOptions(workers=1, progress=False, identify={"n_det": 15})
    good, skipped = chain.reduce_frames([str(d / "c0_00.fits"), str(d / "c0_00_copy.fits"),
                                         str(d / "c0_01.fits")], opts)
    assert len(good) == 2
    assert [os.path.basename(k["file"]) for k in skipped] == ["c0_00_copy.fits"]
    assert "same frame as c0_00.fits" in skipped[0]["reason"]


def _raising_for(name, real):
    """chain.reduce_frame, but the frame called ``name`` raises a KeyError (a stand-in for a
    bug or a library failing on odd data: not an input error)."""
    def reduce_frame(frame, *a, **kw):
        if os.path.basename(os.fspath(getattr(frame, "path", frame))) == name:
            raise KeyError("no such column 'FLUX_WEIRD'")
        return real(frame, *a, **kw)
    return reduce_frame


def test_reduce_skips_a_frame_whatever_it_raises(night, tmp_path, monkeypatch, capsys):
    from zenith_astrometry import chain

    monkeypatch.setattr(chain, "reduce_frame", _raising_for("c1_00.fits", chain.reduce_frame))
    files = [str(night / n) for n in ("c0_00.fits", "c0_01.fits", "c1_00.fits")]
    out = tmp_path / "out"
    rc = main(["reduce", *files, "--out", str(out), "--workers", "1", "--no-progress",
               "--json", "-v"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    doc = json.loads(cap.out)
    assert doc["n_frames"] == 2 and doc["n_skipped"] == 1 and doc["n_skipped_unexpected"] == 1
    (skip,) = doc["skipped"]
    assert skip["file"] == files[2] and skip["unexpected"] is True
    assert skip["reason"].startswith("unexpected KeyError") and "traceback" not in skip
    # the bug stays visible: a WARNING naming the frame, the traceback under -v
    assert f"{files[2]} skipped: unexpected KeyError" in cap.err
    assert "Traceback (most recent call last)" in cap.err and "FLUX_WEIRD" in cap.err
    with open(out / "fix.json") as fh:
        assert json.load(fh)["n_skipped_unexpected"] == 1


def test_stage_cycle_and_watch_skip_a_frame_whatever_it_raises(night, tmp_path, monkeypatch):
    from zenith_astrometry import chain, stage
    from zenith_astrometry.watch import watch

    monkeypatch.setattr(chain, "reduce_frame", _raising_for("c1_00.fits", chain.reduce_frame))
    files = [str(night / n) for n in ("c0_00.fits", "c0_01.fits", "c1_00.fits")]
    res = stage.solve_cycle(files, compare_tan=False, identify_options={"n_det": 15},
                            keep_data=False)
    assert len(res.frames) == 2
    assert [(s["file"], s.get("unexpected")) for s in res.skipped] == [(files[2], True)]
    # one frame given alone still raises: there is no cycle to go on with
    with pytest.raises(KeyError):
        stage.solve_cycle([files[2]])
    # watch: the frame is skipped and named, the others reduced
    d = tmp_path / "camera"
    d.mkdir()
    for f in files:
        shutil.copyfile(f, d / os.path.basename(f))
    w = watch(str(d), str(tmp_path / "wout"), chain.ChainOptions(workers=1, progress=False),
              max_frames=3, idle_timeout_s=0.5, poll_s=0.05, stable_s=0.0)
    status = {os.path.basename(r["file"]): r["status"] for r in w.frames}
    assert status == {"c0_00.fits": "reduced", "c0_01.fits": "reduced",
                      "c1_00.fits": "skipped"}
    assert w.skipped[0]["unexpected"] is True


def test_a_campaign_solving_nothing_leaves_the_earlier_results(night, tmp_path, capsys):
    """--overwrite over a good campaign with frames none of which solves: a failed run, its
    transaction dropped; the earlier results stay byte for byte."""
    from test_bad_inputs import frame

    out = tmp_path / "out"
    assert main(["campaign", str(night / "c0_00.fits"), str(night / "c0_01.fits"), "--out",
                 str(out), "--workers", "0", "--no-progress", "-q"]) == 0
    bad = tmp_path / "dark"
    bad.mkdir()
    frame(bad, "d0.fits")
    frame(bad, "d1.fits", **{"DATE-OBS": "2025-07-15T20:00:30.000"})
    before = _tree(tmp_path)
    capsys.readouterr()
    rc = main(["campaign", str(bad), "--out", str(out), "--overwrite", "--workers", "0",
               "--no-progress", "--json"])
    cap = capsys.readouterr()
    assert rc == 2 and cap.err.rstrip().endswith("no cycle could be solved")
    doc = json.loads(cap.out)
    assert doc["n_ok"] == 0 and doc["written"] is False and doc["table"] is None
    assert doc["cycles"][0]["status"] == "failed" and doc["cycles"][0]["reason"]
    assert _tree(tmp_path) == before  # the earlier run, the inputs: all as they were


def test_annotate_per_frame_skips_a_frame_whose_solve_raises_anything(night, tmp_path,
                                                                      monkeypatch, capsys):
    from zenith_astrometry import chain

    real = chain.solve_cycle

    def solve_cycle(frames, *a, **kw):
        if any(os.path.basename(f.path) == "c0_01.fits" for f in frames):
            raise RuntimeError("a solver bug")
        return real(frames, *a, **kw)

    monkeypatch.setattr(chain, "solve_cycle", solve_cycle)
    files = [str(night / n) for n in ("c0_00.fits", "c0_01.fits")]
    rc = main(["annotate", *files, "--out", str(tmp_path / "a"), "--workers", "1",
               "--no-progress", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and [os.path.basename(f["file"]) for f in doc["frames"]] == ["c0_00.fits"]
    (skip,) = doc["skipped"]
    assert skip["file"] == files[1] and skip["unexpected"] is True
    assert skip["reason"].startswith("unexpected RuntimeError: a solver bug")
