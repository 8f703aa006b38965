"""Simulated digital zenith camera (DZC) cycles with a known truth.

A cycle is a sequence of frames taken in several turntable positions. Every frame is a
FITS image with the header conventions of ``frames.py`` (docs/simulator.md lists them) and
is rendered from a physical truth:

* the station: geodetic φ, λ, h (the header's ``OBSGEO-*``) and the deflection of the
  vertical, giving the astronomical Φ = φ + ξ and Λ = λ + η / cos φ of the plumb line;
* real catalogue stars (``zenith_astrometry.catalog.cone``) carried to apparent topocentric
  Earth-fixed directions at each frame's true mid-exposure instant
  (``zenith_astrometry.apparent.apparent_places``), or a synthetic star list;
* the Earth's rotation during the exposure (stars trail at 15″/s·cos δ; the trail is the
  star's pixel path computed with the camera model at sub-steps across the exposure, so the
  centroid of the symmetric trail belongs to mid-exposure);
* normal refraction from the header's pressure, temperature and humidity (erfa's
  A·tan z + B·tan³ z model about the plumb line, the formulation astropy's ``AltAz`` uses),
  and anomalous refraction as a random shift common to all stars of a frame;
* the camera (``zenith_astrometry.camera.CameraModel``): true focal length (nominal + Δf),
  pixel size, θ₀, parity, rotation sense, pivot (nominal centre + offset), optical-axis
  offset, radial distortion; per frame the turntable error Δβ and the rotation-axis tilt,
  whose tiltmeter readings (with noise) go into ``TILTX``/``TILTY``;
* time-tag jitter (the header's time differs from the true instant), any ``TIMESYS``
  (UTC, TAI, GPS, TT);
* the image: a Moffat PSF (seeing and defocus combined), sky background with a gradient,
  Poisson and read noise, gain and bias, 16-bit saturation, hot pixels and cosmic rays,
  and optionally faint uncatalogued stars (spurious detections for the identification).

Pixel coordinates are 0-based with x the column; the centre of the first pixel is (0, 0).
Angles are in degrees unless a name says ``_arcsec``; longitudes east-positive.

The entry points are :func:`scenario` (named set-ups), :func:`simulate_cycle` (render and
write a cycle and its ``truth.json``) and the lower-level :func:`render_stars`.

The package, by concept (every name is importable from ``zenith_astrometry.simulate`` as
before the split):

* :mod:`~zenith_astrometry.simulate.scenarios` — :class:`Scenario`, the named set-ups
  (:data:`SCENARIOS`, :func:`scenario`) and the turntable sequence (:func:`cycle_rotations`);
* :mod:`~zenith_astrometry.simulate.sky` — star fields (:func:`synthetic_catalog`,
  :func:`synthetic_star_field`, the catalogue cone), apparent directions, the Earth's
  rotation, :func:`refract`, :func:`axis_tilt_components`;
* :mod:`~zenith_astrometry.simulate.render` — the images: :func:`render_stars`,
  :func:`expose`, sky, saturation, cosmic rays, the FITS write;
* :mod:`~zenith_astrometry.simulate.cycle` — :func:`simulate_cycle`, the frame plan, the
  headers and ``truth.json`` (:class:`SimulatedCycle`);
* :mod:`~zenith_astrometry.simulate.calibration` — tiltmeter calibration runs (also
  :mod:`zenith_astrometry.simulate_calibration`).
"""

from __future__ import annotations

from zenith_astrometry.simulate.cycle import (
    SimulatedCycle,
    simulate_cycle,
)
from zenith_astrometry.simulate.cycle import _frame_plan as _frame_plan
from zenith_astrometry.simulate.cycle import _header_time_strings as _header_time_strings
from zenith_astrometry.simulate.cycle import _isot as _isot
from zenith_astrometry.simulate.cycle import _make_header as _make_header
from zenith_astrometry.simulate.cycle import _run_jobs as _run_jobs
from zenith_astrometry.simulate.cycle import _truth_doc as _truth_doc
from zenith_astrometry.simulate.cycle import _write_json as _write_json
from zenith_astrometry.simulate.cycle import _write_table as _write_table
from zenith_astrometry.simulate.render import _add_cosmics as _add_cosmics
from zenith_astrometry.simulate.render import _moffat_alpha as _moffat_alpha
from zenith_astrometry.simulate.render import _publish as _publish
from zenith_astrometry.simulate.render import _render_frame_job as _render_frame_job
from zenith_astrometry.simulate.render import _write_fits as _write_fits
from zenith_astrometry.simulate.render import expose as expose
from zenith_astrometry.simulate.render import render_stars
from zenith_astrometry.simulate.render import saturation_adu as saturation_adu
from zenith_astrometry.simulate.render import sky_electrons_per_px as sky_electrons_per_px
from zenith_astrometry.simulate.render import sky_rows as sky_rows
from zenith_astrometry.simulate.scenarios import (
    EARTH_ROTATION_RAD_S,
    SCENARIOS,
    Scenario,
    cycle_rotations,
    scenario,
)
from zenith_astrometry.simulate.scenarios import GPS_MINUS_TAI_S as GPS_MINUS_TAI_S
from zenith_astrometry.simulate.scenarios import TIMESYS_VALUES as TIMESYS_VALUES
from zenith_astrometry.simulate.scenarios import _no_errors as _no_errors
from zenith_astrometry.simulate.sky import _apparent_vectors as _apparent_vectors
from zenith_astrometry.simulate.sky import _astropy_apparent_vectors as _astropy_apparent_vectors
from zenith_astrometry.simulate.sky import _catalog_stars as _catalog_stars
from zenith_astrometry.simulate.sky import _cycle_cone as _cycle_cone
from zenith_astrometry.simulate.sky import _cycle_times as _cycle_times
from zenith_astrometry.simulate.sky import _earth_rotate as _earth_rotate
from zenith_astrometry.simulate.sky import _site as _site
from zenith_astrometry.simulate.sky import _tangent_shift as _tangent_shift
from zenith_astrometry.simulate.sky import _zenith_icrs as _zenith_icrs
from zenith_astrometry.simulate.sky import axis_tilt_components as axis_tilt_components
from zenith_astrometry.simulate.sky import (
    refract,
    synthetic_catalog,
    synthetic_star_field,
)

__all__ = [
    "EARTH_ROTATION_RAD_S",
    "SCENARIOS",
    "Scenario",
    "SimulatedCycle",
    "cycle_rotations",
    "refract",
    "render_stars",
    "scenario",
    "simulate_cycle",
    "synthetic_catalog",
    "synthetic_star_field",
]
