"""Running BANZAI offline: a SQLite database, a runtime context, frames from FITS files.

BANZAI normally runs against a PostgreSQL database, LCO's configuration and archive
services and a message broker. For a station's own pipeline (and for tests) none of that is
needed: a SQLite file holds the site and instrument records that ``LCOFrameFactory.open``
looks up, and a :class:`banzai.context.Context` built from ``banzai.settings`` plus the
command-line values of ``banzai.main.parse_args`` drives
``banzai.utils.stage_utils.run_pipeline_stages``.
"""

from __future__ import annotations

import os
from types import ModuleType

import numpy as np
from astropy.io import fits

__all__ = ["frame_from_hdus", "register_instrument", "run_stages", "runtime_context"]

#: the command-line values of banzai.main.parse_args, offline (no archive, no OpenSearch)
CLI_DEFAULTS = {
    "log_level": "info",
    "post_to_archive": False,
    "no_file_cache": False,
    "post_to_opensearch": False,
    "fpack": False,
    "override_missing": True,
    "reduction_level": 91,
    "opensearch_url": "",
    "opensearch_qc_index": "banzai_qc",
    "no_bpm": True,
    "use_only_older_calibrations": False,
    "preview_mode": False,
    "max_tries": 5,
    "broker_url": None,
    "delay_to_block_end": False,
}


def runtime_context(processed_path: str, db_address: str, *, ordered_stages=None, **extra):
    """A BANZAI runtime context for offline runs.

    Parameters
    ----------
    processed_path : top folder of BANZAI's processed output.
    db_address : SQLAlchemy address, e.g. ``"sqlite:////tmp/banzai.db"``.
    ordered_stages : the stage list (default ``banzai.settings.ORDERED_STAGES``).
    **extra : further context attributes (e.g. ``ZENITH_SIP_ORDER=3``, ``LAST_STAGE=…``).
    """
    from banzai import settings
    from banzai.context import Context

    values = {k: getattr(settings, k) for k in dir(settings)
              if not k.startswith("_") and not isinstance(getattr(settings, k), ModuleType)}
    values.update(CLI_DEFAULTS)
    values.update(processed_path=processed_path, db_address=db_address,
                  cal_db_address=db_address)
    if ordered_stages is not None:
        values["ORDERED_STAGES"] = list(ordered_stages)
    values.update(extra)
    return Context(values)


def register_instrument(db_address: str, *, site: str, camera: str, nx: int, ny: int,
                        name: str | None = None, type: str = "DZC", latitude: float = 0.0,
                        longitude: float = 0.0, elevation: float = 0.0, timezone: int = 0):
    """Create the SQLite database (if new) and add a site and an instrument to it."""
    from banzai import dbs

    dbs.create_db(db_address)
    dbs.add_site({"code": site, "timezone": timezone, "latitude": latitude,
                  "longitude": longitude, "elevation": elevation}, db_address)
    dbs.add_instrument({"site": site, "camera": camera, "name": name or camera, "type": type,
                        "nx": int(nx), "ny": int(ny)}, db_address)
    return dbs.query_for_instrument(db_address, site, camera)


def frame_from_hdus(data: np.ndarray, header: fits.Header, *, db_address: str,
                    file_path: str = "frame-e00.fits", catalog=None):
    """A ``banzai.lco.LCOObservationFrame`` from an image and its header (no file needed).

    Parameters
    ----------
    data, header : the science image (``data[y, x]``) and its header (``SITEID``,
        ``INSTRUME`` must name an instrument of the database).
    db_address : the database that knows the instrument.
    file_path : the frame's file name in BANZAI's logs and outputs.
    catalog : optional source table for the ``CAT`` extension (x, y 1-based FITS pixels).
    """
    from banzai.data import CCDData, DataTable
    from banzai.lco import LCOFrameFactory, LCOObservationFrame

    hdr = header.copy()
    hdr.setdefault("EXTNAME", "SCI")
    hdus = [CCDData(data=np.asarray(data, dtype=np.float32), meta=hdr, name="SCI")]
    if catalog is not None:
        hdus.append(DataTable(catalog, name="CAT"))
    frame = LCOObservationFrame(hdus, os.path.basename(file_path),
                                hdu_order=["SCI", "CAT", "BPM", "ERR"])
    frame.instrument = LCOFrameFactory.get_instrument_from_header(hdr, db_address)
    if frame.instrument is None:
        raise ValueError(f"instrument {hdr.get('SITEID')}/{hdr.get('INSTRUME')} is not in "
                         f"the database {db_address}")
    return frame


def run_stages(paths, context):
    """Run BANZAI's own stage sequence (``run_pipeline_stages``) on FITS files."""
    from banzai.utils import stage_utils

    return stage_utils.run_pipeline_stages([{"path": os.fspath(p)} for p in paths], context)
