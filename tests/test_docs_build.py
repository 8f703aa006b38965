"""The Sphinx documentation builds without a warning (docs/conf.py: the Markdown pages and
the API pages from the docstrings). .ci/run builds it itself, so CI skips this copy."""

import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

pytest.importorskip("sphinx", reason="sphinx is not installed (pip install -e '.[docs]')")
pytest.importorskip("myst_parser", reason="myst-parser is not installed "
                    "(pip install -e '.[docs]')")


@pytest.mark.skipif(bool(os.environ.get("CI")), reason=".ci/run builds the documentation")
def test_docs_build_without_warnings(tmp_path):
    # a copy, so that autosummary's generated pages stay out of the checkout
    shutil.copytree(os.path.join(ROOT, "docs"), tmp_path / "docs",
                    ignore=shutil.ignore_patterns("_api", "_build"))
    for name in ("README.md", "CHANGELOG.md"):
        shutil.copy(os.path.join(ROOT, name), tmp_path / name)
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b",
                           "html", str(tmp_path / "docs"), str(tmp_path / "html")],
                          capture_output=True, text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    html = tmp_path / "html"
    assert (html / "index.html").is_file() and (html / "cli.html").is_file()
    # API pages from the docstrings; the command-line glue and private modules left out
    api = {p.name for p in (html / "_api").iterdir()}
    assert "zenith_astrometry.instrument.html" in api and "zenith_astrometry.camera.html" in api
    assert not any(".commands" in n or "__main__" in n or "_version" in n for n in api)
    page = (html / "_api" / "zenith_astrometry.instrument.html").read_text()
    assert "validate" in page and "markdown_table" in page
