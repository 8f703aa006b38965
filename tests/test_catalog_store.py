"""The HEALPix tile store on small stores built in tmp_path."""

import json
import threading

import numpy as np
import pytest

from zenith_astrometry import catalog
from zenith_astrometry.catalog import store as st
from zenith_astrometry.exceptions import CatalogError, InputError

META = {"source": "test stars", "release": "Gaia DR3", "epoch": 2016.0, "mag_limit": 12.0,
        "mag_band": "V"}


def random_rows(n=3000, seed=5, origin=0, id0=1):
    rng = np.random.default_rng(seed)
    rows = np.zeros(n, dtype=st.STORE_DTYPE)
    rows["source_id"] = np.arange(id0, id0 + n, dtype=np.int64) + 2**60
    rows["ra"] = rng.uniform(0, 360, n)
    rows["dec"] = np.degrees(np.arcsin(rng.uniform(-1, 1, n)))
    rows["pmra"] = rng.normal(0, 20, n)
    rows["pmdec"] = rng.normal(0, 20, n)
    rows["parallax"] = rng.uniform(0.1, 10, n)
    rows["mag"] = rng.uniform(2, 12, n)
    rows["gmag"] = np.nan
    rows["b_v"] = np.nan
    rows["origin"] = origin
    return rows


@pytest.fixture
def small_store(tmp_path):
    rows = random_rows()
    # a dense patch so that cones see many stars
    patch = random_rows(500, seed=6, id0=10**6)
    patch["ra"] = 200 + np.random.default_rng(7).uniform(-1.5, 1.5, 500)
    patch["dec"] = 50 + np.random.default_rng(8).uniform(-1.5, 1.5, 500)
    rows = np.concatenate([rows, patch])
    root = tmp_path / "store"
    with st.write_lock(root):
        st.write_store(root, rows, META, [{"kind": "test", "stars": len(rows)}])
    return root, rows


def brute_cone(rows, ra, dec, r, mag=None):
    d = st.angular_distance_deg(ra, dec, rows["ra"], rows["dec"])
    keep = d <= r
    if mag is not None:
        keep &= rows["mag"] <= mag
    return set(rows["source_id"][keep].astype(str))


@pytest.mark.parametrize("ra,dec,r", [(200, 50, 1.0), (200.5, 49.2, 2.0), (0.1, 0.0, 3.0),
                                      (359.9, -89.5, 2.0), (10, 89.9, 1.0), (90, 10, 15)])
def test_cone_equals_brute_force(small_store, ra, dec, r):
    root, rows = small_store
    t = catalog.cone(ra, dec, r, store=root)
    assert set(t["id"]) == brute_cone(rows, ra, dec, r)
    assert np.all(np.diff(t["mag"]) >= 0)
    t = catalog.cone(ra, dec, r, mag_limit=8.0, store=root)
    assert set(t["id"]) == brute_cone(rows, ra, dec, r, 8.0)


def test_table_contract(small_store):
    root, _ = small_store
    t = catalog.cone(200, 50, 1.5, store=root)
    assert len(t) > 50
    for c in ("id", "ra", "dec", "pmra", "pmdec", "parallax", "rv", "mag"):
        assert c in t.colnames
    assert t["id"].dtype.kind == "U"
    assert int(t["id"][0]) > 2**53  # ids beyond float precision survive as strings
    assert t.meta["epoch"] == 2016.0 and t.meta["release"] == "Gaia DR3"
    assert t.meta["source"] == "test stars"


@pytest.mark.parametrize("lo,hi", [(49.0, 51.0), (-90, -80), (85, 90), (-5, 5)])
def test_band_equals_brute_force(small_store, lo, hi):
    root, rows = small_store
    t = catalog.band(lo, hi, store=root)
    keep = (rows["dec"] >= lo) & (rows["dec"] <= hi)
    assert set(t["id"]) == set(rows["source_id"][keep].astype(str))


def test_manifest_contents(small_store):
    root, rows = small_store
    m = json.loads((root / "manifest.json").read_text())
    assert m["counts"]["stars"] == len(rows)
    assert m["healpix"] == {"level": 5, "nside": 32, "order": "nested", "frame": "icrs",
                            "npix": 12288, "at": "catalogue epoch"}
    for key in ("source", "release", "epoch", "mag_limit", "columns", "licence", "credit",
                "provenance", "files"):
        assert key in m
    info = st.TileStore(root).info()
    assert info["counts"]["stars"] == len(rows)


def test_missing_store_is_a_clear_error(tmp_path):
    with pytest.raises(CatalogError, match="no catalogue store"):
        catalog.cone(10, 10, 1, store=tmp_path / "nothing")


def test_missing_data_file(small_store):
    root, _ = small_store
    for p in root.glob("stars-*.npy"):
        p.unlink()
    with pytest.raises(CatalogError, match="do not exist"):
        st.TileStore(root)


def test_truncated_data_file(small_store):
    root, _ = small_store
    p = next(root.glob("stars-*.npy"))
    p.write_bytes(p.read_bytes()[:-48])
    with pytest.raises(CatalogError, match="truncated or corrupted"):
        st.TileStore(root)


def test_corrupted_tile_is_detected(small_store):
    root, rows = small_store
    ts = st.TileStore(root)
    pix = int(st.pixels_of(200.0, 50.0))
    start = int(ts.tiles["start"][pix])
    assert ts.tiles["count"][pix] > 0
    p = ts._stars_path
    del ts
    data = bytearray(p.read_bytes())
    header = len(data) - len(rows) * st.STORE_DTYPE.itemsize
    k = header + start * st.STORE_DTYPE.itemsize + 20  # inside a coordinate
    data[k] ^= 0xFF
    p.write_bytes(bytes(data))
    fresh = st.TileStore(root)  # sizes still fine
    with pytest.raises(CatalogError, match="CRC-32"):
        fresh.cone(200, 50, 0.5)
    # a cone elsewhere still works, and the full check finds the damage
    assert len(fresh.cone(20, -30, 3)) >= 0
    with pytest.raises(CatalogError, match="SHA-256"):
        fresh.verify()


def test_corrupted_index_is_detected(small_store):
    root, _ = small_store
    p = next(root.glob("tiles-*.npy"))
    data = bytearray(p.read_bytes())
    data[-3] ^= 0x01
    p.write_bytes(bytes(data))
    with pytest.raises(CatalogError, match="SHA-256"):
        st.TileStore(root)


def test_bad_query_input(small_store):
    root, _ = small_store
    with pytest.raises(InputError):
        catalog.cone(10, 95, 1, store=root)
    with pytest.raises(InputError):
        catalog.cone(10, 10, -1, store=root)
    with pytest.raises(InputError):
        catalog.band(10, 5, store=root)


def test_concurrent_writers_and_reopen(small_store):
    root, _rows = small_store
    reader = catalog.open_store(root)
    n0 = len(reader.stars)

    def add(seed):
        new = random_rows(100, seed=seed, origin=1, id0=10**7 * seed)
        with st.write_lock(root):
            old, m = st.read_all_rows(root)
            st.write_store(root, st.merge_rows(old, new), META,
                           [*m["provenance"], {"kind": "add", "seed": seed}])

    threads = [threading.Thread(target=add, args=(s,)) for s in range(1, 5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ts = st.TileStore(root)
    ts.verify()
    assert len(ts.stars) == n0 + 400
    assert len(ts.manifest["provenance"]) == 5
    assert len(list(root.glob("stars-*.npy"))) == 1  # old versions removed
    # the cached reader notices the new version
    assert catalog.open_store(root) is not reader
    assert len(catalog.open_store(root).stars) == n0 + 400


def test_merge_replaces_same_source_id(small_store):
    _root, rows = small_store
    new = rows[:10].copy()
    new["mag"] = 1.0
    new["origin"] = 1
    merged = st.merge_rows(rows, new)
    assert len(merged) == len(rows)
    assert np.sum(merged["origin"] == 1) == 10


def test_store_location(monkeypatch, tmp_path):
    monkeypatch.setenv(st.ENV_VAR, str(tmp_path / "x"))
    path, why = st.default_store_path()
    assert path == (tmp_path / "x").resolve() and st.ENV_VAR in why
    monkeypatch.delenv(st.ENV_VAR)
    path, why = st.default_store_path()
    assert path.name in ("catalog_cache", "catalog")
    assert ("source checkout" in why) == (path.name == "catalog_cache")



def test_store_pickles_by_location(small_store):
    import pickle

    root, _ = small_store
    ts = st.TileStore(root)
    blob = pickle.dumps(ts)
    assert len(blob) < 2000  # not the star data
    again = pickle.loads(blob)
    assert len(again.cone(200, 50, 1.0)) == len(ts.cone(200, 50, 1.0)) > 0
