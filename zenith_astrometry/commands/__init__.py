"""Command-line glue: one module per sub-command (see zenith_astrometry.cli).

Nothing here imports numpy or the core at import time: ``zenith-astrometry --help`` must stay
fast.
"""

import json
import sys


def _default(obj):
    import numpy as np

    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return None if not np.isfinite(obj) else float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _clean(obj):
    """Replace non-finite floats by None so that the output is strict JSON."""
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    np = sys.modules.get("numpy")  # a numpy object implies numpy is loaded
    if np is not None:
        if isinstance(obj, np.ndarray):
            return _clean(obj.tolist())
        if isinstance(obj, np.floating):
            return _clean(float(obj))
    return obj


def emit_json(doc) -> None:
    """Print one strict JSON document on stdout (NaN/inf become null)."""
    json.dump(_clean(doc), sys.stdout, default=_default, allow_nan=False)
    sys.stdout.write("\n")
    sys.stdout.flush()


def progress(args) -> bool:
    """Whether the command shows progress bars: not with ``--no-progress`` or ``-q``."""
    return not (getattr(args, "no_progress", False) or getattr(args, "quiet", False))
