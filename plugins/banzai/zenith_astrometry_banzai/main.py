"""BANZAI's own command line with our stage in place of ``WCSSolver``.

``zenith-banzai-reduce-individual-frame`` takes the arguments of BANZAI's
``banzai_reduce_individual_frame`` (BANZAI's own parser, ``banzai.main.parse_args``:
``--filepath``, ``--db-address``, ``--processed-path``, ``--override-missing-calibrations``,
``--no-bpm``, ``--fpack``, ``--log-level``, …) and runs BANZAI's
``stage_utils.run_pipeline_stages`` on the file, as that command does, after
:func:`zenith_astrometry_banzai.use_in_banzai_settings` has put our stage into
``banzai.settings.ORDERED_STAGES`` (and left out ``CosmicRayDetector`` where torch is not
installed). ``ZENITH_INSTRUMENT`` in the environment names an instrument file.

BANZAI 1.40's own ``banzai_reduce_individual_frame`` stops before reducing anything: its
pre-check ``image_utils.image_can_be_processed`` is handed a FITS header where it expects a
frame (``AttributeError: 'Header' object has no attribute 'obstype'``). Here the frame
factory's own checks (instrument in the database, OBSTYPE known) do that job, inside
``run_pipeline_stages``.
"""

from __future__ import annotations

from zenith_astrometry_banzai import use_in_banzai_settings

_FILEPATH = [{"args": ["--filepath"],
              "kwargs": {"dest": "path", "required": True,
                         "help": "Full path to the file to process"}}]


def reduce_single_frame(argv=None):
    """``banzai_reduce_individual_frame`` with the zenith_astrometry WCS stage; returns the
    processed frames (``None`` when BANZAI could not open the file)."""
    import sys

    from banzai import main, settings
    from banzai.utils import stage_utils

    use_in_banzai_settings(settings)
    saved = sys.argv
    if argv is not None:  # BANZAI's parser reads sys.argv
        sys.argv = [saved[0], *argv]
    try:
        context = main.parse_args(settings, extra_console_arguments=_FILEPATH,
                                  parser_description="Reduce one frame with BANZAI, the "
                                  "zenith_astrometry stage solving its WCS.")
    finally:
        sys.argv = saved
    return stage_utils.run_pipeline_stages([{"path": context.path}], context)
