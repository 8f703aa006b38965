"""Command-line glue: one module per sub-command (see zenith_astrometry.cli)."""

import sys

from zenith_astrometry.atomic import json_text


def emit_json(doc) -> None:
    """Print one strict JSON document on stdout (NaN/inf become null)."""
    sys.stdout.write(json_text(doc, indent=None))
    sys.stdout.flush()
