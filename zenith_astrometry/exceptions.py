"""Exceptions raised by zenith_astrometry.

Every error a user can cause (bad input, unreadable file, unsolvable frame) is a
:class:`ZenithError`; the command line turns it into one line on stderr and a non-zero exit.
"""


class ZenithError(Exception):
    """A user-facing error: the message is one clear sentence saying what is wrong."""


class InputError(ZenithError):
    """Bad input: an unreadable file, a missing column or keyword, an invalid option."""


class SolveError(ZenithError):
    """A frame or a cycle could not be identified or fitted."""


class CatalogError(ZenithError):
    """The catalogue store is missing, corrupted or cannot answer the query."""


class ZenithWarning(UserWarning):
    """A warning of zenith_astrometry: the result is usable but less certain than usual."""


class IERSRangeWarning(ZenithWarning):
    """The instant lies outside the Earth-orientation (IERS) tables available offline:
    UT1−UTC and polar motion are held at the tables' edge values, not extrapolated."""
