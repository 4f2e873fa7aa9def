"""The package version (one place; the model-file writer stores it)."""

__version__ = "0.1.0"
"""The package version (the one place it is written; setuptools reads it for the metadata)."""
