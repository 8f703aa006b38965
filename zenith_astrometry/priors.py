"""The instrument's calibration carried from cycle to cycle as priors with uncertainties.

A prior file is either the previous cycle's ``fix.json`` (``reduce``'s output, or
``fit-stars --json``, or ``CycleSolution.to_dict()``) or a small TOML file::

    # priors.toml: value and 1σ of each camera parameter (units as the solver's)
    parity = 1                 # exact (imposed)
    sense = -1                 # exact (imposed)
    [priors]
    focal_mm = { value = 600.31, sigma = 0.02 }
    theta0_deg = { value = 0.4998, sigma = 0.0005 }
    xc = { value = 2049.82, sigma = 0.3 }          # pivot, px (0-based)
    yc = { value = 2046.41, sigma = 0.3 }
    k1 = { value = 0.0, sigma = 0.001 }
    axis_x_arcsec = { value = 1.2, sigma = 0.5 }

Keys of ``[priors]``: ``focal_mm`` or ``focal_px``, ``theta0_deg``, ``xc``, ``yc``,
``axis_x_arcsec``, ``axis_y_arcsec``, ``k1``, ``k2``. :func:`load_priors` returns what
:func:`zenith_astrometry.solver.fit_cycle` takes: ``parity``, ``sense`` (imposed) and
``priors`` (name → (value, σ) in the solver's parameter units: px, arcsec of angle, 1);
``CycleSolution.prior_report`` (``priors`` in its JSON) says what each parameter moved.
``scale`` inflates every prior σ (drift
between cycles: a camera that was re-focused or re-mounted is not the same camera). The
station (Φ, Λ) never gets a prior: it is what the cycle measures. The tiltmeter calibration
is carried by the instrument file's ``[tiltmeter]`` table (``calibrate-tilt``), with its σ
in the systematic budget; a prior file's ``[tiltmeter]`` table is returned as ``tiltmeter``
by :func:`load_priors`, and the commands refuse it (:func:`refuse_tiltmeter`: the readings
are corrected with the instrument file's table, which is where it belongs).
"""

from __future__ import annotations

import json
import math
import os
import tomllib

from zenith_astrometry.exceptions import InputError

__all__ = ["PRIOR_KEYS", "chain_priors", "load_priors", "prior_block", "refuse_tiltmeter",
           "solver_priors"]

#: prior-file key -> (solver parameter, factor from the file's unit to the solver's)
PRIOR_KEYS = {
    "focal_px": ("focal_px", 1.0),
    "theta0_deg": ("theta0", 3600.0),
    "xc": ("xc", 1.0),
    "yc": ("yc", 1.0),
    "axis_x_arcsec": ("axis_x", 1.0),
    "axis_y_arcsec": ("axis_y", 1.0),
    "k1": ("k1", 1.0),
    "k2": ("k2", 1.0),
}


def _num(v, what):
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise InputError(f"prior {what} must be a finite number, not {v!r}")
    return float(v)


def _from_fix(doc):
    p, s = doc.get("parameters"), doc.get("sigma")
    if not isinstance(p, dict) or not isinstance(s, dict):
        raise InputError("the fix has no parameters/sigma")
    out = {}
    pairs = {"focal_px": ("focal_px", "focal_px", 1.0), "theta0": ("theta_deg", "theta_deg",
                                                                   3600.0),
             "xc": ("xc", "xc", 1.0), "yc": ("yc", "yc", 1.0),
             "axis_x": ("axis_x_arcsec", "axis_x_arcsec", 1.0),
             "axis_y": ("axis_y_arcsec", "axis_y_arcsec", 1.0),
             "k1": ("k1", "k1", 1.0), "k2": ("k2", "k2", 1.0)}
    for name, (kv, ks, f) in pairs.items():
        if kv in p and p[kv] is not None and s.get(ks) is not None:
            sig = float(s[ks]) * f
            if sig > 0 and math.isfinite(sig):
                out[name] = (float(p[kv]) * f, sig)
    pivot_fixed = bool(doc.get("pivot_fixed"))
    if pivot_fixed:                   # a held pivot was not measured: no prior from it
        out.pop("xc", None)
        out.pop("yc", None)
    parity = p.get("parity")
    sense = doc.get("rotation_sense")
    return out, parity, sense, None


def _from_toml(cfg, pixel_um, defer_focal=False):
    bad = set(cfg) - {"parity", "sense", "priors", "tiltmeter", "name"}
    if bad:
        raise InputError(f"unknown key(s) or table(s) {sorted(bad)} in the prior file "
                         "(parity, sense, [priors], [tiltmeter])")
    table = cfg.get("priors", {})
    out = {}
    for key, entry in table.items():
        if key == "focal_mm" and pixel_um is None and defer_focal:
            if not isinstance(entry, dict) or set(entry) != {"value", "sigma"}:
                raise InputError(f"prior {key} must be {{ value = …, sigma = … }}")
            val, sig = _num(entry["value"], "focal_mm.value"), _num(entry["sigma"],
                                                                     "focal_mm.sigma")
            if sig <= 0:
                raise InputError("prior focal_mm: sigma must be positive")
            out["focal_mm"] = (val, sig)          # converted with the frames' pixel size
            continue
        if key == "focal_mm":
            if pixel_um is None:
                raise InputError("a focal_mm prior needs the pixel size (give focal_px, or "
                                 "the pixel size)")
            name, f = "focal_px", 1000.0 / float(pixel_um)
        elif key in PRIOR_KEYS:
            name, f = PRIOR_KEYS[key]
        else:
            raise InputError(f"unknown prior {key!r}; known: focal_mm, "
                             f"{', '.join(PRIOR_KEYS)}")
        if not isinstance(entry, dict) or set(entry) != {"value", "sigma"}:
            raise InputError(f"prior {key} must be {{ value = …, sigma = … }}")
        val, sig = _num(entry["value"], f"{key}.value"), _num(entry["sigma"], f"{key}.sigma")
        if sig <= 0:
            raise InputError(f"prior {key}: sigma must be positive")
        out[name] = (val * f, sig * f)
    return out, cfg.get("parity"), cfg.get("sense"), cfg.get("tiltmeter")


def load_priors(source, *, scale: float = 1.0, pixel_um: float | None = None,
                parameters=None, defer_focal: bool = False) -> dict:
    """Priors for :func:`solver.fit_cycle` from a previous fix or a TOML prior file.

    Parameters
    ----------
    source : path of a ``fix.json`` / TOML prior file, or a fix dict.
    scale : factor on every prior σ (≥ 1 allows for drift between cycles).
    pixel_um : pixel size (µm), to convert a ``focal_mm`` prior to px.
    parameters : keep only these solver parameters (e.g. ``("focal_px", "theta0")``);
        default all the file gives.
    defer_focal : a TOML ``focal_mm`` prior without ``pixel_um`` stays in mm (``priors``
        key ``focal_mm``) for :func:`solver_priors` to convert with the frames' pixel size.

    Returns
    -------
    dict with ``priors`` (solver name → (value, σ)), ``parity``, ``sense`` (±1 or None),
    ``tiltmeter`` (a ``[tiltmeter]`` table or None), ``source`` and ``scale``.
    """
    if not (isinstance(scale, int | float) and scale > 0):
        raise InputError(f"the prior scale must be positive, not {scale!r}")
    if isinstance(source, dict):
        got = _from_fix(source)
        where = "a fix"
    else:
        path = os.fspath(source)
        if not os.path.isfile(path):
            raise InputError(f"no such prior file: {path}")
        where = path
        try:
            if path.lower().endswith(".toml"):
                with open(path, "rb") as fh:
                    got = _from_toml(tomllib.load(fh), pixel_um, defer_focal)
            else:
                with open(path, encoding="utf-8") as fh:
                    got = _from_fix(json.load(fh))
        except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{path} is not a readable prior file: {exc}") from None
    priors, parity, sense, tilt = got
    for name, v in (("parity", parity), ("sense", sense)):
        if v is not None and v not in (1, -1):
            raise InputError(f"{where}: {name} must be +1 or -1, not {v!r}")
    if parameters is not None:
        unknown = set(parameters) - {n for n, _ in PRIOR_KEYS.values()}
        if unknown:
            raise InputError(f"unknown prior parameter(s) {sorted(unknown)}")
        keep = set(parameters) | ({"focal_mm"} if "focal_px" in parameters else set())
        priors = {k: v for k, v in priors.items() if k in keep}
    priors = {k: (v, s * float(scale)) for k, (v, s) in priors.items()}
    return {"priors": priors, "parity": None if parity is None else int(parity),
            "sense": None if sense is None else int(sense), "tiltmeter": tilt,
            "source": where, "scale": float(scale)}


def _is_loaded(value) -> bool:
    return isinstance(value, dict) and {"priors", "parity", "sense", "source"} <= set(value)


def chain_priors(value, *, scale=None, base_dir=None) -> dict | None:
    """The priors of :class:`zenith_astrometry.chain.ChainOptions` (``priors=``) read once.

    ``value``: None (no priors), a prior-file path (relative paths against ``base_dir``,
    the instrument file's folder when it comes from its ``[reduce]`` table), a fix dict, or
    the result of :func:`load_priors` (kept as it is: reading is idempotent). ``scale``
    multiplies every σ (default 1). A TOML ``focal_mm`` prior waits for the frames' pixel
    size (:func:`solver_priors`).
    """
    if value is None or value is False:
        return None
    if _is_loaded(value):
        return value
    if scale is not None and not (isinstance(scale, int | float) and not isinstance(scale, bool)
                                  and scale > 0 and math.isfinite(scale)):
        raise InputError(f"prior_scale must be a positive number, not {scale!r}")
    if isinstance(value, dict):
        return load_priors(value, scale=scale or 1.0)
    if not isinstance(value, str | os.PathLike):
        raise InputError(f"priors must be a prior-file path or a fix, not {value!r}")
    path = os.fspath(value)
    if base_dir and not os.path.isabs(path):
        path = os.path.join(base_dir, path)
    return refuse_tiltmeter(load_priors(path, scale=scale or 1.0, defer_focal=True))


def refuse_tiltmeter(loaded: dict) -> dict:
    """``loaded`` (:func:`load_priors`' result) unless its file has a ``[tiltmeter]`` table:
    that table is not applied to any readings (the frames' readings are corrected with the
    instrument file's, the star tables' already are), so it is refused rather than ignored."""
    if loaded.get("tiltmeter") is not None:
        raise InputError(f"{loaded['source']}: a [tiltmeter] table in a prior file is not "
                         "applied to the readings: put it in the instrument file "
                         "(calibrate-tilt writes it there, docs/tilt-calibration.md)")
    return loaded


def solver_priors(loaded: dict | None, pixel_um: float | None) -> dict:
    """``fit_cycle`` keyword arguments (``priors``, and ``parity``/``sense`` when the prior
    file states them) of :func:`chain_priors`' result; a deferred ``focal_mm`` prior is
    converted with ``pixel_um`` (µm)."""
    if not loaded:
        return {}
    pri = dict(loaded["priors"])
    if "focal_mm" in pri:
        if not pixel_um:
            raise InputError("a focal_mm prior needs the pixel size (give focal_px, or the "
                             "pixel size in the frames or the instrument file)")
        v, s = pri.pop("focal_mm")
        pri["focal_px"] = (v * 1000.0 / float(pixel_um), s * 1000.0 / float(pixel_um))
    out = {"priors": pri}
    for k in ("parity", "sense"):
        if loaded.get(k) is not None:
            out[k] = int(loaded[k])
    return out


def prior_block(report: list, loaded: dict | None = None) -> dict | None:
    """The ``priors`` block of a fix (docs/cli.md): where the priors came from, their σ
    scale, the parity/sense they imposed and per parameter the prior, the fitted value and
    how far the fit moved it (``moved_sigma``), with χ² = Σ moved_sigma² over ``n``
    parameters (≫ n: the instrument changed). None without priors."""
    if not report and not loaded:
        return None
    report = list(report or [])
    ms = [float(r["moved_sigma"]) for r in report if r.get("moved_sigma") is not None]
    loaded = loaded or {}
    return {"source": loaded.get("source"), "scale": loaded.get("scale"),
            "parity": loaded.get("parity"), "sense": loaded.get("sense"),
            "n": len(report), "chi2": float(sum(m * m for m in ms)),
            "max_abs_moved_sigma": max((abs(m) for m in ms), default=None),
            "parameters": report}

