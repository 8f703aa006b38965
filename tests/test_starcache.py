"""Stored star tables and `resolve`: a cycle solved again without pixels.

Same options: the very same fix (bit for bit). A user's IERS file with UT1−UTC raised by
0.1 s: the Earth rotation angle at each frame's instant is larger by ΔERA (erfa.era00 at
UT1 + 0.1 s minus at UT1 ≈ 0.1 s × 15.041″/s), every apparent Earth-fixed longitude smaller
by ΔERA, so the fitted Λ moves by −ΔERA and Φ stays; and `reduce --eop` of the frames gives
what `resolve --eop` of their tables gives.
"""

import glob
import json
import math
import os
import shutil

import erfa
import numpy as np
import pytest
from astropy.time import Time
from helpers import bumped_finals

from zenith_astrometry import starcache, validate
from zenith_astrometry.cli import main
from zenith_astrometry.simulate import scenario, simulate_cycle, synthetic_star_field


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Four frames (0°, 90°, 180°, 270°) of a small paper-like cycle, reduced once."""
    root = tmp_path_factory.mktemp("cache")
    sc = scenario("paper", size=400, keep="scale", positions=8, direction="cw")
    cat = synthetic_star_field(sc, seed=1, density_deg2=1500, mag_min=7)
    simulate_cycle(sc, str(root / "frames"), seed=3, stars=cat, workers=1, progress=False)
    frames = sorted(glob.glob(str(root / "frames" / "frame_*.fits")))[0:7:2]
    cat_path = str(root / "cat.ecsv")
    cat.write(cat_path)
    out = root / "out"
    # no plots and no TAN comparison (the resolves take them from the stored options): fast
    cfg = root / "instrument.toml"
    cfg.write_text("[reduce]\nplots = false\ntan = false\n")
    assert main(["reduce", *frames, "--out", str(out), "--catalog", cat_path, "--workers", "1",
                 "--config", str(cfg), "--no-progress", "-q"]) == 0
    eop = bumped_finals(root / "finals2000A.all", dut=0.1, mjd=(60800, 60950))
    return {"root": root, "frames": frames, "catalog": cat_path, "out": out, "eop": eop,
            "fix": json.loads((out / "fix.json").read_text())}


def _resolve(argv, capsys):
    assert main(["resolve", *argv, "--no-progress", "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_tables_hold_what_a_solve_needs(run):
    paths = starcache.table_paths(run["out"])
    assert [os.path.basename(p) for p in paths] == [f"frame_{k:02d}.ecsv" for k in (0, 2, 4, 6)]
    t = starcache.read_frame_table(paths[1])
    fr = t.meta["frame"]
    assert fr["file"] == os.path.abspath(run["frames"][1]) and fr["position"] == 1
    assert fr["sha256"] == validate.content_digest(run["frames"][1])
    assert fr["shape"] == [400, 400] and fr["rotation_deg"] == pytest.approx(90.0)
    # the frame's mid-exposure instant exactly as the chain used it (fix.json, to the µs)
    used = next(f for f in run["fix"]["frames"] if f["frame"] == "frame_02.fits")
    t_used = Time(used["time_utc"], scale="utc")
    t_stored = Time(fr["time"]["jd1"], fr["time"]["jd2"], format="jd", scale="utc")
    assert abs((t_stored - t_used).to_value("s")) < 1e-3
    assert t.meta["catalog"]["epoch"] is not None and t.meta["eop"]["ut1_utc"] is not None
    assert t["catalog_id"].dtype.kind == "U" and t["x"].unit == "pix"
    for c in ("x", "y", "sigma_x", "sigma_y", "flags", "ra", "dec", "pmra", "pmdec",
              "parallax", "epoch", "mag"):
        assert c in t.colnames, c
    # 0-based pixels of the identified stars: the fit's stars of this frame are among them
    with open(run["out"] / "fix.json") as fh:
        n_used = next(f["n_used"] for f in json.load(fh)["frames"]
                      if f["frame"] == "frame_02.fits")
    assert len(t) >= n_used >= 6
    assert np.all((t["x"] > -0.5) & (t["x"] < 399.5) & (t["y"] > -0.5) & (t["y"] < 399.5))
    assert t.meta["options"]["exclude_flags"] == ["saturated", "edge", "centroid", "blended"]


def test_same_settings_give_the_same_fix(run, tmp_path, capsys):
    doc = _resolve([str(run["out"]), "--out", str(tmp_path / "re")], capsys)
    a, b = run["fix"]["station"], doc["station"]
    for k in ("lat_deg", "lon_deg", "sigma_lat_arcsec", "sigma_lon_arcsec"):
        assert a[k] == b[k], k
    assert doc["n_stars"] == run["fix"]["n_stars"]
    assert doc["provenance"]["resolved_from"] == str(run["out"])
    # the originals are there unchanged: the same outputs as reduce, star tables included
    names = set(os.listdir(tmp_path / "re"))
    assert {"fix.json", "frame_00.fits", "frame_00.head", "frame_00.wcs", "stars",
            "report.html", "dov.csv"} <= names
    assert "residuals.png" not in names and doc["tan_fix"] is None   # the stored options
    assert sorted(os.listdir(tmp_path / "re" / "stars")) == sorted(
        os.listdir(run["out"] / "stars"))


def test_a_users_iers_file_moves_the_fix_by_the_rotation_angle(run, tmp_path, capsys):
    doc = _resolve([str(run["out"]), "--out", str(tmp_path / "re"), "--eop", str(run["eop"]),
                    "--no-annotate"], capsys)
    # the expected shift from erfa's Earth rotation angle directly, per frame, meaned
    dera = []
    for e0, e1, f in zip(run["fix"]["provenance"]["eop"], doc["provenance"]["eop"],
                         doc["frames"], strict=True):
        assert e1["ut1_utc_s"] - e0["ut1_utc_s"] == pytest.approx(0.1, abs=1e-7)
        utc = Time(f["time_utc"], scale="utc")
        u0 = erfa.utcut1(utc.jd1, utc.jd2, e0["ut1_utc_s"])
        u1 = erfa.utcut1(utc.jd1, utc.jd2, e1["ut1_utc_s"])
        dera.append(math.degrees(erfa.era00(*u1) - erfa.era00(*u0)) * 3600)
    dera = float(np.mean(dera))
    assert dera == pytest.approx(0.1 * 15.0411, abs=1e-3)
    a, b = run["fix"]["station"], doc["station"]
    dlon = (b["lon_deg"] - a["lon_deg"]) * 3600
    dlat = (b["lat_deg"] - a["lat_deg"]) * 3600
    # a rigid turn of every direction about the pole: 1.5″ in Λ; what differs is the
    # refraction of a field shifted by 1.5″ (≈ 58″·1.5″/206265″ ≈ 0.4 mas)
    assert dlon == pytest.approx(-dera, abs=0.005)
    assert abs(dlat) < 0.005
    assert b["sigma_lat_arcsec"] == pytest.approx(a["sigma_lat_arcsec"], rel=0.01)
    prov = doc["provenance"]
    assert prov["eop_file"] == str(run["eop"])
    assert "user file" in prov["iers_table_version"] and str(run["eop"]) in \
        prov["iers_table_version"]
    assert "frame_00.fits" not in os.listdir(tmp_path / "re")       # --no-annotate
    # reduce --eop over the frames gives what resolve --eop over their tables gives
    assert main(["reduce", *run["frames"], "--out", str(tmp_path / "red"), "--catalog",
                 run["catalog"], "--eop", str(run["eop"]), "--workers", "1", "--no-progress",
                 "--config", str(run["root"] / "instrument.toml"), "-q"]) == 0
    red = json.loads((tmp_path / "red" / "fix.json").read_text())
    for k in ("lat_deg", "lon_deg", "sigma_lat_arcsec", "sigma_lon_arcsec"):
        assert red["station"][k] == b[k], k
    assert red["provenance"]["eop_file"] == str(run["eop"])


def test_other_solver_options_and_bad_inputs(run, tmp_path, capsys):
    doc = _resolve([str(run["out"]), "--out", str(tmp_path / "re"), "--solver",
                    "fix_pivot=true", "--no-annotate"], capsys)
    assert doc["n_frames"] == 4
    assert doc["pivot_fixed"] and not run["fix"]["pivot_fixed"]     # the option was used
    # a solver key that does not exist, a folder without tables: one line, exit 2
    assert main(["resolve", str(run["out"]), "--out", str(tmp_path / "x"), "--solver",
                 "no_such_key=1"]) == 2
    assert "no_such_key" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["resolve", str(empty), "--out", str(tmp_path / "y")]) == 2
    assert "no stored star tables" in capsys.readouterr().err
    # the stored run's folder is never the output
    assert main(["resolve", str(run["out"]), "--out", str(run["out"] / "inner")]) == 2
    assert "must not be" in capsys.readouterr().err
    assert main(["resolve", str(run["out"]), "--out", str(tmp_path / "z"),
                 "--eop", str(tmp_path / "missing.all")]) == 2
    assert "no such Earth-orientation file" in capsys.readouterr().err
    # a frame that changed since its stars were stored (its digest in a copy of the run):
    # no annotated copies by default (noted), an error when they are required
    copy = tmp_path / "copy"
    shutil.copytree(run["out"], copy)
    p = copy / "stars" / "frame_04.ecsv"
    p.write_text(p.read_text().replace(validate.content_digest(run["frames"][2]), "ab" * 32))
    doc = _resolve([str(copy), "--out", str(tmp_path / "w")], capsys)
    assert any("frame_04.fits changed" in n for n in doc["notes"])
    assert "frame_00.fits" not in os.listdir(tmp_path / "w")
    assert doc["station"]["lat_deg"] == run["fix"]["station"]["lat_deg"]
    assert main(["resolve", str(copy), "--out", str(tmp_path / "v"), "--annotate"]) == 2
    assert "changed since" in capsys.readouterr().err


def test_a_campaign_its_night_means_and_its_resolve(tmp_path, capsys):
    """Two cycles of one night through `campaign` (serial): night means written beside the
    cycles; `resolve` of the campaign folder with the bumped IERS file moves every cycle's
    Λ by −ΔERA (the same settings giving the same fix: the cycle tests above)."""
    pytest.importorskip("dask.distributed", reason="the `dask` extra is not installed")
    from helpers import need_catalogue

    from zenith_astrometry import campaign, simulate

    need_catalogue()
    folder = tmp_path / "frames"
    for k, start in enumerate(["2025-07-15T20:00:00", "2025-07-15T20:10:00"]):
        sc = simulate.scenario("two-position", size=256, mag_limit=9.0, start_utc=start)
        simulate.simulate_cycle(sc, str(folder), seed=10 + k, workers=1, progress=False,
                                prefix=f"c{k}")
    files = campaign.find_frames([folder])
    cycles = campaign.group_cycles([campaign.header_info(f) for f in files])
    opts = {"prepare": {"keep_data": False, "identify_options": {"n_det": 15}},
            "solve": {"compare_tan": False, "plots": False}}
    out = tmp_path / "camp"
    summ = campaign.run_campaign(cycles, str(out), workers=0, progress=False, options=opts)
    assert summ["n_ok"] == 2
    nights = summ["nights"]
    assert os.path.isfile(nights["json"]) and os.path.isfile(nights["csv"])
    (g,) = nights["means"]
    assert g["n_cycles"] == 2 and g["night"] == "2025-07-15"
    # the night mean is the weighted mean of the two cycles (by hand)
    c0, c1 = summ["cycles"]
    w = np.array([1 / c0["sigma_lat_arcsec"] ** 2, 1 / c1["sigma_lat_arcsec"] ** 2])
    lat = (w[0] * c0["lat_deg"] + w[1] * c1["lat_deg"]) / w.sum()
    assert g["lat_deg"] == pytest.approx(lat, abs=1e-10)
    assert g["lat"]["sigma_internal"] == pytest.approx(1 / math.sqrt(w.sum()))
    assert all(os.path.isfile(c["source"]) for c in g["cycles"])
    assert json.loads((out / "campaign.json").read_text())["nights"]["csv"] == nights["csv"]
    # solved again from the star tables with the bumped IERS file (the campaign's date is
    # inside its range): every cycle's Λ moves by −ΔERA, Φ stays; new night means
    eop = bumped_finals(tmp_path / "finals2000A.all", dut=0.1, mjd=(60800, 60950))
    doc = _resolve([str(out), "--out", str(tmp_path / "re"), "--eop", str(eop)], capsys)
    assert doc["n_ok"] == 2 and doc["resolved_from"] == str(out)
    assert json.loads((tmp_path / "re" / "campaign.json").read_text())["resolved_from"] == \
        str(out)
    assert doc["nights"]["means"][0]["n_cycles"] == 2
    for a, b in zip(summ["cycles"], doc["cycles"], strict=True):
        utc = Time(a["time_utc"], scale="utc")
        e0 = erfa.utcut1(utc.jd1, utc.jd2, 0.0)
        e1 = erfa.utcut1(utc.jd1, utc.jd2, 0.1)
        dera = math.degrees(erfa.era00(*e1) - erfa.era00(*e0)) * 3600
        assert (b["lon_deg"] - a["lon_deg"]) * 3600 == pytest.approx(-dera, abs=0.005)
        assert abs(b["lat_deg"] - a["lat_deg"]) * 3600 < 0.005
        assert b["sigma_lon_arcsec"] == pytest.approx(a["sigma_lon_arcsec"], rel=0.01)


def test_the_eop_option_of_the_chain_and_the_stage(run, tmp_path):
    from zenith_astrometry import chain, stage
    from zenith_astrometry.exceptions import InputError

    opts = stage.options(eop=str(run["eop"]))
    assert isinstance(opts, chain.ChainOptions) and opts.eop == str(run["eop"])
    # checked when the options are made, before any frame
    with pytest.raises(InputError, match="no such Earth-orientation file"):
        stage.options(eop=str(tmp_path / "missing.all"))
    bad = tmp_path / "bad.all"
    bad.write_text("not an IERS table\n")
    with pytest.raises(InputError, match="finals2000A"):
        chain.ChainOptions(eop=str(bad))


def test_a_run_with_priors_is_solved_again_with_them(run, tmp_path, capsys):
    """The priors of a run (here: the fixture's own fix.json) are kept with its tables."""
    out = tmp_path / "p"
    assert main(["reduce", *run["frames"], "--out", str(out), "--catalog", run["catalog"],
                 "--config", str(run["root"] / "instrument.toml"), "--workers", "1",
                 "--priors", str(run["out"] / "fix.json"), "--no-progress", "-q"]) == 0
    fix = json.loads((out / "fix.json").read_text())
    doc = _resolve([str(out), "--out", str(tmp_path / "re"), "--no-annotate"], capsys)
    assert fix["priors"] and doc["priors"] == fix["priors"]
    for k in ("lat_deg", "lon_deg", "sigma_lat_arcsec", "sigma_lon_arcsec"):
        assert doc["station"][k] == fix["station"][k], k


def test_a_frame_left_out_is_stored_and_reconsidered(run, tmp_path, capsys, monkeypatch):
    """A frame the screening fit leaves out keeps its star table, marked with the reason;
    resolve reconsiders it under its own options: the same cycle as a run that kept it."""
    from zenith_astrometry import solver

    real = solver.fit_frame
    bad = os.path.basename(run["frames"][2])           # frame_04.fits

    def failing(stars, *a, **kw):
        if any(bad in str(f) for f in np.unique(np.asarray(stars["frame"]))):
            raise RuntimeError("a screening fit that fails on this frame")
        return real(stars, *a, **kw)

    out = tmp_path / "left"
    cfg = run["root"] / "instrument.toml"
    monkeypatch.setattr(solver, "fit_frame", failing)
    assert main(["reduce", *run["frames"], "--out", str(out), "--catalog", run["catalog"],
                 "--workers", "1", "--config", str(cfg), "--no-progress", "-q"]) == 0
    fix = json.loads((out / "fix.json").read_text())
    assert fix["n_frames"] == 3
    (skip,) = [s for s in fix["skipped"] if bad in s["file"]]
    assert "cannot be fitted" in skip["reason"] and "RuntimeError" in skip["reason"]
    t = starcache.read_frame_table(out / "stars" / "frame_04.ecsv")
    assert t.meta["left_out"]["reason"] == skip["reason"]
    assert starcache.read_frame_table(out / "stars" / "frame_00.ecsv").meta["left_out"] is None
    # resolved while the screening still fails: left out again, its table written again
    doc = _resolve([str(out), "--out", str(tmp_path / "again"), "--no-annotate"], capsys)
    assert doc["n_frames"] == 3
    assert next(s for s in doc["skipped"] if bad in s["file"])["reason"].startswith(
        "cannot be fitted")
    assert not any("(stored run)" in s["reason"] for s in doc["skipped"])
    assert starcache.read_frame_table(tmp_path / "again" / "stars" / "frame_04.ecsv"
                                      ).meta["left_out"]
    # resolved under options where it fits: readmitted, the fix of the run that kept it
    monkeypatch.setattr(solver, "fit_frame", real)
    doc = _resolve([str(out), "--out", str(tmp_path / "re"), "--no-annotate"], capsys)
    assert doc["n_frames"] == 4 and not doc["skipped"]
    assert any("reconsidered" in n and "frame_04.fits" in n for n in doc["notes"])
    for k in ("lat_deg", "lon_deg", "sigma_lat_arcsec", "sigma_lon_arcsec"):
        assert doc["station"][k] == pytest.approx(run["fix"]["station"][k], rel=1e-9,
                                                  abs=1e-12)


def test_resolve_skips_a_frame_whatever_it_raises(run, tmp_path, capsys, monkeypatch):
    """resolve names and skips a stored frame that raises anything (chain.skip_record), for
    a cycle and for a campaign's per-frame task, and solves the others."""
    real = starcache.frame_stars

    def odd(table, options):
        if "frame_02" in str(table.meta["frame"]["file"]):
            raise ZeroDivisionError("a library failing on odd data")
        return real(table, options)

    monkeypatch.setattr(starcache, "frame_stars", odd)
    doc = _resolve([str(run["out"]), "--out", str(tmp_path / "re"), "--no-annotate"], capsys)
    assert doc["n_frames"] == 3
    (skip,) = doc["skipped"]
    assert "frame_02.fits" in skip["file"]
    assert "unexpected ZeroDivisionError" in skip["reason"] and "traceback" not in skip
    path = run["frames"][1]
    t = starcache.read_frame_table(run["out"] / "stars" / "frame_02.ecsv")
    got = starcache._cached_extract(path, None, tables={path: t})
    assert got[1] is None and "unexpected ZeroDivisionError" in got[2]
