"""The instrument file: one TOML file per camera that every command and the stage read.

This module is the schema: every table, every key, its type, unit, default and meaning
(:func:`schema`), and :func:`validate`, which :func:`zenith_astrometry.frames.load_instrument`
calls, so ``identify``, ``annotate``, ``reduce``, ``campaign`` and the stage accept the same
file. A bad file is one :class:`~zenith_astrometry.exceptions.InputError` line naming the
table and key (with a suggestion for a near-miss), never a traceback.

Tables (docs/frames.md lists every key):

* ``[keywords]`` — our field name → the header keyword that holds it;
* ``[defaults]`` — values used where the header lacks one;
* ``[tiltmeter]`` — the tiltmeter's signs, rotation and zero offsets;
* ``[image]`` — which HDU / colour channel, saturation level, gain, bad-pixel mask, dark;
* ``[camera]`` — the nominal camera model's constants (``CameraModel`` fields);
* ``[extraction]``, ``[identify]`` — options of ``extraction.extract`` and
  ``identify.identify_frame``;
* ``[budget]`` — the systematic error budget's σ (``zenith_astrometry.budget``);
* ``[solver]``, ``[reduce]`` — options of the compensator and of the reduction chain.

``python -m zenith_astrometry.instrument`` prints the schema as the Markdown table of
docs/frames.md; ``python -m zenith_astrometry.instrument FILE`` checks a file.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass

from zenith_astrometry.exceptions import InputError

__all__ = ["KINDS", "Key", "markdown_table", "schema", "validate"]


@dataclass(frozen=True)
class Key:
    """One key of the instrument file: its kind (see :data:`KINDS`), unit, default and
    meaning (``default`` is a sentence where there is no single value)."""

    kind: str
    unit: str
    default: object
    meaning: str
    choices: tuple = ()


def _is_num(v):
    return isinstance(v, int | float) and not isinstance(v, bool)


def _is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


#: kind -> (test, wording of the expected value)
KINDS = {
    "number": (_is_num, "a number"),
    "integer": (_is_int, "an integer"),
    "string": (lambda v: isinstance(v, str), "a string"),
    "boolean": (lambda v: isinstance(v, bool), "true or false"),
    "sign": (lambda v: _is_int(v) and v in (-1, 1), "+1 or -1"),
    "angle": (lambda v: _is_num(v) or isinstance(v, str),
              "a number (deg) or a sexagesimal string"),
    "hdu": (lambda v: _is_int(v) or isinstance(v, str), "an HDU index or EXTNAME"),
    "channel": (lambda v: _is_int(v) or v in ("sum", "mean"), '"sum", "mean" or an index'),
    "floor": (lambda v: _is_num(v) or v == "estimate", 'a number (px) or "estimate"'),
    "refraction": (lambda v: v in ("auto", "header", "off", False) or isinstance(v, dict),
                   '"auto", "header", "off", false or a table of pressure/temperature/'
                   "humidity/wavelength"),
    "strings": (lambda v: isinstance(v, list) and all(isinstance(s, str) for s in v),
                "a list of strings"),
    "choice": (None, "one of"),
}

# --- the header fields ([keywords] and [defaults]) ------------------------------------

#: our field name -> (unit, kind of its [defaults] value, meaning)
_FIELD_DOC = {
    "date_avg": ("ISO 8601", "string", "mid-exposure instant"),
    "date_obs": ("ISO 8601", "string", "start of the exposure (date, or date and time)"),
    "time_obs": ("hh:mm:ss", "string", "start time, for a date-only date_obs"),
    "mjd_avg": ("d", "number", "mid-exposure MJD"),
    "mjd_obs": ("d", "number", "start MJD"),
    "exptime": ("s", "number", "exposure time"),
    "timesys": ("", "choice", "time scale of the time tags: UTC, TAI, GPS or TT"),
    "site_lat": ("deg", "angle", "geodetic latitude (north positive)"),
    "site_lon": ("deg", "angle", "geodetic longitude (east positive)"),
    "site_height": ("m", "number", "height above the WGS84 ellipsoid"),
    "site_x": ("m", "number", "geocentric X (ITRS)"),
    "site_y": ("m", "number", "geocentric Y (ITRS)"),
    "site_z": ("m", "number", "geocentric Z (ITRS)"),
    "focal_mm": ("mm", "number", "nominal focal length"),
    "pixel_x_um": ("µm", "number", "pixel size along x (binning included)"),
    "pixel_y_um": ("µm", "number", "pixel size along y (binning included)"),
    "rotation_deg": ("deg", "number", "nominal turntable angle β"),
    "tilt_x_arcsec": ("arcsec", "number", "tiltmeter reading along the sensor's +x"),
    "tilt_y_arcsec": ("arcsec", "number", "tiltmeter reading along the sensor's +y"),
    "pressure_hpa": ("hPa", "number", "air pressure (0 switches refraction off)"),
    "temperature_c": ("°C", "number", "air temperature"),
    "humidity_pct": ("%", "number", "relative humidity"),
    "saturation": ("data units", "number", "saturation level"),
    "gain": ("e⁻/data unit", "number", "detector gain"),
}


def _fields():
    from zenith_astrometry.frames import FIELDS

    missing = set(FIELDS) ^ set(_FIELD_DOC)
    if missing:  # pragma: no cover - a developer adding a field without its documentation
        raise RuntimeError(f"instrument schema out of date with frames.FIELDS: {missing}")
    return FIELDS


def _budget_keys() -> dict[str, Key]:
    from zenith_astrometry.budget import BUDGET_DEFAULTS

    return {k: Key("number", unit, "from the IERS table's age" if default is None else default,
                   "a term of the systematic budget, ≥ 0 (the [budget] table above)")
            for k, (default, unit, _source) in BUDGET_DEFAULTS.items()}


def _build_schema() -> dict[str, dict[str, Key]]:
    fields = _fields()
    keywords = {name: Key("string", "", " / ".join(fields[name]),
                          f"header keyword of: {_FIELD_DOC[name][2]}")
                for name in fields}
    defaults = {name: Key(kind, unit, "none (from the header)", meaning,
                          ("UTC", "TAI", "GPS", "TT") if kind == "choice" else ())
                for name, (unit, kind, meaning) in _FIELD_DOC.items()}
    defaults["time_offset_s"] = Key("number", "s", 0.0,
                                    "added to every time tag (e.g. shutter latency)")
    defaults["site_lon_sign"] = Key("sign", "", 1,
                                    "-1 where the header's SITELONG counts west-positive")
    return {
        "": {"name": Key("string", "", "none", "the instrument's name (informative)")},
        "keywords": keywords,
        "defaults": defaults,
        "tiltmeter": {  # frames.Tiltmeter (docs/frames.md) checks the geometry further
            "sign_x": Key("sign", "", 1, "sign of tiltmeter X's reading"),
            "sign_y": Key("sign", "", 1, "sign of tiltmeter Y's reading"),
            "scale_x": Key("number", "arcsec/arcsec", 1.0,
                           "scale factor of tiltmeter X (1.01: reads 1 % low)"),
            "scale_y": Key("number", "arcsec/arcsec", 1.0, "scale factor of tiltmeter Y"),
            "rotation_deg": Key("number", "deg", 0.0,
                                "rotation of both sensitive axes from the sensor axes"),
            "rotation_x_deg": Key("number", "deg", 0.0, "further rotation of X's axis"),
            "rotation_y_deg": Key("number", "deg", 0.0, "further rotation of Y's axis"),
            "zero_x_arcsec": Key("number", "arcsec", 0.0, "zero offset of X's reading"),
            "zero_y_arcsec": Key("number", "arcsec", 0.0, "zero offset of Y's reading"),
            "sigma_scale": Key("number", "1", "none (not calibrated)",
                               "1σ of the calibrated scale factors, relative"),
            "sigma_rotation_deg": Key("number", "deg", "none (not calibrated)",
                                      "1σ of the calibrated axis orientations"),
        },
        "image": {
            "hdu": Key("hdu", "", "the first image HDU", "FITS HDU (index or EXTNAME)"),
            "channel": Key("channel", "", "sum", "how a colour image becomes one plane"),
            "saturation": Key("number", "data units", "SATURATE, else the type's largest",
                              "saturation level (over the header)"),
            "gain": Key("number", "e⁻/data unit", "GAIN / EGAIN, else unknown",
                        "detector gain (over the header)"),
            "bad_pixel_mask": Key("string", "", "none",
                                  "bad-pixel mask file (non-zero = bad; relative to the "
                                  "instrument file): filled before extraction"),
            "dark": Key("string", "", "none",
                        "dark frame file (relative to the instrument file): subtracted, "
                        "× EXPTIME ratio when both are known"),
        },
        "camera": {
            "theta0_deg": Key("number", "deg", 0.0, "image rotation θ₀ at turntable angle 0"),
            "sense": Key("sign", "", 1, "rotation sense s (θ = θ₀ + s·β + Δβ)"),
            "parity": Key("sign", "", 1, "image parity p"),
            "xc": Key("number", "px", "(W − 1)/2", "pivot x (0-based)"),
            "yc": Key("number", "px", "(H − 1)/2", "pivot y (0-based)"),
            "axis_x_arcsec": Key("number", "arcsec", 0.0,
                                 "optical-axis offset from the rotation axis along x"),
            "axis_y_arcsec": Key("number", "arcsec", 0.0,
                                 "optical-axis offset from the rotation axis along y"),
            "k1": Key("number", "", 0.0, "radial distortion coefficient of ρ³ (ρ = r/F)"),
            "k2": Key("number", "", 0.0, "radial distortion coefficient of ρ⁵"),
            "ppx": Key("number", "px", "(W − 1)/2", "principal point x (distortion centre)"),
            "ppy": Key("number", "px", "(H − 1)/2", "principal point y"),
        },
        "extraction": {
            "threshold": Key("number", "σ", 5.0,
                             "detection threshold in σ of the filtered frame's noise"),
            "fwhm": Key("number", "px", "estimated", "PSF FWHM of the matched filter"),
            "minarea": Key("integer", "px", 3, "fewest connected pixels of a detection"),
            "background_box": Key("integer", "px", 64, "background mesh size"),
            "deblend": Key("boolean", "", True, "deblend touching stars"),
            "max_sources": Key("integer", "", "all", "keep the brightest N detections"),
            "detection": Key("choice", "", "auto", "sep engine's detection (docs/frames.md)",
                             ("auto", "sep", "sampled", "measured")),
        },
        "identify": {
            "mag_limit": Key("number", "mag", "the store's", "faintest catalogue magnitude"),
            "store": Key("string", "", "the default store", "catalogue store folder"),
            "epoch": Key("number", "Julian year", "the frame's time",
                         "epoch the catalogue is propagated to"),
            "sip_order": Key("integer", "", "1, 2 or 3 by the number of matches",
                             "order of the identification's TAN-SIP fit"),
            "scale_tolerance": Key("number", "", 0.03,
                                   "relative tolerance of the plate scale"),
            "n_det": Key("integer", "", 30, "brightest detections used for the triangles"),
            "predict": Key("boolean", "", True,
                           "identify by prediction first (site, time and nominal optics)"),
        },
        # the systematic budget's σ (zenith_astrometry.budget checks them further)
        "budget": _budget_keys(),
        "solver": {
            "mode": Key("choice", "", "lm", "lm (Levenberg–Marquardt) or paper",
                        ("lm", "paper")),
            "clip": Key("number", "σ", 4.0, "σ-clipping threshold"),
            "robust": Key("boolean", "", True, "outlier rejection"),
            "frame_sigma_arcsec": Key("number", "arcsec", "estimated in ≥ 4 frames",
                                      "hold the per-frame common error"),
            "fit_distortion": Key("boolean", "", False, "also fit k1, k2"),
            "fit_axis": Key("boolean", "", False, "also fit the optical-axis offset"),
            "dbeta_constraint": Key("choice", "", "sum", "sum or first", ("sum", "first")),
            "parity": Key("sign", "", "from the data", "impose the parity"),
            "sense": Key("sign", "", "from the data", "impose the rotation sense"),
            "fix_pivot": Key("boolean", "", False, "hold the pivot (only when degenerate)"),
            "floor": Key("floor", "px", "estimate",
                         "error floor added to every centroid σ (REML estimate)"),
            "frame_components": Key("choice", "", "auto",
                                    "per-frame common error: one isotropic component, or one "
                                    "per direction (auto: directional from 6 frames on)",
                                    ("auto", "isotropic", "directional")),
        },
        "reduce": {
            "method": Key("choice", "", "sep", "extraction engine", ("sep", "photutils")),
            "mag_limit": Key("number", "mag", "the store's", "catalogue magnitude limit"),
            "store": Key("string", "", "the default store", "catalogue store folder"),
            "refraction": Key("refraction", "", "auto",
                              "auto: header weather, else [defaults], else a standard "
                              "atmosphere; off; or given values"),
            "apparent_frame": Key("choice", "", "itrs", "itrs or gast", ("itrs", "gast")),
            "tan": Key("boolean", "", True, "run the TAN comparison"),
            "sip_order": Key("integer", "", 3, "order of the TAN-SIP primary WCS"),
            "tpv_order": Key("integer", "", 3, "order of the TPV .head sidecar"),
            "exclude_flags": Key("strings", "", "saturated, edge, centroid",
                                 "detection flags whose stars are left out of the fit"),
            "plots": Key("boolean", "", True, "write residuals.png and fix_per_frame.png"),
            "sidecars": Key("boolean", "", True, "write the .head / .wcs sidecars"),
            "workers": Key("integer", "", "one per core", "processes for per-frame work"),
            "floor": Key("floor", "px", "estimate", "the solver's centroid error floor"),
            "screen": Key("boolean", "", True, "fit each frame alone first, skip the unfit"),
            "star_tables": Key("boolean", "", True,
                               "write stars/<stem>.ecsv per frame (for resolve)"),
            "priors": Key("string", "", "none",
                          "prior file (earlier fix.json or TOML, relative to this file): the "
                          "calibration carried as priors of the cycle fit"),
            "prior_scale": Key("number", "", 1.0, "factor on every prior σ"),
        },
    }


_SCHEMA: dict | None = None


def schema() -> dict[str, dict[str, Key]]:
    """table name (``""`` for the top level) → key → :class:`Key`."""
    global _SCHEMA
    if _SCHEMA is None:
        _SCHEMA = _build_schema()
    return _SCHEMA


def _suggest(word, known) -> str:
    close = difflib.get_close_matches(word, known, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


#: (table, key) -> (low, high, low refused): the range of a number of the [extraction],
#: [identify], [solver] and [reduce] tables (the command line's options take the same,
#: zenith_astrometry.commands.number); the [defaults] header values are range-checked
#: where a frame is read (validate.HEADER_RANGES)
RANGES = {
    ("extraction", "threshold"): (0.0, 1000.0, True),
    ("extraction", "fwhm"): (0.0, 1000.0, True),
    ("extraction", "minarea"): (1, 10**6, False),
    ("extraction", "background_box"): (4, 10**5, False),
    ("extraction", "max_sources"): (1, 10**9, False),
    ("identify", "mag_limit"): (-2.0, 25.0, False),
    ("identify", "epoch"): (1900.0, 2100.0, False),
    ("identify", "sip_order"): (1, 7, False),
    ("identify", "scale_tolerance"): (0.0, 0.999, True),
    ("identify", "n_det"): (3, 10**5, False),
    ("solver", "clip"): (0.0, 100.0, True),
    ("solver", "frame_sigma_arcsec"): (0.0, 3600.0, False),
    ("solver", "floor"): (0.0, 100.0, False),
    ("reduce", "mag_limit"): (-2.0, 25.0, False),
    ("reduce", "sip_order"): (1, 7, False),
    ("reduce", "tpv_order"): (1, 7, False),
    ("reduce", "workers"): (1, 1024, False),
    ("reduce", "floor"): (0.0, 100.0, False),
}


def _check(where: str, table: str, key: str, value, spec: Key) -> None:
    test, wording = KINDS[spec.kind]
    if spec.kind == "choice":
        ok = value in spec.choices
        wording = "one of " + ", ".join(repr(c) for c in spec.choices)
    else:
        ok = test(value)
    if not ok:
        unit = f" ({spec.unit})" if spec.unit else ""
        name = f"[{table}] {key}" if table else key
        raise InputError(f"{where}: {name} = {value!r} is not {wording}{unit}")
    rng = RANGES.get((table, key))
    if rng is not None and _is_num(value):
        lo, hi, open_low = rng
        if not math.isfinite(value) or (value <= lo if open_low else value < lo) or \
                value > hi:
            unit = f" {spec.unit}" if spec.unit else ""
            raise InputError(f"{where}: [{table}] {key} = {value!r} is outside "
                             f"{'(' if open_low else '['}{lo:g}, {hi:g}]{unit}")


def validate(cfg: dict, where="instrument file") -> dict:
    """Check an instrument file's content against :func:`schema`; returns ``cfg``.

    Raises :class:`InputError` (one line naming the table and key) for an unknown table or
    key and for a value of the wrong type.
    """
    sch = schema()
    tables = [t for t in sch if t]
    for key, value in cfg.items():
        if isinstance(value, dict):
            if key not in sch or not key:
                raise InputError(f"{where}: unknown table [{key}]{_suggest(key, tables)}; "
                                 f"the tables are {', '.join(f'[{t}]' for t in tables)}")
            for k, v in value.items():
                if k not in sch[key]:
                    raise InputError(f"{where}: unknown key {k!r} in [{key}]"
                                     f"{_suggest(k, list(sch[key]))}")
                _check(where, key, k, v, sch[key][k])
        elif key in sch[""]:
            _check(where, "", key, value, sch[""][key])
        elif key in sch:
            raise InputError(f"{where}: {key} must be a table ([{key}]), not {value!r}")
        else:
            raise InputError(f"{where}: unknown top-level key {key!r}"
                             f"{_suggest(key, list(sch['']) + tables)}")
    return cfg


def _fmt_default(v) -> str:
    if isinstance(v, bool):
        return f"`{str(v).lower()}`"
    if isinstance(v, int | float):
        return f"`{v}`"
    return v


def markdown_table() -> str:
    """The schema as the Markdown table of docs/frames.md (one row per key)."""
    rows = ["| table | key | type | unit | default | meaning |", "|---|---|---|---|---|---|"]
    for table, keys in schema().items():
        label = f"`[{table}]`" if table else "top level"
        for key, spec in keys.items():
            kind = ("one of " + ", ".join(f"`{c}`" for c in spec.choices)
                    if spec.kind == "choice" else spec.kind)
            rows.append(f"| {label} | `{key}` | {kind} | {spec.unit} | "
                        f"{_fmt_default(spec.default)} | {spec.meaning} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":  # pragma: no cover
    import sys

    if len(sys.argv) > 1:
        from zenith_astrometry.frames import load_instrument

        try:
            load_instrument(sys.argv[1])
        except InputError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
        print(f"{sys.argv[1]}: ok")
    else:
        sys.stdout.write(markdown_table())
