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
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from zenith_astrometry._version import __version__
from zenith_astrometry.camera import (
    ARCSEC,
    CameraModel,
    FrameState,
    enu_matrix,
    unit_vector,
    vector_to_lonlat,
)
from zenith_astrometry.exceptions import InputError

log = logging.getLogger(__name__)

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

#: Earth's rotation rate with respect to the stars (rad / s of UT1, IERS Conventions).
EARTH_ROTATION_RAD_S = 7.292115146706979e-5
#: GPS time = TAI − 19 s.
GPS_MINUS_TAI_S = -19.0
TIMESYS_VALUES = ("UTC", "TAI", "GPS", "TT")


@dataclass
class Scenario:
    """Everything a simulated cycle depends on, with the design note's paper set-up as default.

    Angles are degrees unless the name says ``_arcsec``; lengths as the name says.
    The *true* camera is the nominal one (header values) plus the error factors.
    """

    name: str = "custom"
    description: str = ""
    # -- station -------------------------------------------------------------------------
    geodetic_lat_deg: float = 33.0
    geodetic_lon_deg: float = 108.0
    height_m: float = 400.0
    dov_xi_arcsec: float = 4.0       #: ξ = Φ − φ
    dov_eta_arcsec: float = -3.0     #: η = (Λ − λ)·cos φ
    # -- time ----------------------------------------------------------------------------
    start_utc: str = "2025-07-15T15:00:00"   #: start of the first exposure (true, UTC)
    exptime_s: float = 0.5
    frame_interval_s: float = 20.0           #: start-to-start
    timesys: str = "UTC"                     #: time scale of the header's DATE-OBS/DATE-AVG
    time_keywords: str = "both"              #: "both", "date-obs" (+EXPTIME) or "date-avg"
    time_jitter_ms: float = 1.0              #: σ of the time tag against the true instant
    # -- cycle ---------------------------------------------------------------------------
    positions: int = 16                      #: 2, 8 or 16 frames per cycle
    direction: str = "cw+ccw"                #: "cw", "ccw" or "cw+ccw"
    # -- optics and sensor (nominal = header) --------------------------------------------
    focal_mm: float = 600.0
    pixel_um: float = 9.0
    width: int = 4096
    height: int = 4096
    theta0_deg: float = 0.5
    sense: int = 1
    parity: int = 1
    k1: float = 0.0
    k2: float = 0.0
    principal_dx_px: float = 0.0             #: distortion centre − sensor centre
    principal_dy_px: float = 0.0
    # -- error factors (the paper's Table 5 for the paper scenario) -----------------------
    dfocal_mm: float = 0.30                  #: true f − nominal f
    dpixel_um: float = 0.0                   #: true pixel size − nominal (header) pixel size
    pivot_dx_px: float = 2.32                #: pivot − sensor centre (Δx′)
    pivot_dy_px: float = -1.09               #: (Δy′)
    axis_x_arcsec: float = 1.27              #: optical axis against rotation axis (Δλ)
    axis_y_arcsec: float = 2.36              #: (Δφ)
    dbeta_rms_arcsec: float = 5.04           #: σ of the per-frame turntable error Δβ
    dbeta_fixed_arcsec: float | None = None  #: if set, every frame has this Δβ instead
    # -- rotation axis against the plumb line and its tiltmeters -------------------------
    axis_tilt_arcsec: float = 3.0            #: magnitude of the (fixed) axis tilt
    axis_tilt_azimuth_deg: float = 40.0      #: direction it leans to, from north through east
    tiltmeter_noise_arcsec: float = 0.05
    tiltmeters: bool = True                  #: False: no TILTX/TILTY in the header
    # -- atmosphere ----------------------------------------------------------------------
    pressure_hpa: float = 950.0
    temperature_c: float = 15.0
    humidity_pct: float = 50.0
    wavelength_um: float = 0.55
    anomalous_refraction_arcsec: float = 0.08  #: σ per axis of the per-frame common shift
    # -- image ---------------------------------------------------------------------------
    mag_limit: float = 10.5
    seeing_arcsec: float = 2.5
    defocus_px: float = 2.6                  #: FWHM of the defocus blur (px)
    moffat_beta: float = 3.0
    sky_mag_arcsec2: float = 19.5
    sky_gradient: float = 0.05               #: fractional sky change across the frame
    zeropoint_mag: float = 21.0              #: magnitude giving 1 e⁻/s
    gain_e_adu: float = 1.5
    read_noise_e: float = 8.0
    bias_adu: float = 500.0
    full_well_e: float = 90000.0
    dark_e_s: float = 0.5
    hot_pixel_fraction: float = 2e-5
    cosmic_rate_cm2_s: float = 2.0
    faint_star_density_deg2: float = 10.0    #: uncatalogued stars, mag_limit … mag_limit+1.5
    oversample: int = 2                      #: sub-pixel samples per axis for the PSF
    stamp_fwhm: float = 5.0                  #: stamp half-size in FWHM (trail added)
    extra: dict = field(default_factory=dict)

    # -- derived -------------------------------------------------------------------------
    @property
    def lat_deg(self) -> float:
        """Astronomical latitude Φ of the plumb line (deg)."""
        return self.geodetic_lat_deg + self.dov_xi_arcsec / 3600.0

    @property
    def lon_deg(self) -> float:
        """Astronomical longitude Λ of the plumb line (deg, east positive)."""
        lon = self.geodetic_lon_deg + self.dov_eta_arcsec / 3600.0 / math.cos(
            math.radians(self.geodetic_lat_deg))
        return float((lon + 180.0) % 360.0 - 180.0) if lon != 180.0 else 180.0

    @property
    def plate_scale_arcsec(self) -> float:
        """Nominal plate scale (arcsec / px)."""
        return self.pixel_um / (self.focal_mm * 1000.0) / ARCSEC

    def fwhm_px(self) -> float:
        """FWHM of the combined seeing and defocus PSF (px)."""
        seeing_px = self.seeing_arcsec / self.plate_scale_arcsec
        return float(math.hypot(seeing_px, self.defocus_px))

    def validate(self) -> None:
        """Raise :class:`InputError` for settings that make no physical sense."""
        if self.positions not in (2, 8, 16):
            raise InputError(f"a cycle has 2, 8 or 16 positions, not {self.positions}")
        if self.direction not in ("cw", "ccw", "cw+ccw"):
            raise InputError(f"direction must be cw, ccw or cw+ccw, not {self.direction!r}")
        if self.positions == 16 and self.direction != "cw+ccw":
            raise InputError("a 16-position cycle is 8 positions clockwise and 8 counter-"
                             "clockwise: use direction cw+ccw")
        if self.timesys.upper() not in TIMESYS_VALUES:
            raise InputError(f"TIMESYS must be one of {', '.join(TIMESYS_VALUES)}, "
                             f"not {self.timesys!r}")
        if self.time_keywords not in ("both", "date-obs", "date-avg"):
            raise InputError("time_keywords must be both, date-obs or date-avg")
        if self.exptime_s <= 0 or self.width < 16 or self.height < 16:
            raise InputError("exposure time must be positive and the sensor at least 16 px")
        if self.parity not in (1, -1) or self.sense not in (1, -1):
            raise InputError("parity and rotation sense must be +1 or -1")

    def resized(self, size: int, keep: str = "field") -> Scenario:
        """The same set-up on a ``size`` × ``size`` sensor.

        ``keep="field"`` shortens the focal length in proportion (same field of view and
        stars, coarser plate scale; pixel-valued offsets scale too); ``keep="scale"`` keeps
        the focal length and pixel size (a smaller field, fewer stars).
        """
        if size < 64:
            raise InputError(f"--size must be at least 64 px, not {size}")
        if keep not in ("field", "scale"):
            raise InputError("keep must be 'field' or 'scale'")
        r = size / self.width
        ch = {"width": int(size), "height": round(self.height * r)}
        if keep == "field":
            ch.update(focal_mm=self.focal_mm * r, dfocal_mm=self.dfocal_mm * r,
                      pivot_dx_px=self.pivot_dx_px * r, pivot_dy_px=self.pivot_dy_px * r,
                      principal_dx_px=self.principal_dx_px * r,
                      principal_dy_px=self.principal_dy_px * r)
        return dataclasses.replace(self, **ch)

    def camera(self) -> CameraModel:
        """The true camera model (the error factors applied; no per-frame state)."""
        cx, cy = (self.width - 1) / 2.0, (self.height - 1) / 2.0
        return CameraModel(
            lon_deg=self.lon_deg, lat_deg=self.lat_deg,
            focal_mm=self.focal_mm + self.dfocal_mm, pixel_um=self.pixel_um + self.dpixel_um,
            width=self.width, height=self.height, theta0_deg=self.theta0_deg,
            sense=self.sense, parity=self.parity,
            xc=cx + self.pivot_dx_px, yc=cy + self.pivot_dy_px,
            axis_x_arcsec=self.axis_x_arcsec, axis_y_arcsec=self.axis_y_arcsec,
            k1=self.k1, k2=self.k2,
            ppx=cx + self.principal_dx_px, ppy=cy + self.principal_dy_px)

    def to_dict(self) -> dict:
        """All settings as a plain dict (for truth.json)."""
        d = dataclasses.asdict(self)
        d.pop("extra", None)
        return d


def _no_errors(**kw):
    base = {"dfocal_mm": 0.0, "pivot_dx_px": 0.0, "pivot_dy_px": 0.0, "axis_x_arcsec": 0.0,
            "axis_y_arcsec": 0.0, "dbeta_rms_arcsec": 0.0, "axis_tilt_arcsec": 0.0}
    base.update(kw)
    return base


#: named scenarios: name -> (description, overrides of the Scenario defaults)
SCENARIOS: dict[str, tuple[str, dict]] = {
    "paper": ("The design note's set-up (108° E / 33° N, f = 600 mm, 9 µm, 4096², 8 symmetric "
              "positions CW + CCW) with the paper's Table 5 errors (Δβ 5.04″ per frame RMS, "
              "optical axis 1.27″/2.36″, Δf 0.30 mm, pivot 2.32/−1.09 px), a 3″ axis tilt with "
              "0.05″ tiltmeters, anomalous refraction 0.08″ per frame.", {}),
    "none": ("Paper set-up without any of the paper's error factors (and no axis tilt).",
             _no_errors()),
    "dbeta": ("Paper error case: turntable error, Δβ of 2′ RMS per frame.",
              _no_errors(dbeta_rms_arcsec=120.0)),
    "tilt": ("Paper error case: optical-axis tilt of 1′ in each of Δλ, Δφ (the optical axis "
             "against the rotation axis).", _no_errors(axis_x_arcsec=60.0, axis_y_arcsec=60.0)),
    "focal": ("Paper error case: focal-length error Δf = 1 mm.", _no_errors(dfocal_mm=1.0)),
    "principal-point": ("Paper error case: principal-point (pivot) offset Δx = 5 px, Δy = 3 px.",
                        _no_errors(pivot_dx_px=5.0, pivot_dy_px=3.0)),
    "composite": ("Paper error case: all four factors at once (Δβ 2′ RMS, optical-axis tilt "
                  "1′/1′, Δf 1 mm, pivot 5/3 px) and the paper's 0.01 µm pixel-size error "
                  "(true pixel 8.99 µm against the header's 9 µm: like Δf +0.67 mm).",
                  _no_errors(dbeta_rms_arcsec=120.0, axis_x_arcsec=60.0, axis_y_arcsec=60.0,
                             dfocal_mm=1.0, pivot_dx_px=5.0, pivot_dy_px=3.0,
                             dpixel_um=-0.01)),
    "axis-tilt": ("Paper set-up with a 20″ rotation-axis tilt read by the tiltmeters "
                  "(0.05″ noise) and no other error factor.",
                  _no_errors(axis_tilt_arcsec=20.0, axis_tilt_azimuth_deg=120.0)),
    "mirror-gps": ("Mirrored camera read out the other way: parity −1, rotation sense −1, "
                   "θ₀ = 137°, an 8-position counter-clockwise cycle, TIMESYS = GPS with "
                   "DATE-AVG only, southern station (−33.9°, −70.7°), radial distortion.",
                   {"parity": -1, "sense": -1, "theta0_deg": 137.0, "positions": 8,
                    "direction": "ccw", "timesys": "GPS", "time_keywords": "date-avg",
                    "geodetic_lat_deg": -33.9, "geodetic_lon_deg": -70.7,
                    "dov_xi_arcsec": -7.0, "dov_eta_arcsec": 11.0, "k1": 0.05,
                    "principal_dx_px": -30.0, "principal_dy_px": 20.0,
                    "start_utc": "2025-03-20T03:00:00"}),
    "two-position": ("Two opposite positions (0°, 180°), TIMESYS = TAI, no tiltmeters.",
                     {"positions": 2, "direction": "cw", "timesys": "TAI", "tiltmeters": False,
                      "axis_tilt_arcsec": 0.0}),
}


def scenario(name: str, size: int | None = None, keep: str = "field", **overrides) -> Scenario:
    """A named :class:`Scenario` (see :data:`SCENARIOS`), optionally resized and overridden."""
    if name not in SCENARIOS:
        raise InputError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}")
    desc, ch = SCENARIOS[name]
    sc = Scenario(name=name, description=desc, **ch)
    if size is not None:
        sc = sc.resized(size, keep=keep)
    if overrides:
        sc = dataclasses.replace(sc, **overrides)
    sc.validate()
    return sc


def cycle_rotations(positions: int, direction: str) -> np.ndarray:
    """Nominal turntable angles β (deg, in [0, 360)) of the frames of a cycle.

    ``cw`` steps by +360/n from 0, ``ccw`` by −360/n; a 16-frame cycle is 8 positions
    clockwise then the same 8 counter-clockwise, starting where the first half ended.
    """
    if positions == 16:
        cw = np.arange(8) * 45.0
        return np.concatenate([cw, cw[::-1]])
    step = 360.0 / positions
    k = np.arange(positions)
    if direction == "ccw":
        return np.mod(-k * step, 360.0)
    return k * step


# --------------------------------------------------------------------------------------
# physics helpers
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------

def _moffat_alpha(fwhm, beta):
    return fwhm / (2.0 * math.sqrt(2.0 ** (1.0 / beta) - 1.0))


def render_stars(shape, x, y, flux, fwhm_px, beta=3.0, oversample=3, half_size=None,
                 stamp_fwhm=5.0, batch=24):
    """Render trailed Moffat stars into an image of expected electrons.

    Parameters
    ----------
    shape : (ny, nx)
        Image shape (rows, columns).
    x, y : arrays (n_star, n_sub)
        Pixel positions (0-based, x = column) of each star at equally weighted sub-steps of
        the exposure (the trail); a 1-D array is a single, untrailed position.
    flux : array (n_star,)
        Total electrons of each star (before the stamp truncation).
    fwhm_px, beta : float
        Moffat FWHM (px) and index; the profile integrates to 1 over the plane.
    oversample : int
        Sub-pixel samples per axis: the profile is integrated over each pixel's area.
    half_size : int or None
        Stamp half-size (px); default ``stamp_fwhm``·FWHM plus the longest trail half-length.

    Returns
    -------
    float32 array ``shape``: expected electrons from the stars (no noise).
    """
    ny, nx = shape
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.ndim == 1:
        x, y = x[:, None], y[:, None]
    flux = np.asarray(flux, dtype=float)
    img = np.zeros((ny, nx), dtype=np.float64)
    ok = np.all(np.isfinite(x) & np.isfinite(y), axis=1) & np.isfinite(flux) & (flux > 0)
    x, y, flux = x[ok], y[ok], flux[ok]
    if len(flux) == 0:
        return img.astype(np.float32)
    xc = np.round(np.mean(x, axis=1)).astype(int)
    yc = np.round(np.mean(y, axis=1)).astype(int)
    if half_size is None:
        ext = np.max(np.maximum(np.ptp(x, axis=1), np.ptp(y, axis=1))) / 2.0
        half_size = math.ceil(stamp_fwhm * fwhm_px + ext) + 1
    r = int(half_size)
    # keep stars whose stamp touches the image
    vis = (xc + r >= 0) & (xc - r < nx) & (yc + r >= 0) & (yc - r < ny)
    x, y, flux, xc, yc = x[vis], y[vis], flux[vis], xc[vis], yc[vis]
    alpha2 = _moffat_alpha(fwhm_px, beta) ** 2
    norm = (beta - 1.0) / (math.pi * alpha2)
    os_ = int(max(1, oversample))
    sub = (np.arange(os_) + 0.5) / os_ - 0.5          # sub-pixel sample offsets
    grid = np.arange(-r, r + 1)
    # sample coordinates relative to the stamp centre: (S·os,)
    g = (grid[:, None] + sub[None, :]).ravel()
    n_sub = x.shape[1]
    w_sample = 1.0 / (os_ * os_ * n_sub)
    s = 2 * r + 1
    for i0 in range(0, len(flux), batch):
        sl = slice(i0, i0 + batch)
        dx = g[None, None, :] - (x[sl] - xc[sl, None])[:, :, None]     # (b, n_sub, S·os)
        dy = g[None, None, :] - (y[sl] - yc[sl, None])[:, :, None]
        r2 = dy[:, :, :, None] ** 2 + dx[:, :, None, :] ** 2          # (b, n_sub, Sy, Sx)
        q = 1.0 + r2 * (1.0 / alpha2)
        if beta == 3.0:
            prof = 1.0 / (q * q * q)
        elif beta == 2.5:
            prof = 1.0 / (q * q * np.sqrt(q))
        else:
            prof = q ** (-beta)
        prof = prof.sum(axis=1).reshape(-1, s, os_, s, os_).sum(axis=(2, 4))
        stamps = prof * (norm * w_sample) * flux[sl, None, None]
        for k in range(stamps.shape[0]):
            x0, y0 = xc[i0 + k] - r, yc[i0 + k] - r
            xa, xb = max(0, x0), min(nx, x0 + s)
            ya, yb = max(0, y0), min(ny, y0 + s)
            if xa >= xb or ya >= yb:
                continue
            img[ya:yb, xa:xb] += stamps[k, ya - y0:yb - y0, xa - x0:xb - x0]
    return img.astype(np.float32)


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


# --------------------------------------------------------------------------------------
# the cycle
# --------------------------------------------------------------------------------------

@dataclass
class SimulatedCycle:
    """The result of :func:`simulate_cycle`: file paths and the truth document."""

    files: list
    truth: dict
    truth_path: str | None = None
    stars: object = None  #: astropy Table of the rendered stars' true positions per frame


def _header_time_strings(t_mid_header, exptime_s, timesys):
    """DATE-OBS (start) and DATE-AVG (mid) in the header's time scale (ISO, µs)."""
    from astropy import units as u

    start = t_mid_header - exptime_s / 2.0 * u.s

    def fmt(t):
        if timesys == "UTC":
            tt = t.utc
        elif timesys == "TAI":
            tt = t.tai
        elif timesys == "TT":
            tt = t.tt
        else:  # GPS = TAI − 19 s, written as a TAI-like calendar string
            tt = t.tai + GPS_MINUS_TAI_S * u.s
        tt.precision = 6
        return tt.isot

    return fmt(start), fmt(t_mid_header)


def _isot(t):
    """UTC ISO string with µs precision."""
    t = t.utc
    t.precision = 6
    return t.isot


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


def _frame_plan(sc: Scenario, rng):
    """Per-frame truth that does not need the stars: angles, Δβ, tilt, times, shifts."""
    rot = cycle_rotations(sc.positions, sc.direction)
    n = len(rot)
    t_true = _cycle_times(sc)
    if sc.dbeta_fixed_arcsec is not None:
        dbeta = np.full(n, float(sc.dbeta_fixed_arcsec))
    else:
        dbeta = rng.normal(0.0, sc.dbeta_rms_arcsec, n) if sc.dbeta_rms_arcsec > 0 else np.zeros(n)
    jitter = (rng.normal(0.0, sc.time_jitter_ms / 1000.0, n) if sc.time_jitter_ms > 0
              else np.zeros(n))
    ar = (rng.normal(0.0, sc.anomalous_refraction_arcsec, (n, 2))
          if sc.anomalous_refraction_arcsec > 0 else np.zeros((n, 2)))
    tilt_noise = (rng.normal(0.0, sc.tiltmeter_noise_arcsec, (n, 2))
                  if sc.tiltmeter_noise_arcsec > 0 else np.zeros((n, 2)))
    az = math.radians(sc.axis_tilt_azimuth_deg)
    tilt_e = sc.axis_tilt_arcsec * math.sin(az)
    tilt_n = sc.axis_tilt_arcsec * math.cos(az)
    return {"rotation": rot, "dbeta": dbeta, "t_true": t_true, "jitter": jitter, "ar": ar,
            "tilt_noise": tilt_noise, "tilt_en": (tilt_e, tilt_n)}


def _render_frame_job(job):
    """Worker: expected image → noise → ADU → FITS file (atomic). Returns the path."""
    sc = job["scenario"]
    rng = np.random.default_rng(job["seed"])
    ny, nx = sc.height, sc.width
    expected = render_stars((ny, nx), job["x"], job["y"], job["flux"], job["fwhm"],
                            beta=sc.moffat_beta, oversample=sc.oversample,
                            stamp_fwhm=sc.stamp_fwhm)
    adu = expose(expected, sc, rng, job["hot_idx"], job["hot_e_s"])
    _write_fits(job["path"], adu, job["header"])
    return job["path"]


def sky_electrons_per_px(sc: Scenario) -> float:
    """Mean sky + dark electrons per pixel in one exposure."""
    pix_area = sc.plate_scale_arcsec ** 2
    sky_rate = 10.0 ** (-0.4 * (sc.sky_mag_arcsec2 - sc.zeropoint_mag)) * pix_area
    return (sky_rate + sc.dark_e_s) * sc.exptime_s


def sky_rows(sc: Scenario, ny: int):
    """Expected sky + dark electrons per pixel for each row (the gradient runs along y).

    The linear gradient (total ``sky_gradient`` across the frame) is applied in 64 equal
    row blocks (steps of ``sky_gradient``/64 of the sky), so that each block draws its
    Poisson noise with one scalar mean.
    """
    sky = sky_electrons_per_px(sc)
    nblk = min(64, ny)
    blk = np.minimum((np.arange(ny) * nblk) // ny, nblk - 1)
    frac = (blk + 0.5) / nblk - 0.5
    return sky * (1.0 + sc.sky_gradient * frac), blk


def expose(expected_stars_e, sc: Scenario, rng, hot_idx=None, hot_e_s=None):
    """Noise model: photon (Poisson) noise, read noise, gain, bias, saturation.

    ``expected_stars_e`` are the expected electrons from the stars; the sky (with a
    gradient along y, :func:`sky_rows`) and dark current, hot pixels (flat indices
    ``hot_idx`` with dark rates ``hot_e_s`` in e⁻/s) and cosmic rays are added here.
    The photon counts are exact Poisson draws: Poisson(sky) per row block plus
    Poisson(stars + hot pixels) where those are non-zero (the sum of independent Poisson
    variables is Poisson). Returns uint16 ADU: ``ADU = bias + e⁻ / gain``, rounded, clipped
    to [0, 65535], and every pixel whose charge exceeds the full well is set to the
    saturation level.
    """
    ny, nx = expected_stars_e.shape
    rows, blk = sky_rows(sc, ny)
    e = np.empty((ny, nx), dtype=np.float32)
    for b in np.unique(blk):
        sel = np.nonzero(blk == b)[0]
        e[sel[0]:sel[-1] + 1] = rng.poisson(rows[sel[0]], size=(len(sel), nx))
    extra = np.asarray(expected_stars_e, dtype=np.float32).reshape(-1).copy()
    if hot_idx is not None and len(hot_idx):
        extra[hot_idx] += np.asarray(hot_e_s, np.float32) * np.float32(sc.exptime_s)
    nz = np.flatnonzero(extra > 0)
    ef = e.reshape(-1)
    ef[nz] += rng.poisson(extra[nz].astype(np.float64))
    del extra
    _add_cosmics(e, sc, rng)
    sat_mask = e > sc.full_well_e
    e += rng.standard_normal(e.shape, dtype=np.float32) * np.float32(sc.read_noise_e)
    adu = e / np.float32(sc.gain_e_adu) + np.float32(sc.bias_adu)
    del e
    np.rint(adu, out=adu)
    np.clip(adu, 0, 65535, out=adu)
    adu = adu.astype(np.uint16)
    adu[sat_mask] = saturation_adu(sc)
    return adu


def saturation_adu(sc: Scenario) -> int:
    """The ADU of a saturated pixel (full well or the 16-bit ceiling, whichever is lower)."""
    return int(min(65535, round(sc.bias_adu + sc.full_well_e / sc.gain_e_adu)))


def _add_cosmics(e, sc: Scenario, rng):
    """Cosmic-ray hits: short straight tracks of 1–8 px depositing 300–3000 e⁻ per px."""
    ny, nx = e.shape
    area_cm2 = nx * ny * (sc.pixel_um * 1e-4) ** 2
    n = int(rng.poisson(sc.cosmic_rate_cm2_s * area_cm2 * sc.exptime_s))
    for _ in range(n):
        x0, y0 = rng.uniform(0, nx), rng.uniform(0, ny)
        length = rng.uniform(0.5, 8.0)
        ang = rng.uniform(0, 2 * math.pi)
        m = max(2, int(length * 3))
        t = np.linspace(0, length, m)
        xs = np.clip((x0 + t * math.cos(ang)).astype(int), 0, nx - 1)
        ys = np.clip((y0 + t * math.sin(ang)).astype(int), 0, ny - 1)
        dep = rng.uniform(300, 3000) / 3.0
        np.add.at(e, (ys, xs), dep)


def _publish(tmp, path):
    """Give a finished temp file the usual permissions and move it into place."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def _write_fits(path, data, header):
    """Write a primary HDU atomically (temp file in the same folder, then os.replace)."""
    from astropy.io import fits

    hdu = fits.PrimaryHDU(data=data, header=header)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".fits", dir=d)
    os.close(fd)
    try:
        hdu.writeto(tmp, overwrite=True)
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _write_json(path, doc):
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=d)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=1, allow_nan=False)
            f.write("\n")
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _make_header(sc: Scenario, k, n, rotation, t_mid_header, tilt_reading, seed):
    from astropy.io import fits

    date_obs, date_avg = _header_time_strings(t_mid_header, sc.exptime_s, sc.timesys.upper())
    h = fits.Header()
    h["OBJECT"] = ("ZENITH", "zenith camera frame")
    h["IMAGETYP"] = ("LIGHT", "frame type")
    h["INSTRUME"] = ("zenith_astrometry simulator", "simulated digital zenith camera")
    h["ORIGIN"] = (f"zenith_astrometry {__version__}", "software that wrote the file")
    h["TIMESYS"] = (sc.timesys.upper(), "time scale of DATE-OBS and DATE-AVG")
    if sc.time_keywords in ("both", "date-obs"):
        h["DATE-OBS"] = (date_obs, "start of exposure (TIMESYS)")
        h["EXPTIME"] = (sc.exptime_s, "[s] exposure time")
    if sc.time_keywords in ("both", "date-avg"):
        h["DATE-AVG"] = (date_avg, "mid-exposure (TIMESYS)")
        if "EXPTIME" not in h:
            h["EXPTIME"] = (sc.exptime_s, "[s] exposure time")
    h["OBSGEO-B"] = (sc.geodetic_lat_deg, "[deg] geodetic latitude (WGS84)")
    h["OBSGEO-L"] = (sc.geodetic_lon_deg, "[deg] geodetic longitude, east positive")
    h["OBSGEO-H"] = (sc.height_m, "[m] ellipsoidal height")
    h["FOCALLEN"] = (sc.focal_mm, "[mm] nominal focal length")
    h["XPIXSZ"] = (sc.pixel_um, "[um] pixel size along x")
    h["YPIXSZ"] = (sc.pixel_um, "[um] pixel size along y")
    h["XBINNING"] = (1, "binning along x")
    h["YBINNING"] = (1, "binning along y")
    h["ROTANGLE"] = (float(rotation), "[deg] nominal turntable angle")
    if sc.tiltmeters:
        h["TILTX"] = (round(float(tilt_reading[0]), 4), "[arcsec] axis tilt along sensor +x")
        h["TILTY"] = (round(float(tilt_reading[1]), 4), "[arcsec] axis tilt along sensor +y")
    h["PRESSURE"] = (sc.pressure_hpa, "[hPa] ambient pressure")
    h["AMBTEMP"] = (sc.temperature_c, "[degC] ambient temperature")
    h["RELHUM"] = (sc.humidity_pct, "[%] relative humidity")
    h["GAIN"] = (sc.gain_e_adu, "[e-/ADU] gain")
    h["RDNOISE"] = (sc.read_noise_e, "[e-] read noise")
    h["PEDESTAL"] = (sc.bias_adu, "[ADU] bias level")
    h["SATURATE"] = (saturation_adu(sc), "[ADU] saturation level")
    h["CYCLEPOS"] = (k, "index of the frame in its cycle (0-based)")
    h["CYCLELEN"] = (n, "frames in the cycle")
    h["SIMULATE"] = (True, "simulated frame (truth in truth.json)")
    h["SIMSCEN"] = (sc.name, "simulation scenario")
    h["SIMSEED"] = (int(seed), "simulation seed")
    return h


def simulate_cycle(sc: Scenario, out_dir, seed: int = 0, stars=None, workers: int | None = None,
                   progress: bool = True, prefix: str = "frame") -> SimulatedCycle:
    """Simulate one cycle: write its FITS frames, ``truth.json`` and ``truth_stars.ecsv``.

    Parameters
    ----------
    sc : Scenario
        The set-up (see :func:`scenario`).
    out_dir : str
        Output folder (created); files ``<prefix>_NN.fits``, ``truth.json``,
        ``truth_stars.ecsv``. Each file is written atomically.
    seed : int
        Seeds every random draw (the same seed gives the same files).
    stars : astropy Table or None
        Catalogue stars in the contract of docs/architecture.md; ``None`` queries
        ``zenith_astrometry.catalog.cone`` around the zenith.
    workers : int or None
        Processes for the rendering (default: up to 2; 1 renders in this process).
    progress : bool
        Show a tqdm bar on stderr.

    Returns
    -------
    SimulatedCycle
    """
    from astropy import units as u
    from astropy.table import Table

    sc.validate()
    os.makedirs(out_dir, exist_ok=True)
    ss = np.random.SeedSequence(int(seed))
    cyc_seq, cat_seq, hot_seq, *frame_seqs = ss.spawn(3 + sc.positions)
    rng = np.random.default_rng(cyc_seq)
    plan = _frame_plan(sc, rng)
    site = _site(sc)
    cam = sc.camera()
    n = len(plan["rotation"])
    stars, cone = _catalog_stars(sc, site, plan["t_true"], np.random.default_rng(cat_seq), stars)
    mags = np.asarray(stars["mag"], float)
    flux_e = 10.0 ** (-0.4 * (mags - sc.zeropoint_mag)) * sc.exptime_s

    # hot pixels: fixed for the camera (the same pixels in every frame of the cycle)
    hrng = np.random.default_rng(hot_seq)
    n_hot = round(sc.hot_pixel_fraction * sc.width * sc.height)
    hot_idx = hrng.choice(sc.width * sc.height, size=n_hot, replace=False) if n_hot else None
    hot_e_s = hrng.uniform(200.0, 60000.0, n_hot) if n_hot else None

    fwhm = sc.fwhm_px()
    # sub-steps: trail step ≤ 0.2 px
    trail_px = (EARTH_ROTATION_RAD_S * sc.exptime_s / ARCSEC
                * math.cos(math.radians(sc.lat_deg)) / sc.plate_scale_arcsec)
    n_sub = max(5, math.ceil(trail_px / 0.2))
    tau = ((np.arange(n_sub) + 0.5) / n_sub - 0.5) * sc.exptime_s

    enu = enu_matrix(cam.lon_deg, cam.lat_deg)
    east, north, zen = enu[0], enu[1], enu[2]
    t_header = plan["t_true"] + plan["jitter"] * u.s

    jobs, frames_truth, star_rows = [], [], []
    for k in range(n):
        t_k = plan["t_true"][k]
        v_mid = _apparent_vectors(stars, site, t_k)
        v = _earth_rotate(v_mid, tau)                               # (n_star, n_sub, 3)
        v = refract(v, zen, sc.pressure_hpa, sc.temperature_c, sc.humidity_pct, sc.wavelength_um)
        de, dn = plan["ar"][k] * ARCSEC
        v = _tangent_shift(v, east, north, de, dn)
        state0 = FrameState(rotation_deg=float(plan["rotation"][k]),
                            dbeta_arcsec=float(plan["dbeta"][k]))
        tx, ty = axis_tilt_components(cam, state0, *plan["tilt_en"])
        state = dataclasses.replace(state0, tilt_x_arcsec=tx, tilt_y_arcsec=ty)
        x, y = cam.project_vectors(v, state)
        # the mid-exposure image of each star (refracted, shifted)
        vm = refract(v_mid, zen, sc.pressure_hpa, sc.temperature_c, sc.humidity_pct,
                     sc.wavelength_um)
        vm = _tangent_shift(vm, east, north, de, dn)
        xm, ym = cam.project_vectors(vm, state)
        margin = 3 * fwhm + trail_px
        inside = (np.isfinite(xm) & (xm > -margin) & (xm < sc.width - 1 + margin)
                  & (ym > -margin) & (ym < sc.height - 1 + margin))
        reading = (tx + plan["tilt_noise"][k, 0], ty + plan["tilt_noise"][k, 1])
        path = os.path.join(out_dir, f"{prefix}_{k:02d}.fits")
        header = _make_header(sc, k, n, plan["rotation"][k], t_header[k], reading, seed)
        jobs.append({"scenario": sc, "seed": frame_seqs[k], "x": x[inside], "y": y[inside],
                     "flux": flux_e[inside], "fwhm": fwhm, "hot_idx": hot_idx,
                     "hot_e_s": hot_e_s, "header": header, "path": path})
        zx, zy = cam.zenith_pixel(state)
        on = inside & (xm >= 0) & (xm <= sc.width - 1) & (ym >= 0) & (ym <= sc.height - 1)
        t_true_iso = _isot(t_k)
        frames_truth.append({
            "file": os.path.basename(path),
            "rotation_deg": float(plan["rotation"][k]),
            "theta_deg": float(cam.theta_deg(state)),
            "dbeta_arcsec": float(plan["dbeta"][k]),
            "tilt_x_arcsec": tx, "tilt_y_arcsec": ty,
            "tiltx_reading_arcsec": header.get("TILTX"),
            "tilty_reading_arcsec": header.get("TILTY"),
            "time_utc_mid": t_true_iso,
            "time_utc_mid_header": _isot(t_header[k]),
            "time_jitter_s": float(plan["jitter"][k]),
            "date_obs": header.get("DATE-OBS"), "date_avg": header.get("DATE-AVG"),
            "anomalous_refraction_east_arcsec": float(plan["ar"][k, 0]),
            "anomalous_refraction_north_arcsec": float(plan["ar"][k, 1]),
            "zenith_pixel": [float(zx), float(zy)],
            "optical_axis_pixel": [float(c) for c in cam.optical_axis_pixel()],
            "n_stars_on_sensor": int(np.sum(on & np.asarray(stars["catalogued"]))),
            "n_faint_on_sensor": int(np.sum(on & ~np.asarray(stars["catalogued"]))),
        })
        lon_m, lat_m = vector_to_lonlat(vm)
        for i in np.nonzero(on)[0]:
            star_rows.append((k, str(stars["id"][i]), bool(stars["catalogued"][i]),
                              float(xm[i]), float(ym[i]), float(np.mean(x[i])),
                              float(np.mean(y[i])), float(lon_m[i]), float(lat_m[i]),
                              float(mags[i]), float(flux_e[i])))

    _run_jobs(jobs, workers, progress)
    star_tab = Table(rows=star_rows, names=("frame", "id", "catalogued", "x_mid", "y_mid",
                                             "x_trail", "y_trail", "lon", "lat", "mag",
                                             "flux_e"))
    star_tab.meta["comment"] = ("true image positions at mid-exposure (0-based px) and the "
                                "apparent refracted Earth-fixed directions (deg)")
    _write_table(os.path.join(out_dir, "truth_stars.ecsv"), star_tab)
    truth = _truth_doc(sc, seed, cam, plan, frames_truth, stars, cone, fwhm, trail_px, n_sub)
    tpath = os.path.join(out_dir, "truth.json")
    _write_json(tpath, truth)
    return SimulatedCycle(files=[j["path"] for j in jobs], truth=truth, truth_path=tpath,
                          stars=star_tab)


def _write_table(path, tab):
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".ecsv", dir=d)
    os.close(fd)
    try:
        tab.write(tmp, format="ascii.ecsv", overwrite=True)
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _run_jobs(jobs, workers, progress):
    from tqdm import tqdm

    if workers is None:
        workers = min(2, os.cpu_count() or 1, len(jobs))
    bar = tqdm(total=len(jobs), desc="simulate frames", unit="frame", disable=not progress,
               leave=False)
    try:
        if workers <= 1:
            for j in jobs:
                _render_frame_job(j)
                bar.update()
        else:
            import multiprocessing as mp

            # numpy's Poisson generator holds the GIL, so threads do not help: processes.
            # "fork" needs no importable __main__ (scripts without a main guard work).
            methods = mp.get_all_start_methods()
            ctx = mp.get_context("fork" if "fork" in methods else "spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
                for _ in ex.map(_render_frame_job, jobs):
                    bar.update()
    finally:
        bar.close()


def _truth_doc(sc, seed, cam, plan, frames_truth, stars, cone, fwhm, trail_px, n_sub):
    from astropy import units as u

    tt = plan["t_true"]
    t_mean = tt[0] + np.mean((tt - tt[0]).to_value("s")) * u.s
    te, tn = plan["tilt_en"]
    return {
        "software_version": __version__,
        "scenario": sc.name,
        "description": sc.description,
        "seed": int(seed),
        "station": {
            "lat_deg": sc.lat_deg, "lon_deg": sc.lon_deg,
            "geodetic_lat_deg": sc.geodetic_lat_deg, "geodetic_lon_deg": sc.geodetic_lon_deg,
            "height_m": sc.height_m,
            "xi_arcsec": sc.dov_xi_arcsec, "eta_arcsec": sc.dov_eta_arcsec,
        },
        "camera": {
            "focal_mm": cam.focal_mm, "focal_mm_nominal": sc.focal_mm,
            "focal_px": cam.focal_px, "pixel_um": cam.pixel_um,
            "plate_scale_arcsec": cam.scale_arcsec,
            "width": cam.width, "height": cam.height,
            "theta0_deg": cam.theta0_deg, "sense": cam.sense, "parity": cam.parity,
            "xc": cam.xc, "yc": cam.yc,
            "axis_x_arcsec": cam.axis_x_arcsec, "axis_y_arcsec": cam.axis_y_arcsec,
            "k1": cam.k1, "k2": cam.k2, "ppx": cam.ppx, "ppy": cam.ppy,
        },
        "errors": {
            "dfocal_mm": sc.dfocal_mm, "dpixel_um": sc.dpixel_um,
            "dfocal_equivalent_mm": cam.focal_px * sc.pixel_um / 1000.0 - sc.focal_mm,
            "pivot_dx_px": sc.pivot_dx_px,
            "pivot_dy_px": sc.pivot_dy_px, "axis_x_arcsec": sc.axis_x_arcsec,
            "axis_y_arcsec": sc.axis_y_arcsec, "dbeta_rms_arcsec": sc.dbeta_rms_arcsec,
            "dbeta_fixed_arcsec": sc.dbeta_fixed_arcsec,
            "anomalous_refraction_arcsec": sc.anomalous_refraction_arcsec,
            "time_jitter_s": sc.time_jitter_ms / 1000.0,
            "tiltmeter_noise_arcsec": sc.tiltmeter_noise_arcsec,
        },
        "axis_tilt": {"arcsec": sc.axis_tilt_arcsec, "azimuth_deg": sc.axis_tilt_azimuth_deg,
                      "east_arcsec": te, "north_arcsec": tn, "tiltmeters": sc.tiltmeters},
        "atmosphere": {"pressure_hpa": sc.pressure_hpa, "temperature_c": sc.temperature_c,
                       "humidity_pct": sc.humidity_pct, "wavelength_um": sc.wavelength_um},
        "image": {"fwhm_px": fwhm, "moffat_beta": sc.moffat_beta,
                  "seeing_arcsec": sc.seeing_arcsec, "defocus_px": sc.defocus_px,
                  "trail_px": trail_px, "trail_substeps": n_sub,
                  "sky_e_per_px": sky_electrons_per_px(sc), "gain_e_adu": sc.gain_e_adu,
                  "read_noise_e": sc.read_noise_e, "bias_adu": sc.bias_adu,
                  "saturate_adu": saturation_adu(sc), "full_well_e": sc.full_well_e,
                  "zeropoint_mag": sc.zeropoint_mag, "exptime_s": sc.exptime_s},
        "catalog": {"source": str(stars.meta.get("source", "")),
                    "release": str(stars.meta.get("release", "")),
                    "epoch": float(stars.meta.get("epoch", 2016.0)),
                    "cone_ra_deg": cone[0], "cone_dec_deg": cone[1], "cone_radius_deg": cone[2],
                    "mag_limit": sc.mag_limit, "n_stars": int(np.sum(stars["catalogued"])),
                    "n_faint_uncatalogued": int(np.sum(~np.asarray(stars["catalogued"])))},
        "timesys": sc.timesys.upper(),
        "time_utc": _isot(t_mean),
        "frames": frames_truth,
        "settings": sc.to_dict(),
    }
