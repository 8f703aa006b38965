"""``python -m zenith_astrometry``: the command line (zenith_astrometry.cli)."""

from zenith_astrometry.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
