"""Header, clock, event, checksum and footer elements of the XML format: text out, objects in.

The writer emits these as text (so the layout is exactly one element per line
in the body); the reader parses them with lxml. Free-form dictionaries
(``config``, clock ``fields``) are carried as JSON text inside their element.
"""

from __future__ import annotations

import json
import re
import zlib
from typing import Any

from lxml import etree

from formats.catalog import StreamSpec, stream
from formats.meta import ClockRecord, Event, Footer, Header, StreamStats

NAMESPACE = "urn:handle-acq:recording:1"
MAJOR_VERSION = 1
_NS = "{%s}" % NAMESPACE

# XML 1.0 cannot carry these characters at all, not even as references.
_INVALID_XML = re.compile("[^\u0009\u000a\u000d\u0020-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")


def esc(value: Any) -> str:
    """Text escaped for element content or a double-quoted attribute."""
    s = _INVALID_XML.sub("\ufffd", str(value))
    return (
        s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
        .replace('"', "&quot;").replace("\n", "&#10;").replace("\r", "&#13;").replace("\t", "&#9;")
    )


def esc_text(value: Any) -> str:
    """Text escaped for element content (quotes stay readable; line breaks become references)."""
    s = _INVALID_XML.sub("\ufffd", str(value))
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace("\n", "&#10;").replace("\r", "&#13;")


def _json(value: Any) -> str:
    # ensure_ascii keeps every character XML-safe (controls become \u escapes)
    return esc_text(json.dumps(value, ensure_ascii=True, sort_keys=True, default=str))


def _attrs(pairs: list[tuple[str, Any]]) -> str:
    return "".join(f' {k}="{esc(v)}"' for k, v in pairs if v is not None)


def _num(x: float) -> str:
    return repr(float(x))


# -- writing ----------------------------------------------------------------------
def root_open(version: str) -> str:
    return f'<?xml version="1.0" encoding="UTF-8"?>\n<recording xmlns="{NAMESPACE}" version="{esc(version)}">\n'


def stream_element(index: int, spec: StreamSpec) -> str:
    attrs = _attrs([
        ("id", index), ("name", spec.name), ("dtype", spec.dtype.name),
        ("shape", " ".join(str(d) for d in spec.shape)), ("units", spec.units),
        ("rate_hz", _num(spec.rate_hz)), ("max_rate_hz", _num(spec.max_rate_hz)),
    ])
    return f"    <stream{attrs}>\n      <channels>{esc_text(' '.join(spec.channels))}</channels>\n    </stream>\n"


def header_text(h: Header) -> str:
    attrs = _attrs([
        ("device", h.device), ("client_id", h.client_id), ("session_id", h.session_id),
        ("run_id", h.run_id), ("host", h.host), ("created_ns", int(h.created_ns)),
    ])
    items = "".join(f'    <item key="{esc(k)}">{esc_text(v)}</item>\n' for k, v in h.device_info.items())
    streams = "".join(stream_element(i, stream(n)) for i, n in enumerate(h.streams))
    return (
        f"<header{attrs}>\n  <device_info>\n{items}  </device_info>\n"
        f"  <config>{_json(h.config)}</config>\n  <streams>\n{streams}  </streams>\n</header>\n"
    )


def clock_text(r: ClockRecord) -> str:
    attrs = _attrs([
        ("kind", r.kind), ("t_ns", int(r.t_ns)), ("phase", r.phase),
        ("offset_ns", None if r.offset_ns is None else int(r.offset_ns)),
        ("delay_ns", None if r.delay_ns is None else int(r.delay_ns)),
        ("error_ns", None if r.error_ns is None else int(r.error_ns)),
    ])
    return f"<clock{attrs}>{_json(r.fields)}</clock>\n"


def footer_text(f: Footer) -> str:
    attrs = _attrs([
        ("closed", f.closed), ("reason", f.reason), ("dropped", int(f.dropped)),
        ("parse_errors", int(f.parse_errors)),
        ("rejected", " ".join(f"{k}:{int(v)}" for k, v in sorted(f.rejected.items())) or None),
        ("closed_ns", int(f.closed_ns)),
        ("events", int(f.events)), ("outage_ns", int(f.outage_ns)),
    ])
    rows = "".join(
        "  <stream"
        + _attrs([("name", name), ("count", s.count), ("first_t_ns", s.first_t_ns), ("last_t_ns", s.last_t_ns)])
        + "/>\n"
        for name, s in f.streams.items()
    )
    return f"<footer{attrs}>\n{rows}</footer>\n"


ROOT_CLOSE = b"</recording>\n"


def event_text(e: Event) -> str:
    attrs = _attrs([
        ("t_ns", int(e.t_ns)), ("kind", e.kind), ("end_ns", None if e.end_ns is None else int(e.end_ns)),
        ("stream", e.stream or None), ("detail", json.dumps(e.detail, sort_keys=True) if e.detail else None),
    ])
    return f"<event{attrs}>{esc_text(e.text)}</event>\n"


# What a checksum covers: every non-blank line without the white space around it, plus a
# newline. So a file re-indented by an XML tool (xmllint --format) still checks; any other
# change of a line's bytes does not.
_INDENT = re.compile(rb"^[ \t]+", re.M)


def canonical_crc(lines: list[bytes]) -> tuple[int, int]:
    """CRC-32 and count of ``lines`` in the checksummed form (the reader's side)."""
    crc, n = 0, 0
    for line in lines:
        content = line.strip()
        if content:
            crc = zlib.crc32(content + b"\n", crc)
            n += 1
    return crc, n


def seal(data: bytes) -> bytes:
    """The ``<sum>`` line that seals ``data``, whole lines as this writer writes them
    (no trailing white space, no blank lines; only the header is indented)."""
    canon = _INDENT.sub(b"", data)
    return b'<sum n="%d" crc="%08x"/>\n' % (canon.count(b"\n"), zlib.crc32(canon))


# -- reading ----------------------------------------------------------------------
def local(tag: Any) -> str:
    return etree.QName(tag).localname if isinstance(tag, str) else ""


def _opt_int(el: etree._Element, name: str) -> int | None:
    v = el.get(name)
    return None if v is None else int(v)


def parse_header(root: etree._Element) -> tuple[Header, list[tuple[str, str, str, tuple[int, ...]]]]:
    """Header and declared ``(id, name, dtype, shape)`` per stream from the root element."""
    h = next((c for c in root if local(c.tag) == "header"), None)
    if h is None:
        raise ValueError("no <header> element")
    info = {}
    config: dict[str, Any] = {}
    declared: list[tuple[str, str, str, tuple[int, ...]]] = []
    for child in h:
        name = local(child.tag)
        if name == "device_info":
            info = {i.get("key", ""): i.text or "" for i in child if local(i.tag) == "item"}
        elif name == "config":
            config = json.loads(child.text or "{}")
        elif name == "streams":
            for s in child:
                if local(s.tag) == "stream":
                    shape = tuple(int(d) for d in (s.get("shape") or "").split())
                    declared.append((s.get("id", ""), s.get("name", ""), s.get("dtype", ""), shape))
    header = Header(
        device=h.get("device", ""),
        streams=[d[1] for d in declared],
        client_id=h.get("client_id", ""),
        session_id=h.get("session_id", ""),
        run_id=h.get("run_id", ""),
        device_info=info,
        config=config,
        host=h.get("host", ""),
        created_ns=int(h.get("created_ns", "0")),
        format_version=root.get("version", ""),
    )
    return header, declared


def parse_clock(el: etree._Element) -> ClockRecord:
    return ClockRecord(
        kind=el.get("kind", ""),
        t_ns=int(el.get("t_ns", "0")),
        phase=el.get("phase", "run"),
        offset_ns=_opt_int(el, "offset_ns"),
        delay_ns=_opt_int(el, "delay_ns"),
        error_ns=_opt_int(el, "error_ns"),
        fields=json.loads(el.text or "{}"),
    )


def parse_rejected(text: str) -> dict[str, int]:
    """The footer's ``rejected`` attribute, ``reason:count`` words, as a dict."""
    out: dict[str, int] = {}
    for word in text.split():
        key, _, n = word.rpartition(":")
        if key and n.isdigit():
            out[key] = int(n)
    return out


def parse_footer(el: etree._Element) -> Footer:
    streams = {
        s.get("name", ""): StreamStats(int(s.get("count", "0")), _opt_int(s, "first_t_ns"), _opt_int(s, "last_t_ns"))
        for s in el
        if local(s.tag) == "stream"
    }
    return Footer(
        streams=streams,
        dropped=int(el.get("dropped", "0")),
        parse_errors=int(el.get("parse_errors", "0")),
        rejected=parse_rejected(el.get("rejected", "")),
        closed=el.get("closed", ""),
        reason=el.get("reason", ""),
        closed_ns=int(el.get("closed_ns", "0")),
        events=int(el.get("events", "0")),
        outage_ns=int(el.get("outage_ns", "0")),
    )


def parse_event(el: etree._Element) -> Event:
    detail = el.get("detail")
    return Event(
        t_ns=int(el.get("t_ns", "")),
        kind=el.get("kind", ""),
        end_ns=_opt_int(el, "end_ns"),
        stream=el.get("stream", ""),
        text=el.text or "",
        detail=json.loads(detail) if detail else {},
    )


_SUM = re.compile(rb'<sum n="(\d+)" crc="([0-9a-f]{8})"/>\s*$')


def parse_sum(line: bytes) -> tuple[int, int] | None:
    """``(lines, crc)`` of a checksum line, or None if it is not one (or damaged)."""
    m = _SUM.match(line.strip())
    return (int(m.group(1)), int(m.group(2), 16)) if m else None
