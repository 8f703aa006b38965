"""``python -m zenith_astrometry``: the command line (zenith_astrometry.cli)."""

from zenith_astrometry.cli import process_main

if __name__ == "__main__":
    raise SystemExit(process_main())
