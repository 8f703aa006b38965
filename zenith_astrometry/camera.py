"""The physical camera model of a digital zenith camera (design note, section 3).

A star's apparent direction in the Earth-fixed frame, longitude L (east positive) and
latitude B, is carried to the pixel (x, y) of one frame of a turntable cycle by a chain of
rotations and a gnomonic projection:

1. ``ENU(Λ, Φ)``: Earth-fixed → local east e, north u, plumb line n of the station
   (astronomical longitude Λ, latitude Φ).
2. ``P(θ, p)``: the sensor axes in the tangent plane, ``a_x = cos θ e − p sin θ u`` and
   ``a_y = sin θ e + p cos θ u``; θ is the image rotation of the frame,
   ``θ = θ₀ + s·β + Δβ`` with β the nominal turntable angle (``ROTANGLE``), s = ±1 the
   rotation sense and Δβ the turntable (transposition) error; p = ±1 is the parity.
3. ``T(tilt)``: the rotation axis against the plumb line (tiltmeter readings, camera-fixed,
   positive when the axis leans toward +x / +y). The zenith is then imaged at
   ``pivot − F·tilt`` (design note, section 4).
4. ``O(axis)``: the optical axis against the rotation axis, camera-fixed (it turns with the
   turntable). The projection is gnomonic about the optical axis; the optical axis is imaged
   at ``pivot + F·axis`` to first order.
5. Gnomonic projection: ``X = c₀/c₂, Y = c₁/c₂`` of the camera-frame vector c, shifted so that
   the rotation axis is imaged exactly at the pivot (x_c, y_c), scaled by F = f / pixel size.
6. Radial distortion about the principal point (x_p, y_p):
   ``d = u·(1 + k₁ρ² + k₂ρ⁴)``, u the pixel offset from the principal point, ρ = ‖u‖ / F.

With no tilt, no optical-axis offset and no distortion this is exactly the design note's
``[x, y] = [x_c, y_c] + F·R(θ)·diag(1, p)·[ξ, η]`` with ξ, η the standard coordinates about
the zenith.

Pixel coordinates are 0-based with x the column; the centre of the first pixel is (0, 0).
Angles at the interface are in degrees (``*_deg``) or arcseconds (``*_arcsec``); the
Jacobian is per radian for angles (see :meth:`CameraModel.jacobian`).

The three points that must not be confused: the **pivot** (x_c, y_c), image of the
rotation axis and fixed point of the image rotation; the **optical axis** pixel (tangent
point of the projection); the **principal point** (centre of the lens distortion).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from zenith_astrometry.exceptions import InputError

ARCSEC = np.pi / (180.0 * 3600.0)
DEG = np.pi / 180.0

__all__ = [
    "JACOBIAN_PARAMETERS",
    "CameraModel",
    "FrameState",
    "enu_matrix",
    "gnomonic_standard",
    "unit_vector",
    "wrap_lon",
]


def wrap_lon(lon_deg):
    """Wrap longitudes (deg) into (−180, 180]."""
    lon = np.asarray(lon_deg, dtype=float)
    w = np.mod(lon + 180.0, 360.0) - 180.0
    w = np.where(w == -180.0, 180.0, w)
    return w if w.ndim else float(w)


def unit_vector(lon_deg, lat_deg):
    """Earth-fixed unit vectors (…, 3) of directions (L, B) in degrees."""
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    cb = np.cos(lat)
    return np.stack([cb * np.cos(lon), cb * np.sin(lon), np.sin(lat)], axis=-1)


def vector_to_lonlat(v):
    """(L, B) in degrees of (…, 3) vectors (need not be normalised); L in (−180, 180]."""
    v = np.asarray(v, dtype=float)
    lon = np.degrees(np.arctan2(v[..., 1], v[..., 0]))
    lat = np.degrees(np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1])))
    return wrap_lon(lon), lat


# --- elementary frame rotations (passive, as in the IAU SOFA convention) -------------------

def _r1(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, s], -1),
                     np.stack([z, -s, c], -1)], -2)


def _dr1(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    z = np.zeros_like(a)
    return np.stack([np.stack([z, z, z], -1), np.stack([z, -s, c], -1),
                     np.stack([z, -c, -s], -1)], -2)


def _r2(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, -s], -1), np.stack([z, o, z], -1),
                     np.stack([s, z, c], -1)], -2)


def _dr2(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    z = np.zeros_like(a)
    return np.stack([np.stack([-s, z, -c], -1), np.stack([z, z, z], -1),
                     np.stack([c, z, -s], -1)], -2)


def _r3(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, s, z], -1), np.stack([-s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def _dr3(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    z = np.zeros_like(a)
    return np.stack([np.stack([-s, c, z], -1), np.stack([-c, -s, z], -1),
                     np.stack([z, z, z], -1)], -2)


def enu_matrix(lon_deg, lat_deg):
    """Rows e (east), u (north), n (plumb line / zenith) of the station (Λ, Φ) in degrees."""
    lon = np.radians(lon_deg)
    lat = np.radians(lat_deg)
    return _r1(np.pi / 2 - lat) @ _r3(np.pi / 2 + lon)


def gnomonic_standard(lon_deg, lat_deg, lon0_deg, lat0_deg):
    """Gnomonic standard coordinates (ξ, η) (radians, east and north) about (Λ0, Φ0).

    ``ξ = (s·e)/(s·n)``, ``η = (s·u)/(s·n)`` of the design note, section 3.
    """
    m = enu_matrix(lon0_deg, lat0_deg)
    c = np.einsum("...ij,...j->...i", m, unit_vector(lon_deg, lat_deg))
    return c[..., 0] / c[..., 2], c[..., 1] / c[..., 2]


def _tilt_matrix(tx, ty):
    """Frame change that takes the camera z axis to the direction (≈ tx, ty, 1)."""
    return _r1(-ty) @ _r2(tx)


@dataclass
class FrameState:
    """What changes from frame to frame of a cycle (scalars or arrays, one value per star).

    Attributes
    ----------
    rotation_deg : nominal turntable angle β (deg), e.g. the ``ROTANGLE`` keyword.
    dbeta_arcsec : turntable (transposition) error Δβ of the frame (arcsec).
    tilt_x_arcsec, tilt_y_arcsec : tilt of the rotation axis against the plumb line along the
        sensor's +x / +y axes (arcsec), i.e. the tiltmeter readings (design note, section 4).
    """

    rotation_deg: float | np.ndarray = 0.0
    dbeta_arcsec: float | np.ndarray = 0.0
    tilt_x_arcsec: float | np.ndarray = 0.0
    tilt_y_arcsec: float | np.ndarray = 0.0


#: parameters of :meth:`CameraModel.jacobian`, with the unit each derivative is taken in
JACOBIAN_PARAMETERS: dict[str, str] = {
    "lon": "rad",        # station astronomical longitude Λ
    "lat": "rad",        # station astronomical latitude Φ
    "theta": "rad",      # image rotation θ of the frame (θ₀, or Δβ of the frame)
    "focal_px": "px",    # F = f / pixel size
    "xc": "px",          # pivot x
    "yc": "px",          # pivot y
    "axis_x": "rad",     # optical-axis offset along sensor +x
    "axis_y": "rad",     # optical-axis offset along sensor +y
    "tilt_x": "rad",     # rotation-axis tilt along sensor +x
    "tilt_y": "rad",     # rotation-axis tilt along sensor +y
    "k1": "1",           # radial distortion, ρ² term
    "k2": "1",           # radial distortion, ρ⁴ term
    "ppx": "px",         # principal point x (distortion centre)
    "ppy": "px",         # principal point y
}


@dataclass
class CameraModel:
    """A zenith camera: station, optics, sensor and the error parameters of a cycle.

    Attributes
    ----------
    lon_deg, lat_deg : astronomical longitude Λ (east positive) and latitude Φ of the
        station (the plumb line), degrees.
    focal_mm : focal length f (mm).
    pixel_um : pixel size (µm). ``focal_px = F = f / pixel``.
    width, height : sensor size (px); they set the default pivot and principal point.
    theta0_deg : image rotation θ₀ at turntable angle 0 (deg).
    sense : rotation sense s = ±1 (θ = θ₀ + s·β + Δβ).
    parity : image parity p = ±1.
    xc, yc : the pivot (px, 0-based); ``None`` means the sensor centre ((W−1)/2, (H−1)/2).
    axis_x_arcsec, axis_y_arcsec : optical-axis offset from the rotation axis along the
        sensor axes (arcsec, camera-fixed).
    k1, k2 : radial distortion coefficients (ρ = r / F, dimensionless).
    ppx, ppy : principal point (px); ``None`` means the sensor centre.
    """

    lon_deg: float = 0.0
    lat_deg: float = 0.0
    focal_mm: float = 600.0
    pixel_um: float = 9.0
    width: int = 4096
    height: int = 4096
    theta0_deg: float = 0.0
    sense: int = 1
    parity: int = 1
    xc: float | None = None
    yc: float | None = None
    axis_x_arcsec: float = 0.0
    axis_y_arcsec: float = 0.0
    k1: float = 0.0
    k2: float = 0.0
    ppx: float | None = None
    ppy: float | None = None
    extra: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        if self.parity not in (1, -1):
            raise InputError(f"parity must be +1 or -1, not {self.parity!r}")
        if self.sense not in (1, -1):
            raise InputError(f"rotation sense must be +1 or -1, not {self.sense!r}")
        if not (self.focal_mm > 0 and self.pixel_um > 0):
            raise InputError("focal length and pixel size must be positive")
        if not (self.width > 0 and self.height > 0):
            raise InputError("sensor width and height must be positive")
        if self.xc is None:
            self.xc = (self.width - 1) / 2.0
        if self.yc is None:
            self.yc = (self.height - 1) / 2.0
        if self.ppx is None:
            self.ppx = (self.width - 1) / 2.0
        if self.ppy is None:
            self.ppy = (self.height - 1) / 2.0

    # -- derived quantities ---------------------------------------------------------------
    @property
    def focal_px(self) -> float:
        """F = f / pixel size, in pixels."""
        return self.focal_mm * 1000.0 / self.pixel_um

    @property
    def scale_arcsec(self) -> float:
        """Plate scale at the tangent point (arcsec / px)."""
        return 1.0 / self.focal_px / ARCSEC

    def replace(self, **changes) -> CameraModel:
        """A copy with some attributes changed (``focal_px=`` is accepted too).

        A pivot or principal point that sits at the default sensor centre follows a change of
        ``width``/``height`` unless it is given explicitly.
        """
        if "focal_px" in changes:
            changes["focal_mm"] = changes.pop("focal_px") * self.pixel_um / 1000.0
        cx, cy = (self.width - 1) / 2.0, (self.height - 1) / 2.0
        if "width" in changes or "height" in changes:
            for nx, ny in (("xc", "yc"), ("ppx", "ppy")):
                if nx not in changes and getattr(self, nx) == cx:
                    changes[nx] = None
                if ny not in changes and getattr(self, ny) == cy:
                    changes[ny] = None
        return dataclasses.replace(self, **changes)

    def theta_deg(self, frame: FrameState | None = None):
        """Image rotation θ = θ₀ + s·β + Δβ of a frame (deg)."""
        frame = frame or FrameState()
        return (self.theta0_deg + self.sense * np.asarray(frame.rotation_deg, dtype=float)
                + np.asarray(frame.dbeta_arcsec, dtype=float) / 3600.0)

    # -- the rotation chain ---------------------------------------------------------------
    def _chain(self, frame: FrameState | None):
        """Matrices of the chain: ENU, P, T, O (each (…, 3, 3))."""
        frame = frame or FrameState()
        theta = np.radians(self.theta_deg(frame))
        enu = enu_matrix(self.lon_deg, self.lat_deg)
        p = np.diag([1.0, float(self.parity), 1.0])
        pm = _r3(-theta) @ p
        tm = _tilt_matrix(np.asarray(frame.tilt_x_arcsec, dtype=float) * ARCSEC,
                          np.asarray(frame.tilt_y_arcsec, dtype=float) * ARCSEC)
        om = _tilt_matrix(self.axis_x_arcsec * ARCSEC, self.axis_y_arcsec * ARCSEC)
        return enu, pm, tm, om

    def rotation_matrix(self, frame: FrameState | None = None):
        """Earth-fixed → camera frame matrix M = O·T·P·ENU (…, 3, 3).

        Camera axis 0 is along the sensor's +x, 1 along +y, 2 the optical axis.
        """
        enu, pm, tm, om = self._chain(frame)
        return om @ tm @ pm @ enu

    def _axis_offset(self):
        """Gnomonic coordinates of the rotation axis in the optical-axis projection."""
        om = _tilt_matrix(self.axis_x_arcsec * ARCSEC, self.axis_y_arcsec * ARCSEC)
        return om[0, 2] / om[2, 2], om[1, 2] / om[2, 2]

    def optical_axis_pixel(self):
        """Pixel where the optical axis (the tangent point) is imaged."""
        xa, ya = self._axis_offset()
        return self._distort(self.xc - self.focal_px * xa, self.yc - self.focal_px * ya)

    def zenith_pixel(self, frame: FrameState | None = None):
        """Pixel where the plumb line (the zenith) is imaged in a frame."""
        return self.project(self.lon_deg, self.lat_deg, frame)

    def tangent_point(self, frame: FrameState | None = None):
        """Earth-fixed direction (L, B) in degrees of the optical axis in a frame."""
        m = self.rotation_matrix(frame)
        return vector_to_lonlat(m[..., 2, :])

    # -- distortion -----------------------------------------------------------------------
    def _distort(self, x, y):
        if self.k1 == 0.0 and self.k2 == 0.0:
            return x, y
        ux, uy = x - self.ppx, y - self.ppy
        r2 = (ux * ux + uy * uy) / self.focal_px**2
        g = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
        return self.ppx + ux * g, self.ppy + uy * g

    def _undistort(self, x, y):
        if self.k1 == 0.0 and self.k2 == 0.0:
            return x, y
        dx, dy = x - self.ppx, y - self.ppy
        rd = np.hypot(dx, dy) / self.focal_px
        # Solve r (1 + k1 r² + k2 r⁴) = rd for r by Newton's method (monotonic branch).
        r = rd.copy()
        for _ in range(50):
            f = r * (1 + self.k1 * r**2 + self.k2 * r**4) - rd
            fp = 1 + 3 * self.k1 * r**2 + 5 * self.k2 * r**4
            step = f / fp
            r = r - step
            if np.all(np.abs(step) < 1e-16):
                break
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(rd > 0, r / rd, 1.0)
        return self.ppx + dx * scale, self.ppy + dy * scale

    # -- forward and inverse --------------------------------------------------------------
    def project_vectors(self, s, frame: FrameState | None = None):
        """Pixel (x, y) of Earth-fixed unit vectors s (…, 3).

        Directions more than 90° from the optical axis have no image and give NaN.
        """
        m = self.rotation_matrix(frame)
        c = np.einsum("...ij,...j->...i", m, s)
        xa, ya = self._axis_offset()
        with np.errstate(invalid="ignore", divide="ignore"):
            cz = np.where(c[..., 2] > 0, c[..., 2], np.nan)
            x = self.xc + self.focal_px * (c[..., 0] / cz - xa)
            y = self.yc + self.focal_px * (c[..., 1] / cz - ya)
        return self._distort(x, y)

    def project(self, lon_deg, lat_deg, frame: FrameState | None = None):
        """Pixel (x, y) (0-based, x = column) of apparent Earth-fixed directions (L, B) (deg)."""
        return self.project_vectors(unit_vector(lon_deg, lat_deg), frame)

    def unproject_vectors(self, x, y, frame: FrameState | None = None):
        """Earth-fixed unit vectors (…, 3) imaged at pixels (x, y); exact inverse of project."""
        xu, yu = self._undistort(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        xa, ya = self._axis_offset()
        gx = (xu - self.xc) / self.focal_px + xa
        gy = (yu - self.yc) / self.focal_px + ya
        c = np.stack([gx, gy, np.ones_like(gx)], axis=-1)
        c /= np.linalg.norm(c, axis=-1, keepdims=True)
        m = self.rotation_matrix(frame)
        return np.einsum("...ji,...j->...i", m, c)

    def unproject(self, x, y, frame: FrameState | None = None):
        """Apparent Earth-fixed directions (L, B) in degrees of pixels (x, y)."""
        return vector_to_lonlat(self.unproject_vectors(x, y, frame))

    # -- Jacobian -------------------------------------------------------------------------
    def jacobian(self, lon_deg, lat_deg, frame: FrameState | None = None,
                 parameters=None):
        """Analytic derivatives of (x, y) with respect to the model parameters.

        Returns a dict ``name -> (dx, dy)`` with arrays shaped like the stars. Units per
        :data:`JACOBIAN_PARAMETERS`: angles per radian, F / pivot / principal point per
        pixel, k1, k2 per unit. ``theta`` is the derivative with respect to the frame's image
        rotation (the same for θ₀ and Δβ; for β multiply by the sense s). The focal length
        in mm: ``d/df_mm = d/dF · 1000 / pixel_um``.
        """
        names = list(JACOBIAN_PARAMETERS) if parameters is None else list(parameters)
        unknown = set(names) - set(JACOBIAN_PARAMETERS)
        if unknown:
            raise InputError(f"unknown Jacobian parameter(s): {sorted(unknown)}")
        frame = frame or FrameState()
        s = unit_vector(lon_deg, lat_deg)
        enu, pm, tm, om = self._chain(frame)
        theta = np.radians(self.theta_deg(frame))
        lon, lat = np.radians(self.lon_deg), np.radians(self.lat_deg)
        tx = np.asarray(frame.tilt_x_arcsec, dtype=float) * ARCSEC
        ty = np.asarray(frame.tilt_y_arcsec, dtype=float) * ARCSEC
        ax, ay = self.axis_x_arcsec * ARCSEC, self.axis_y_arcsec * ARCSEC
        F = self.focal_px
        m = om @ tm @ pm @ enu
        c = np.einsum("...ij,...j->...i", m, s)
        X, Y = c[..., 0] / c[..., 2], c[..., 1] / c[..., 2]
        xa, ya = om[0, 2] / om[2, 2], om[1, 2] / om[2, 2]
        xu = self.xc + F * (X - xa)
        yu = self.yc + F * (Y - ya)

        # Distortion chain rule: (x, y) = D(xu, yu); J_D is the 2x2 Jacobian.
        ux, uy = xu - self.ppx, yu - self.ppy
        r2 = (ux * ux + uy * uy) / F**2
        g = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
        dg_dr2 = self.k1 + 2 * self.k2 * r2
        # d(u g)/du = g I + u (dg/dr2)(2 u^T / F²)
        j11 = g + ux * dg_dr2 * 2 * ux / F**2
        j12 = ux * dg_dr2 * 2 * uy / F**2
        j21 = uy * dg_dr2 * 2 * ux / F**2
        j22 = g + uy * dg_dr2 * 2 * uy / F**2

        def through_d(dxu, dyu):
            return j11 * dxu + j12 * dyu, j21 * dxu + j22 * dyu

        def from_dm(dm, dxa=0.0, dya=0.0):
            dc = np.einsum("...ij,...j->...i", dm, s)
            dX = (dc[..., 0] * c[..., 2] - c[..., 0] * dc[..., 2]) / c[..., 2] ** 2
            dY = (dc[..., 1] * c[..., 2] - c[..., 1] * dc[..., 2]) / c[..., 2] ** 2
            return through_d(F * (dX - dxa), F * (dY - dya))

        p = np.diag([1.0, float(self.parity), 1.0])
        out = {}
        for name in names:
            if name == "lon":
                denu = _r1(np.pi / 2 - lat) @ _dr3(np.pi / 2 + lon)
                out[name] = from_dm(om @ tm @ pm @ denu)
            elif name == "lat":
                denu = -_dr1(np.pi / 2 - lat) @ _r3(np.pi / 2 + lon)
                out[name] = from_dm(om @ tm @ pm @ denu)
            elif name == "theta":
                dpm = -_dr3(-theta) @ p
                out[name] = from_dm(om @ tm @ dpm @ enu)
            elif name == "tilt_x":
                dtm = _r1(-ty) @ _dr2(tx)
                out[name] = from_dm(om @ dtm @ pm @ enu)
            elif name == "tilt_y":
                dtm = -_dr1(-ty) @ _r2(tx)
                out[name] = from_dm(om @ dtm @ pm @ enu)
            elif name in ("axis_x", "axis_y"):
                if name == "axis_x":
                    dom = _r1(-ay) @ _dr2(ax)
                else:
                    dom = -_dr1(-ay) @ _r2(ax)
                dxa = (dom[0, 2] * om[2, 2] - om[0, 2] * dom[2, 2]) / om[2, 2] ** 2
                dya = (dom[1, 2] * om[2, 2] - om[1, 2] * dom[2, 2]) / om[2, 2] ** 2
                out[name] = from_dm(dom @ tm @ pm @ enu, dxa, dya)
            elif name == "focal_px":
                # F enters the projection and ρ = |u| / F of the distortion.
                dxu, dyu = X - xa, Y - ya
                dx, dy = through_d(dxu, dyu)
                dg_dF = dg_dr2 * (-2.0 * r2 / F)
                out[name] = (dx + ux * dg_dF, dy + uy * dg_dF)
            elif name == "xc":
                out[name] = through_d(np.ones_like(X), np.zeros_like(X))
            elif name == "yc":
                out[name] = through_d(np.zeros_like(X), np.ones_like(X))
            elif name == "k1":
                out[name] = (ux * r2, uy * r2)
            elif name == "k2":
                out[name] = (ux * r2 * r2, uy * r2 * r2)
            elif name == "ppx":
                # x = ppx + (xu − ppx) g: ∂/∂ppx = 1 − J_D[:, 0] (u depends on −ppx).
                out[name] = (1.0 - j11, -j21)
            elif name == "ppy":
                out[name] = (-j12, 1.0 - j22)
        return out
