"""Command-line glue: one module per sub-command (see zenith_astrometry.cli).

Nothing here imports numpy or the core at import time: ``zenith-astrometry --help`` must stay
fast.
"""

import sys


def emit_json(doc) -> None:
    """Print one strict JSON document on stdout (NaN/inf become null)."""
    from zenith_astrometry.atomic import json_text

    sys.stdout.write(json_text(doc, indent=None))
    sys.stdout.flush()


def progress(args) -> bool:
    """Whether the command shows progress bars: not with ``--no-progress`` or ``-q``."""
    return not (getattr(args, "no_progress", False) or getattr(args, "quiet", False))
