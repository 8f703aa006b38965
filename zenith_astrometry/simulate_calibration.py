"""Simulated tiltmeter calibration runs: :mod:`zenith_astrometry.simulate.calibration`.

This module keeps the import path of before the simulator became a package; the home of
the code is :mod:`zenith_astrometry.simulate.calibration`.
"""

from zenith_astrometry.simulate.calibration import (  # noqa: F401 (re-exported)
    __all__,
    calibration_star_tables,
    calibration_tilts,
    cycle_rotations_of,
    simulate_calibration_run,
)
