"""The device side of a command link: command lines split from the bytes, each answered by one frame."""

from __future__ import annotations

from collections.abc import Callable

from acq_wire.framing import MAX_LINE, FrameFormat, split_command


class CommandReader:
    """Device side: split incoming bytes into command lines (LF or CR ends a line).

    An over-long line comes out as ``None`` so the device can answer an error.
    """

    def __init__(self, max_line: int = MAX_LINE) -> None:
        self.max_line = max_line
        self._buf = bytearray()
        self._overflow = False

    def feed(self, data: bytes) -> list[str | None]:
        out: list[str | None] = []
        buf = self._buf
        buf += data.replace(b"\r", b"\n")
        while (i := buf.find(b"\n")) >= 0:
            line, self._buf = bytes(buf[:i]), buf[i + 1 :]
            buf = self._buf
            if self._overflow or len(line) > self.max_line:
                self._overflow = False
                out.append(None)
            elif line.strip():
                out.append(line.decode("ascii", "replace").strip())
        if len(buf) > self.max_line:
            buf.clear()
            self._overflow = True
        return out


class CommandServer:
    """Device side of the commands: every line gets one ``R`` or ``E`` frame.

    For a simulator or bridge with ``fmt``, ``send``, ``commands`` (the lines
    received) and ``_reader`` (a :class:`CommandReader`). Verb ``X`` is
    answered by a method ``_cmd_x(args) -> reply text``; a ``ValueError`` or
    ``IndexError`` it raises is answered ``bad value: ...``.
    """

    # What the host class gives the mixin (annotations only: the host sets or defines them).
    fmt: FrameFormat
    send: Callable[[bytes], None]
    commands: list[str]
    _reader: CommandReader

    def on_bytes(self, data: bytes) -> None:
        for line in self._reader.feed(data):
            self.send(self.answer(line))

    def answer(self, line: str | None) -> bytes:
        """The reply frame to one command line (``None``: a line that was too long)."""
        if line is None:
            return self.fmt.encode_error("?", "line too long")
        self.commands.append(line)
        verb, args = split_command(line)
        handler = getattr(self, "_cmd_" + verb.lower(), None) if verb.isalpha() else None
        if handler is None:
            return self.fmt.encode_error(verb, "unknown command")
        try:
            return self.fmt.encode_reply(verb, handler(args) or "")
        except (ValueError, IndexError) as exc:
            return self.fmt.encode_error(verb, f"bad value: {exc}")
