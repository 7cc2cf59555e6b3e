"""Decoding many sample lines of one stream at once.

Lines in the writer's layout (``<s k="0" t="..." q="..." r="...">`` +
fixed-width values + ``</s>``; ``r``, the read time, since version 1.1) are
decoded as 2-D byte arrays: lines of equal length are stacked, their structure
is checked column-wise against the first line, and ``t``, ``q``, ``r`` and the
values are computed with numpy. A line without ``r`` was read at ``t``. Any line that does not
fit (another layout, negative numbers, damage) is parsed on its own, and is
reported as damaged only if that fails too.
"""

from __future__ import annotations

import functools
import re

import numpy as np

from formats.catalog import StreamSpec

from . import codec as xml_codec

_HEAD = re.compile(rb'<s k="\d+" t="(\d{1,19})" q="(\d{1,19})"(?: r="(\d{1,19})")?>')
_TAIL = np.frombuffer(b"</s>\n", dtype=np.uint8)
_ATTR = re.compile(rb"""([A-Za-z_][\w.-]*)\s*=\s*(?:"([^"]*)"|'([^']*)')""")
_SAMPLE = re.compile(rb"^\s*<s((?:\s+[A-Za-z_][\w.-]*\s*=\s*(?:\"[^\"]*\"|'[^']*'))*)\s*>([^<]*)</s>\s*$")
_INT64_MAX = np.uint64(2**63 - 1)


def parse_sample_line(line: bytes) -> tuple[bytes, bytes, bytes, bytes, bytes] | None:
    """``(k, t, q, values text, r)`` of one ``<s>`` line in any attribute layout, or None (``r`` is ``t`` when absent)."""
    parts = line.split(b'"', 8)
    if len(parts) >= 7 and parts[0] == b"<s k=" and parts[2] == b" t=" and parts[4] == b" q=":
        if len(parts) == 9 and parts[6] == b" r=":
            r, rest = parts[7], parts[8].rstrip()
        else:
            r, rest = parts[3], b'"'.join(parts[6:]).rstrip()
        if rest.startswith(b">") and rest.endswith(b"</s>") and b"<" not in rest[1:-4]:
            return parts[1], parts[3], parts[5], rest[1:-4], r
    m = _SAMPLE.match(line)
    if m is None:
        return None
    attrs = {k: (v1 if v1 or not v2 else v2) for k, v1, v2 in _ATTR.findall(m.group(1))}
    if not {b"k", b"t", b"q"} <= attrs.keys():
        return None
    t = attrs[b"t"].strip()
    return attrs[b"k"].strip(), t, attrs[b"q"].strip(), m.group(2), attrs.get(b"r", t).strip()


def decode_lines(spec: StreamSpec, raw: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Decode sample lines of ``spec``: ``t_ns``, ``seq``, values (n, width), ``ok`` and ``t_read_ns`` per line."""
    n = len(raw)
    t = np.zeros(n, dtype=np.int64)
    q = np.zeros(n, dtype=np.int64)
    r = np.zeros(n, dtype=np.int64)
    values = np.zeros((n, spec.width), dtype=spec.dtype)
    ok = np.ones(n, dtype=bool)
    slow = np.ones(n, dtype=bool)
    w = xml_codec.field_width(spec.dtype)
    if w is not None and n:
        size = spec.width * (w + 1)
        lens = np.fromiter(map(len, raw), dtype=np.int64, count=n)
        for length in np.unique(lens).tolist():
            idx = np.flatnonzero(lens == length)
            group = raw if len(idx) == n else [raw[i] for i in idx.tolist()]
            arr = np.frombuffer(b"".join(group), dtype=np.uint8).reshape(len(idx), length)
            good = _decode_group(arr, size, spec, idx, (t, q, r), values)
            slow[idx[good]] = False
    if slow.any():
        _decode_each(spec, raw, np.flatnonzero(slow).tolist(), (t, q, r), values, ok)
    return t, q, values, ok, r


def decode_run(rows: np.ndarray, spec: StreamSpec,
               out: np.ndarray | None = None) -> tuple[int, tuple[np.ndarray, ...]]:
    """Decode the leading lines of ``rows`` that are in the writer's layout.

    ``rows`` is (n, length) uint8, one whole line (newline included) per row; rows may be
    strided views into a larger buffer. Returns how many leading lines decoded and their
    ``(t_ns, seq, values (n, width), t_read_ns)``; the line after them (if any) did not.
    The values go into ``out`` ((n, width)) when it is given (uint8 streams).
    """
    w = xml_codec.field_width(spec.dtype)
    got = _group(rows, spec.width * (w + 1), spec, out) if w is not None and len(rows) else None
    if got is None:
        return 0, ()
    good, arrays = got
    n = len(good) if good.all() else int(np.argmin(good))
    return n, tuple(a[:n] for a in arrays)


def _decode_group(arr: np.ndarray, size: int, spec: StreamSpec, idx: np.ndarray,
                  times: tuple[np.ndarray, np.ndarray, np.ndarray], values: np.ndarray) -> np.ndarray:
    """Decode equal-length lines with ``size`` bytes of fixed-width values; return which were."""
    got = _group(arr, size, spec)
    if got is None:
        return np.zeros(len(arr), dtype=bool)
    good, (tv, qv, vals, rv) = got
    t, q, r = times
    if good.all():
        t[idx], q[idx], r[idx], values[idx] = tv, qv, rv, vals
    else:
        sel = idx[good]
        t[sel], q[sel], r[sel], values[sel] = tv[good], qv[good], rv[good], vals[good]
    return good


def _group(arr: np.ndarray, size: int, spec: StreamSpec,
           out: np.ndarray | None = None) -> tuple[np.ndarray, tuple[np.ndarray, ...]] | None:
    """Which of the equal-length lines ``arr`` are in the first one's layout, and all of their
    ``(t, q, values, r)`` (garbage in the rows that are not); None if the first line is not."""
    n, length = arr.shape
    start = length - len(_TAIL) - size
    m = _HEAD.fullmatch(arr[0, : max(start, 0)].tobytes())
    if m is None:
        return None
    (t0, t1), (q0, q1) = m.span(1), m.span(2)
    r0, r1 = m.span(3) if m.group(3) is not None else (q1, q1)
    cols = _fixed_columns(length, start, (t0, t1, q0, q1, r0, r1))
    good = (arr[:, cols] == arr[0, cols]).all(axis=1)
    good &= (arr[0, length - len(_TAIL):] == _TAIL).all()
    spans = [(t0, t1), (q0, q1)] + ([(r0, r1)] if r1 > r0 else [])
    nums, nums_ok = _numbers(arr, spans)
    good &= nums_ok
    tv, qv = nums[:, 0], nums[:, 1]
    rv = nums[:, 2] if r1 > r0 else tv
    vals, bad = xml_codec.decode_fixed(arr[:, start : start + size], spec.width, spec.dtype, out)
    good &= ~bad
    return good, (tv, qv, vals, rv)


@functools.lru_cache(maxsize=256)
def _fixed_columns(length: int, start: int, spans: tuple[int, ...]) -> np.ndarray:
    """The columns of a line's layout that are the same in every line of it (all but the numbers and values)."""
    t0, t1, q0, q1, r0, r1 = spans
    cols = np.r_[0:t0, t1:q0, q1:r0, r1:start, length - len(_TAIL) : length]
    cols.flags.writeable = False  # shared by every call with this layout
    return cols


@functools.lru_cache(maxsize=256)
def _number_weights(spans: tuple[tuple[int, int], ...]) -> tuple[np.ndarray, np.ndarray]:
    """The columns of the digits in ``spans`` and the weights that sum them per number: a
    number = its leading digits * 10**9 + its last 9 digits, both sums exact in float64."""
    cols = np.concatenate([np.arange(a, b) for a, b in spans])
    weights = np.zeros((len(cols), 2 * len(spans)))
    pos = 0
    for k, (a, b) in enumerate(spans):
        for j in range(b - a):
            power = b - a - 1 - j
            weights[pos + j, 2 * k + (power < 9)] = 10.0 ** (power - 9 if power >= 9 else power)
        pos += b - a
    return cols, weights


def _numbers(arr: np.ndarray, spans: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """int64 of the decimal digits in columns ``spans`` of every row (one result column per
    span, at most 19 digits each), and which rows hold only digits, in range."""
    cols, weights = _number_weights(tuple(spans))
    dig = arr[:, cols] - np.uint8(48)  # non-digits wrap around to values above 9
    good = (dig <= 9).all(axis=1)
    parts = (dig.astype(np.float64) @ weights).astype(np.uint64)  # cast first: a float64 product runs in BLAS
    acc = parts[:, 0::2] * np.uint64(10**9) + parts[:, 1::2]
    for k, (a, b) in enumerate(spans):
        if b - a == 19:
            good &= acc[:, k] <= _INT64_MAX
    return acc.astype(np.int64), good  # type: ignore[return-value]  # numpy stubs: all(axis=1) of 2-d is an array


def _int64(text: bytes) -> int | None:
    digits = text[1:] if text[:1] == b"-" else text
    if not digits.isdigit():
        return None
    v = int(text)
    return v if -(2**63) <= v < 2**63 else None


def _decode_each(spec: StreamSpec, raw: list[bytes], idx: list[int],
                 times: tuple[np.ndarray, np.ndarray, np.ndarray], values: np.ndarray, ok: np.ndarray) -> None:
    """Decode lines one by one (values of all of them still in one numpy call)."""
    t, q, r = times
    rows: list[int] = []
    flat: list[bytes] = []
    for i in idx:
        parsed = parse_sample_line(raw[i])
        ti = qi = ri = None
        tokens: list[bytes] = []
        if parsed is not None:
            ti, qi, tokens, ri = _int64(parsed[1]), _int64(parsed[2]), parsed[3].split(), _int64(parsed[4])
        if ti is None or qi is None or ri is None or len(tokens) != spec.width:
            ok[i] = False
            continue
        t[i], q[i], r[i] = ti, qi, ri
        rows.append(i)
        flat.extend(tokens)
    if not rows:
        return
    block = xml_codec.decode_token_block(flat, len(rows), spec.width, spec.dtype)
    if block is not None:
        values[rows] = block
        return
    for i in rows:  # some value is invalid: find which lines
        parsed = parse_sample_line(raw[i])
        assert parsed is not None  # only lines that parsed above are in rows
        one = xml_codec.decode_tokens(parsed[3], spec.width, spec.dtype)
        if one is None:
            ok[i] = False
        else:
            values[i] = one[0]
