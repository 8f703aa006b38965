"""The online Gaia path, offline: request building and a replayed stored response."""

from pathlib import Path

import numpy as np
import pytest

from zenith_astrometry import catalog
from zenith_astrometry.catalog import gaia_online
from zenith_astrometry.catalog import store as st
from zenith_astrometry.exceptions import CatalogError, InputError

RESPONSE = Path(__file__).parent / "data" / "gaia_dr3_cone_response.vot"


def test_queries_are_built_without_network():
    q = gaia_online.cone_query(150, 30, 0.25, 14)
    assert "FROM gaiadr3.gaia_source" in q
    assert "CIRCLE('ICRS', 150.00000000, 30.00000000, 0.25000000)" in q
    assert "phot_g_mean_mag <= 14.000" in q and "pmra IS NOT NULL" in q
    q = gaia_online.band_query(47.5, 52.5, 13)
    assert "dec BETWEEN 47.50000000 AND 52.50000000" in q
    with pytest.raises(InputError):
        gaia_online.cone_query(0, 95, 1, 14)
    with pytest.raises(InputError):
        gaia_online.band_query(10, 0, 14)
    with pytest.raises(InputError):
        gaia_online.cone_query(0, 0, 1, 30)


def test_v_from_g_relation():
    # Riello et al. (2021) table C.2 at BP-RP = 0, 1, 2
    v = gaia_online.v_from_g([10.0, 10.0, 10.0, 10.0], [0.0, 1.0, 2.0, np.nan])
    assert v == pytest.approx([10.02704, 10.0 + 0.02704 - 0.01424 + 0.2156 - 0.01426,
                               10.0 + 0.02704 - 0.02848 + 0.8624 - 0.11408, 10.25], abs=1e-5)


def test_replayed_response_into_new_store(tmp_path):
    resp = gaia_online.read_response(RESPONSE)
    root = tmp_path / "store"
    prov = gaia_online.fetch_into_store(root, cone=(150, 30, 0.25), gmag_limit=14,
                                        response=RESPONSE)
    assert prov["stars"] == len(resp) == 37
    assert prov["kind"] == "gaia-dr3-tap" and "CONTAINS" in prov["query"]
    t = catalog.cone(150, 30, 0.3, store=root)
    assert len(t) == 37 and set(t["origin"]) == {1}
    assert set(t["id"]) == {str(s) for s in resp["source_id"]}
    # the ids carry the HEALPix pixel, and big ids survive as strings
    sid = np.array([int(s) for s in t["id"]])
    assert np.all((sid >> 49) == st.pixels_of(t["ra"], t["dec"]))
    row = t[t["id"] == str(resp["source_id"][0])][0]
    assert row["gmag"] == pytest.approx(float(resp["phot_g_mean_mag"][0]))
    assert row["rv"] != 0  # bright enough for a radial velocity
    assert np.all(t["parallax"] >= 0)  # the negative parallax became "unknown"
    m = st.TileStore(root).manifest
    assert m["provenance"][-1]["query"] == prov["query"]
    assert m["counts"]["by_origin"] == {"gaia-dr3-tap": 37}


def test_replay_merges_into_existing_store(tmp_path):
    root = tmp_path / "store"
    rows = np.zeros(3, dtype=st.STORE_DTYPE)
    resp = gaia_online.read_response(RESPONSE)
    rows["source_id"] = [int(resp["source_id"][0]), 7, 8]
    rows["ra"] = [150.0, 150.1, 10.0]
    rows["dec"] = [30.0, 30.1, -10.0]
    rows["mag"] = 9.0
    with st.write_lock(root):
        st.write_store(root, rows, {"source": "default", "release": "Gaia DR3", "epoch": 2016.0,
                                    "mag_limit": 10.5, "mag_band": "V"}, [{"kind": "x"}])
    gaia_online.fetch_into_store(root, cone=(150, 30, 0.25), gmag_limit=14, response=RESPONSE)
    ts = st.TileStore(root)
    ts.verify()
    assert len(ts.stars) == 37 + 2  # one replaced, two kept
    assert [p["kind"] for p in ts.manifest["provenance"]] == ["x", "gaia-dr3-tap"]
    assert "Gaia DR3 archive" in ts.manifest["source"]


def test_bad_response(tmp_path):
    from astropy.table import Table

    with pytest.raises(CatalogError, match="lacks the columns"):
        gaia_online.fetch_into_store(tmp_path / "s", cone=(1, 1, 1), response=Table({"ra": [1.0]}))
    with pytest.raises(InputError):
        gaia_online.fetch_into_store(tmp_path / "s", response=RESPONSE)
