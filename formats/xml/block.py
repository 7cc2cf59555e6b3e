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

import re

import numpy as np

from . import codec as xml_codec
from formats.catalog import StreamSpec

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


def _decode_group(arr: np.ndarray, size: int, spec: StreamSpec, idx: np.ndarray,
                  times: tuple[np.ndarray, np.ndarray, np.ndarray], values: np.ndarray) -> np.ndarray:
    """Decode equal-length lines with ``size`` bytes of fixed-width values; return which were."""
    n, length = arr.shape
    start = length - len(_TAIL) - size
    none = np.zeros(n, dtype=bool)
    m = _HEAD.fullmatch(arr[0, : max(start, 0)].tobytes())
    if m is None:
        return none
    t, q, r = times
    (t0, t1), (q0, q1) = m.span(1), m.span(2)
    r0, r1 = m.span(3) if m.group(3) is not None else (q1, q1)
    cols = np.r_[0:t0, t1:q0, q1:r0, r1:start]
    good = (arr[:, cols] == arr[0, cols]).all(axis=1)
    good &= (arr[:, length - len(_TAIL):] == _TAIL).all(axis=1)
    tv, t_ok = _digits(arr[:, t0:t1])
    qv, q_ok = _digits(arr[:, q0:q1])
    rv, r_ok = _digits(arr[:, r0:r1]) if r1 > r0 else (tv, t_ok)
    good &= t_ok & q_ok & r_ok
    vals, bad = xml_codec.decode_fixed(np.ascontiguousarray(arr[:, start : start + size]), spec.width, spec.dtype)
    good &= ~bad
    if good.all():
        t[idx], q[idx], r[idx], values[idx] = tv, qv, rv, vals
    else:
        sel = idx[good]
        t[sel], q[sel], r[sel], values[sel] = tv[good], qv[good], rv[good], vals[good]
    return good


def _digits(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int64 of rows of ASCII digits (at most 19), and which rows were valid."""
    dig = d - np.uint8(48)  # non-digits wrap around to values above 9
    good = (dig <= 9).all(axis=1)
    acc = np.zeros(len(d), dtype=np.uint64)
    for j in range(d.shape[1]):
        acc *= np.uint64(10)
        acc += dig[:, j]
    if d.shape[1] == 19:
        good &= acc <= _INT64_MAX
    return acc.astype(np.int64), good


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
        one = xml_codec.decode_tokens(parse_sample_line(raw[i])[3], spec.width, spec.dtype)
        if one is None:
            ok[i] = False
        else:
            values[i] = one[0]
