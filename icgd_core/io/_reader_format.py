"""Formats the readers recognise that ``data.format`` has no member for: read with ``auto``."""

import enum

__all__ = ["ReaderFormat"]


class ReaderFormat(enum.StrEnum):
    """Formats read only with ``data.format: auto`` (``DataFormat`` has no member for them):
    detected from their signature, never chosen by a config."""

    EMPAD = "empad"
    TIFF = "tiff"
    DM = "dm"
