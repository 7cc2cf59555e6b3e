"""The instrumented Rubik cube on CAN: its messages (``rubik.dbc`` beside this module), their codecs, sample assembly and bus configuration (docs/can.md).

The driver (:mod:`acq_clients.devices.rubik`) and the simulator
(:mod:`replay.sim_rubik`) both read the same DBC from here.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from acq_common.errors import (
    CubeLayoutError,
    DeviceOpenError,
    MalformedFrame,
    UnsafeInterfaceError,
)
from formats.catalog import DEFAULT_STREAMS, StreamSpec, stream

DBC_PATH = Path(__file__).with_name("rubik.dbc")
DEVICE = "rubik"
DEFAULT_BITRATE = 1_000_000


# Interfaces that would put the cube's frames on a network: never used.
REFUSED_INTERFACES = frozenset({"udp_multicast"})
_EXTENDED = 1 << 31  # key bit for 29-bit ids in the id table
_STRUCT_CODES = {8: "B", 16: "H", 32: "I"}


@dataclass(frozen=True, eq=False)
class CubeMessage:
    """One CAN message of the cube, as the DBC describes it."""

    name: str
    frame_id: int
    is_extended: bool
    length: int
    bit: int  # this message's bit in a cycle's "received" mask
    signals: tuple[str, ...]
    positions: np.ndarray  # flat index in the cube sample, one per signal
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    codec: struct.Struct | None  # fast path, None -> cantools
    message: Any  # cantools.database.can.Message

    @property
    def label(self) -> str:
        return f"{self.name} (0x{self.frame_id:03X})"

    def decode(self, data: bytes) -> tuple[int, ...]:
        """Raw signal values of ``data`` (which must have the DBC length)."""
        if self.codec is not None:
            values = self.codec.unpack(data)
        else:
            decoded = self.message.decode(bytes(data), decode_choices=False)
            values = tuple(int(round(decoded[s])) for s in self.signals)
        for v, lo, hi in zip(values, self.lo, self.hi):
            if v < lo or v > hi:
                raise MalformedFrame(f"{self.label}: value {v} outside [{lo:g}, {hi:g}]")
        return values

    def encode(self, values: Any) -> bytes:
        """The payload carrying ``values`` (one per signal, in DBC order)."""
        if self.codec is not None:
            return self.codec.pack(*(int(v) for v in values))
        return self.message.encode(dict(zip(self.signals, (int(v) for v in values))), strict=True)


def _fast_codec(message: Any) -> struct.Struct | None:
    """A struct for messages of byte-aligned little-endian unsigned raw integers, else None."""
    fmt, pos = "<", 0
    for sig in sorted(message.signals, key=lambda s: s.start):
        code = _STRUCT_CODES.get(sig.length)
        if (
            code is None or sig.byte_order != "little_endian" or sig.is_signed or sig.is_float
            or sig.start % 8 or sig.start // 8 < pos or sig.scale != 1 or sig.offset != 0
        ):
            return None
        fmt += "x" * (sig.start // 8 - pos) + code
        pos = sig.start // 8 + sig.length // 8
    if [s.start for s in message.signals] != sorted(s.start for s in message.signals):
        return None  # struct order must be the DBC's signal order
    codec = struct.Struct(fmt + "x" * (message.length - pos))
    return codec if codec.size == message.length else None


class CubeLayout:
    """The cube's messages and where their values go, built from a DBC.

    A cube sample is a flat uint16 vector: the cube's streams (catalog order)
    concatenated; :meth:`split` turns it into per-stream arrays.
    """

    def __init__(self, messages: list[CubeMessage], specs: tuple[StreamSpec, ...], source: str) -> None:
        self.messages = tuple(messages)
        self.specs = specs
        self.source = source
        self.width = sum(s.width for s in specs)
        self.full_mask = (1 << len(messages)) - 1
        self.by_key = {m.frame_id | (_EXTENDED if m.is_extended else 0): m for m in messages}
        bounds = np.cumsum([0] + [s.width for s in specs])
        self._slices = [(s, slice(int(a), int(b))) for s, a, b in zip(specs, bounds[:-1], bounds[1:])]

    @classmethod
    def from_dbc(cls, path: str | Path | None = None) -> "CubeLayout":
        """Read and check a DBC (the packaged ``rubik.dbc`` by default)."""
        import cantools

        path = Path(path) if path else DBC_PATH
        try:
            db = cantools.database.load_file(str(path), database_format="dbc")
        except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError) as exc:
            raise CubeLayoutError(f"rubik: cannot read DBC {path}: {exc}") from exc
        specs = tuple(stream(n) for n in DEFAULT_STREAMS[DEVICE])
        return cls(_build_messages(db, specs, path), specs, str(path))

    def lookup(self, frame_id: int, is_extended: bool = False) -> CubeMessage | None:
        return self.by_key.get(frame_id | (_EXTENDED if is_extended else 0))

    def split(self, sample: np.ndarray) -> dict[str, np.ndarray]:
        """Per-stream values (catalog shapes) of flat cube samples, shape (..., width)."""
        lead = sample.shape[:-1]
        return {s.name: sample[..., sl].reshape(*lead, *s.shape) for s, sl in self._slices}

    def join(self, values: dict[str, np.ndarray]) -> np.ndarray:
        """Flat cube samples (n, width) from per-stream arrays (n, *shape)."""
        parts = [np.asarray(values[s.name]).reshape(len(values[s.name]), -1) for s, _ in self._slices]
        return np.concatenate(parts, axis=1).astype(np.uint16)

    def encode(self, sample: np.ndarray) -> list[tuple[CubeMessage, bytes]]:
        """The frames of one flat cube sample, in DBC order."""
        return [(m, m.encode(sample[m.positions])) for m in self.messages]


def _build_messages(db: Any, specs: tuple[StreamSpec, ...], path: Path) -> list[CubeMessage]:
    channels: dict[str, int] = {}
    offset = 0
    for spec in specs:
        for i, ch in enumerate(spec.channels):
            channels[f"{spec.signal}_{ch.replace('.', '_')}"] = offset + i
        offset += spec.width
    seen: dict[str, str] = {}
    ids: dict[int, str] = {}
    messages: list[CubeMessage] = []
    for msg in db.messages:
        key = msg.frame_id | (_EXTENDED if msg.is_extended_frame else 0)
        if key in ids:
            raise CubeLayoutError(f"rubik: DBC {path}: messages {ids[key]} and {msg.name} share id 0x{msg.frame_id:X}")
        ids[key] = msg.name
        positions = []
        for sig in msg.signals:
            if sig.name not in channels:
                raise CubeLayoutError(
                    f"rubik: DBC {path}: signal {sig.name} of {msg.name} names no cube channel "
                    f"(expected <stream>_<face>_<channel>, e.g. taxels_green_t0 or accel_red_z)"
                )
            if sig.name in seen:
                raise CubeLayoutError(f"rubik: DBC {path}: signal {sig.name} in both {seen[sig.name]} and {msg.name}")
            seen[sig.name] = msg.name
            positions.append(channels[sig.name])
        spec_lo, spec_hi = specs[0].value_range
        messages.append(CubeMessage(
            name=msg.name, frame_id=msg.frame_id, is_extended=msg.is_extended_frame, length=msg.length,
            bit=1 << len(messages), signals=tuple(s.name for s in msg.signals),
            positions=np.array(positions, dtype=np.intp),
            lo=tuple(spec_lo if s.minimum is None else s.minimum for s in msg.signals),
            hi=tuple(spec_hi if s.maximum is None else s.maximum for s in msg.signals),
            codec=_fast_codec(msg), message=msg,
        ))
    missing = sorted(set(channels) - set(seen), key=channels.__getitem__)
    if missing:
        raise CubeLayoutError(f"rubik: DBC {path}: no signal for {len(missing)} channel(s): {', '.join(missing[:6])}")
    return messages


@functools.lru_cache(maxsize=8)
def load_layout(path: str | None = None) -> CubeLayout:
    """The (cached) layout of a DBC path, the packaged DBC by default."""
    return CubeLayout.from_dbc(path)


class CubeAssembler:
    """Assembles cube samples from CAN frames; counts, never raises, for bad frames.

    ``feed`` returns ``(seq, sample)`` when a frame completes a cube sample.
    ``on_error(reason)`` is called for each malformed frame and
    ``on_incomplete(reason)`` for each abandoned incomplete sample.
    """

    def __init__(
        self,
        layout: CubeLayout,
        *,
        cycle_gap_s: float | None = None,
        on_error: Callable[[str], None] | None = None,
        on_incomplete: Callable[[str], None] | None = None,
    ) -> None:
        self.layout = layout
        self.cycle_gap_s = cycle_gap_s
        self.on_error = on_error
        self.on_incomplete = on_incomplete
        self.parse_errors = 0
        self.incomplete = 0
        self.completed = 0
        self._buf = np.zeros(layout.width, dtype=np.uint16)
        self.reset()

    def reset(self, *, keep_seq: bool = False) -> None:
        """Forget the current cycle; restart the sequence at 0 unless ``keep_seq``."""
        self._mask = 0
        if not keep_seq:
            self._cycle = 0
        self._last_t = 0.0
        self._joined = False  # false until a first cycle ended (listening may start mid-cycle)

    def feed(
        self,
        frame_id: int,
        data: bytes,
        t: float = 0.0,
        *,
        is_extended: bool = False,
        is_error: bool = False,
        is_remote: bool = False,
    ) -> tuple[int, np.ndarray] | None:
        """Take one frame received at time ``t`` (seconds)."""
        try:
            msg, values = self._decode(frame_id, data, is_extended, is_error, is_remote)
        except MalformedFrame as exc:
            self.parse_errors += 1
            if self.on_error is not None:
                self.on_error(str(exc))
            return None
        gap = self.cycle_gap_s
        if self._mask and (self._mask & msg.bit or (gap is not None and t - self._last_t > gap)):
            self._abandon()
        self._buf[msg.positions] = values
        self._mask |= msg.bit
        self._last_t = t
        if self._mask != self.layout.full_mask:
            return None
        seq = self._cycle
        self._cycle += 1
        self._mask = 0
        self._joined = True
        self.completed += 1
        return seq, self._buf.copy()

    def _decode(self, frame_id, data, is_extended, is_error, is_remote) -> tuple[CubeMessage, tuple[int, ...]]:
        if is_error:
            raise MalformedFrame("CAN error frame")
        msg = self.layout.lookup(frame_id, is_extended)
        if msg is None:
            raise MalformedFrame(f"unknown CAN id 0x{frame_id:X}{' (29-bit)' if is_extended else ''}")
        if is_remote:
            raise MalformedFrame(f"{msg.label}: remote frame")
        if len(data) != msg.length:
            raise MalformedFrame(f"{msg.label}: {len(data)} data bytes instead of {msg.length}")
        return msg, msg.decode(data)

    def _abandon(self) -> None:
        if self._joined:
            missing = [m.label for m in self.layout.messages if not self._mask & m.bit]
            self.incomplete += 1
            self._cycle += 1
            if self.on_incomplete is not None:
                self.on_incomplete(f"incomplete cube sample {self._cycle - 1}: missing {', '.join(missing[:4])}"
                                   + (f" and {len(missing) - 4} more" if len(missing) > 4 else ""))
        self._joined = True
        self._mask = 0


def resolve_bus_config(interface: str | None, channel: Any, **kwargs: Any) -> dict[str, Any]:
    """python-can's effective bus config (config files and environment fill gaps),
    refusing interfaces that send over a network."""
    import can

    config = {k: v for k, v in {"interface": interface, "channel": channel, **kwargs}.items() if v is not None}
    try:
        config = can.util.load_config(config=config)
    except (can.CanError, ValueError, KeyError) as exc:
        raise DeviceOpenError(f"rubik: bad CAN bus configuration {config}: {exc}") from exc
    name = str(config.get("interface", "")).lower()
    if name in REFUSED_INTERFACES:
        raise UnsafeInterfaceError(
            f"rubik: refusing python-can interface {name!r}: it sends CAN frames as network packets "
            "that can leave this machine; use socketcan (a real or vcan bus) or virtual"
        )
    if not name:
        raise DeviceOpenError("rubik: no CAN interface given (e.g. interface='socketcan', channel='can0')")
    return config
