"""Night means of simulated cycles (simstars → solver.fit_cycle → combine), the combine
command and the campaign's night means.

Each cycle is a 4-position star table fitted by the solver; its fix.json-like document is
the solution's. A night of M cycles whose fixes scatter only as their σ say: the internal
σ gives pulls of unit scatter and χ²/dof of mean 1 (within 3 standard errors). With an
error common to each cycle but different between cycles (anomalous refraction drifting
over the hours; injected as a station shift τ per cycle, which is exact in this simulator:
simstars applies a common shift as a shift of the truth station), the internal σ is too
small, the external σ is larger (Birge ratio² ≈ 1 + τ²/σ²) and its pulls follow Student's
t with M − 1 degrees of freedom (scatter √((M − 1)/(M − 3))).
"""

import json
import math

import numpy as np
import pytest

from zenith_astrometry.camera import CameraModel
from zenith_astrometry.cli import main
from zenith_astrometry.combine import combine_fixes
from zenith_astrometry.simstars import simulate_star_table
from zenith_astrometry.solver import fit_cycle

NOMINAL = CameraModel(lon_deg=108.0, lat_deg=33.0, width=1024, height=1024)
TRUTH = NOMINAL.replace(lon_deg=108.0 + 2.0 / 3600, lat_deg=33.0 - 3.0 / 3600,
                        theta0_deg=5.0)
N_NIGHTS, M = 36, 6
TAU = 0.1          # arcsec, per coordinate: the cycle-common error between cycles


@pytest.fixture(scope="module")
def cycles():
    """N_NIGHTS × M fitted cycles (no common error) and their truth."""
    rng = np.random.default_rng(2024)
    out = []
    for n in range(N_NIGHTS):
        night = []
        for k in range(M):
            t = simulate_star_table(TRUTH, [0.0, 90.0, 180.0, 270.0], n_per_frame=12,
                                    sigma_px=0.1, rng=rng)
            sol = fit_cycle(t, NOMINAL, geodetic=(108.0, 33.0), per_frame=False,
                            frame_sigma_arcsec=0.0)
            doc = json.loads(json.dumps(sol.to_dict(), default=float))
            # nights a day apart, cycles 20 min apart from 21:00 local time (108° E)
            day = 1 + n % 28
            doc["time_utc"] = {"mean": f"2025-{7 + n // 28:02d}-{day:02d}T"
                                       f"{13 + k // 3:02d}:{20 * (k % 3):02d}:00"}
            night.append(doc)
        out.append(night)
    return out


def _shifted(doc, d_lat, d_lon_sky):
    d = json.loads(json.dumps(doc))
    st = d["station"]
    st["lat_deg"] += d_lat / 3600.0
    st["lon_deg"] += d_lon_sky / 3600.0 / math.cos(math.radians(st["lat_deg"]))
    return d


def _pulls(groups, kind):
    """(Φ, Λ·cos Φ) pulls of the night means against the truth with the ``kind`` σ."""
    cphi = math.cos(math.radians(TRUTH.lat_deg))
    p = []
    for g in groups:
        p.append((g["lat_deg"] - TRUTH.lat_deg) * 3600 / g["lat"][f"sigma_{kind}"])
        p.append((g["lon_deg"] - TRUTH.lon_deg) * 3600 * cphi / g["lon_sky"][f"sigma_{kind}"])
    return np.array(p)


def test_nights_of_honest_cycles(cycles):
    groups = combine_fixes([d for night in cycles for d in night])
    assert len(groups) == N_NIGHTS and all(g["n_cycles"] == M for g in groups)
    p = _pulls(groups, "internal")
    n = len(p)
    assert abs(np.mean(p)) < 3 / math.sqrt(n)
    assert abs(np.std(p) - 1) < 3 / math.sqrt(2 * n)
    # χ² of M cycles about their mean: M − 1 degrees of freedom, mean χ²/dof 1
    r = np.array([g[c]["chi2"] / g[c]["dof"] for g in groups for c in ("lat", "lon_sky")])
    assert abs(np.mean(r) - 1) < 3 * math.sqrt(2 / (M - 1)) / math.sqrt(len(r))


def test_scatter_between_cycles_is_seen_by_the_external_sigma(cycles):
    rng = np.random.default_rng(99)
    docs = [_shifted(d, *rng.normal(0, TAU, 2)) for night in cycles for d in night]
    groups = combine_fixes(docs)
    s_int = np.array([g[c]["sigma_internal"] for g in groups for c in ("lat", "lon_sky")])
    s_ext = np.array([g[c]["sigma_external"] for g in groups for c in ("lat", "lon_sky")])
    # the cycles' own σ (≈ 0.03″) against τ = 0.1″: the external σ is the larger in (nearly)
    # every night, and its ratio² estimates 1 + τ²/σ²
    sig = np.median([d["station"]["sigma_lat_arcsec"] for night in cycles for d in night])
    assert np.mean(s_ext > s_int) > 0.9
    birge2 = (s_ext / s_int) ** 2
    expected = 1 + TAU**2 / sig**2
    assert abs(np.mean(birge2) - expected) < 3 * expected * math.sqrt(2 / (M - 1)) / \
        math.sqrt(len(birge2)) + 0.1 * expected
    p_int, p_ext = _pulls(groups, "internal"), _pulls(groups, "external")
    n = len(p_ext)
    # internal σ: pulls scatter ≈ √(1 + τ²/σ²) (far from 1); external: Student's t, M − 1 dof
    assert np.std(p_int) > 2.0
    t_sd = math.sqrt((M - 1) / (M - 3))
    assert abs(np.mean(p_ext)) < 3 * t_sd / math.sqrt(n)
    assert abs(np.std(p_ext) - t_sd) < 3 * t_sd / math.sqrt(2 * n) + 0.1


def test_reference_from_the_register_and_its_significance(cycles, tmp_path, capsys):
    docs = cycles[0]
    truth_xi = (TRUTH.lat_deg - 33.0) * 3600
    truth_eta = (TRUTH.lon_deg - 108.0) * 3600 * math.cos(math.radians(33.0))
    reg = tmp_path / "stations.csv"
    reg.write_text("name,lat_deg,lon_deg,height_m,xi_arcsec,eta_arcsec,sigma_xi_arcsec,"
                   f"sigma_eta_arcsec\nPILLAR,33.0,108.0,400,{truth_xi + 0.5},{truth_eta},"
                   "0.05,0.05\n")
    paths = []
    for k, d in enumerate(docs):
        p = tmp_path / f"c{k}" / "fix.json"
        p.parent.mkdir()
        p.write_text(json.dumps(d))
        paths.append(str(p.parent))
    assert main(["combine", *paths, "--stations", str(reg), "--out", str(tmp_path / "o"),
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    g = doc["groups"][0]
    c = g["comparison"]
    assert "PILLAR" in c["source"]
    # the reference is 0.5″ north of the truth in ξ: the mean's Δξ ≈ −0.5″ with the
    # reference's σ in quadrature; Δη consistent with 0
    assert c["dxi_arcsec"] == pytest.approx(-0.5, abs=4 * c["sigma_dxi_internal_arcsec"])
    assert c["sigma_dxi_internal_arcsec"] == pytest.approx(
        math.hypot(g["dov"]["sigma_xi_internal_arcsec"], 0.05))
    assert c["significance_xi"] < -5
    assert abs(c["significance_eta"]) < 4
    assert doc["files"]["csv"].endswith("nights.csv")
    from astropy.table import Table

    t = Table.read(doc["files"]["csv"], format="ascii.csv")
    assert len(t) == 1 and t["n_cycles"][0] == M
    assert t["dxi_arcsec"][0] == pytest.approx(c["dxi_arcsec"])
    # every JSON key is documented in docs/cli.md, section combine, and every CSV column
    import os

    with open(os.path.join(os.path.dirname(__file__), "..", "docs", "cli.md")) as fh:
        text = fh.read()
    section = text[text.index("## combine"):]
    for key in list(doc) + list(t.colnames):
        assert f"`{key}`" in section, key
    # bad inputs: one line, exit 2
    assert main(["combine", str(tmp_path / "nothing")]) == 2
    assert main(["combine", *paths, "--reference", "1"]) == 2
