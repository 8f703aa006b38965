"""The camera model of one frame as a WCS.

Two faces:

- :class:`CameraWCS`, the exact model through astropy's shared WCS API (APE 14:
  ``BaseLowLevelWCS`` + ``HighLevelWCSMixin``), so that ``pixel_to_world`` /
  ``world_to_pixel``, WCSAxes, photutils sky apertures and reproject accept it.
  World coordinates are **ICRS** (the astrometric place at the frame's instant, the
  apparent-place chain undone) when the frame's ``site`` and ``time`` are given, and the
  **apparent topocentric Earth-fixed frame** (L, B) — astropy ``ITRS`` with the station as
  location, lon east-positive — otherwise.
- :func:`tan_sip_header`, a FITS TAN-SIP approximation of the model (projection point at
  the model's tangent point, the optical axis), with the largest approximation error over
  the sensor reported, for tools that only read FITS WCS.

Pixel coordinates are 0-based (x = column) on the API side, as in astropy's APE 14; the FITS
header follows the FITS convention (CRPIX 1-based), which astropy.wcs converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from astropy import units as u
from astropy.coordinates import ICRS, ITRS, EarthLocation, SkyCoord
from astropy.io import fits
from astropy.time import Time
from astropy.wcs import WCS
from astropy.wcs.wcsapi import BaseLowLevelWCS, HighLevelWCSMixin

from zenith_astrometry.camera import (
    CameraModel,
    FrameState,
    enu_matrix,
    unit_vector,
    wrap_lon,
)
from zenith_astrometry.exceptions import InputError

__all__ = ["CameraWCS", "SipApproximation", "tan_sip_header"]

#: FITS axis types of the Earth-fixed frame (wcslib's generic ``xyLN``/``xyLT`` pair;
#: "TL" for terrestrial, apparent topocentric directions, lon east-positive).
EARTH_CTYPE = ("TLON", "TLAT")


def _to_world_vectors(lon, lat, site, time, refraction=None):
    """Earth-fixed apparent directions → the WCS world frame (ICRS when site/time given)."""
    if site is None or time is None:
        return lon, lat
    from zenith_astrometry import apparent

    return apparent.earth_fixed_to_icrs(lon, lat, site, time, refraction=refraction)


def _from_world_vectors(a, b, site, time, refraction=None):
    if site is None or time is None:
        return a, b
    from zenith_astrometry import apparent

    return apparent.icrs_to_earth_fixed(a, b, site, time, refraction=refraction)


class CameraWCS(BaseLowLevelWCS, HighLevelWCSMixin):
    """One frame of the camera model as an APE 14 WCS.

    Parameters
    ----------
    model : CameraModel
        The camera (station, optics, sensor, error parameters).
    frame : FrameState, optional
        Turntable angle, Δβ and tiltmeter readings of this frame.
    site : astropy.coordinates.EarthLocation, optional
        The station (geodetic); with ``time`` it makes the world frame ICRS.
    time : astropy.time.Time, optional
        Mid-exposure instant of the frame.
    refraction : dict, optional
        The normal refraction the model's directions carry (the keys of
        :func:`zenith_astrometry.apparent.apparent_places`: pressure hPa, temperature °C,
        humidity 0-1, wavelength µm). The ICRS world coordinates then have it undone. Use
        the same refraction the star directions of the fit were computed with.

    Notes
    -----
    Pixel coordinates are 0-based, x the column (APE 14 convention). Without ``site`` and
    ``time`` the world frame is the apparent topocentric Earth-fixed frame: (lon, lat) of
    astropy's ``ITRS`` (``location`` = the station when known), degrees, lon east-positive.
    """

    def __init__(self, model: CameraModel, frame: FrameState | None = None,
                 site: EarthLocation | None = None, time: Time | None = None,
                 refraction: dict | None = None):
        self.model = model
        self.frame = frame or FrameState()
        self.site = site
        self.time = time
        self.refraction = refraction
        self._icrs = site is not None and time is not None

    # -- APE 14 low-level API -------------------------------------------------------------
    @property
    def pixel_n_dim(self):
        return 2

    @property
    def world_n_dim(self):
        return 2

    @property
    def world_axis_physical_types(self):
        if self._icrs:
            return ["pos.eq.ra", "pos.eq.dec"]
        return ["pos.earth.lon", "pos.earth.lat"]

    @property
    def world_axis_units(self):
        return ["deg", "deg"]

    @property
    def world_axis_names(self):
        if self._icrs:
            return ["Right Ascension", "Declination"]
        return ["Earth-fixed longitude", "Earth-fixed latitude"]

    @property
    def pixel_shape(self):
        return (self.model.width, self.model.height)

    @property
    def pixel_bounds(self):
        return [(-0.5, self.model.width - 0.5), (-0.5, self.model.height - 0.5)]

    @property
    def axis_correlation_matrix(self):
        return np.ones((2, 2), dtype=bool)

    def pixel_to_world_values(self, x, y):
        lon, lat = self.model.unproject(x, y, self.frame)
        a, b = _to_world_vectors(lon, lat, self.site, self.time, self.refraction)
        if self._icrs:
            a = np.mod(a, 360.0)
        return a, b

    def world_to_pixel_values(self, a, b):
        lon, lat = _from_world_vectors(np.asarray(a, float), np.asarray(b, float),
                                       self.site, self.time, self.refraction)
        return self.model.project(lon, lat, self.frame)

    @property
    def world_axis_object_components(self):
        # the same in both world frames; the frame itself is in world_axis_object_classes
        return [("celestial", 0, "spherical.lon.degree"),
                ("celestial", 1, "spherical.lat.degree")]

    @property
    def world_axis_object_classes(self):
        if self._icrs:
            frame = ICRS()
        else:
            kwargs = {}
            if self.time is not None:
                kwargs["obstime"] = self.time
            if self.site is not None:
                kwargs["location"] = self.site
            frame = ITRS(**kwargs)
        return {"celestial": (SkyCoord, (), {"frame": frame, "unit": u.deg,
                                              "representation_type": "unitspherical"})}

    def __repr__(self):
        world = "ICRS" if self._icrs else "Earth-fixed (L, B)"
        return (f"<CameraWCS {self.model.width}x{self.model.height} px, world {world}, "
                f"station ({self.model.lon_deg:.6f}, {self.model.lat_deg:.6f}) deg, "
                f"rotation {self.frame.rotation_deg} deg>")


@dataclass
class SipApproximation:
    """A TAN-SIP approximation of the camera model and its measured error.

    Attributes
    ----------
    header : astropy.io.fits.Header
        The FITS WCS (``CTYPE`` ``RA---TAN-SIP`` in ICRS, or ``TLON-TAN-SIP`` in the
        Earth-fixed frame), with ``A_``/``B_`` and inverse ``AP_``/``BP_`` polynomials.
    max_error_px : float
        Largest pixel → world error over the sensor, expressed in pixels (the angular
        error divided by the plate scale).
    max_error_inverse_px : float
        Largest world → pixel error over the sensor (px), using the inverse polynomials.
    rms_error_px : float
        RMS of the pixel → world error over the evaluation grid (px).
    order : int
        SIP polynomial order.
    """

    header: fits.Header
    max_error_px: float
    max_error_inverse_px: float
    rms_error_px: float
    order: int

    @property
    def wcs(self) -> WCS:
        return WCS(self.header, relax=True)


def _poly_terms(u_, v_, order, min_order):
    terms, powers = [], []
    for total in range(min_order, order + 1):
        for p in range(total, -1, -1):
            q = total - p
            terms.append(u_**p * v_**q)
            powers.append((p, q))
    return np.stack(terms, axis=-1), powers


def tan_sip_header(model: CameraModel, frame: FrameState | None = None, order: int = 3,
                   site: EarthLocation | None = None, time: Time | None = None,
                   grid: int = 33, refraction: dict | None = None) -> SipApproximation:
    """Fit a FITS TAN-SIP WCS to the camera model of one frame.

    The projection point (``CRVAL``) is the model's tangent point (the optical axis) and
    ``CRPIX`` its pixel, so that a distortion-free model is reproduced by the linear part
    alone. The SIP polynomials (``A``/``B`` of ``order``, inverse ``AP``/``BP`` of
    ``order + 1``) take up distortion and, in ICRS, the small non-gnomonic part of the
    apparent-place chain (differential aberration and refraction).

    Parameters
    ----------
    model, frame : the camera model and the frame.
    order : SIP order (2 to 9).
    site, time : with both, the header is in ICRS (``RA---TAN-SIP``); otherwise in the
        apparent Earth-fixed frame (``TLON-TAN-SIP``/``TLAT-TAN-SIP``, lon east-positive).
    grid : points per axis of the fitting grid (the error is measured on a finer one).
    refraction : the normal refraction the model's directions carry, undone in ICRS (see
        :class:`CameraWCS`).

    Returns
    -------
    SipApproximation
        The header and its largest pixel → world and world → pixel errors in pixels.
    """
    if not 2 <= order <= 9:
        raise InputError(f"SIP order must be between 2 and 9, not {order}")
    frame = frame or FrameState()
    icrs = site is not None and time is not None
    w, h = model.width, model.height

    # Tangent point in the world frame and its pixel.
    lon_t, lat_t = model.tangent_point(frame)
    crval = _to_world_vectors(np.atleast_1d(lon_t), np.atleast_1d(lat_t), site, time,
                              refraction)
    crval = (float(np.mod(crval[0][0], 360.0)) if icrs else float(wrap_lon(crval[0][0])),
             float(crval[1][0]))
    lon_c, lat_c = _from_world_vectors(np.atleast_1d(crval[0]), np.atleast_1d(crval[1]),
                                       site, time, refraction)
    x0, y0 = model.project(lon_c, lat_c, frame)
    x0, y0 = float(x0[0]), float(y0[0])

    def world_of(xp, yp):
        lon, lat = model.unproject(xp, yp, frame)
        return _to_world_vectors(lon, lat, site, time, refraction)

    def standard(a, b):
        """Gnomonic standard coordinates (deg) about CRVAL in the world frame."""
        m = enu_matrix(crval[0], crval[1])
        c = np.einsum("ij,...j->...i", m, unit_vector(a, b))
        return np.degrees(c[..., 0] / c[..., 2]), np.degrees(c[..., 1] / c[..., 2])

    gx, gy = np.meshgrid(np.linspace(-0.5, w - 0.5, grid), np.linspace(-0.5, h - 0.5, grid))
    gx, gy = gx.ravel(), gy.ravel()
    xi, eta = standard(*world_of(gx, gy))
    # Scale pixel offsets to O(1) for a well-conditioned fit.
    s = 0.5 * max(w, h)
    uu, vv = (gx - x0) / s, (gy - y0) / s
    design, powers = _poly_terms(uu, vv, order, 1)
    coef_xi, *_ = np.linalg.lstsq(design, xi, rcond=None)
    coef_eta, *_ = np.linalg.lstsq(design, eta, rcond=None)
    # Linear part → CD (deg/px); higher orders → SIP A, B (in pixels).
    cd = np.array([[coef_xi[0], coef_xi[1]], [coef_eta[0], coef_eta[1]]]) / s
    cdinv = np.linalg.inv(cd)
    hdr = fits.Header()
    hdr["WCSAXES"] = 2
    if icrs:
        hdr["CTYPE1"], hdr["CTYPE2"] = "RA---TAN-SIP", "DEC--TAN-SIP"
        hdr["RADESYS"] = "ICRS"
    else:
        hdr["CTYPE1"] = f"{EARTH_CTYPE[0]}-TAN-SIP"
        hdr["CTYPE2"] = f"{EARTH_CTYPE[1]}-TAN-SIP"
    hdr["CRPIX1"], hdr["CRPIX2"] = x0 + 1.0, y0 + 1.0
    hdr["CRVAL1"], hdr["CRVAL2"] = crval
    hdr["CUNIT1"], hdr["CUNIT2"] = "deg", "deg"
    hdr["CD1_1"], hdr["CD1_2"] = cd[0]
    hdr["CD2_1"], hdr["CD2_2"] = cd[1]
    hdr["LONPOLE"] = 180.0
    hdr["A_ORDER"] = order
    hdr["B_ORDER"] = order
    for k, (p, q) in enumerate(powers):
        if p + q < 2:
            continue
        a_pq, b_pq = cdinv @ np.array([coef_xi[k], coef_eta[k]])
        hdr[f"A_{p}_{q}"] = float(a_pq / s ** (p + q))
        hdr[f"B_{p}_{q}"] = float(b_pq / s ** (p + q))
    # Inverse polynomials: from intermediate pixel offsets (U, V) back to (u, v).
    uv_i = cdinv @ np.stack([xi, eta])
    ui, vi = uv_i[0] / s, uv_i[1] / s
    inv_order = min(order + 1, 9)
    design_i, powers_i = _poly_terms(ui, vi, inv_order, 1)
    cu, *_ = np.linalg.lstsq(design_i, uu - ui, rcond=None)
    cv, *_ = np.linalg.lstsq(design_i, vv - vi, rcond=None)
    hdr["AP_ORDER"] = inv_order
    hdr["BP_ORDER"] = inv_order
    for k, (p, q) in enumerate(powers_i):
        hdr[f"AP_{p}_{q}"] = float(cu[k] * s / s ** (p + q))
        hdr[f"BP_{p}_{q}"] = float(cv[k] * s / s ** (p + q))
    hdr["WCSNAME"] = "zenith_astrometry TAN-SIP approximation"
    if not icrs:
        hdr.add_comment("World axes: apparent topocentric Earth-fixed (L, B), lon east-positive")

    # Measure the approximation on a finer grid offset from the fitting one.
    wcs = WCS(hdr, relax=True)
    fx, fy = np.meshgrid(np.linspace(-0.5, w - 0.5, 2 * grid + 1),
                         np.linspace(-0.5, h - 0.5, 2 * grid + 1))
    fx, fy = fx.ravel(), fy.ravel()
    a_true, b_true = world_of(fx, fy)
    a_fit, b_fit = wcs.all_pix2world(fx, fy, 0)
    sep = _angle_between(a_true, b_true, a_fit, b_fit)
    scale_deg = np.sqrt(abs(np.linalg.det(cd)))
    err = sep / scale_deg
    px, py = _sip_world2pix(wcs, a_true, b_true)
    err_inv = np.hypot(px - fx, py - fy)
    approx = SipApproximation(hdr, float(err.max()), float(err_inv.max()),
                              float(np.sqrt(np.mean(err**2))), order)
    hdr["ZA_SIPER"] = (approx.max_error_px, "[px] max TAN-SIP error vs the camera model")
    hdr["ZA_SIPIE"] = (approx.max_error_inverse_px, "[px] max error of the inverse (AP/BP)")
    return approx


def _sip_world2pix(wcs: WCS, a, b):
    """World → pixel with the header's inverse polynomials AP/BP (what FITS readers do)."""
    lin = wcs.wcs.s2p(np.column_stack([a, b]), 0)["pixcrd"]  # linear part only, 0-based
    crpix = wcs.wcs.crpix
    uv = np.stack([lin[:, 0] - (crpix[0] - 1.0), lin[:, 1] - (crpix[1] - 1.0)])
    up, vp = wcs.sip.ap, wcs.sip.bp
    du = np.zeros_like(uv[0])
    dv = np.zeros_like(uv[0])
    for p in range(up.shape[0]):
        for q in range(up.shape[1]):
            if up[p, q]:
                du += up[p, q] * uv[0] ** p * uv[1] ** q
            if vp[p, q]:
                dv += vp[p, q] * uv[0] ** p * uv[1] ** q
    return uv[0] + du + crpix[0] - 1.0, uv[1] + dv + crpix[1] - 1.0


def _angle_between(a1, b1, a2, b2):
    """Angle (deg) between directions given in degrees (robust for small angles)."""
    v1 = unit_vector(a1, b1)
    v2 = unit_vector(a2, b2)
    cross = np.linalg.norm(np.cross(v1, v2), axis=-1)
    dot = np.sum(v1 * v2, axis=-1)
    return np.degrees(np.arctan2(cross, dot))
