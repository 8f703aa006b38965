"""How well the binned residual map (plots.binned_map) sees a pattern the per-star quiver
hides: χ²/dof of the map for a pattern of 0, 0.02, 0.04 px at the field edge under 0.1 px of
centroid noise (8 × 2 frames of 120 stars, 1024² px, 5 seeds each).

Run: python benchmarks/bench_quality_map.py (from the repository root).
"""
import numpy as np

from zenith_astrometry import plots
from zenith_astrometry.camera import CameraModel
from zenith_astrometry.simstars import cycle_rotations, simulate_star_table
from zenith_astrometry.solver import fit_cycle

nominal = CameraModel(lon_deg=108.0, lat_deg=33.0, width=1024, height=1024)
for amp_px in (0.0, 0.02, 0.04):
    res = []
    for seed in range(5):
        # a radial pattern about the sensor centre the model does not fit: dx = a·(r/R)³ (px)
        t = simulate_star_table(nominal, cycle_rotations(8), n_per_frame=120, sigma_px=0.1,
                                seed=seed)
        cx = cy = (1024 - 1) / 2
        r = np.hypot(t["x"] - cx, t["y"] - cy) / 512
        ang = np.arctan2(t["y"] - cy, t["x"] - cx)
        t["x"] += amp_px * r**3 * np.cos(ang) * np.sign(np.sin(2 * ang))
        t["y"] += amp_px * r**3 * np.sin(ang) * np.sign(np.sin(2 * ang))
        sol = fit_cycle(t, nominal, geodetic=(108.0, 33.0))
        st = plots.quality_statistics(sol.residuals, 1024, 1024)
        m = st["map"]
        res.append((m["chi2"], m["dof"], sol.rms_px))
    chi = np.array([c for c, _, _ in res])
    dof = res[0][1]
    print(f"pattern {amp_px:.2f} px at the edge: map chi2/dof = {np.mean(chi)/dof:.2f} "
          f"(+- {np.std(chi)/dof:.2f}, {dof} terms, {len(res)} seeds), per-star rms "
          f"{np.mean([x for *_, x in res]):.4f} px")
