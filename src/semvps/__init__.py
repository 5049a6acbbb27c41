"""semvps: semantic visual positioning against labelled 3D city models."""
__version__ = "0.1.0"
