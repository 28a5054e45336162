"""Ensembles of vision-based safety control filters."""

__version__ = "0.1.0"
