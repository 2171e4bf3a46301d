"""EFRS service: terrain class and geometry ahead of a powered prosthesis."""

__version__ = "0.1.0"
