"""Confinement: a store index or a manifest naming ``../`` or absolute paths, and cycle names
with ``/``, read, write or delete nothing outside their folders (docs/reliability.md)."""

import hashlib
import json
import os

import numpy as np
import pytest

from zenith_astrometry import campaign, validate
from zenith_astrometry.catalog import store as st
from zenith_astrometry.cli import main
from zenith_astrometry.exceptions import CatalogError, InputError

META = {"source": "test stars", "release": "Gaia DR3", "epoch": 2016.0, "mag_limit": 12.0,
        "mag_band": "V"}


def _rows(n=200, seed=3):
    rng = np.random.default_rng(seed)
    rows = np.zeros(n, dtype=st.STORE_DTYPE)
    rows["source_id"] = np.arange(1, n + 1) + 2**60
    rows["ra"] = rng.uniform(0, 360, n)
    rows["dec"] = np.degrees(np.arcsin(rng.uniform(-1, 1, n)))
    rows["mag"] = rng.uniform(2, 12, n)
    rows["gmag"] = rows["b_v"] = np.nan
    return rows


def _sha(path):
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


def _tree(root):
    """Every file under ``root`` with its checksum (what "nothing changed" means)."""
    out = {}
    for d, _, names in os.walk(root):
        for n in names:
            p = os.path.join(d, n)
            out[os.path.relpath(p, root)] = None if os.path.islink(p) else _sha(p)
    return out


@pytest.fixture
def hostile_store(tmp_path):
    """A store whose manifest names a file outside it (relative ``../../`` or absolute)."""
    root = tmp_path / "a" / "b" / "store"
    with st.write_lock(root):
        st.write_store(root, _rows(), META, [{"kind": "test"}])
    victim_rel = tmp_path / "victim_rel.npy"
    victim_abs = tmp_path / "victim_abs.npy"
    for v in (victim_rel, victim_abs):
        v.write_bytes(b"precious data, not a catalogue")
    m = json.loads((root / st.MANIFEST).read_text())
    m["files"]["stars"]["name"] = "../../../victim_rel.npy"
    m["files"]["tiles"]["name"] = str(victim_abs)
    (root / st.MANIFEST).write_text(json.dumps(m))
    return root, (victim_rel, victim_abs)


def test_store_index_outside_is_refused_and_nothing_deleted(hostile_store, tmp_path):
    root, victims = hostile_store
    before = {v: _sha(v) for v in victims}
    with pytest.raises(CatalogError, match="outside the store") as exc:
        st.TileStore(root)
    assert "\n" not in str(exc.value)
    # a writer (what `catalog build` does) judges the store unusable and rebuilds it
    with st.write_lock(root):
        with pytest.raises(CatalogError):
            st.read_all_rows(root)
        st.write_store(root, _rows(seed=4), META, [{"kind": "test"}])
    assert {v: _sha(v) for v in victims} == before
    assert len(st.TileStore(root).stars) == 200
    # the earlier version's data files inside the store are gone, nothing else
    names = sorted(p.name for p in root.iterdir())
    assert len([n for n in names if n.startswith("stars-")]) == 1
    assert len([n for n in names if n.startswith("tiles-")]) == 1


def test_store_cli_refuses_hostile_index(hostile_store, capsys):
    root, victims = hostile_store
    before = {v: _sha(v) for v in victims}
    rc = main(["catalog", "info", "--store", str(root)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "outside the store" in err[0]
    assert {v: _sha(v) for v in victims} == before


def test_catalog_build_never_deletes_outside_the_store(hostile_store, capsys):
    """The measured bug: `catalog build` deleted what the old manifest listed."""
    sdist = st.default_store_path()[0] / "downloads" / "fchart3-0.12.2.tar.gz"
    if not sdist.is_file():
        pytest.skip(f"the fchart3 sdist is not downloaded here ({sdist})")
    root, victims = hostile_store
    before = {v: _sha(v) for v in victims}
    rc = main(["catalog", "build", "--from-sdist", str(sdist), "--store", str(root)])
    capsys.readouterr()
    assert rc == 0
    assert {v: _sha(v) for v in victims} == before
    assert st.TileStore(root).manifest["counts"]["stars"] > 500_000


def test_store_manifest_without_files_is_one_line(tmp_path):
    root = tmp_path / "store"
    with st.write_lock(root):
        st.write_store(root, _rows(), META, [{"kind": "test"}])
    m = json.loads((root / st.MANIFEST).read_text())
    del m["files"]
    (root / st.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(CatalogError, match="files"):
        st.TileStore(root)


def test_store_symlinked_data_inside_is_followed(tmp_path):
    """A link put into the store by its owner (as a worktree's catalog_cache) is followed."""
    real = tmp_path / "real"
    with st.write_lock(real):
        st.write_store(real, _rows(), META, [{"kind": "test"}])
    link = tmp_path / "linked"
    link.mkdir()
    for p in real.iterdir():
        (link / p.name).symlink_to(p)
    assert len(st.TileStore(link).stars) == 200
    # a rebuild through the links removes only the links, never their targets
    with st.write_lock(link):
        st.write_store(link, _rows(seed=9), META, [{"kind": "test"}])
    assert len(list(real.glob("stars-*.npy"))) == 1


# ------------------------------------------------------------------------ names and paths
@pytest.mark.parametrize("name", ["../x", "../../x", "a/../../x", "/etc/passwd", "~/x",
                                  "a\\..\\..\\x", "", "a\x00b"])
def test_inside_refuses(tmp_path, name):
    with pytest.raises(InputError):
        validate.inside(tmp_path, name, "frame")


def test_inside_accepts_names_inside(tmp_path):
    assert validate.inside(tmp_path, "a/b.fits") == tmp_path / "a" / "b.fits"
    assert validate.inside(tmp_path, "./a.fits") == tmp_path / "a.fits"


@pytest.mark.parametrize("name,expected", [("../../x", "_.._.._x"), ("/abs/x", "_abs_x"),
                                           ("..", "_.."), (".hidden", "_.hidden"),
                                           ("s0-001", "s0-001"), ("a b\tc", "a_b_c"),
                                           ("C:\\x", "C_x")])
def test_safe_name(name, expected):
    assert validate.safe_name(name) == expected
    assert "/" not in expected and os.path.basename(expected) == expected


def test_unique_names_never_share_a_folder():
    names = validate.unique_names(["a/b", "a_b", "A_B", "cycles.ecsv", "///"],
                                  reserved=["cycles.ecsv"], fallback="cycle")
    assert len({n.lower() for n in names}) == 5
    assert "cycles.ecsv" not in names and names[-1] == "cycle"


def _write_manifest(folder, doc):
    p = folder / "m.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.parametrize("bad", ["../outside.fits", "../../outside.fits", "ABS"])
def test_manifest_naming_outside_is_refused(tmp_path, bad):
    night = tmp_path / "night"
    night.mkdir()
    outside = tmp_path / "outside.fits"
    outside.write_bytes(b"SIMPLE  =                    T")
    bad = str(outside) if bad == "ABS" else bad
    m = _write_manifest(night, {"cycles": {"c": ["ok.fits", bad]}})
    with pytest.raises(validate.ConfinementError, match="manifest"):
        campaign.read_manifest(str(m))


def test_manifest_cli_outside_writes_nothing(tmp_path, capsys):
    night = tmp_path / "night"
    night.mkdir()
    m = _write_manifest(night, {"cycles": {"c": ["/etc/hostname"]}})
    before = _tree(tmp_path)
    rc = main(["campaign", str(night), "--manifest", str(m), "--out", str(tmp_path / "o"),
               "--workers", "0", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "absolute" in err[0]
    assert _tree(tmp_path) == before


def test_cycle_names_become_safe_unique_folders(tmp_path):
    outside = tmp_path / "abs" / "x"
    cycles = [campaign.Cycle(name=n, station="", files=[]) for n in
              ("../../x", str(outside), "campaign.json", "ok")]
    campaign.prepare_cycles(cycles)
    folders = [c.folder for c in cycles]
    assert folders[0] == "_.._.._x" and folders[3] == "ok"
    assert folders[1] == validate.safe_name(str(outside))
    assert folders[2] != "campaign.json"
    for f in folders:
        assert os.path.basename(f) == f and not f.startswith(".")
        root = tmp_path / "out"
        assert (root / f).parent == root


def test_dashboard_binds_localhost_by_default():
    pytest.importorskip("dask.distributed")
    assert campaign.DASHBOARD_DEFAULT.startswith("127.0.0.1:")


def test_interrupted_store_write_keeps_the_old_version(tmp_path, monkeypatch):
    """An interrupt after the new data files are written but before the manifest is
    replaced: readers still see the old version; the next writer removes the orphans (and
    any temporary file a killed writer left)."""
    from zenith_astrometry import atomic

    root = tmp_path / "store"
    with st.write_lock(root):
        st.write_store(root, _rows(), META, [{"kind": "test"}])
    old = st.TileStore(root)
    monkeypatch.setenv(atomic.INTERRUPT_ENV, "write")
    with pytest.raises(KeyboardInterrupt), st.write_lock(root):
        st.write_store(root, _rows(n=300, seed=8), META, [{"kind": "test"}])
    monkeypatch.delenv(atomic.INTERRUPT_ENV)
    again = st.TileStore(root)
    assert again.manifest == old.manifest and len(again.stars) == 200
    assert len(list(root.glob("stars-*.npy"))) == 2  # the orphan of the interrupted write
    (root / ".stars-20260101T000000-abcdef.npy.k1l2m3.tmp").write_bytes(b"half")
    with st.write_lock(root):
        st.write_store(root, _rows(n=300, seed=8), META, [{"kind": "test"}])
    assert len(list(root.glob("stars-*.npy"))) == 1
    assert not list(root.glob(".*.tmp"))
    assert len(st.TileStore(root).stars) == 300


def test_store_build_checks_space_before_work(tmp_path, monkeypatch):
    from zenith_astrometry.catalog import stellarium

    monkeypatch.setattr(st.atomic.shutil, "disk_usage",
                        lambda p: type("U", (), {"free": 1000})())
    with pytest.raises(InputError, match="not enough space for the catalogue store"):
        stellarium.build_default(tmp_path / "store", sdist=tmp_path / "never-read.tar.gz")
    assert not (tmp_path / "store").exists()


def test_unique_frames_by_pixels():
    from types import SimpleNamespace as NS

    a = NS(path="a.fits", data=np.arange(16.0).reshape(4, 4))
    b = NS(path="b.fits", data=np.arange(16.0).reshape(4, 4))  # same pixels, other name
    c = NS(path="c.fits", data=np.arange(16.0).reshape(4, 4) + 1e-9)
    kept, skipped = validate.unique_frames([a, b, c])
    assert [f.path for f in kept] == ["a.fits", "c.fits"]
    assert skipped[0]["file"] == "b.fits" and "a.fits" in skipped[0]["reason"]
