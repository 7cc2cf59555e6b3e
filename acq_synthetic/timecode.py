"""A machine-readable timecode burned into a picture: its true instant and frame number.

Two rows of 64 black/white blocks along the bottom of the picture carry 128 bits:
``t_ns`` (int64), ``seq`` (uint32) and the CRC-32 of those 12 bytes, most
significant bit first. Blocks are ``BLOCK_H`` pixels high and a 64th of the
width wide, so they survive JPEG compression; the CRC tells a misread.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

BITS_PER_ROW = 64
ROWS = 2
BLOCK_H = 8  # pixels per row of blocks
MIN_WIDTH = 256  # blocks of 4 pixels at least
_PACK = struct.Struct(">qI")


class TimecodeError(ValueError):
    """No valid timecode in the picture (a misread block fails the CRC)."""


def _bits(t_ns: int, seq: int) -> np.ndarray:
    raw = _PACK.pack(int(t_ns), int(seq) & 0xFFFFFFFF)
    raw += struct.pack(">I", zlib.crc32(raw))
    return np.unpackbits(np.frombuffer(raw, dtype=np.uint8))


def band_height() -> int:
    return ROWS * BLOCK_H


def burn(img: np.ndarray, t_ns: int, seq: int, *, high: int = 255) -> np.ndarray:
    """Write the timecode into the bottom rows of ``img`` (H x W or H x W x C), in place."""
    h, w = img.shape[:2]
    if w < MIN_WIDTH or h < 4 * band_height():
        raise ValueError(f"picture {w}x{h} too small for the timecode (at least {MIN_WIDTH} wide)")
    bits = _bits(t_ns, seq).reshape(ROWS, BITS_PER_ROW)
    bw = w // BITS_PER_ROW
    for r in range(ROWS):
        y0 = h - band_height() + r * BLOCK_H
        row = np.repeat(bits[r].astype(img.dtype) * img.dtype.type(high), bw)
        img[y0 : y0 + BLOCK_H, : len(row)] = row[:, None] if img.ndim == 3 else row
        img[y0 : y0 + BLOCK_H, len(row) :] = 0
    return img


def read(img: np.ndarray, *, high: int = 255) -> tuple[int, int]:
    """``(t_ns, seq)`` of the timecode in ``img`` (decoded picture, grey or colour)."""
    grey = img.astype(np.float64) if img.ndim == 2 else img.astype(np.float64).mean(axis=2)
    h, w = grey.shape
    bw = w // BITS_PER_ROW
    bits = []
    for r in range(ROWS):
        yc = h - band_height() + r * BLOCK_H + BLOCK_H // 2
        band = grey[yc - 1 : yc + 2, : bw * BITS_PER_ROW].reshape(3, BITS_PER_ROW, bw)
        centre = band[:, :, max(0, bw // 2 - 1) : bw // 2 + 1].mean(axis=(0, 2))
        bits.append(centre > high / 2)
    raw = np.packbits(np.concatenate(bits).astype(np.uint8)).tobytes()
    if zlib.crc32(raw[:12]) != struct.unpack(">I", raw[12:])[0]:
        raise TimecodeError("timecode CRC does not match (blocks misread)")
    t_ns, seq = _PACK.unpack(raw[:12])
    return t_ns, seq
