"""An MCAP chunk's records: decompressed from the file's mapping, checked, split by channel.

Every stream's messages have one fixed length (formats/mcap/messages.py), so a chunk of
one channel is one numpy view; a mixed chunk is split record by record. ``streams`` maps
a channel id to its reader stream (``name``, ``dtype``). Safe in worker threads (each
keeps its own zstd decompressor; the codecs release the GIL).
"""

from __future__ import annotations

import struct
import threading

import numpy as np

from acq_common.errors import ChunkError
from formats.crc import crc32

from . import records

_local = threading.local()


def decompress(mm, head: records.ChunkHead) -> bytes:
    """The records of the chunk ``head`` from the file's mapping ``mm``, decompressed and checked (ChunkError if not)."""
    start, end = head.records
    try:
        # Straight from the file's mapping, not a pread's copy of every compressed byte
        # (docs/results/bench_import.md). Released before the map may close.
        with memoryview(mm)[start:end] as raw:
            if head.compression == "zstd":
                dec = getattr(_local, "zstd", None)
                if dec is None:  # a ZstdDecompressor must not be shared between threads
                    import zstandard

                    dec = _local.zstd = zstandard.ZstdDecompressor()
                data = dec.decompress(raw, max_output_size=head.uncompressed_size)
            elif head.compression == "lz4":
                import lz4.frame

                data = lz4.frame.decompress(raw)
            else:
                data = bytes(raw)
    except Exception as exc:  # zstd/lz4 raise their own error types for bad frames
        raise ChunkError(f"cannot decompress ({head.compression}): {exc}") from exc
    if len(data) != head.uncompressed_size:
        raise ChunkError(f"decompressed to {len(data)} bytes, the chunk says {head.uncompressed_size}")
    if head.uncompressed_crc and crc32(data) != head.uncompressed_crc:
        raise ChunkError("CRC mismatch of the uncompressed records")
    return data


def split_records(data: bytes, streams: dict) -> list[tuple[int, np.ndarray]]:
    """Per-channel record arrays of a decompressed chunk (one view when it holds one channel only)."""
    if len(data) >= records.RECORD_PREFIX + 2 and data[0] == records.OP_MESSAGE:
        cid = struct.unpack_from("<H", data, 9)[0]
        st = streams.get(cid)
        if st is not None and len(data) % st.dtype.itemsize == 0:
            rec = np.frombuffer(data, dtype=st.dtype)
            if (
                (rec["opcode"] == records.OP_MESSAGE).all()
                and (rec["length"] == st.dtype.itemsize - records.RECORD_PREFIX).all()
                and (rec["channel_id"] == cid).all()
            ):
                return [(cid, rec)]
    return _decode_mixed(data, streams)


def _decode_mixed(data: bytes, streams: dict) -> list[tuple[int, np.ndarray]]:
    """Split a chunk with several channels or other records into per-channel record arrays."""
    starts: dict[int, list[int]] = {}
    pos, size = 0, len(data)
    while pos < size:
        if size - pos < records.RECORD_PREFIX:
            raise ChunkError(f"record prefix cut at chunk offset {pos}")
        op, n = records.read_prefix(data, pos)
        end = pos + records.RECORD_PREFIX + n
        if end > size or op not in records.KNOWN_OPCODES:
            raise ChunkError(f"bad record at chunk offset {pos} (opcode 0x{op:02x}, length {n})")
        if op == records.OP_MESSAGE:
            if n < records.MESSAGE_FIXED:
                raise ChunkError(f"message record of {n} bytes at chunk offset {pos}")
            cid = struct.unpack_from("<H", data, pos + 9)[0]
            st = streams.get(cid)
            if st is not None and records.RECORD_PREFIX + n != st.dtype.itemsize:
                raise ChunkError(f"{st.name} message of {n} bytes at chunk offset {pos}, expected the fixed layout")
            starts.setdefault(cid, []).append(pos)
        pos = end
    u8 = np.frombuffer(data, np.uint8)
    out = []
    for cid, offs in starts.items():
        st = streams.get(cid)
        if st is None:
            continue
        rows = u8[np.asarray(offs)[:, None] + np.arange(st.dtype.itemsize)[None, :]]
        out.append((cid, rows.reshape(-1).view(st.dtype)))
    return out
