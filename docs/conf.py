"""Sphinx configuration: the Markdown pages of docs/ (MyST) and API pages from the
docstrings (autodoc + autosummary). CI builds it with warnings as errors:

    python -m sphinx -W --keep-going -b html docs "$(mktemp -d)"
"""

import os
import sys

sys.path.insert(0, os.path.abspath(".."))

from zenith_astrometry._version import __version__

project = "zenith_astrometry"
author = "the zenith_astrometry developers"
copyright = "2026, the zenith_astrometry developers (BSD-3-Clause)"
version = release = __version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build"]
templates_path = ["_templates"]
myst_heading_anchors = 3
myst_enable_extensions = ["dollarmath"]

autosummary_generate = True
autosummary_imported_members = False
autodoc_default_options = {"members": True, "show-inheritance": False}
autodoc_typehints = "description"
autodoc_member_order = "bysource"
napoleon_google_docstring = False
napoleon_numpy_docstring = True
# ambiguous short names in docstring types (e.g. `path`, an attribute of several classes)
suppress_warnings = ["myst.header", "ref.python"]

html_theme = "alabaster"
html_title = f"zenith_astrometry {__version__}"
