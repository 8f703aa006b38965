"""zenith_astrometry: open reduction of digital zenith camera (DZC) frames.

Conventions used throughout (see docs/conventions.md):

- pixel coordinates are 0-based, x is the column, the centre of the first pixel is (0, 0);
- angles are in degrees unless a name says ``_rad`` or ``_arcsec``;
- longitudes are east-positive and wrapped into (-180, 180];
- catalogue identifiers are strings.
"""

from zenith_astrometry._version import __version__

__all__ = ["__version__"]
