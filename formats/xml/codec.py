"""Block-at-a-time text encoding of sample values for the XML format.

Values of one sample are written as decimal numbers, each preceded by one
space. Unsigned integers are right-aligned in a fixed-width field (3 digits
for uint8, 5 for uint16, 10 for uint32), so a block of samples encodes with a
table lookup and decodes with byte arithmetic on a 2-D array, without Python
work per value. float32 values are written with 9 significant digits (enough
to give back the same float32; float64 with 17), ``NaN``, ``INF`` and ``-INF``.

Readers accept any whitespace-separated decimal text; the fixed-width layout
only selects the fast path.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import numpy as np

# Field width (digits) of each unsigned integer dtype's fixed-width layout.
INT_FIELD = {np.dtype(np.uint8): 3, np.dtype(np.uint16): 5, np.dtype(np.uint32): 10}
_SPACE = 32
_ZERO = 48
_BAD = 0xFF


def field_width(dtype: np.dtype) -> int | None:
    """Digits of ``dtype``'s fixed-width field, or None for free-form (floats)."""
    return INT_FIELD.get(np.dtype(dtype))


# -- encoding -------------------------------------------------------------------
@lru_cache(maxsize=None)
def _int_table(w: int, n: int) -> np.ndarray:
    """' ' + right-aligned decimal of every value < n, one (w + 1)-byte item each."""
    return np.frombuffer(_format_ints(np.arange(n, dtype=np.uint64), w).tobytes(), dtype=f"V{w + 1}")


def _format_ints(v: np.ndarray, w: int) -> np.ndarray:
    powers = np.uint64(10) ** np.arange(w - 1, -1, -1, dtype=np.uint64)
    digits = (v[:, None] // powers[None, :]) % np.uint64(10)
    shown = np.maximum.accumulate(digits != 0, axis=1)
    shown[:, -1] = True
    out = np.full((len(v), w + 1), _SPACE, dtype=np.uint8)
    out[:, 1:] = np.where(shown, digits.astype(np.uint8) + _ZERO, _SPACE)
    return out


def encode_payloads(values: np.ndarray) -> list[bytes]:
    """Text of each sample's values (one bytes object per sample)."""
    n = len(values)
    flat = values.reshape(n, -1)
    w = field_width(values.dtype)
    if w is not None:
        if values.dtype.itemsize <= 2:
            text = _int_table(w, 1 << (8 * values.dtype.itemsize)).take(flat)
        else:
            text = _format_ints(flat.reshape(-1).astype(np.uint64), w).reshape(n, -1, w + 1)
        big = text.tobytes()
        step = len(big) // n if n else 0
        return [big[i : i + step] for i in range(0, len(big), step)] if n else []
    if values.dtype.kind == "f":
        fmt = (" %.9g" if values.dtype.itemsize <= 4 else " %.17g") * flat.shape[1]  # digits that give the value back
        rows = flat.astype(np.float64).tolist()
        out = []
        for row in rows:
            s = fmt % tuple(row)
            if "n" in s:  # nan / inf only: digits and exponents never contain 'n'
                s = s.replace("nan", "NaN").replace("inf", "INF")
            out.append(s.encode("ascii"))
        return out
    fmt = " %d" * flat.shape[1]
    return [(fmt % tuple(row)).encode("ascii") for row in flat.tolist()]


# -- decoding -------------------------------------------------------------------
@lru_cache(maxsize=None)
def _digit_table() -> np.ndarray:
    t = np.full(256, _BAD, dtype=np.uint8)
    t[_ZERO : _ZERO + 10] = np.arange(10, dtype=np.uint8)
    t[_SPACE] = 0
    return t


def decode_fixed(text: np.ndarray, width: int, dtype: np.dtype,
                 out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Decode fixed-width payloads: ``text`` is a (n_lines, bytes) uint8 array (rows may be
    strided). uint8 values are decoded into ``out`` when it is given.

    Returns ``(values (n_lines, width), bad)`` where ``bad`` flags the lines
    whose text is not valid fixed-width decimal or out of the dtype's range.
    """
    dtype = np.dtype(dtype)
    w = INT_FIELD[dtype]
    if w == 3:
        return decode_u8_rows(text, width, out)
    n_lines = len(text)
    flat = np.ascontiguousarray(text).reshape(-1)
    acc, bad = _decode_pairs(flat, w) if (w + 1) % 2 == 0 else _decode_digits(flat, w)
    bad |= acc > np.iinfo(dtype).max
    bad_lines = bad.reshape(n_lines, width).any(axis=1) if bad.any() else np.zeros(n_lines, dtype=bool)
    values = acc.astype(dtype, copy=False).reshape(n_lines, width)
    return values, bad_lines  # type: ignore[return-value]  # numpy stubs: any(axis=1) of 2-d is an array


_INVALID = np.uint32(1 << 30)
_LEADS_SPACE = 29
_ENDS_DIGIT = 28
_VALUE_MASK = np.uint32((1 << 28) - 1)


@lru_cache(maxsize=None)
def _pair_tables(w: int) -> tuple[np.ndarray, ...]:
    """For each byte pair of a ' ' + w-digit field: a 65536-entry table giving the pair's
    value contribution, or flags: invalid, leads with a space, ends with a digit."""
    lo = np.arange(65536, dtype=np.uint32) & 0xFF  # first byte (little-endian view)
    hi = np.arange(65536, dtype=np.uint32) >> 8
    digit = _digit_table().astype(np.uint32)
    tables = []
    n_pairs = (w + 1) // 2
    for k in range(n_pairs):
        d_lo, d_hi = digit[lo], digit[hi]
        sp_lo, sp_hi = lo == _SPACE, hi == _SPACE
        # field position of each byte: byte 2k is digit index 2k-1 (byte 0 is the separator)
        p_lo, p_hi = 2 * k - 1, 2 * k
        bad = (d_lo == _BAD) | (d_hi == _BAD) | (~sp_lo & sp_hi)
        if k == 0:
            bad |= ~sp_lo
        if k == n_pairs - 1:
            bad |= sp_hi
        val = d_hi * np.uint32(10 ** (w - 1 - p_hi))
        if p_lo >= 0:
            val += d_lo * np.uint32(10 ** (w - 1 - p_lo))  # a space counts 0
        t = np.where(bad, _INVALID, val | (sp_lo.astype(np.uint32) << _LEADS_SPACE)
                     | ((~sp_hi).astype(np.uint32) << _ENDS_DIGIT))
        tables.append(t.astype(np.uint32))
    return tuple(tables)


def _decode_pairs(flat: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Decode with one table lookup per byte pair (fields of odd width)."""
    n_pairs = (w + 1) // 2
    pairs = flat.view("<u2").reshape(-1, n_pairs)
    tables = _pair_tables(w)
    acc = np.zeros(len(pairs), dtype=np.uint32)
    bad = np.zeros(len(pairs), dtype=bool)
    prev = None
    for k in range(n_pairs):
        t = tables[k][pairs[:, k]]
        bad |= (t & _INVALID) != 0
        if prev is not None:
            bad |= ((prev >> np.uint32(_ENDS_DIGIT)) & (t >> np.uint32(_LEADS_SPACE)) & np.uint32(1)) != 0
        acc += t & _VALUE_MASK
        prev = t
    return acc, bad


@lru_cache(maxsize=None)
def _u8_fields() -> np.ndarray:
    """The writer's field of every uint8 value, ' ' + 3 right-aligned characters, as one little-endian uint32."""
    return np.frombuffer(_int_table(3, 256).tobytes(), dtype="<u4")


_NIBBLES = np.uint32(0x0F0F0F00)
# (d1 << 8 | d2 << 16 | d3 << 24) * _WEIGHTS has 100*d1 + 10*d2 + d3 (mod 256) in its top byte;
# the other partial products stay below bit 24 or overflow out of 32 bits
_WEIGHTS = np.uint32(100 << 16 | 10 << 8 | 1)
_U8_STEP = 1 << 15  # fields per pass: the temporaries stay in the CPU cache
_halves: ThreadPoolExecutor | None = None


def _helper() -> ThreadPoolExecutor:
    """The thread that decodes second halves (made anew in a forked child, which has no threads)."""
    global _halves
    if _halves is None:
        _halves = ThreadPoolExecutor(max_workers=1, thread_name_prefix="xml-decode")
    return _halves


def _forget_helper() -> None:
    global _halves
    _halves = None


os.register_at_fork(after_in_child=_forget_helper)
_PARALLEL_FIELDS = 1 << 17  # from this size the rows are shared with the helper thread (when it is used)
# The file is read, and load()'s output mapped in, by two other threads: with only two CPUs they
# take the second one, and a helper decoding too makes an import slower and costs more CPU
# (docs/results/bench_import.md). So the helper only decodes where at least three CPUs are usable.
_HELPER_CPUS = 3


def _use_helper() -> bool:
    return len(os.sched_getaffinity(0)) >= _HELPER_CPUS


def decode_u8_rows(text: np.ndarray, width: int, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Decode rows of ``width`` ' ' + 3-digit fields: ``text`` is (n_lines, 4 * width) uint8,
    rows may be strided. Returns ``(values (n_lines, width) uint8, bad)``, ``bad`` flagging
    the lines with a field that is not the writer's text of a value up to 255 (``values`` is
    ``out`` when given; the values of flagged lines are garbage).

    Each 4-byte field is one little-endian uint32. Its value is digit arithmetic on the low
    nibbles (a space's is 0, like a leading zero's), and the field is valid exactly when it
    equals the writer's text of that value. Large blocks are shared with a helper thread
    (numpy releases the GIL) where at least three CPUs are usable: both take the next rows
    from one counter, so a thread that gets less of the CPU does less of the work.
    """
    n = len(text)
    values = np.empty((n, width), dtype=np.uint8) if out is None else out
    bad = np.zeros(n, dtype=bool)
    starts = iter(range(0, n, max(1, _U8_STEP // width)))  # next() is atomic under the GIL
    if n * width >= _PARALLEL_FIELDS and _use_helper():
        other = _helper().submit(_u8_rows, text, values, bad, starts)
        _u8_rows(text, values, bad, starts)
        other.result()
    else:
        _u8_rows(text, values, bad, starts)
    return values, bad


def _u8_rows(text: np.ndarray, values: np.ndarray, bad: np.ndarray, starts: Iterator[int]) -> None:
    """Decode the row blocks that start at the rows ``starts`` gives (shared with another thread)."""
    width = values.shape[1]
    rows = max(1, _U8_STEP // width)
    fields = _u8_fields()
    scratch = np.empty((min(len(text), rows), 4 * width), dtype=np.uint8)  # aligned, for the uint32 view
    tmp = np.empty((len(scratch), width), dtype=np.uint32)
    enc = np.empty_like(tmp)
    for i in starts:
        part = text[i : i + rows]
        r = len(part)
        x = scratch[:r]
        np.copyto(x, part)
        x = x.view("<u4")
        t, e = tmp[:r], enc[:r]
        np.bitwise_and(x, _NIBBLES, out=t)
        np.multiply(t, _WEIGHTS, out=t)
        np.right_shift(t, 24, out=t)
        np.copyto(values[i : i + r], t, casting="unsafe")
        np.take(fields, t, out=e, mode="clip")  # every index is below 256; "clip" skips the bounds check
        if not np.array_equal(e, x):
            bad[i : i + r] = (e != x).any(axis=1)


def _decode_digits(flat: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Decode with one table lookup per digit (any field width)."""
    g = flat.reshape(-1, w + 1)
    digits = g[:, 1:]
    space = digits == _SPACE
    bad = g[:, 0] != _SPACE
    bad |= space[:, -1]
    if w > 1:
        # a space may only lead the field: no space right of a digit
        bad |= (space[:, 1:] & ~space[:, :-1]).any(axis=1)
    val = _digit_table()[digits]
    bad |= (val == _BAD).any(axis=1)
    acc = val[:, 0].astype(np.uint64)
    for j in range(1, w):
        acc *= np.uint64(10)
        acc += val[:, j]
    return acc, bad


def decode_tokens(payload: bytes, width: int, dtype: np.dtype) -> np.ndarray | None:
    """Decode one free-form payload; None if it is not ``width`` valid values."""
    tokens = payload.split()
    if len(tokens) != width:
        return None
    return decode_token_block(tokens, 1, width, dtype)


def decode_token_block(tokens: list[bytes], n_lines: int, width: int, dtype: np.dtype) -> np.ndarray | None:
    """Decode ``n_lines * width`` tokens at once; None if any token is invalid."""
    dtype = np.dtype(dtype)
    arr = np.array(tokens, dtype=np.bytes_)
    try:
        if dtype.kind == "f":
            wide = arr.astype(np.float64)
            out = wide.astype(dtype)
            if np.any(np.isinf(out) & np.isfinite(wide)):
                return None
        else:
            wide = arr.astype(np.int64) if dtype.kind == "i" or dtype.itemsize < 8 else arr.astype(np.uint64)
            info = np.iinfo(dtype)
            if wide.size and (wide.min() < info.min or wide.max() > info.max):
                return None
            out = wide.astype(dtype)
    except (ValueError, OverflowError):
        return None
    return out.reshape(n_lines, width)
