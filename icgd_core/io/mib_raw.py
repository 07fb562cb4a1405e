"""Merlin raw-mode frames (pixel depth ``R64``): the chips' counter words, unscrambled.

In raw mode the Medipix3 readout is written as it leaves the chips, in 64-bit words,
big-endian, the pixels of each word in reverse order:

- 1-bit counters: 64 pixels per word, one bit each; pixel ``j`` of a word is bit ``j`` of the
  word read as a big-endian 64-bit integer.
- 6-bit counters: one byte per pixel, 8 pixels per word, in reverse order within the word.
- 12-bit counters: one big-endian 16-bit value per pixel, 4 per word, reversed within it.
- 24-bit counters: two 12-bit frames one after the other (each laid out as above), the first
  holding the 12 most significant bits: ``value = first << 12 | second``.

A single chip's frame is its rows one after the other. A quad (``2x2``) frame of
``2R × 2W`` pixels is written as ``R`` rows, each the four chips' rows of ``W`` pixels side
by side: the fourth segment of each row belongs to the top-left quadrant and the third to the
top-right, as read; the second and the first to the bottom-left and bottom-right quadrants,
each turned by 180° (flipped in y and x).
The width of one chip's row must fill whole 64-bit words.
"""

import numpy as np

from icgd_core.io.errors import DatasetError

__all__ = [
    "RAW_COUNTER_DEPTHS",
    "check_raw_layout",
    "decode_raw",
    "raw_dtype",
    "raw_payload_bytes",
]

RAW_COUNTER_DEPTHS = (1, 6, 12, 24)
_STORED_BITS = {1: 1, 6: 8, 12: 16, 24: 32}
"""Bits each pixel takes in the file (24-bit: two 16-bit halves)."""
_OUT_DTYPE = {1: np.uint8, 6: np.uint8, 12: np.uint16, 24: np.uint32}


def raw_payload_bytes(depth_bits: int, height: int, width: int) -> int:
    """Bytes of one raw frame's pixels (after its header)."""
    return height * width * _STORED_BITS[depth_bits] // 8


def raw_dtype(depth_bits: int) -> np.dtype:
    """The dtype of decoded frames of counter depth ``depth_bits``."""
    return np.dtype(_OUT_DTYPE[depth_bits])


def check_raw_layout(
    depth_bits: int, height: int, width: int, layout: str, *, where: str, path: str
) -> None:
    """Refuse a raw layout this decoder cannot unscramble, naming the fix."""
    if depth_bits not in RAW_COUNTER_DEPTHS:
        raise DatasetError(
            f"{where}: raw frames of counter depth {depth_bits} bits: Merlin writes 1, 6, 12 or "
            "24; the header is corrupt",
            path=path,
        )
    chip_width = width // 2 if layout == "2x2" else width
    if layout not in ("1x1", "2x2"):
        raise DatasetError(
            f"{where}: raw frames in layout '{layout}' are recognised but not supported (only "
            "a single chip, 1x1, and the quad, 2x2, are unscrambled); record in a processed "
            "mode (U08/U16/U32) or convert the file with the Merlin software",
            path=path,
        )
    if layout == "2x2" and (height % 2 or width % 2):
        raise DatasetError(
            f"{where}: a 2x2 quad frame of {height}×{width} pixels cannot be split into four "
            "chips; the header is corrupt",
            path=path,
        )
    if (chip_width * _STORED_BITS[depth_bits]) % 64:
        raise DatasetError(
            f"{where}: a chip row of {chip_width} pixels at {depth_bits} bits does not fill "
            "whole 64-bit raw words; the header is corrupt",
            path=path,
        )


def _unswap(payload: np.ndarray, depth_bits: int) -> np.ndarray:
    """``(n, bytes)`` uint8 → ``(n, pixels)`` in stream order, words unscrambled."""
    n = payload.shape[0]
    if depth_bits == 1:
        words = payload.reshape(n, -1, 8)[:, :, ::-1]
        return np.unpackbits(words, axis=-1, bitorder="little").reshape(n, -1)
    if depth_bits == 6:
        return payload.reshape(n, -1, 8)[:, :, ::-1].reshape(n, -1)
    if depth_bits == 12:
        values = payload.view(">u2").reshape(n, -1, 4)[:, :, ::-1]
        return values.reshape(n, -1).astype(np.uint16)
    if depth_bits == 24:
        half = payload.shape[1] // 2
        high = _unswap(np.ascontiguousarray(payload[:, :half]), 12).astype(np.uint32)
        low = _unswap(np.ascontiguousarray(payload[:, half:]), 12).astype(np.uint32)
        return (high << 12) | low
    raise ValueError(f"counter depth {depth_bits}")


def decode_raw(
    payload: np.ndarray, depth_bits: int, height: int, width: int, layout: str
) -> np.ndarray:
    """Frames ``(n, height, width)`` from raw payloads ``(n, bytes)`` (uint8)."""
    n = payload.shape[0]
    stream = _unswap(np.ascontiguousarray(payload), depth_bits).astype(_OUT_DTYPE[depth_bits])
    if layout == "1x1":
        return stream.reshape(n, height, width)
    if layout == "2x2":
        rows, chip = height // 2, width // 2
        chips = stream.reshape(n, rows, 4, chip)
        out = np.empty((n, height, width), dtype=stream.dtype)
        out[:, :rows, :chip] = chips[:, :, 3]
        out[:, :rows, chip:] = chips[:, :, 2]
        out[:, rows:, :chip] = chips[:, ::-1, 1, ::-1]
        out[:, rows:, chip:] = chips[:, ::-1, 0, ::-1]
        return out
    raise ValueError(f"layout {layout}")
