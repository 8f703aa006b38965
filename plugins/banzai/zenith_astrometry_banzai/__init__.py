"""A BANZAI stage that solves frames with the zenith_astrometry camera model.

:class:`ZenithWCSSolver` stands in for ``banzai.astrometry.WCSSolver`` in BANZAI's
``ORDERED_STAGES`` (see :func:`ordered_stages`). For each frame it

1. takes the image data and header and BANZAI's ``CAT`` source table (``x``, ``y`` there are
   **1-based** FITS pixels; the stage contract converts them to 0-based), or extracts the
   stars itself when the frame has no ``CAT``;
2. solves the frame through :func:`zenith_astrometry.stage.solve_frame`, starting from the
   header's RA/Dec (``image.ra``/``image.dec``, deg) and pixel scale (``PIXSCALE``,
   arcsec/px);
3. writes the TAN-SIP WCS, BANZAI's ``WCSERR`` status (0: solved), our ``ZA_`` keywords and
   per-source ``ra``/``dec`` (ICRS deg, from the exact model) into ``CAT``.

A frame it cannot solve gets ``WCSERR = 4`` (``banzai.astrometry.FAILED_WCS``), the reason
is logged with BANZAI's logger, and the frame is handed on, so the pipeline goes on — as
BANZAI's own ``WCSSolver`` does. The stage holds no science: everything is the core's.

Install (docs/plugins.md): ``pip install --no-deps "lco-banzai==1.40.*"`` and
``pip install -e plugins/banzai``.
"""

from __future__ import annotations

import logging
import time as _time

import numpy as np
from astropy.io import fits
from astropy.table import Table
from banzai.astrometry import FAILED_WCS, SUCCESSFUL_WCS, get_ra_dec_in_sexagesimal
from banzai.data import DataTable
from banzai.logs import get_logger
from banzai.stages import Stage

from zenith_astrometry import stage as za_stage
from zenith_astrometry.exceptions import ZenithError

__all__ = [
    "BANZAI_SITE_KEYWORDS",
    "STAGE_NAME",
    "TORCH_STAGES",
    "ZenithWCSSolver",
    "ordered_stages",
    "torch_stages_available",
    "use_in_banzai_settings",
]

logger = get_logger()
_pylog = logging.getLogger(__name__)

#: dotted name of the stage, for BANZAI's ORDERED_STAGES
STAGE_NAME = "zenith_astrometry_banzai.ZenithWCSSolver"

#: LCO header keywords of the site (deg, deg east, m), mapped for the frame reader
BANZAI_SITE_KEYWORDS = {"site_lat": "LATITUDE", "site_lon": "LONGITUD", "site_height": "HEIGHT"}

#: WCS keywords removed before ours are written (a previous solution must not survive)
_WCS_PREFIXES = ("CTYPE", "CRPIX", "CRVAL", "CDELT", "CUNIT", "CROTA", "CD1_", "CD2_",
                 "PC1_", "PC2_", "PV1_", "PV2_", "A_", "B_", "AP_", "BP_", "LONPOLE",
                 "LATPOLE", "WCSAXES", "WCSNAME", "RADESYS", "EQUINOX")


#: BANZAI stages that need torch (``cosmic-conn``): left out where it is not installed
TORCH_STAGES = ("banzai.cosmic.CosmicRayDetector",)


def torch_stages_available() -> bool:
    """Whether BANZAI's torch-based stages can run here (``cosmic_conn`` importable)."""
    import importlib.util

    return importlib.util.find_spec("cosmic_conn") is not None


def ordered_stages(stages=None, *, exclude=None) -> list[str]:
    """BANZAI's ordered stage list with ``banzai.astrometry.WCSSolver`` replaced by ours.

    Parameters
    ----------
    stages : list of dotted stage names (default: ``banzai.settings.ORDERED_STAGES``).
    exclude : stage names to leave out. Default: :data:`TORCH_STAGES`
        (``CosmicRayDetector``) where ``cosmic_conn`` (and so torch) is not installed,
        nothing where it is. Pass ``exclude=()`` to keep every stage.
    """
    if stages is None:
        from banzai import settings

        stages = settings.ORDERED_STAGES
    if exclude is None:
        exclude = () if torch_stages_available() else TORCH_STAGES
    out = [STAGE_NAME if s == "banzai.astrometry.WCSSolver" else s for s in stages
           if s not in exclude]
    if STAGE_NAME not in out:
        raise ValueError("the stage list has no banzai.astrometry.WCSSolver to replace")
    return out


def use_in_banzai_settings(settings=None, *, exclude=None) -> list[str]:
    """Put our stage in place of ``WCSSolver`` in ``banzai.settings.ORDERED_STAGES`` itself
    (in place, for BANZAI's own commands, which read that module), with the stages of
    :func:`ordered_stages`'s ``exclude`` left out; returns the new list.

    The runtime-context options of :class:`ZenithWCSSolver` are taken from the environment
    where they are not set in the settings: ``ZENITH_INSTRUMENT`` (an instrument TOML file,
    docs/frames.md) and ``ZENITH_SIP_ORDER``.
    """
    import os

    if settings is None:
        from banzai import settings
    settings.ORDERED_STAGES = ordered_stages(settings.ORDERED_STAGES, exclude=exclude)
    for name in ("ZENITH_INSTRUMENT", "ZENITH_SIP_ORDER"):
        if not hasattr(settings, name) and os.environ.get(name):
            value = os.environ[name]
            setattr(settings, name, int(value) if name == "ZENITH_SIP_ORDER" else value)
    return settings.ORDERED_STAGES


def _merged_header(image) -> fits.Header:
    """The frame's header: the science HDU's with the primary's keywords it lacks."""
    hdr = fits.Header(image.meta.copy())
    try:
        ccd = image.ccd_hdus[0].meta if image.ccd_hdus else None
    except Exception:  # pragma: no cover - frames without CCD HDUs
        ccd = None
    if ccd is not None and ccd is not image.meta:
        for card in ccd.cards:
            if card.keyword and card.keyword not in hdr:
                hdr[card.keyword] = (card.value, card.comment)
    return hdr


def _is_wcs_key(key: str) -> bool:
    return any(key.startswith(p) for p in _WCS_PREFIXES) or key in ("A_ORDER", "B_ORDER")


class ZenithWCSSolver(Stage):
    """BANZAI stage: the zenith_astrometry solution as the frame's WCS.

    Runtime-context options (all optional, read with ``getattr``):
    ``ZENITH_SIP_ORDER`` (TAN-SIP order of the written WCS, default 3),
    ``ZENITH_INSTRUMENT`` (instrument TOML file or dict for the frame reader; the LCO site
    keywords ``LATITUDE``/``LONGITUD``/``HEIGHT`` are mapped by default),
    ``ZENITH_SOLVER_OPTIONS`` (dict of :func:`zenith_astrometry.solver.fit_cycle` options),
    ``ZENITH_IDENTIFY_OPTIONS`` (dict of :func:`zenith_astrometry.identify.identify_frame`
    options).
    """

    def __init__(self, runtime_context):
        super().__init__(runtime_context)

    def _option(self, name, default=None):
        return getattr(self.runtime_context, name, default) if self.runtime_context else default

    def do_stage(self, image):
        t0 = _time.perf_counter()
        if np.isnan(image.ra) or np.isnan(image.dec):
            logger.error("Skipping WCS solution. No initial pointing guess from header.",
                         image=image)
            image.meta["WCSERR"] = FAILED_WCS
            return image
        scale = image.pixel_scale
        cat = image["CAT"]
        sources = None
        if cat is not None and len(cat.data) > 0:
            sources = cat.data
        instrument = self._option("ZENITH_INSTRUMENT") or {"keywords": dict(BANZAI_SITE_KEYWORDS)}
        try:
            result = za_stage.solve_frame(
                np.asarray(image.data, dtype=float), header=_merged_header(image),
                sources=sources, one_based=True, instrument=instrument,
                name=image.filename, radec=(float(image.ra), float(image.dec)),
                scale_arcsec=None if scale is None else float(scale),
                sip_order=int(self._option("ZENITH_SIP_ORDER", 3)),
                solver_options=self._option("ZENITH_SOLVER_OPTIONS"),
                identify_options=self._option("ZENITH_IDENTIFY_OPTIONS"))
        except ZenithError as exc:
            logger.error(f"WCS solution failed: {exc}", image=image)
            image.meta["WCSERR"] = FAILED_WCS
            return image

        # The WCS: drop any previous solution, then write ours with the ZA_ keywords.
        for key in [k for k in image.meta if _is_wcs_key(k)]:
            image.meta.remove(key, ignore_missing=True, remove_all=True)
        for card in result.header.cards:
            if card.keyword in ("COMMENT", "HISTORY", ""):
                continue
            image.meta[card.keyword] = (card.value, card.comment)
        image.meta["RA"], image.meta["DEC"] = get_ra_dec_in_sexagesimal(image.meta["CRVAL1"],
                                                                        image.meta["CRVAL2"])
        self._catalog_radec(image, result)
        image.meta["WCSERR"] = SUCCESSFUL_WCS
        logger.info("Attempted WCS Solve", image=image,
                    extra_tags={"WCSERR": image.meta["WCSERR"],
                                "ZA_NSTAR": image.meta.get("ZA_NSTAR"),
                                "ZA_RMS": image.meta.get("ZA_RMS"),
                                "wall_s": _time.perf_counter() - t0})
        return image

    @staticmethod
    def _catalog_radec(image, result):
        """Per-source RA/Dec into CAT (exact model); a CAT of our detections if none."""
        cat = image["CAT"]
        if cat is None or len(cat.data) == 0:
            det = result.prepared.detections
            table = Table({"x": np.asarray(det["x"]) + 1.0, "y": np.asarray(det["y"]) + 1.0,
                           "flux": np.asarray(det["flux"], dtype=float)})
            table["x"].unit = table["y"].unit = "pixel"
            table["x"].description = "X coordinate of the object (1-based FITS pixel)"
            table["y"].description = "Y coordinate of the object (1-based FITS pixel)"
            table["flux"].description = "Flux (zenith_astrometry extraction)"
            image.add_or_update(DataTable(table, name="CAT"))
            cat = image["CAT"]
        table = cat.data
        # Which CAT rows the solution used (identified, not rejected), and their star ids.
        used = np.zeros(len(table), dtype=bool)
        ids = np.full(len(table), "", dtype=object)
        st = result.stars
        if "source_index" in st.colnames:
            k = np.asarray(st["source_index"], dtype=int)
            rejected = np.asarray(st["rejected"], dtype=bool) if "rejected" in st.colnames \
                else np.zeros(len(k), dtype=bool)
            used[k] = ~rejected
            ids[k] = [str(v) for v in st["id"]]
        table["za_used"] = used
        table["za_used"].description = "used by the zenith_astrometry solution"
        table["za_id"] = np.array([str(v) for v in ids])
        table["za_id"].description = "catalogue id (Gaia DR3 source_id) of the identified star"
        # CAT pixels are 1-based: our API is 0-based.
        ra, dec = result.pixel_to_world(np.asarray(table["x"], float) - 1.0,
                                        np.asarray(table["y"], float) - 1.0)
        table["ra"] = ra
        table["dec"] = dec
        table["ra"].unit = "degree"
        table["dec"].unit = "degree"
        table["ra"].description = "Right Ascension"
        table["dec"].description = "Declination"
