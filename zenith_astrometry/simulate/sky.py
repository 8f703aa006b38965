"""The simulated sky: star fields and what happens to a star's direction before the camera
(part of :mod:`zenith_astrometry.simulate`, which re-exports every name).

Real catalogue stars (``catalog.cone``) or a synthetic star list, carried to apparent
topocentric Earth-fixed directions at an instant (``apparent.apparent_places``); the Earth's
rotation during the exposure; normal refraction about the plumb line (erfa's
A·tan z + B·tan³ z); a shift on the tangent plane (anomalous refraction); the components of
a ground-fixed rotation-axis tilt along the sensor axes (what ideal tiltmeters read).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from zenith_astrometry.camera import (
    CameraModel,
    FrameState,
    enu_matrix,
    unit_vector,
)
from zenith_astrometry.simulate.scenarios import (
    EARTH_ROTATION_RAD_S,
    Scenario,
    cycle_rotations,
)

log = logging.getLogger(__name__)


def refract(vectors, zenith, pressure_hpa, temperature_c, humidity_pct, wavelength_um):
    """Apply normal refraction: lift directions toward the zenith by A·tan z + B·tan³ z.

    Parameters
    ----------
    vectors : array (..., 3)
        Unrefracted (topocentric) unit vectors, any Earth-fixed frame.
    zenith : array (3,)
        The local vertical in the same frame (refraction is symmetric about it).
    pressure_hpa, temperature_c, humidity_pct, wavelength_um : float
        Ambient conditions; ``pressure_hpa = 0`` means no refraction. A and B are erfa's
        ``refco`` coefficients, applied with the Newton correction used by erfa ``atioq``
        (and therefore by astropy's ``AltAz``).

    Returns
    -------
    array (..., 3) of unit vectors.
    """
    v = np.asarray(vectors, dtype=float)
    if pressure_hpa <= 0:
        return v.copy()
    import erfa

    refa, refb = erfa.refco(pressure_hpa, temperature_c, humidity_pct / 100.0, wavelength_um)
    n = np.asarray(zenith, dtype=float)
    n = n / np.linalg.norm(n)
    zc = v @ n                                  # cos z
    perp = v - zc[..., None] * n                # horizontal component, length sin z
    r = np.maximum(np.linalg.norm(perp, axis=-1), 1e-12)
    z = np.maximum(zc, 0.05)
    tz = r / z
    w = refb * tz * tz
    d = (refa + w) * tz / (1.0 + (refa + 3.0 * w) / (z * z))
    cosd = 1.0 - d * d / 2.0
    f = cosd - d * z / r
    out = perp * f[..., None] + (cosd * zc + d * r)[..., None] * n
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _earth_rotate(vectors, dt_s):
    """Earth-fixed directions of fixed sky directions ``dt_s`` seconds later.

    The Earth turns east about its axis, so Earth-fixed longitudes of the stars decrease:
    ``v(t + dt) = R_z(−ω dt)·v(t)`` (an active rotation). ``vectors`` (n, 3), ``dt_s`` (m,)
    → (n, m, 3).
    """
    a = -EARTH_ROTATION_RAD_S * np.asarray(dt_s, dtype=float)
    c, s = np.cos(a), np.sin(a)
    v = np.asarray(vectors, dtype=float)
    x = v[:, None, 0] * c - v[:, None, 1] * s
    y = v[:, None, 0] * s + v[:, None, 1] * c
    z = np.broadcast_to(v[:, None, 2], x.shape)
    return np.stack([x, y, z], axis=-1)


def _tangent_shift(vectors, east, north, de_rad, dn_rad):
    """Shift directions by a small common offset (de, dn) in the local tangent plane."""
    out = vectors + de_rad * east + dn_rad * north
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def axis_tilt_components(camera: CameraModel, frame: FrameState, tilt_east_arcsec,
                         tilt_north_arcsec):
    """Components (arcsec) of a ground-fixed axis tilt along the sensor's +x, +y in a frame.

    The tilt is the direction the rotation axis leans to, (east, north) components in
    arcsec; the result is what ideal tiltmeters on the turntable read (design note,
    section 4): positive when the axis leans toward +x / +y.
    """
    # without tilt and optical-axis offset the camera's x and y axes are rows 0, 1 of P·ENU
    plain = camera.replace(axis_x_arcsec=0.0, axis_y_arcsec=0.0)
    m = plain.rotation_matrix(dataclasses.replace(frame, tilt_x_arcsec=0.0, tilt_y_arcsec=0.0))
    enu = enu_matrix(camera.lon_deg, camera.lat_deg)
    tau = tilt_east_arcsec * enu[0] + tilt_north_arcsec * enu[1]
    return float(m[0] @ tau), float(m[1] @ tau)


def synthetic_catalog(ra_deg, dec_deg, radius_deg, density_deg2, mag_min, mag_max, rng,
                      epoch=2016.0, prefix="SYN"):
    """Random stars in a cone, in the catalogue contract (docs/architecture.md).

    Uniform on the sphere; magnitudes with counts rising as 10^(0.35 m) between
    ``mag_min`` and ``mag_max``; no proper motion, parallax or radial velocity.
    """
    from astropy.table import Table

    area = 2 * math.pi * (1 - math.cos(math.radians(radius_deg))) * (180 / math.pi) ** 2
    n = int(rng.poisson(density_deg2 * area))
    # uniform in the cap around the pole, then rotated to (ra, dec)
    cz = rng.uniform(math.cos(math.radians(radius_deg)), 1.0, n)
    phi = rng.uniform(0, 2 * math.pi, n)
    sz = np.sqrt(1 - cz**2)
    v = np.stack([sz * np.cos(phi), sz * np.sin(phi), cz], axis=-1)
    a, d = math.radians(ra_deg), math.radians(dec_deg)
    # rows: local east, north, centre
    e = np.array([-math.sin(a), math.cos(a), 0.0])
    nn = np.array([-math.sin(d) * math.cos(a), -math.sin(d) * math.sin(a), math.cos(d)])
    c = np.array([math.cos(d) * math.cos(a), math.cos(d) * math.sin(a), math.sin(d)])
    w = v[:, 0:1] * e + v[:, 1:2] * nn + v[:, 2:3] * c
    ra = np.degrees(np.arctan2(w[:, 1], w[:, 0])) % 360.0
    dec = np.degrees(np.arcsin(np.clip(w[:, 2], -1, 1)))
    k = 0.35 * math.log(10)
    u = rng.uniform(0, 1, n)
    mag = np.log(np.exp(k * mag_min) + u * (np.exp(k * mag_max) - np.exp(k * mag_min))) / k
    t = Table({"id": [f"{prefix}{i}" for i in range(n)], "ra": ra, "dec": dec,
               "pmra": np.zeros(n), "pmdec": np.zeros(n), "parallax": np.zeros(n),
               "rv": np.zeros(n), "mag": mag})
    t.meta.update(epoch=epoch, source="synthetic", release="synthetic")
    return t


def _site(sc: Scenario):
    from astropy import units as u
    from astropy.coordinates import EarthLocation

    return EarthLocation.from_geodetic(sc.geodetic_lon_deg * u.deg, sc.geodetic_lat_deg * u.deg,
                                       sc.height_m * u.m)


def _zenith_icrs(site, time):
    """ICRS (ra, dec) in degrees of the geodetic zenith at ``time``."""
    from astropy import units as u
    from astropy.coordinates import AltAz, SkyCoord

    z = SkyCoord(alt=90 * u.deg, az=0 * u.deg, frame=AltAz(obstime=time, location=site))
    z = z.icrs
    return float(z.ra.deg), float(z.dec.deg)


def _apparent_vectors(stars, site, time):
    """Unrefracted apparent topocentric Earth-fixed unit vectors (n, 3) at ``time``."""
    from zenith_astrometry import apparent

    tab = apparent.apparent_places(stars, site, time, refraction=None)
    return unit_vector(np.asarray(tab["lon"], float), np.asarray(tab["lat"], float))


def _astropy_apparent_vectors(stars, site, time):
    """Topocentric ITRS directions by astropy (space motion, aberration incl. diurnal)."""
    from astropy import units as u
    from astropy.coordinates import ITRS, Distance, SkyCoord
    from astropy.time import Time

    plx = np.asarray(stars["parallax"], float)
    plx = np.where(plx > 0.01, plx, 0.01)
    c = SkyCoord(ra=np.asarray(stars["ra"], float) * u.deg,
                 dec=np.asarray(stars["dec"], float) * u.deg,
                 pm_ra_cosdec=np.asarray(stars["pmra"], float) * u.mas / u.yr,
                 pm_dec=np.asarray(stars["pmdec"], float) * u.mas / u.yr,
                 distance=Distance(parallax=plx * u.mas),
                 radial_velocity=np.asarray(stars["rv"], float) * u.km / u.s,
                 obstime=Time(float(stars.meta.get("epoch", 2016.0)), format="jyear", scale="tcb"))
    c = c.apply_space_motion(new_obstime=time)
    itrs = c.transform_to(ITRS(obstime=time, location=site))
    v = itrs.cartesian.xyz.value.T
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _cycle_times(sc: Scenario):
    """True UTC mid-exposure instants of the frames of a cycle."""
    from astropy import units as u
    from astropy.time import Time

    n = len(cycle_rotations(sc.positions, sc.direction))
    t0 = Time(sc.start_utc, scale="utc")
    return t0 + (np.arange(n) * sc.frame_interval_s + sc.exptime_s / 2.0) * u.s


def _cycle_cone(sc: Scenario, site, times):
    """A cone (ICRS ra, dec, radius in deg) that covers every frame of the cycle."""
    mid = times[len(times) // 2]
    ra0, dec0 = _zenith_icrs(site, mid)
    half_diag = math.hypot(sc.width, sc.height) / 2.0 * sc.plate_scale_arcsec / 3600.0
    span_s = (times[-1] - times[0]).to_value("s")
    drift = span_s / 2.0 * 15.0 / 3600.0 * math.cos(math.radians(dec0))
    return ra0, dec0, half_diag * 1.03 + drift + 0.1


def synthetic_star_field(sc: Scenario, seed: int = 0, density_deg2: float = 14.0,
                         mag_min: float = 4.0):
    """Random catalogue stars (contract of docs/architecture.md) covering a cycle.

    The default density is that of the embedded Gaia catalogue to V = 10.5 (≈ 14 per deg²,
    docs/catalogs); magnitudes from ``mag_min`` to the scenario's ``mag_limit``.
    """
    site = _site(sc)
    ra0, dec0, radius = _cycle_cone(sc, site, _cycle_times(sc))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
    return synthetic_catalog(ra0, dec0, radius, density_deg2, mag_min, sc.mag_limit, rng)


def _catalog_stars(sc: Scenario, site, times, rng, stars=None):
    """Catalogue stars covering every frame of the cycle (plus faint uncatalogued ones)."""
    from astropy.table import vstack

    ra0, dec0, radius = _cycle_cone(sc, site, times)
    if stars is None:
        from zenith_astrometry import catalog

        stars = catalog.cone(ra0, dec0, radius, mag_limit=sc.mag_limit)
        stars["catalogued"] = np.ones(len(stars), bool)
    else:
        stars = stars.copy()
        if "catalogued" not in stars.colnames:
            stars["catalogued"] = np.ones(len(stars), bool)
    if sc.faint_star_density_deg2 > 0:
        faint = synthetic_catalog(ra0, dec0, radius, sc.faint_star_density_deg2, sc.mag_limit,
                                  sc.mag_limit + 1.5, rng, prefix="FAINT")
        faint.meta["epoch"] = stars.meta.get("epoch", 2016.0)
        faint["catalogued"] = np.zeros(len(faint), bool)
        meta = dict(stars.meta)
        stars["id"] = np.asarray(stars["id"]).astype(str)
        stars = vstack([stars, faint], metadata_conflicts="silent")
        stars.meta.update(meta)
    return stars, (ra0, dec0, radius)
