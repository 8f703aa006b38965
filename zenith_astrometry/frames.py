"""Reading camera frames (FITS, PNG, TIFF) and their metadata into :class:`FrameData`.

Conventions (full list in ``docs/frames.md``):

* Pixel arrays are ``float32`` where that holds the values exactly (8- and 16-bit integer
  images, their sum over colour channels, ``float32`` files: half the memory of a 4096²
  frame), else ``float64`` (:func:`pixel_dtype`); indexed ``data[y, x]``; pixel
  coordinates are 0-based with x the column and the centre of the first pixel at (0, 0).
* FITS: the first HDU holding an image (primary, image extension or tile-compressed), or
  the one named by ``hdu=``. BITPIX 8/16/32/64/−32/−64 with BZERO/BSCALE are applied by
  astropy (unsigned 16-bit images come out as their true values).
* Time: ``DATE-AVG`` (mid-exposure) if present, otherwise ``DATE-OBS`` (start) + ``EXPTIME``/2
  (``TIME-OBS`` is appended to a date-only ``DATE-OBS``; ``MJD-AVG``/``MJD-OBS`` are
  fall-backs). ``TIMESYS`` UTC (default), TAI, GPS (= TAI − 19 s) or TT; the result is
  always an astropy ``Time`` in the UTC scale. An instrument ``time_offset_s`` is added.
* Site: ``OBSGEO-B``/``OBSGEO-L``/``OBSGEO-H`` (geodetic deg, deg east, m above the
  ellipsoid), or ``OBSGEO-X/Y/Z`` (geocentric m), or ``SITELAT``/``SITELONG``/``SITEELEV``
  (degrees or sexagesimal strings; longitude east positive unless the instrument file says
  ``site_lon_sign = -1``).
* Optics: ``FOCALLEN`` (mm), ``XPIXSZ``/``YPIXSZ`` (µm, binning already included as the
  keywords are written by common capture software), ``ROTANGLE`` (nominal turntable angle,
  deg).
* Tiltmeter: ``TILTX``/``TILTY`` (arcsec, along the sensor's +x/+y, positive when the rotation
  axis leans toward +x/+y; design note section 4). The instrument file may flip each sign,
  scale each reading, give each tiltmeter's axis direction (:class:`Tiltmeter`) and remove
  zero offsets. Missing keywords
  mean *no tiltmeter*: ``tilt_x_arcsec``/``tilt_y_arcsec`` are ``None`` (use zero tilt and
  say so).
* Meteorology: ``PRESSURE`` (hPa; 0 switches refraction off), ``AMBTEMP`` (°C), ``RELHUM``
  (%, stored as a fraction 0–1 in ``humidity``).

An instrument file (TOML) has the tables ``[keywords]`` (our field name → the header keyword
that holds it), ``[defaults]`` (values used where the header lacks one), ``[tiltmeter]``
(``sign_x``, ``sign_y``, ``scale_x``, ``scale_y``, ``rotation_deg``, ``rotation_x_deg``,
``rotation_y_deg``, ``zero_x_arcsec``, ``zero_y_arcsec``; :class:`Tiltmeter`) and
``[image]`` (``hdu``, ``channel``, ``saturation``, ``gain``); see ``docs/frames.md``.
Keyword arguments of :func:`read_frame` override everything.
"""

from __future__ import annotations

import logging
import math
import os
import re
import tomllib
from dataclasses import dataclass, field

import numpy as np
from astropy import units as u
from astropy.coordinates import Angle, EarthLocation
from astropy.io import fits
from astropy.time import Time, TimeDelta

from zenith_astrometry.exceptions import InputError

log = logging.getLogger(__name__)

__all__ = ["FIELDS", "FrameData", "Tiltmeter", "frame_from_image", "inherit_primary",
           "load_instrument", "pixel_dtype", "read_frame"]

#: GPS time runs behind TAI by a constant 19 s.
GPS_MINUS_TAI_S = -19.0

#: our field name -> default FITS keyword(s), in order of preference
FIELDS: dict[str, tuple[str, ...]] = {
    "date_avg": ("DATE-AVG",),
    "date_obs": ("DATE-OBS",),
    "time_obs": ("TIME-OBS",),
    "mjd_avg": ("MJD-AVG",),
    "mjd_obs": ("MJD-OBS",),
    "exptime": ("EXPTIME", "EXPOSURE"),
    "timesys": ("TIMESYS",),
    "site_lat": ("OBSGEO-B", "SITELAT"),
    "site_lon": ("OBSGEO-L", "SITELONG"),
    "site_height": ("OBSGEO-H", "SITEELEV"),
    "site_x": ("OBSGEO-X",),
    "site_y": ("OBSGEO-Y",),
    "site_z": ("OBSGEO-Z",),
    "focal_mm": ("FOCALLEN",),
    "pixel_x_um": ("XPIXSZ",),
    "pixel_y_um": ("YPIXSZ",),
    "rotation_deg": ("ROTANGLE",),
    "tilt_x_arcsec": ("TILTX",),
    "tilt_y_arcsec": ("TILTY",),
    "pressure_hpa": ("PRESSURE",),
    "temperature_c": ("AMBTEMP",),
    "humidity_pct": ("RELHUM",),
    "saturation": ("SATURATE",),
    "gain": ("GAIN", "EGAIN"),
}

_TILT_KEYS = {"sign_x", "sign_y", "scale_x", "scale_y", "rotation_deg", "rotation_x_deg",
              "rotation_y_deg", "zero_x_arcsec", "zero_y_arcsec", "sigma_scale",
              "sigma_rotation_deg"}


@dataclass
class FrameData:
    """One camera frame and the metadata the reduction needs.

    Attributes
    ----------
    data : (H, W) float32 or float64 array (:func:`pixel_dtype`), ``data[y, x]``; 0-based
        pixels, x the column.
    header : the FITS header (a synthetic one for PNG/TIFF).
    path : the file read.
    time : mid-exposure instant, astropy ``Time`` in the UTC scale, or ``None``.
    exptime : exposure time (s) or ``None``.
    site : station ``EarthLocation`` or ``None``.
    focal_mm : nominal focal length (mm) or ``None``.
    pixel_um : (x, y) pixel size (µm) or ``None``.
    rotation_deg : nominal turntable angle β (deg), 0 when absent.
    tilt_x_arcsec, tilt_y_arcsec : tiltmeter readings along the sensor +x/+y (arcsec) after
        the instrument's sign/rotation/zero corrections; ``None`` when there is no tiltmeter.
    pressure_hpa, temperature_c : meteorology; ``pressure_hpa == 0`` switches refraction off,
        ``None`` means unknown.
    humidity : relative humidity as a fraction 0–1 (``None`` unknown).
    saturation : saturation level in data units, or ``None``; for colour channels summed,
        the channels' level × their number (the largest value of the sum), the mask
        ``saturated`` flagging every pixel with any channel at its level.
    saturated : boolean mask of saturated pixels (any channel at its limit), or ``None``.
    quantisation_var : variance (data units², per pixel) of the rounding of integer data:
        Δ²/12 for the storage step Δ (1, or BSCALE), × the channels summed (÷ those averaged);
        ``None`` for float data. Extraction takes it as the floor of a pixel's noise.
    gain : electrons per data unit, or ``None`` (unknown: noise from the background only).
    timesys : the time scale the header's times were written in.
    notes : human-readable remarks (e.g. "no tiltmeter keywords: zero tilt assumed").
    meteo_source : where ``pressure_hpa`` came from: ``"header"``, ``"instrument file"`` or
        ``None`` (unknown: the reduction then uses a standard atmosphere).
    """

    data: np.ndarray
    header: fits.Header
    path: str
    time: Time | None = None
    exptime: float | None = None
    site: EarthLocation | None = None
    focal_mm: float | None = None
    pixel_um: tuple[float, float] | None = None
    rotation_deg: float = 0.0
    tilt_x_arcsec: float | None = None
    tilt_y_arcsec: float | None = None
    pressure_hpa: float | None = None
    temperature_c: float | None = None
    humidity: float | None = None
    saturation: float | None = None
    saturated: np.ndarray | None = field(default=None, repr=False)
    gain: float | None = None
    quantisation_var: float | None = None
    timesys: str = "UTC"
    notes: list[str] = field(default_factory=list)
    meteo_source: str | None = None
    #: bad pixels of the instrument file's mask (already filled in ``data``), or None
    bad_pixels: np.ndarray | None = field(default=None, repr=False)

    #: (height, width) of pixels given up by :meth:`drop_pixels`
    dropped_shape: tuple | None = field(default=None, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) in pixels (also after :meth:`drop_pixels`)."""
        if self.dropped_shape is not None and self.data.size == 0:
            return self.dropped_shape
        return self.data.shape

    def drop_pixels(self) -> None:
        """Free the pixel array and the saturation mask (the metadata and ``shape`` stay):
        what the chain does after extraction for frames it can re-read."""
        if self.data.size:
            self.dropped_shape = tuple(int(v) for v in self.data.shape)
        self.data = np.empty((0, 0), dtype=np.float32)
        self.saturated = None

    @property
    def has_tiltmeter(self) -> bool:
        """True when the frame carries tiltmeter readings."""
        return self.tilt_x_arcsec is not None and self.tilt_y_arcsec is not None

    @property
    def refraction_on(self) -> bool:
        """False when ``PRESSURE`` = 0 switched refraction off."""
        return self.pressure_hpa is None or self.pressure_hpa > 0

    @property
    def scale_arcsec(self) -> float | None:
        """Nominal plate scale (arcsec/px, mean of x and y) from focal length and pixel size."""
        if self.focal_mm is None or self.pixel_um is None:
            return None
        pix = 0.5 * (self.pixel_um[0] + self.pixel_um[1])
        return float(np.degrees(pix * 1e-3 / self.focal_mm) * 3600.0)


@dataclass(frozen=True)
class Tiltmeter:
    """The instrument file's ``[tiltmeter]`` table: raw readings → tilt along sensor +x/+y.

    Two tiltmeters ride on the turntable. Tiltmeter X, after its zero offset, sign and scale
    factor, reads the component of the rotation-axis tilt along its sensitive axis
    ``a_x = (cos φ_x, sin φ_x)`` in sensor coordinates (+x, +y), tiltmeter Y along
    ``a_y = (−sin φ_y, cos φ_y)``, with ``φ_x = rotation_deg + rotation_x_deg`` and
    ``φ_y = rotation_deg + rotation_y_deg`` (degrees from +x toward +y; an angle of 0 puts
    the X tiltmeter along +x and the Y tiltmeter along +y). So

        m_i = sign_i · scale_i · (raw_i − zero_i) = a_i · t,     t = A⁻¹ m,

    A the matrix with rows a_x, a_y. With ``rotation_x_deg = rotation_y_deg`` the axes are
    orthogonal and this is ``t = R(rotation)·diag(sign·scale)·(raw − zero)``. The cross angle
    between the two sensitive axes is ``90° + rotation_y_deg − rotation_x_deg``.

    Units: readings, zero offsets and tilts in arcsec; angles in degrees; ``scale_*`` is
    dimensionless (arcsec of tilt per arcsec of reading; 1.01 means the tiltmeter reads
    1 % low). Defaults: sign +1, scale 1, every angle 0, zero 0 (the readings are taken as
    they are). A zero offset turns with the turntable and the cycle fit's pivot absorbs it;
    scale and orientation errors read as a station shift (design note, section 4): they come
    from a calibration run (``zenith-astrometry calibrate-tilt``, docs/tilt-calibration.md).
    """

    sign_x: int = 1
    sign_y: int = 1
    scale_x: float = 1.0
    scale_y: float = 1.0
    rotation_deg: float = 0.0
    rotation_x_deg: float = 0.0
    rotation_y_deg: float = 0.0
    zero_x_arcsec: float = 0.0
    zero_y_arcsec: float = 0.0
    sigma_scale: float | None = None
    sigma_rotation_deg: float | None = None

    def __post_init__(self):
        for name in ("sign_x", "sign_y"):
            if getattr(self, name) not in (1, -1):
                raise InputError(f"[tiltmeter] {name} must be +1 or -1, not "
                                 f"{getattr(self, name)!r}")
        for name in ("scale_x", "scale_y"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise InputError(f"[tiltmeter] {name} must be a positive number, not {v!r}")
        for name in ("rotation_deg", "rotation_x_deg", "rotation_y_deg", "zero_x_arcsec",
                     "zero_y_arcsec"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)):
                raise InputError(f"[tiltmeter] {name} must be a number, not {v!r}")
        for name in ("sigma_scale", "sigma_rotation_deg"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and np.isfinite(v) and v >= 0):
                raise InputError(f"[tiltmeter] {name} must be a non-negative number, not {v!r}")
        if abs(math.sin(math.radians(self.cross_angle_deg))) < math.sin(math.radians(10.0)):
            raise InputError(f"[tiltmeter] the two sensitive axes are {self.cross_angle_deg:g}° "
                             "apart: they must not be (nearly) parallel")

    @classmethod
    def from_instrument(cls, instrument) -> Tiltmeter:
        """From an instrument file (path, parsed dict or None: the defaults)."""
        return cls.from_table(load_instrument(instrument).get("tiltmeter", {}))

    @classmethod
    def from_table(cls, table) -> Tiltmeter:
        """From the ``[tiltmeter]`` table (a dict; None or empty: the defaults)."""
        table = table or {}
        bad = set(table) - _TILT_KEYS
        if bad:
            raise InputError(f"unknown key(s) {sorted(bad)} in [tiltmeter]")
        kw = {}
        for k, v in table.items():
            if k.startswith("sign_"):
                if not isinstance(v, int | float) or isinstance(v, bool) or v not in (1, -1):
                    raise InputError(f"[tiltmeter] {k} must be +1 or -1, not {v!r}")
                kw[k] = int(v)
            else:
                if not isinstance(v, int | float) or isinstance(v, bool):
                    raise InputError(f"[tiltmeter] {k} must be a number, not {v!r}")
                kw[k] = float(v)
        return cls(**kw)

    @property
    def axis_x_deg(self) -> float:
        """φ_x: direction of tiltmeter X's sensitive axis, deg from sensor +x toward +y."""
        return self.rotation_deg + self.rotation_x_deg

    @property
    def axis_y_deg(self) -> float:
        """φ_y: tiltmeter Y's sensitive axis is at 90° + φ_y from sensor +x toward +y."""
        return self.rotation_deg + self.rotation_y_deg

    @property
    def cross_angle_deg(self) -> float:
        """Angle between the two sensitive axes (90° for orthogonal tiltmeters)."""
        return 90.0 + self.rotation_y_deg - self.rotation_x_deg

    def axes(self) -> np.ndarray:
        """A: (2, 2), rows the unit sensitive axes a_x, a_y in sensor coordinates."""
        px, py = math.radians(self.axis_x_deg), math.radians(self.axis_y_deg)
        return np.array([[math.cos(px), math.sin(px)], [-math.sin(py), math.cos(py)]])

    def matrix(self) -> np.ndarray:
        """M = A⁻¹·diag(sign·scale): t = M·(raw − zero)."""
        gain = np.diag([self.sign_x * self.scale_x, self.sign_y * self.scale_y])
        return np.linalg.solve(self.axes(), gain)

    def correct(self, raw_x, raw_y):
        """Tilt (arcsec) along sensor +x, +y from raw readings (scalars or arrays)."""
        raw = np.stack([np.asarray(raw_x, dtype=float) - self.zero_x_arcsec,
                        np.asarray(raw_y, dtype=float) - self.zero_y_arcsec])
        t = np.einsum("ij,j...->i...", self.matrix(), raw)
        return t[0], t[1]

    def readings(self, tilt_x, tilt_y):
        """The inverse of :meth:`correct`: raw readings (arcsec) of a tilt along +x, +y."""
        t = np.stack([np.asarray(tilt_x, dtype=float), np.asarray(tilt_y, dtype=float)])
        m = np.einsum("ij,j...->i...", np.linalg.inv(self.matrix()), t)
        return m[0] + self.zero_x_arcsec, m[1] + self.zero_y_arcsec

    def station_sigma_arcsec(self, tilt_arcsec: float) -> tuple[float, float] | None:
        """1σ of the station shift (arcsec on the sky) that the calibration uncertainty of
        the scale and orientation gives with an axis tilt of ``tilt_arcsec``: (along the
        tilt, across it), i.e. ‖τ‖·σ_scale and ‖τ‖·σ_rotation (rad). None when the table
        states no calibration uncertainty (``sigma_scale``/``sigma_rotation_deg``).

        Over a symmetric cycle only the mean of the two tiltmeters' scale errors and the
        mean of their orientation errors move the station (the differences turn at twice
        the turntable angle and average out): these are what ``sigma_scale`` and
        ``sigma_rotation_deg`` state (docs/tilt-calibration.md).
        """
        if self.sigma_scale is None or self.sigma_rotation_deg is None:
            return None
        t = abs(float(tilt_arcsec))
        return t * float(self.sigma_scale), t * math.radians(float(self.sigma_rotation_deg))

    def to_table(self) -> dict:
        """The ``[tiltmeter]`` table (every key set, for an instrument-file fragment)."""
        keys = ("sign_x", "sign_y", "scale_x", "scale_y", "rotation_deg", "rotation_x_deg",
                "rotation_y_deg", "zero_x_arcsec", "zero_y_arcsec", "sigma_scale",
                "sigma_rotation_deg")
        return {k: getattr(self, k) for k in keys if getattr(self, k) is not None}


def load_instrument(path) -> dict:
    """Read and check an instrument TOML file (path or dict; see ``docs/frames.md`` and
    :mod:`zenith_astrometry.instrument`, the schema of every table and key)."""
    if path is None:
        return {}
    if isinstance(path, dict):
        cfg = path
    else:
        try:
            with open(path, "rb") as fh:
                cfg = tomllib.load(fh)
        except FileNotFoundError:
            raise InputError(f"instrument file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"instrument file {path} is not valid TOML: {exc}") from None
    # Every table and key of every command ([solver] and [reduce] included): the schema
    # of zenith_astrometry.instrument (docs/frames.md).
    from zenith_astrometry.instrument import validate

    validate(cfg, "instrument settings" if isinstance(path, dict) else f"instrument file {path}")
    try:
        Tiltmeter.from_table(cfg.get("tiltmeter", {}))
        if "budget" in cfg:
            from zenith_astrometry.budget import budget_config

            budget_config(cfg["budget"])
    except InputError as exc:
        raise InputError(f"instrument file {path}: {exc}") from None
    if not isinstance(path, dict):
        resolve_calibration_paths(cfg, path)
    return cfg


def resolve_calibration_paths(cfg, config_path):
    """The calibration files named in ``cfg``'s [image] table (``bad_pixel_mask``, ``dark``)
    made absolute: relative names are relative to the instrument file ``config_path``
    (whatever the working directory of the door that reads it). Modifies ``cfg``."""
    img = cfg.get("image", {})
    base = os.path.dirname(os.path.abspath(os.fspath(config_path)))
    for key in ("bad_pixel_mask", "dark"):
        if key in img and not os.path.isabs(str(img[key])):
            img[key] = os.path.join(base, str(img[key]))
    return cfg


def _calibration_image(path, shape, what):
    """A bad-pixel mask or dark frame (FITS, PNG or TIFF) of the frame's shape, and its
    EXPTIME (None if unknown)."""
    if not os.path.exists(path):
        raise InputError(f"{what} {path} (instrument file [image]) does not exist")
    low = path.lower()
    is_fits = low.endswith((".fits", ".fit", ".fts", ".fits.gz", ".fit.gz", ".fz"))
    if not is_fits:
        with open(path, "rb") as fh:
            is_fits = fh.read(9) == b"SIMPLE  ="
    if is_fits:
        data, hdr, _level, _sat, _q = _read_fits(path, None, "sum")
        exptime = hdr.get("EXPTIME", hdr.get("EXPOSURE"))
    else:
        data, _hdr, _level, _sat, _q = _read_raster(path, "sum")
        exptime = None
    if data.shape != tuple(shape):
        raise InputError(f"{what} {path} is {data.shape[1]}×{data.shape[0]} px, the frame "
                         f"{shape[1]}×{shape[0]}")
    return np.asarray(data, float), None if exptime is None else float(exptime)


def fill_bad_pixels(data, bad, half=2):
    """Bad pixels replaced by the median of the good ones in their (2·half + 1)² box (the
    frame median where a box has none), so no extraction sees them."""
    if not bad.any():
        return data
    pad = np.pad(np.where(bad, np.nan, data), half, constant_values=np.nan)
    yy, xx = np.nonzero(bad)
    off = np.arange(-half, half + 1)
    win = pad[(yy[:, None, None] + half + off[None, :, None]),
              (xx[:, None, None] + half + off[None, None, :])].reshape(len(yy), -1)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-bad box
        med = np.nanmedian(win, axis=1)
    fallback = float(np.median(data[~bad])) if (~bad).any() else 0.0
    out = np.array(data, dtype=float, copy=True)
    out[yy, xx] = np.where(np.isfinite(med), med, fallback)
    return out


def apply_calibration(data, img_cfg, exptime, notes):
    """The dark frame (scaled by the exposure times when both are known) subtracted and
    the bad pixels of the mask (non-zero = bad) filled (:func:`fill_bad_pixels`), as named
    in the instrument file's [image] table. Returns (data, bad-pixel mask or None)."""
    bad = None
    if img_cfg.get("dark"):
        dark, dexp = _calibration_image(str(img_cfg["dark"]), data.shape, "dark frame")
        k = 1.0
        if dexp and exptime:
            k = float(exptime) / dexp
            notes.append(f"dark frame subtracted (scaled by {k:.3g}: exposure times)")
        else:
            notes.append("dark frame subtracted (unscaled: an exposure time is unknown)")
        data = np.asarray(data, float) - k * dark
    if img_cfg.get("bad_pixel_mask"):
        m, _e = _calibration_image(str(img_cfg["bad_pixel_mask"]), data.shape,
                                   "bad-pixel mask")
        bad = m != 0
        data = fill_bad_pixels(data, bad)
        notes.append(f"{int(bad.sum())} bad pixel(s) of the mask filled")
    return data, bad


# --- pixel data ------------------------------------------------------------------------

def pixel_dtype(dtype, n_summed=1):
    """The float type a frame's pixels are held in: ``float32`` where it represents the
    values exactly — integers of at most 16 bits (also summed over up to 3 colour
    channels: < 2²⁴), floats of at most 32 bits — else ``float64``."""
    dtype = np.dtype(dtype)
    if dtype.kind in "uib" and dtype.itemsize <= 2 and n_summed <= 3:
        return np.float32
    if dtype.kind == "f" and dtype.itemsize <= 4 and n_summed == 1:
        return np.float32
    return np.float64


def _combine_channels(arr, channel, path):
    """(H, W, C) colour image → (H, W) float (:func:`pixel_dtype`); alpha dropped.
    channel: 'sum', 'mean' or int."""
    if arr.ndim == 2:   # no copy where the type is already the one (the reader's own array)
        return arr.astype(pixel_dtype(arr.dtype), copy=False)
    if arr.ndim != 3:
        raise InputError(f"{path}: image has {arr.ndim} dimensions, expected 2 or 3")
    nch = arr.shape[2]
    colour = {2: arr[..., :1], 4: arr[..., :3]}.get(nch, arr)  # drop an alpha channel
    if isinstance(channel, int) and not isinstance(channel, bool):
        if not 0 <= channel < colour.shape[2]:
            raise InputError(f"{path}: channel {channel} does not exist "
                             f"({colour.shape[2]} colour channels)")
        return colour[..., channel].astype(pixel_dtype(colour.dtype))
    if channel in (None, "sum"):
        dt = pixel_dtype(colour.dtype, colour.shape[2])
        return colour.astype(dt).sum(axis=2, dtype=dt)
    if channel == "mean":
        return colour.astype(np.float64).mean(axis=2)
    raise InputError(f"channel must be 'sum', 'mean' or a channel index, not {channel!r}")


def _n_combined(arr, channel):
    """How :func:`_combine_channels` combines ``arr``'s colour channels: (number of
    channels, 'sum' | 'mean' | 'one')."""
    if arr.ndim != 3:
        return 1, "one"
    nch = {2: 1, 4: 3}.get(arr.shape[2], arr.shape[2])
    if isinstance(channel, int) and not isinstance(channel, bool):
        return 1, "one"
    return nch, ("mean" if channel == "mean" else "sum")


def combined_level(level, arr, channel):
    """The saturation level of the combined image of a channel ``level``: × the number
    of channels summed (the largest value of the sum); the same for a mean or one channel."""
    if level is None:
        return None
    n, how = _n_combined(arr, channel)
    return float(level) * n if how == "sum" else float(level)


def combined_quantisation(step, arr, channel):
    """The rounding variance per pixel (data units²) of the combined image of integer data
    stored in steps of ``step``: step²/12 per channel, × the channels summed, ÷ those
    averaged (the channels' roundings are independent)."""
    if step is None:
        return None
    n, how = _n_combined(arr, channel)
    q = float(step) ** 2 / 12.0
    return q * n if how == "sum" else (q / n if how == "mean" else q)


def _saturated_mask(arr, level):
    """Pixels where any channel reaches ``level``."""
    if level is None:
        return None
    m = arr >= level
    return m.any(axis=2) if m.ndim == 3 else m


def _read_raster(path, channel):
    """PNG/TIFF/JPEG via Pillow (tifffile as a fall-back for what Pillow cannot decode)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            mode = im.mode
            if mode == "P":
                im = im.convert("RGBA" if "transparency" in im.info else "RGB")
            elif mode in ("1",):
                im = im.convert("L")
            arr = np.asarray(im)
    except FileNotFoundError:
        raise InputError(f"frame {path} does not exist") from None
    except Exception as exc:  # Pillow cannot decode e.g. some 16-bit colour TIFFs
        if str(path).lower().endswith((".tif", ".tiff")):
            try:
                import tifffile
            except ImportError:
                raise InputError(f"{path}: Pillow cannot read this TIFF ({exc}); install "
                                 "tifffile (pip install zenith-astrometry[tiff])") from None
            arr = np.asarray(tifffile.imread(path))
        else:
            raise InputError(f"{path}: not a readable image ({exc})") from None
    if arr.dtype.kind in "ui":
        level = float(np.iinfo(arr.dtype).max)
    else:
        level = None
    sat = _saturated_mask(arr if arr.ndim == 2 else arr[..., :3], level)
    data = _combine_channels(arr, channel, path)
    quant = combined_quantisation(1.0 if arr.dtype.kind in "uib" else None, arr, channel)
    hdr = fits.Header()
    hdr["NAXIS1"], hdr["NAXIS2"] = data.shape[1], data.shape[0]
    return data, hdr, combined_level(level, arr, channel), sat, quant


def _find_image_hdu(hdul, hdu, path, header_only=False):
    """The HDU ``hdu`` (index or EXTNAME) or the first image HDU. ``header_only``: judged
    by the header alone (``NAXIS`` ≥ 2), the data left unread (:func:`_open_fits` reads
    them only where it keeps the HDU)."""
    def has_image(h):
        if header_only:
            return h.header.get("NAXIS", 0) >= 2
        return h.data is not None and h.data.ndim >= 2

    if hdu is not None:
        try:
            h = hdul[hdu]
        except (KeyError, IndexError):
            raise InputError(f"{path}: no HDU {hdu!r}") from None
        if not getattr(h, "is_image", False) or not has_image(h):
            raise InputError(f"{path}: HDU {hdu!r} holds no image")
        return h
    for h in hdul:
        if getattr(h, "is_image", False) and h.header.get("NAXIS", 0) >= 2 and has_image(h):
            return h
    raise InputError(f"{path}: no image HDU found")


def _read_fits(path, hdu, channel):
    """(pixels, header, saturation level, saturated mask, quantisation variance) of a FITS
    frame. A plain 2-D integer image of at most 16 bits stored unscaled or by the unsigned
    16-bit convention (:func:`_integer_plane`) is converted to ``float32`` by this
    reader in one pass from the stored integers (the values, header and mask astropy's
    scaled read gives, without its intermediate integer copy); any other image is read
    through astropy's scaling."""
    return _read_fits_checked(path, hdu, channel)[:5]


def _read_fits_checked(path, hdu, channel):
    """:func:`_read_fits` and whether the pixels are integers converted by this reader
    (finite by construction: :func:`frame_from_image` ``integer_valued``)."""
    got = _open_fits(path, hdu, channel, unscaled=True)
    if got is not None:
        return (*got, True)
    return (*_open_fits(path, hdu, channel, unscaled=False), False)


#: BZERO of the integer conventions astropy's scaled read leaves the header of as it is:
#: none, and the unsigned 16-bit convention (32768); signed bytes (BZERO −128) are not
#: among them (astropy rewrites that header)
_PLAIN_BZERO = {8: (0,), 16: (0, 32768)}


def _integer_plane(h) -> bool:
    """Whether HDU ``h`` is a plain 2-D integer image of 8 or 16 bits, BSCALE 1, BZERO
    of :data:`_PLAIN_BZERO`, no ``BLANK`` (astropy would make those pixels NaN), not
    tile-compressed: its values are the stored integers plus BZERO, exact in float32."""
    hd = h.header
    if type(h) not in (fits.PrimaryHDU, fits.ImageHDU) or hd.get("NAXIS") != 2:
        return False
    bitpix = hd.get("BITPIX")
    if bitpix not in _PLAIN_BZERO or "BLANK" in hd:
        return False
    try:
        return float(hd.get("BSCALE", 1)) == 1.0 and \
            float(hd.get("BZERO", 0)) in _PLAIN_BZERO[bitpix]
    except (TypeError, ValueError):
        return False


def _plane_to_float32(h, hdr, raw):
    """:func:`_read_fits`'s result of an :func:`_integer_plane` HDU from its stored
    integers ``raw``: float32 pixels (stored value + BZERO, one conversion), the type's
    saturation level and mask, the quantisation variance 1/12."""
    bitpix = h.header["BITPIX"]
    bzero = float(h.header.get("BZERO", 0))
    data = np.empty(raw.shape, np.float32)
    # stored (big-endian) integers + BZERO → float32 in one pass; exact (|values| < 2²⁴)
    np.add(raw, np.float32(bzero), out=data, dtype=np.float32, casting="unsafe")
    level = (255.0 if bitpix == 8 else float(2 ** (bitpix - 1) - 1)) + bzero
    return data, hdr, level, data >= np.float32(level), 1.0 / 12.0


def _open_fits(path, hdu, channel, unscaled):
    """:func:`_read_fits` with astropy's scaling (``unscaled`` False) or from the stored
    integers of an :func:`_integer_plane` (True: None for any other image)."""
    import warnings

    from zenith_astrometry import validate

    fast = None
    with warnings.catch_warnings(record=True) as caught:
        # truncation is checked here (validate.fits_images; for gzip files astropy's
        # warning), one line instead of a warning and garbage pixels
        warnings.simplefilter("always")
        try:
            hdul = fits.open(path, memmap=False, do_not_scale_image_data=unscaled)
        except FileNotFoundError:
            raise InputError(f"frame {path} does not exist") from None
        except (OSError, ValueError, TypeError, IndexError, KeyError) as exc:
            raise InputError(f"{path}: not a readable FITS file "
                             f"({validate.first_line(exc)})") from None
        with hdul:
            try:
                validate.fits_images(hdul, path)
                if unscaled:
                    h = _find_image_hdu(hdul, hdu, path, header_only=True)
                    if not _integer_plane(h):
                        return None
                else:
                    h = _find_image_hdu(hdul, hdu, path)
                raw = h.data
            except (OSError, ValueError, TypeError, IndexError, KeyError, MemoryError) as exc:
                raise InputError(f"{path}: the image data cannot be read, the file is "
                                 f"truncated or corrupted ({validate.first_line(exc)})") from None
            if unscaled and (raw is None or raw.ndim != 2):
                return None
            hdr, arr, bitpix = _fits_parts(hdul, h, raw)
            if unscaled:
                fast = _plane_to_float32(h, hdr, arr)
    for w in caught:
        if "truncated" in str(w.message):
            raise InputError(f"{path}: truncated ({validate.first_line(w.message)})")
    for w in caught:  # anything else is passed on
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if fast is not None:
        return fast
    return _fits_image(path, channel, h, hdr, arr, bitpix)


def _fits_parts(hdul, h, raw):
    """The image HDU's header (primary keywords inherited), pixels and BITPIX."""
    hdr = h.header.copy()
    if h is not hdul[0]:
        inherit_primary(hdr, hdul[0].header)
    arr = np.asarray(raw)
    while arr.ndim > 2 and arr.shape[0] == 1:  # a one-plane cube is its plane
        arr = arr[0]
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    bitpix = h.header.get("BITPIX", hdr.get("ZBITPIX"))
    return hdr, arr, bitpix


def _fits_image(path, channel, h, hdr, arr, bitpix):
    if arr.ndim == 3:
        if channel in (None, "sum") and arr.shape[0] not in (3, 4):
            raise InputError(f"{path}: image cube with {arr.shape[0]} planes; choose one with "
                             "the instrument file's [image] channel")
        arr = np.moveaxis(arr, 0, -1)
    # Saturation of integer data: the largest value the stored type can hold (after BZERO).
    level = None
    step = None
    if bitpix in (8, 16, 32, 64):
        bzero = h.header.get("BZERO", 0)
        bscale = h.header.get("BSCALE", 1)
        step = abs(float(bscale))
        if bitpix == 8:
            level = 255.0 * bscale + bzero
        else:
            level = float(2 ** (bitpix - 1) - 1) * bscale + bzero
    data = _combine_channels(arr, channel, path)
    sat = _saturated_mask(arr, level) if level is not None else None
    return (data, hdr, combined_level(level, arr, channel), sat,
            combined_quantisation(step, arr, channel))


# --- header conventions ----------------------------------------------------------------

#: structural keywords never inherited from a primary header
_STRUCTURAL = {"SIMPLE", "XTENSION", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "NAXIS3", "EXTEND",
               "PCOUNT", "GCOUNT", "BZERO", "BSCALE", "COMMENT", "HISTORY", ""}


def inherit_primary(header, primary) -> fits.Header:
    """Copy into an extension's ``header`` (in place) the primary-header keywords it lacks
    (the FITS ``INHERIT`` convention), structural keywords excepted; returns ``header``."""
    for card in primary.cards:
        if card.keyword and card.keyword not in header and card.keyword not in _STRUCTURAL:
            header[card.keyword] = (card.value, card.comment)
    return header


def _lookup(hdr, cfg, name):
    """Value of our field ``name``: mapped keyword, default keywords, instrument default."""
    keys = []
    mapped = cfg.get("keywords", {}).get(name)
    if mapped:
        keys.append(mapped)
    keys.extend(FIELDS.get(name, ()))
    for k in keys:
        if k in hdr and hdr[k] is not None and not (isinstance(hdr[k], str) and
                                                    not hdr[k].strip()):
            return hdr[k], k
    if name in cfg.get("defaults", {}):
        return cfg["defaults"][name], f"the instrument file's [defaults] {name}"
    return None, None


def _float(value, key, path, field=None):
    """A header number: finite, not a boolean, inside ``field``'s physical range
    (:func:`zenith_astrometry.validate.check_number`; a warning where unusual)."""
    from zenith_astrometry import validate

    return validate.check_number(value, key, path, field)


def _angle_deg(value, key, path):
    if value is None:
        return None
    if isinstance(value, bool | np.bool_):
        raise InputError(f"{path}: {key} = {value!r} is a boolean, not an angle")
    if isinstance(value, int | float):
        return _float(value, key, path)
    if not isinstance(value, str):  # a complex or other non-angle header value
        raise InputError(f"{path}: {key} = {value!r} is not an angle")
    try:
        return float(value)
    except ValueError:
        pass
    try:
        return float(Angle(str(value).strip(), unit=u.deg).deg)
    except Exception:
        raise InputError(f"{path}: {key} = {value!r} is not an angle") from None


def _time_from_header(hdr, cfg, path, exptime, notes):
    timesys_v, _ = _lookup(hdr, cfg, "timesys")
    timesys = str(timesys_v or "UTC").strip().upper()
    if timesys not in ("UTC", "TAI", "GPS", "TT"):
        raise InputError(f"{path}: TIMESYS = {timesys!r} is not supported "
                         "(UTC, TAI, GPS or TT)")
    scale = {"UTC": "utc", "TAI": "tai", "GPS": "tai", "TT": "tt"}[timesys]

    def parse(value, key, fmt=None):
        import warnings

        try:
            with warnings.catch_warnings():
                # "dubious year": the instant is range-checked (validate.check_time)
                warnings.filterwarnings("ignore", message=".*dubious year")
                if fmt == "mjd":
                    return Time(float(value), format="mjd", scale=scale)
                return Time(str(value).strip(), format="isot" if "T" in str(value) else None,
                            scale=scale)
        except Exception:
            raise InputError(f"{path}: {key} = {value!r} is not a valid time") from None

    t = None
    avg, k_avg = _lookup(hdr, cfg, "date_avg")
    if avg is not None:
        t = parse(avg, k_avg)
    else:
        mavg, k = _lookup(hdr, cfg, "mjd_avg")
        if mavg is not None:
            t = parse(mavg, k, "mjd")
    if t is None:
        start, k_start = _lookup(hdr, cfg, "date_obs")
        if start is not None:
            s = str(start).strip()
            if "T" not in s:
                tobs, _ = _lookup(hdr, cfg, "time_obs")
                if tobs is not None:
                    s = f"{s}T{str(tobs).strip()}"
                elif re.fullmatch(r"\d{4}-\d{2}-\d{2}", s):
                    # a date alone would be read as midnight: a wrong time, silently
                    raise InputError(f"{path}: {k_start} = {start!r} has no time of day and "
                                     "there is no TIME-OBS")
            t = parse(s, k_start)
        else:
            mobs, k_start = _lookup(hdr, cfg, "mjd_obs")
            if mobs is not None:
                t = parse(mobs, k_start, "mjd")
        if t is not None:
            if exptime is None:
                notes.append(f"{k_start} is the exposure start but EXPTIME is missing: "
                             "the start is used as the epoch")
            else:
                t = t + TimeDelta(exptime / 2.0, format="sec")
    if t is None:
        return None, timesys
    if timesys == "GPS":
        t = Time(t.tai + TimeDelta(-GPS_MINUS_TAI_S, format="sec"), scale="tai")
        # the value written was GPS time: TAI = GPS + 19 s
    off = cfg.get("defaults", {}).get("time_offset_s", 0.0)
    if off:
        t = t + TimeDelta(float(off), format="sec")
    return t.utc, timesys


def _site_from_header(hdr, cfg, path):
    """The station: ``OBSGEO-X/Y/Z`` (geocentric, exact) when the header has all three, else
    the geodetic ``OBSGEO-B/L/H`` / ``SITELAT``/``SITELONG`` (WGS84), else None. (wcslib,
    and so the annotated headers, state OBSGEO-B/L/H on the IAU 1976 ellipsoid, ≈ 3 m from
    WGS84 in height: the geocentric triple is the unambiguous one.)"""
    xyz = [_lookup(hdr, cfg, n) for n in ("site_x", "site_y", "site_z")]
    if all(v is not None and not str(k).startswith("the instrument file")
           and k != "instrument file" for v, k in xyz):
        return _site_geocentric(xyz, path)
    lat, k_lat = _lookup(hdr, cfg, "site_lat")
    lon, k_lon = _lookup(hdr, cfg, "site_lon")
    if lat is not None and lon is not None:
        h, k_h = _lookup(hdr, cfg, "site_height")
        lat_d = _angle_deg(lat, k_lat, path)
        lon_d = _angle_deg(lon, k_lon, path)
        if k_lon == "SITELONG" or k_lon.startswith("the instrument file"):
            lon_d *= float(cfg.get("defaults", {}).get("site_lon_sign", 1))
        lat_d = _float(lat_d, k_lat, path, "site_lat")
        lon_d = _float(lon_d, k_lon, path, "site_lon")
        return EarthLocation.from_geodetic(lon_d * u.deg, lat_d * u.deg,
                                           (_float(h, k_h, path, "site_height") or 0.0) * u.m)
    if all(v is not None for v, _ in xyz):
        return _site_geocentric(xyz, path)
    return None


def _site_geocentric(xyz, path):
    from zenith_astrometry import validate

    x, y, z = (_float(v, k, path, n) for (v, k), n in
               zip(xyz, ("site_x", "site_y", "site_z"), strict=True))
    validate.check_geocentric(x, y, z, path)
    return EarthLocation.from_geocentric(x, y, z, unit=u.m)


def read_frame(path, instrument=None, *, hdu=None, channel=None, **overrides) -> FrameData:
    """Read a frame and its metadata.

    Parameters
    ----------
    path : str or path-like
        FITS (``.fits``, ``.fit``, ``.fts``, optionally ``.gz``/``.fz``), PNG or TIFF file.
    instrument : str, path-like or dict, optional
        Instrument TOML file (or its parsed content) mapping keywords and supplying
        constants.
    hdu : int or str, optional
        FITS HDU index or EXTNAME (default: the first HDU with an image).
    channel : 'sum', 'mean' or int, optional
        How colour images are reduced to one plane (default 'sum' of R, G, B; alpha
        dropped).
    **overrides
        FrameData fields given directly (e.g. ``time=``, ``site=``, ``focal_mm=``,
        ``pixel_um=``, ``rotation_deg=``); they win over header and instrument file.

    Returns
    -------
    FrameData
    """
    path = os.fspath(path)
    cfg = load_instrument(instrument)
    img_cfg = cfg.get("image", {})
    hdu = hdu if hdu is not None else img_cfg.get("hdu")
    channel = channel if channel is not None else img_cfg.get("channel")
    if not os.path.exists(path):
        raise InputError(f"frame {path} does not exist")
    if os.path.isdir(path):
        raise InputError(f"{path} is a folder, not a frame")
    if os.path.getsize(path) == 0:
        raise InputError(f"frame {path} is an empty file")
    low = path.lower()
    is_fits = low.endswith((".fits", ".fit", ".fts", ".fits.gz", ".fit.gz", ".fits.fz",
                            ".fz", ".new"))
    if not is_fits:
        with open(path, "rb") as fh:
            is_fits = fh.read(9) == b"SIMPLE  ="
    if is_fits:
        data, hdr, level, sat, quant, ints = _read_fits_checked(path, hdu, channel)
    else:
        data, hdr, level, sat, quant = _read_raster(path, channel)
        ints = False
    return frame_from_image(data, hdr, cfg, path=path, saturation_level=level, saturated=sat,
                            quantisation_var=quant, integer_valued=ints, **overrides)


def frame_from_image(data, header=None, instrument=None, *, path="frame",
                     saturation_level=None, saturated=None, quantisation_var=None,
                     integer_valued=False, **overrides) -> FrameData:
    """A 2-D image and its header → :class:`FrameData`, by the header conventions above.

    The one header reader: :func:`read_frame` calls it after reading the pixels, and
    in-memory frames (arrays, HDUs, ``CCDData``: :func:`zenith_astrometry.chain.load_frame`)
    come here directly, without a temporary file.

    Parameters
    ----------
    data : (H, W) array, ``data[y, x]`` (0-based pixels, x the column).
    header : ``fits.Header`` (or None: an empty one).
    instrument : instrument TOML file, dict or None (see :func:`load_instrument`).
    path : the name of the frame in messages and reports.
    saturation_level, saturated : the storage type's saturation level and mask, when known.
    quantisation_var : the rounding variance of integer pixels (data units² per pixel);
        None: 1/12 for an integer array, none for floats.
    integer_valued : the pixels are integers already converted to float (the FITS
        reader's own conversion): finite by construction, not checked again.
    **overrides : FrameData fields that win over header and instrument file.
    """
    cfg = load_instrument(instrument)
    img_cfg = cfg.get("image", {})
    hdr = header if header is not None else fits.Header()
    level, sat = saturation_level, saturated
    data = np.asarray(data)
    if quantisation_var is None and data.dtype.kind in "uib":
        quantisation_var = 1.0 / 12.0
    if data.ndim != 2:
        raise InputError(f"{path}: a frame must be a 2-D image, not {data.ndim}-D")
    if data.dtype.kind not in "fiub":
        raise InputError(f"{path}: the image has a non-numeric type {data.dtype}")
    integer_valued = integer_valued or data.dtype.kind in "uib"
    if data.dtype.kind != "f" or data.dtype.itemsize < 4:
        data = data.astype(pixel_dtype(data.dtype))
    if data.size == 0 or min(data.shape) < 2:
        raise InputError(f"{path}: the image is {' × '.join(map(str, data.shape[::-1]))} "
                         "pixels, too small to be a frame")
    if not integer_valued and not np.all(np.isfinite(data)):
        nbad = int((~np.isfinite(data)).sum())
        if nbad == data.size:
            raise InputError(f"{path}: no pixel has a finite value")
        log.warning("%s: %d non-finite pixels set to the median", path, nbad)
        data = np.where(np.isfinite(data), data, np.nanmedian(data))
    notes: list[str] = []
    import warnings

    from zenith_astrometry import validate

    # a keyword we read given twice with different values: refused, not the first taken
    validate.duplicate_keywords(
        hdr, [*(k for ks in FIELDS.values() for k in ks),
              *(v for v in cfg.get("keywords", {}).values() if isinstance(v, str))], path)
    exptime = _float(*_lookup(hdr, cfg, "exptime"), path, "exptime")

    with warnings.catch_warnings():
        # ERFA's "dubious year" for an instant outside its tables: the instant is
        # range-checked here instead (validate.check_time)
        warnings.filterwarnings("ignore", message=".*dubious year")
        time, timesys = _time_from_header(hdr, cfg, path, exptime, notes)
        if time is not None:
            validate.check_time(time, path)
    site = _site_from_header(hdr, cfg, path)
    focal = _float(*_lookup(hdr, cfg, "focal_mm"), path, "focal_mm")
    px = _float(*_lookup(hdr, cfg, "pixel_x_um"), path, "pixel_x_um")
    py = _float(*_lookup(hdr, cfg, "pixel_y_um"), path, "pixel_y_um")
    if px is not None and py is None:
        py = px
    if py is not None and px is None:
        px = py
    pixel = (px, py) if px is not None else None
    rot = _float(*_lookup(hdr, cfg, "rotation_deg"), path, "rotation_deg")
    tx = _float(*_lookup(hdr, cfg, "tilt_x_arcsec"), path, "tilt_x_arcsec")
    ty = _float(*_lookup(hdr, cfg, "tilt_y_arcsec"), path, "tilt_y_arcsec")
    if tx is not None and ty is not None:
        tx, ty = Tiltmeter.from_table(cfg.get("tiltmeter", {})).correct(tx, ty)
        tx, ty = float(tx), float(ty)
    else:
        if (tx is None) != (ty is None):
            notes.append("only one tiltmeter keyword present: tiltmeter ignored")
        tx = ty = None
        notes.append("no tiltmeter keywords (TILTX/TILTY): zero tilt assumed")
    pres_v, pres_k = _lookup(hdr, cfg, "pressure_hpa")
    pres = _float(pres_v, pres_k, path, "pressure_hpa")
    temp = _float(*_lookup(hdr, cfg, "temperature_c"), path, "temperature_c")
    hum = _float(*_lookup(hdr, cfg, "humidity_pct"), path, "humidity_pct")
    if pres == 0:
        notes.append("PRESSURE = 0: refraction switched off")
    sat_kw = _float(*_lookup(hdr, cfg, "saturation"), path, "saturation")
    if img_cfg.get("saturation") is not None:
        sat_kw = float(img_cfg["saturation"])
    if sat_kw is not None and sat_kw != level:
        level = sat_kw
        sat = data >= level
    gain = _float(*_lookup(hdr, cfg, "gain"), path, "gain")
    if img_cfg.get("gain") is not None:
        gain = float(img_cfg["gain"])
    if gain is not None and gain <= 0:
        gain = None

    # the instrument file's dark frame and bad-pixel mask, before any extraction
    data, bad = apply_calibration(data, img_cfg, exptime, notes)
    if bad is not None and sat is not None:
        sat = sat & ~bad
    frame = FrameData(
        data=np.ascontiguousarray(data, dtype=pixel_dtype(data.dtype)), header=hdr,
        path=path, time=time,
        exptime=exptime, site=site, focal_mm=focal, pixel_um=pixel,
        rotation_deg=rot if rot is not None else 0.0, tilt_x_arcsec=tx, tilt_y_arcsec=ty,
        pressure_hpa=pres, temperature_c=temp,
        humidity=None if hum is None else hum / 100.0, saturation=level, saturated=sat,
        gain=gain, quantisation_var=quantisation_var, timesys=timesys, notes=notes,
        bad_pixels=bad,
        meteo_source=None if pres_k is None else (
            "instrument file" if pres_k == "instrument file" else "header"),
    )
    for key, value in overrides.items():
        if not hasattr(frame, key):
            raise InputError(f"read_frame: unknown field {key!r}")
        if value is not None:
            if key == "time" and not isinstance(value, Time):
                value = Time(value, scale="utc")
            setattr(frame, key, value)
    return frame
