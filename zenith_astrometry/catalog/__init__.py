"""Offline star catalogue: the HEALPix tile store and its sources.

- :mod:`~zenith_astrometry.catalog.store` — the tile store (location, queries, writing);
- :mod:`~zenith_astrometry.catalog.stellarium` — the Stellarium Gaia DR3 star files and the
  embedded default catalogue (``zenith-astrometry catalog build --default``);
- :mod:`~zenith_astrometry.catalog.gaia_online` — fainter stars from the Gaia archive.

The catalogue-star Table (docs/architecture.md) has columns ``id`` (str: the Gaia DR3
source_id, or ``"HIP n"`` for the few bright stars without one), ``ra``, ``dec`` (deg, ICRS
at the catalogue epoch), ``pmra`` (mas/yr, µα·cos δ), ``pmdec`` (mas/yr), ``parallax``
(mas), ``rv`` (km/s, 0 where unknown), ``mag``, plus ``hip``, ``gmag`` and ``origin``;
``meta["epoch"]`` (Julian year; ``meta["epoch_scale"]`` "tcb", Gaia's J2016.0),
``meta["source"]``, ``meta["release"]``.
"""

from __future__ import annotations

import threading

from zenith_astrometry.catalog.store import TileStore, default_store_path

__all__ = ["TileStore", "band", "cone", "default_store_path", "open_store"]

_lock = threading.Lock()
_open: dict = {}


def open_store(store=None) -> TileStore:
    """The store at ``store`` (path, a :class:`TileStore`, or None for the default
    location), opened once per process and reopened when a writer replaced it."""
    if isinstance(store, TileStore):
        return store
    from pathlib import Path

    root = Path(store) if store is not None else default_store_path()[0]
    key = str(root.resolve())
    with _lock:
        st = _open.get(key)
        if st is None or not st.is_current():
            st = TileStore(root) if store is not None else TileStore()
            _open[key] = st
        return st


def cone(ra_deg, dec_deg, radius_deg, mag_limit=None, store=None):
    """Catalogue stars within ``radius_deg`` of (``ra_deg``, ``dec_deg``).

    Parameters
    ----------
    ra_deg, dec_deg : float
        Cone centre, ICRS, degrees. Stars are selected by their position at the catalogue
        epoch (J2016.0): pad the radius by the largest proper motion × elapsed time if the
        edge matters (≈ 0.03° for the fastest stars over a decade).
    radius_deg : float
        Cone radius (deg), in (0, 180].
    mag_limit : float, optional
        Keep stars with ``mag <= mag_limit``.
    store : path or TileStore, optional
        Default: :func:`default_store_path`.

    Returns
    -------
    astropy.table.Table
        The catalogue-star Table (module docstring), sorted by magnitude.

    Raises
    ------
    CatalogError
        Missing or corrupted store (never a silently empty result).
    """
    return open_store(store).cone(ra_deg, dec_deg, radius_deg, mag_limit)


def band(dec_min, dec_max, mag_limit=None, store=None):
    """Catalogue stars with ``dec_min <= dec <= dec_max`` (deg, catalogue epoch)."""
    return open_store(store).band(dec_min, dec_max, mag_limit)
