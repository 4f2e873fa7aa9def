"""The package version (one place; the model-file writer stores it)."""

__version__ = "0.1.0"
