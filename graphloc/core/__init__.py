"""What every room may import: rejection counts and the error a bad file raises (no sensor, no format)."""

from .rejections import LogReadError, Rejections

__all__ = ["LogReadError", "Rejections"]
