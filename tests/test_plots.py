"""Quality plots and the per-frame fix plot: made from the right numbers, readable."""

import math
import os

import numpy as np
import pytest
from astropy.table import Table

from zenith_astrometry import atomic, plots
from zenith_astrometry.camera import CameraModel
from zenith_astrometry.simstars import cycle_rotations, simulate_star_table
from zenith_astrometry.solver import fit_cycle

W, H = 400, 300


def _random_residuals(n, seed, sigma=0.1):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.5, W - 0.5, n)
    y = rng.uniform(-0.5, H - 0.5, n)
    return x, y, rng.normal(0, sigma, n), rng.normal(0, sigma, n), rng


def test_binned_map_cell_means_equal_a_direct_computation():
    x, y, dx, dy, _ = _random_residuals(600, 1)
    m = plots.binned_map(x, y, dx, dy, W, H, nbins=(5, 4), min_count=1)
    assert m["mean_dx"].shape == (4, 5)
    xe = np.linspace(-0.5, W - 0.5, 6)
    ye = np.linspace(-0.5, H - 0.5, 5)
    for j in range(4):
        for i in range(5):
            sel = (x >= xe[i]) & (x < xe[i + 1]) & (y >= ye[j]) & (y < ye[j + 1])
            assert m["count"][j, i] == sel.sum()
            assert m["mean_dx"][j, i] == pytest.approx(dx[sel].mean(), abs=1e-12)
            assert m["mean_dy"][j, i] == pytest.approx(dy[sel].mean(), abs=1e-12)
            assert m["sem_dx"][j, i] == pytest.approx(dx[sel].std(ddof=1) / math.sqrt(
                sel.sum()), rel=1e-9)
    assert m["count"].sum() == 600


def test_binned_map_finds_a_systematic_pattern_a_quiver_hides():
    # 0.03 px of radial scale error at the edge under 0.1 px of noise: invisible per star
    x, y, dx, dy, _ = _random_residuals(4000, 2)
    r = np.hypot(x - W / 2, y - H / 2) / (W / 2)
    flat = plots.binned_map(x, y, dx, dy, W, H, nbins=6)
    a = 0.03
    px = dx + a * (x - W / 2) / (W / 2)
    py = dy + a * (y - H / 2) / (W / 2)
    pat = plots.binned_map(x, y, px, py, W, H, nbins=6)
    dof = flat["dof"]
    assert dof == 72
    # no pattern: χ² with dof degrees of freedom (pooled σ)
    assert abs(flat["chi2"] - dof) < 4 * math.sqrt(2 * dof)
    s2x, s2y = np.mean(dx**2), np.mean(dy**2)
    direct = np.nansum(flat["count"] * flat["mean_dx"] ** 2) / s2x + np.nansum(
        flat["count"] * flat["mean_dy"] ** 2) / s2y
    assert flat["chi2"] == pytest.approx(direct, rel=1e-12)
    assert pat["chi2"] > dof + 10 * math.sqrt(2 * dof)
    # and each cell mean is the pattern's mean over the cell within 4 s.e.
    xe, ye = pat["x_edges"], pat["y_edges"]
    for j in range(6):
        for i in range(6):
            sel = (x >= xe[i]) & (x < xe[i + 1]) & (y >= ye[j]) & (y < ye[j + 1])
            expect = np.mean(a * (x[sel] - W / 2) / (W / 2))
            assert abs(pat["mean_dx"][j, i] - expect) < 4 * pat["sem_dx"][j, i]
    assert r.max() > 1.0


def test_pixel_phase_and_a_pixel_locking_bias():
    assert plots.pixel_phase([3.2, 2.7, 5.0, -0.5, 0.49])[:4] == pytest.approx(
        [0.2, -0.3, 0.0, -0.5])
    x, _y, dx, dy, _ = _random_residuals(5000, 3)
    ph = plots.pixel_phase(x)
    assert ph.min() >= -0.5 and ph.max() < 0.5
    biased = dx + 0.04 * np.sin(2 * np.pi * ph)        # centroids pulled to pixel centres
    edges = np.linspace(-0.5, 0.5, 11)
    prof = plots.binned_profile(ph, biased, dy, edges=edges)
    for k in range(10):
        sel = (ph >= edges[k]) & (ph < edges[k + 1])
        assert prof["count"][k] == sel.sum()
        assert prof["mean_dx"][k] == pytest.approx(biased[sel].mean(), abs=1e-12)
        expect = np.mean(0.04 * np.sin(2 * np.pi * ph[sel]))
        assert abs(prof["mean_dx"][k] - expect) < 4 * prof["sem_dx"][k]
    # the dy profile shows nothing
    assert np.all(np.abs(prof["mean_dy"]) < 4 * prof["sem_dy"])


def _residual_table(n=800, seed=4, colour=True):
    x, y, dx, dy, rng = _random_residuals(n, seed)
    t = Table({"x": x, "y": y, "dx": dx, "dy": dy, "rejected": np.zeros(n, bool)})
    t["mag"] = rng.uniform(6, 10, n)
    if colour:
        t["b_v"] = rng.uniform(-0.2, 1.6, n)
        t["b_v"][:10] = np.nan                      # unknown colours are left out
        # chromatic refraction: red stars displaced along +y
        t["dy"] += 0.05 * np.nan_to_num(t["b_v"])
    t["rejected"][:7] = True
    t["dx"][:7] = 50.0                              # rejected outliers stay out
    return t


def test_quality_statistics_from_the_residual_table():
    t = _residual_table()
    st = plots.quality_statistics(t, W, H)
    ok = ~np.asarray(t["rejected"])
    assert st["n_stars"] == ok.sum()
    assert st["map"]["count"].sum() == ok.sum()
    assert st["colour_column"] == "b_v" and st["colour_label"] == "B−V"
    assert st["colour"]["count"].sum() == np.isfinite(np.asarray(t["b_v"])[ok]).sum()
    # the colour profile shows the 0.05 px/mag slope of dy
    c, m, s = st["colour"]["centres"], st["colour"]["mean_dy"], st["colour"]["sem_dy"]
    slope = np.polyfit(c, m, 1, w=1 / s)[0]
    assert abs(slope - 0.05) < 0.02
    assert st["mag"]["count"].sum() == ok.sum()
    assert st["notes"] == []
    none = plots.quality_statistics(_residual_table(colour=False), W, H)
    assert none["colour"] is None
    assert any(n.startswith("colour: unavailable") for n in none["notes"])


def test_plot_quality_writes_the_plots(tmp_path):
    t = _residual_table()
    paths = plots.plot_quality(t, str(tmp_path), W, H)
    assert set(paths) == {"map", "mag", "colour", "phase", "hist"}
    for p in paths.values():
        with open(p, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    paths = plots.plot_quality(_residual_table(colour=False), str(tmp_path / "b"), W, H)
    assert "colour" not in paths


@pytest.fixture(scope="module")
def cycle_solution():
    nominal = CameraModel(lon_deg=108.0, lat_deg=33.0, width=512, height=512)
    truth = nominal.replace(lon_deg=108.0 + 1.2 / 3600, lat_deg=33.0 - 0.8 / 3600,
                            theta0_deg=7.0)
    t = simulate_star_table(truth, cycle_rotations(4), n_per_frame=30, sigma_px=0.1,
                            frame_sigma_arcsec=0.05, seed=5)
    return fit_cycle(t, nominal, geodetic=(108.0, 33.0))


def test_normalised_residuals_of_a_fit_are_unit_normal(cycle_solution):
    nx, ny, _ = plots.normalised_residuals(cycle_solution.residuals)
    n = len(nx)
    assert n == cycle_solution.n_stars
    # std of n normal values: s.e. 1/√(2n); the per-frame component adds a little
    for v in (nx, ny):
        assert abs(np.std(v) - 1.0) < 4 / math.sqrt(2 * n) + 0.05


class _Tan:
    def __init__(self, fix):
        self.fix = fix


def _capture(monkeypatch):
    figs = []

    def keep(fig, path, dpi=110, close=True):
        figs.append(fig)
        with open(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=dpi)

    monkeypatch.setattr(atomic, "savefig", keep)
    return figs


def test_fix_per_frame_tan_far_off_does_not_squeeze_the_points(cycle_solution, tmp_path,
                                                               monkeypatch):
    figs = _capture(monkeypatch)
    st = cycle_solution.station()
    # a TAN-based fix 2.3″ north and 2.0″ east of the cycle fix (the demo's case)
    cphi = math.cos(math.radians(st["lat_deg"]))
    tan = _Tan({"lat_deg": st["lat_deg"] + 2.3 / 3600,
                "lon_deg": st["lon_deg"] + 2.0 / 3600 / cphi})
    info = plots.plot_fix_per_frame(cycle_solution, str(tmp_path / "f.png"), tan)
    d = plots.fix_per_frame_data(cycle_solution, tan)
    assert d["tan"] == pytest.approx((2.3, 2.0), abs=1e-6)
    fig = figs[0]
    axes = fig.axes[:2]
    for k, (ax, val, sig) in enumerate(((axes[0], d["dlat"], d["sigma_lat"]),
                                        (axes[1], d["dlon"], d["sigma_lon"]))):
        lo, hi = ax.get_ylim()
        assert (lo, hi) == pytest.approx(info["ylim"][k])
        # every point with its bar is inside, the TAN value is not, and the points fill
        # most of the axis (not squeezed into a sliver)
        assert np.all(val - sig >= lo) and np.all(val + sig <= hi)
        assert not lo <= d["tan"][k] <= hi
        assert info["tan_inside"][k] is False
        assert (np.max(val + sig) - np.min(val - sig)) / (hi - lo) > 0.5
        # an arrow marks the TAN value
        texts = [a.get_text() for a in ax.texts]
        assert any(t.startswith("TAN-based fix") for t in texts)
    # the legend covers no point: its box holds no data point's display position
    fig.canvas.draw()
    leg = fig.legends[0]
    box = leg.get_window_extent()
    for ax, val in ((axes[0], d["dlat"]), (axes[1], d["dlon"])):
        pts = ax.transData.transform(np.column_stack([np.arange(len(val)), val]))
        inside = ((pts[:, 0] >= box.x0) & (pts[:, 0] <= box.x1) & (pts[:, 1] >= box.y0)
                  & (pts[:, 1] <= box.y1))
        assert not inside.any()
        # and the legend is drawn (inside the figure)
        assert box.x1 <= fig.bbox.x1 + 1 and box.width > 10


def test_fix_per_frame_tan_nearby_is_a_line(cycle_solution, tmp_path, monkeypatch):
    _capture(monkeypatch)
    st = cycle_solution.station()
    tan = _Tan({"lat_deg": st["lat_deg"] + 0.01 / 3600, "lon_deg": st["lon_deg"]})
    info = plots.plot_fix_per_frame(cycle_solution, str(tmp_path / "f.png"), tan)
    assert info["tan_inside"] == [True, True]


def test_plot_cycle_writes_quality_plots(cycle_solution, tmp_path):
    paths = plots.plot_cycle(cycle_solution, str(tmp_path))
    names = sorted(os.path.basename(p) for p in paths)
    assert names == ["fix_per_frame.png", "quality_hist.png", "quality_map.png",
                     "quality_phase.png", "residuals.png"]


def test_plot_cycle_parts_are_the_whole(cycle_solution, tmp_path):
    """The two parts drawn apart (the writer's two jobs) are the files of the whole, with
    the same pixels."""
    from PIL import Image

    whole = plots.plot_cycle(cycle_solution, str(tmp_path / "whole"))
    parts = [p for part in plots.CYCLE_PLOT_PARTS
             for p in plots.plot_cycle(cycle_solution, str(tmp_path / "parts"), part=part)]
    assert [os.path.basename(p) for p in parts] == [os.path.basename(p) for p in whole]
    for a, b in zip(whole, parts):
        with Image.open(a) as ia, Image.open(b) as ib:
            assert ia.size == ib.size and ia.tobytes() == ib.tobytes(), a
    with pytest.raises(ValueError, match="part"):
        plots.plot_cycle(cycle_solution, str(tmp_path), part="all")
