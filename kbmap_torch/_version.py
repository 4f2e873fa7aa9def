"""The package version, written once: setuptools reads it for the metadata (pyproject's
dynamic version), ``kbmap_torch.__version__`` re-exports it, and modules of any layer may import
it from here without importing the package root."""

__version__ = "0.1.0"
"""The package version (the one place it is written; setuptools reads it for the metadata)."""
