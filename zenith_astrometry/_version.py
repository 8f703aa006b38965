"""The one version source: pyproject.toml reads it (setuptools dynamic version), the command
line reports it (``zenith-astrometry --version``), provenance records write it."""

__version__ = "0.2.0.dev0"
