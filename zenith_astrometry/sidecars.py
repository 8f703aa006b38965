"""Sidecar WCS files for other tools: a SCAMP-style ``.head`` (TPV) and an astrometry.net-style
``.wcs`` (TAN-SIP).

SWarp ignores SIP and reads SCAMP's TPV polynomials from a ``.head`` file beside the image;
astrometry.net-based tools read a ``.wcs`` file (a FITS primary header holding a TAN-SIP
WCS). Both are approximations of the camera model of one frame; each file states its own
approximation error against the model (``ZA_TPVER`` / ``ZA_SIPER`` in pixels, and a COMMENT).

The TPV convention (SCAMP's, as implemented by wcslib): intermediate world coordinates
``(x', y') = CD · (p − CRPIX)`` (degrees, ``p`` 1-based FITS pixels) are carried to the
gnomonic standard coordinates (ξ', η') (degrees) about ``CRVAL`` by

    ξ' = PV1_0 + PV1_1 x' + PV1_2 y' + PV1_3 r + PV1_4 x'² + PV1_5 x'y' + PV1_6 y'² + …
    η' = PV2_0 + PV2_1 y' + PV2_2 x' + PV2_3 r + PV2_4 y'² + PV2_5 y'x' + PV2_6 x'² + …

with the roles of x' and y' swapped in the ``PV2`` series (``r = √(x'² + y'²)``; the odd
radial terms PV?_3, PV?_11, PV?_23, PV?_39 are not used here). Within each degree the terms
run from the highest power of the first variable down: degree 3 is ``x'³, x'²y', x'y'², y'³``
(``PV1_7 … PV1_10``).

Pixel coordinates at the Python interface are 0-based (x = column); the headers follow
the FITS convention (``CRPIX`` 1-based).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from astropy.io import fits
from astropy.wcs import WCS

from zenith_astrometry import atomic
from zenith_astrometry._version import __version__
from zenith_astrometry.camera import CameraModel, FrameState, enu_matrix, unit_vector
from zenith_astrometry.exceptions import InputError

__all__ = [
    "TpvApproximation",
    "tpv_header",
    "tpv_powers",
    "write_anet_wcs",
    "write_scamp_head",
]



def tpv_powers(order: int) -> list[tuple[int, int, int]]:
    """TPV terms up to ``order``: ``(k, i, j)`` meaning ``PV1_k`` multiplies ``x'^i y'^j``.

    For ``PV2_k`` the same ``(i, j)`` multiply ``y'^i x'^j`` (the variables swap).
    Radial (odd-power-of-r) terms are skipped; their indices stay reserved.
    """
    if not 1 <= order <= 7:
        raise InputError(f"TPV order must be between 1 and 7, not {order}")
    out = []
    k = 0
    for degree in range(order + 1):
        for i in range(degree, -1, -1):
            out.append((k, i, degree - i))
            k += 1
        if degree % 2 == 1:  # an r^degree term follows every odd degree
            k += 1
    return out


def _tpv_eval(powers, coef, u, v):
    return sum(c * u**i * v**j for (_, i, j), c in zip(powers, coef))


@dataclass
class TpvApproximation:
    """A TPV approximation of the camera model of one frame and its measured error.

    Attributes
    ----------
    header : astropy.io.fits.Header
        ``CTYPE`` ``RA---TPV``/``DEC--TPV`` (ICRS) or ``TLON-TPV``/``TLAT-TPV`` (apparent
        Earth-fixed), ``CRPIX`` (1-based), ``CRVAL``, ``CD`` and ``PV1_k``/``PV2_k``.
    max_error_px : float
        Largest pixel → world error over the sensor in pixels (angle / plate scale),
        measured with astropy.wcs (wcslib) reading the header, against the model.
    rms_error_px : float
        RMS of that error over the evaluation grid (px).
    order : int
        Polynomial order.
    """

    header: fits.Header
    max_error_px: float
    rms_error_px: float
    order: int

    @property
    def wcs(self) -> WCS:
        return WCS(self.header)


def _standard(crval, a, b):
    """Gnomonic standard coordinates (deg) of world directions about ``crval``."""
    m = enu_matrix(crval[0], crval[1])
    c = np.einsum("ij,...j->...i", m, unit_vector(a, b))
    return np.degrees(c[..., 0] / c[..., 2]), np.degrees(c[..., 1] / c[..., 2])


def _angle_between(a1, b1, a2, b2):
    v1, v2 = unit_vector(a1, b1), unit_vector(a2, b2)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(v1, v2), axis=-1),
                                 np.sum(v1 * v2, axis=-1)))


def tpv_header(model: CameraModel, frame: FrameState | None = None, order: int = 3,
               site=None, time=None, grid: int = 33, refraction=None) -> TpvApproximation:
    """Fit a FITS TPV WCS (SCAMP's convention) to the camera model of one frame.

    The projection point is the model's tangent point in the world frame (as for
    :func:`zenith_astrometry.wcs.tan_sip_header`), ``CD`` the linear part of a fit over a
    ``grid`` × ``grid`` pixel grid, and the ``PV`` polynomials of ``order`` take up the rest
    (lens distortion and, in ICRS, the non-gnomonic part of the apparent-place chain).

    Parameters
    ----------
    model, frame : the camera model and the frame.
    order : polynomial order (1 to 7; SCAMP's default is 3).
    site, time : the station (``EarthLocation``) and mid-exposure ``Time``; with both the
        header is in ICRS, otherwise in the apparent Earth-fixed frame.
    grid : fitting grid points per axis (the error is measured on a finer, offset grid).
    refraction : the normal refraction the model's directions carry (as for
        :class:`~zenith_astrometry.wcs.CameraWCS`): undone in the ICRS header.

    Returns
    -------
    TpvApproximation
    """
    from zenith_astrometry.wcs import CameraWCS

    frame = frame or FrameState()
    cw = CameraWCS(model, frame, site=site, time=time, refraction=refraction)
    icrs = site is not None and time is not None
    w, h = model.width, model.height

    lon_t, lat_t = model.tangent_point(frame)
    x0, y0 = model.project(np.atleast_1d(lon_t), np.atleast_1d(lat_t), frame)
    x0, y0 = float(np.ravel(x0)[0]), float(np.ravel(y0)[0])
    a0, b0 = cw.pixel_to_world_values(np.array([x0]), np.array([y0]))
    crval = (float(np.ravel(a0)[0]), float(np.ravel(b0)[0]))

    gx, gy = np.meshgrid(np.linspace(-0.5, w - 0.5, grid), np.linspace(-0.5, h - 0.5, grid))
    gx, gy = gx.ravel(), gy.ravel()
    xi, eta = _standard(crval, *cw.pixel_to_world_values(gx, gy))
    dx, dy = gx - x0, gy - y0

    # Linear part: CD (deg/px) from a first-order fit through the tangent pixel.
    lin = np.column_stack([dx, dy])
    cd = np.vstack([np.linalg.lstsq(lin, xi, rcond=None)[0],
                    np.linalg.lstsq(lin, eta, rcond=None)[0]])
    u = cd[0, 0] * dx + cd[0, 1] * dy
    v = cd[1, 0] * dx + cd[1, 1] * dy
    powers = tpv_powers(order)
    s = max(np.abs(u).max(), np.abs(v).max())  # scale for conditioning
    d1 = np.column_stack([(u / s) ** i * (v / s) ** j for _, i, j in powers])
    d2 = np.column_stack([(v / s) ** i * (u / s) ** j for _, i, j in powers])
    c1 = np.linalg.lstsq(d1, xi, rcond=None)[0]
    c2 = np.linalg.lstsq(d2, eta, rcond=None)[0]
    c1 = [c / s ** (i + j) for c, (_, i, j) in zip(c1, powers)]
    c2 = [c / s ** (i + j) for c, (_, i, j) in zip(c2, powers)]

    hdr = fits.Header()
    hdr["WCSAXES"] = 2
    if icrs:
        hdr["CTYPE1"], hdr["CTYPE2"] = "RA---TPV", "DEC--TPV"
        hdr["RADESYS"] = "ICRS"
        hdr["EQUINOX"] = 2000.0
    else:
        hdr["CTYPE1"], hdr["CTYPE2"] = "TLON-TPV", "TLAT-TPV"
    hdr["CUNIT1"], hdr["CUNIT2"] = "deg", "deg"
    hdr["CRVAL1"], hdr["CRVAL2"] = crval
    hdr["CRPIX1"], hdr["CRPIX2"] = x0 + 1.0, y0 + 1.0
    hdr["CD1_1"], hdr["CD1_2"] = float(cd[0, 0]), float(cd[0, 1])
    hdr["CD2_1"], hdr["CD2_2"] = float(cd[1, 0]), float(cd[1, 1])
    for (k, _, _), c in zip(powers, c1):
        hdr[f"PV1_{k}"] = float(c)
    for (k, _, _), c in zip(powers, c2):
        hdr[f"PV2_{k}"] = float(c)

    # Measure with wcslib reading the header (independent of the evaluation above).
    fx, fy = np.meshgrid(np.linspace(-0.5, w - 0.5, 2 * grid + 1),
                         np.linspace(-0.5, h - 0.5, 2 * grid + 1))
    fx, fy = fx.ravel(), fy.ravel()
    a_true, b_true = cw.pixel_to_world_values(fx, fy)
    a_fit, b_fit = WCS(hdr).all_pix2world(fx, fy, 0)
    scale = np.sqrt(abs(np.linalg.det(cd)))
    err = _angle_between(a_true, b_true, a_fit, b_fit) / scale
    approx = TpvApproximation(hdr, float(err.max()), float(np.sqrt(np.mean(err**2))), order)
    hdr["ZA_TPVER"] = (approx.max_error_px, "[px] max TPV error vs the camera model")
    hdr["ZA_TPVRM"] = (approx.rms_error_px, "[px] rms TPV error vs the camera model")
    return approx


def _atomic_write_bytes(path: str, data: bytes) -> None:
    atomic.write_bytes(path, data)


def write_scamp_head(path: str, approx: TpvApproximation, *, image_shape=None) -> None:
    """Write a SCAMP-style ``.head`` file: ASCII FITS cards, one per line, ending in END.

    SWarp and SCAMP read it beside the image of the same stem (``image.head``).

    Parameters
    ----------
    path : output file (written atomically).
    approx : the TPV approximation (:func:`tpv_header`).
    image_shape : optional ``(height, width)``, recorded as ``IMAGEW``/``IMAGEH``.
    """
    hdr = approx.header.copy()
    hdr.add_comment(f"TPV approximation of the zenith_astrometry {__version__} camera model")
    hdr.add_comment(f"max approximation error {approx.max_error_px:.4g} px "
                    f"(rms {approx.rms_error_px:.4g} px) over the sensor")
    if image_shape is not None:
        hdr["IMAGEH"], hdr["IMAGEW"] = int(image_shape[0]), int(image_shape[1])
    lines = [str(card).ljust(80)[:80] for card in hdr.cards]
    lines.append("END".ljust(80))
    _atomic_write_bytes(path, ("\n".join(lines) + "\n").encode("ascii"))


def read_scamp_head(path: str) -> fits.Header:
    """Read a SCAMP-style ``.head`` file (ASCII cards, one per line) into a Header."""
    with open(path, encoding="ascii") as f:
        text = f.read()
    return fits.Header.fromstring(text, sep="\n")


def write_anet_wcs(path: str, header: fits.Header, max_error_px: float, *,
                   image_shape=None) -> None:
    """Write an astrometry.net-style ``.wcs`` file: a FITS primary HDU with no data.

    Parameters
    ----------
    path : output file (written atomically).
    header : a TAN-SIP WCS header (:func:`zenith_astrometry.wcs.tan_sip_header`).
    max_error_px : its largest approximation error (px), stored as ``ZA_SIPER``.
    image_shape : optional ``(height, width)``, recorded as ``IMAGEW``/``IMAGEH`` as
        astrometry.net does.
    """
    hdu = fits.PrimaryHDU()
    for card in header.cards:
        if card.keyword in ("SIMPLE", "BITPIX", "NAXIS", "EXTEND", "COMMENT", "HISTORY", ""):
            continue
        hdu.header[card.keyword] = (card.value, card.comment)
    if image_shape is not None:
        hdu.header["IMAGEH"], hdu.header["IMAGEW"] = int(image_shape[0]), int(image_shape[1])
    hdu.header["ZA_SIPER"] = (float(max_error_px), "[px] max TAN-SIP error vs the camera model")
    hdu.header.add_comment(f"TAN-SIP approximation of the zenith_astrometry {__version__} "
                           "camera model")
    hdu.header.add_comment(f"max approximation error {max_error_px:.4g} px over the sensor")
    import io

    buf = io.BytesIO()
    hdu.writeto(buf)
    _atomic_write_bytes(path, buf.getvalue())
