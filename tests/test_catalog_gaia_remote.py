"""Live Gaia archive checks (network: run with pytest --remote-data)."""

import numpy as np
import pytest

from zenith_astrometry.catalog import gaia_online
from zenith_astrometry.catalog import store as st


@pytest.mark.remote_data
def test_live_cone_agrees_with_default_store(tmp_path):
    pytest.importorskip("astroquery")
    prov = gaia_online.fetch_into_store(tmp_path / "s", cone=(269.45, 4.74, 0.3),
                                        gmag_limit=11.0)
    assert prov["stars"] > 0
    live = st.TileStore(tmp_path / "s").cone(269.45, 4.74, 0.3)
    root, _ = st.default_store_path()
    if not (root / st.MANIFEST).is_file():
        pytest.skip("the default catalogue is not built")
    ref = st.TileStore(root).cone(269.45, 4.74, 0.3)
    common = np.intersect1d(live["id"], ref["id"])
    assert len(common) > 0
    for sid in common:
        a, b = live[live["id"] == sid][0], ref[ref["id"] == sid][0]
        assert st.angular_distance_deg(a["ra"], a["dec"], b["ra"], b["dec"]) * 3.6e6 < 0.5
        assert abs(a["pmra"] - b["pmra"]) < 0.01 and abs(a["pmdec"] - b["pmdec"]) < 0.01
