"""Campaigns: simulated cycles reduced serially and on a 2-worker LocalCluster agree exactly;
a failing cycle is reported with its reason while the others finish."""

import json
import os

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table
from helpers import need_catalogue

from zenith_astrometry import campaign, simulate
from zenith_astrometry.cli import main

pytest.importorskip("dask.distributed", reason="the `dask` extra is not installed")

# dask.distributed's comms occasionally leave a probe socket for the garbage collector
# (distributed's, not ours): only that ResourceWarning is ignored here.
pytestmark = [
    pytest.mark.filterwarnings("ignore:unclosed <socket.socket:ResourceWarning"),
    pytest.mark.filterwarnings(
        "ignore:Exception ignored in. <socket.socket:pytest.PytestUnraisableExceptionWarning"),
]

# small frames, few bright stars, a light identification: the whole module runs in seconds
# (the TAN comparison fits are the annotate tests' business)
OPTIONS = {"prepare": {"keep_data": False, "identify_options": {"n_det": 15}},
           "solve": {"compare_tan": False}}
STARTS = ["2025-07-15T20:00:00", "2025-07-15T20:10:00"]


@pytest.fixture(scope="module")
def night(tmp_path_factory):
    need_catalogue()
    folder = tmp_path_factory.mktemp("night")
    truth = []
    for k, start in enumerate(STARTS):
        sc = simulate.scenario("two-position", size=256, mag_limit=9.0, start_utc=start)
        cyc = simulate.simulate_cycle(sc, str(folder), seed=10 + k, workers=1, progress=False,
                                      prefix=f"c{k}")
        truth.append(cyc.truth)
    # a third cycle whose frames hold no star (the dome was closed)
    rng = np.random.default_rng(5)
    for j, rot in enumerate((0.0, 180.0)):
        with fits.open(folder / "c0_00.fits") as hdul:
            hdr = hdul[0].header.copy()
        hdr["ROTANGLE"] = rot
        hdr["DATE-OBS"] = f"2025-07-15T20:30:{20 * j:02d}.000"
        del hdr["DATE-AVG"]
        data = (600 + rng.normal(0, 5, (256, 256))).astype(np.int32)
        fits.PrimaryHDU(data, header=hdr).writeto(folder / f"c2_{j:02d}.fits")
    return folder, truth


def _cycles(folder):
    files = campaign.find_frames([folder])
    return campaign.group_cycles([campaign.header_info(f) for f in files])


def test_grouping_finds_the_cycles(night):
    folder, _ = night
    cycles = _cycles(folder)
    assert [len(c.files) for c in cycles] == [2, 2, 2]
    assert [os.path.basename(c.files[0])[:2] for c in cycles] == ["c0", "c1", "c2"]


def test_serial_and_two_workers_agree_and_failure_is_reported(night, tmp_path):
    folder, truth = night
    cycles = _cycles(folder)
    serial = campaign.run_campaign(cycles, str(tmp_path / "serial"), workers=0,
                                   progress=False, options=OPTIONS)
    dask = campaign.run_campaign(cycles, str(tmp_path / "dask"), workers=2, progress=False,
                                 options=OPTIONS)
    assert dask["mode"] == "dask:LocalCluster(2)"
    for s in (serial, dask):
        assert s["n_cycles"] == 3 and s["n_ok"] == 2 and s["n_failed"] == 1
        bad = s["cycles"][2]
        assert bad["status"] == "failed"
        assert "no star" in bad["reason"]
        assert len(bad["skipped"]) == 2
    keys = ("lat_deg", "lon_deg", "sigma_lat_arcsec", "sigma_lon_arcsec", "xi_arcsec",
            "eta_arcsec", "n_stars", "n_rejected", "rms_px")
    for a, b in zip(serial["cycles"], dask["cycles"]):
        assert a["cycle"] == b["cycle"]
        for k in keys:
            assert a[k] == b[k], (a["cycle"], k)
    # the fixes are physical: within 5 σ of the simulated truth
    for c, t in zip(serial["cycles"][:2], truth):
        xi_true = t["station"]["xi_arcsec"]
        eta_true = t["station"]["eta_arcsec"]
        assert abs(c["xi_arcsec"] - xi_true) < 5 * c["sigma_xi_arcsec"] + 0.05
        assert abs(c["eta_arcsec"] - eta_true) < 5 * c["sigma_eta_arcsec"] + 0.05
    # outputs: table (ECSV + CSV), plot, per-cycle folders with fix.json and annotated frames
    out = tmp_path / "dask"
    t = Table.read(out / "cycles.ecsv")
    assert list(t["status"]) == ["ok", "ok", "failed"]
    assert t["sigma_lat_arcsec"].unit == "arcsec"
    assert (out / "cycles.csv").exists() and (out / "fix_vs_time.png").stat().st_size > 10000
    c0 = out / serial["cycles"][0]["cycle"]
    fix = json.loads((c0 / "fix.json").read_text())
    assert fix["station"]["lat_deg"] == serial["cycles"][0]["lat_deg"]
    assert sorted(p.name for p in c0.iterdir() if p.suffix == ".fits") == ["c0_00.fits",
                                                                            "c0_01.fits"]
    with fits.open(c0 / "c0_00.fits") as hdul:
        assert hdul[0].header["ZA_NFRM"] == 2
        assert "ZA_STARS" in hdul


def test_campaign_cli_json_when_no_cycle_solves(night, tmp_path, capsys):
    folder, _ = night
    # a manifest names frames inside its own folder (docs/reliability.md): links to them here
    manifest = tmp_path / "m.csv"
    for j in range(2):
        (tmp_path / f"c2_{j:02d}.fits").symlink_to(folder / f"c2_{j:02d}.fits")
    manifest.write_text("file,cycle\n" + "".join(f"c2_{j:02d}.fits,dark\n" for j in range(2)))
    rc = main(["campaign", str(folder), "--out", str(tmp_path / "o"), "--workers", "0",
               "--manifest", str(manifest), "--no-progress", "--json"])
    captured = capsys.readouterr()
    assert rc == 2
    doc = json.loads(captured.out)  # still one JSON document on stdout
    assert doc["n_cycles"] == 1 and doc["n_ok"] == 0
    assert doc["cycles"][0]["cycle"] == "dark" and doc["cycles"][0]["status"] == "failed"
    assert "no cycle could be solved" in captured.err
    # a failed run writes nothing (an earlier run's results would stay as they were)
    assert not (tmp_path / "o").exists() and doc["written"] is False
    # every JSON key is documented in docs/cli.md, section campaign
    here = os.path.dirname(os.path.abspath(__file__))
    with open(os.path.join(here, "..", "docs", "cli.md")) as fh:
        text = fh.read()
    section = text[text.index("## campaign"):]
    for key in list(doc) + list(doc["cycles"][0]):
        assert f"`{key}`" in section, key


def test_existing_scheduler_and_pinned_blas(night, tmp_path):
    """--scheduler ADDRESS: the campaign runs on a cluster it did not start (and leaves it up);
    our LocalCluster's workers have one BLAS/OpenMP thread each."""
    folder, _ = night
    dark = [c for c in _cycles(folder) if os.path.basename(c.files[0]).startswith("c2")]
    client, cluster = campaign._make_client(1, None)
    try:
        env = client.run(lambda: {k: os.environ.get(k) for k in campaign.BLAS_ENV})
        assert all(v == "1" for e in env.values() for v in e.values())
        s = campaign.run_campaign(dark, str(tmp_path / "o"), scheduler=cluster.scheduler_address,
                                  progress=False, options=OPTIONS)
        assert s["mode"] == f"dask:{cluster.scheduler_address}"
        assert s["n_cycles"] == 1 and s["cycles"][0]["status"] == "failed"
        assert len(client.scheduler_info()["workers"]) == 1  # still up: not ours to close
    finally:
        client.close()
        cluster.close()
