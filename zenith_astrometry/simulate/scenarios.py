"""Simulator set-ups: the :class:`Scenario` dataclass, the named scenarios and the cycle's
turntable sequence (part of :mod:`zenith_astrometry.simulate`, which re-exports every name).

Angles in degrees unless a name says ``_arcsec``; longitudes east-positive.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from zenith_astrometry.camera import (
    ARCSEC,
    CameraModel,
)
from zenith_astrometry.exceptions import InputError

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
    #: σ of the per-frame shift east–west / north–south when they differ (None: the one
    #: ``anomalous_refraction_arcsec`` for both); with ``time_jitter_ms`` (east–west only)
    #: this makes the anisotropic per-frame error of issue 13
    anomalous_refraction_east_arcsec: float | None = None
    anomalous_refraction_north_arcsec: float | None = None
    # -- errors common to every frame of the cycle (the systematic budget; default none) --
    clock_offset_ms: float = 0.0             #: header time − true time in every frame
    common_refraction_east_arcsec: float = 0.0   #: a shift of every frame's zenith (east)
    common_refraction_north_arcsec: float = 0.0  #: (north)
    #: a rotation (x, y, z of the Earth-fixed frame, arcsec) of every star's true direction
    #: against the one the reduction computes: what an error of the pole (x, y), of UT1 (z:
    #: 15.041″ per second) or of the catalogue frame does
    sky_rotation_arcsec: tuple = (0.0, 0.0, 0.0)
    #: the tiltmeters' readings are (1 + scale error)·R(rotation error)·(true tilt) + noise
    tiltmeter_scale_error: float = 0.0
    tiltmeter_rotation_error_deg: float = 0.0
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
        if len(tuple(self.sky_rotation_arcsec)) != 3:
            raise InputError("sky_rotation_arcsec needs three numbers (x, y, z; arcsec)")
        for name in ("anomalous_refraction_east_arcsec", "anomalous_refraction_north_arcsec"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise InputError(f"{name} must be a non-negative number, not {v!r}")
        if not self.tiltmeter_scale_error > -1:
            raise InputError("tiltmeter_scale_error must be above −1 (a relative error)")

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
