"""Export recordings to tables: a CSV folder or a Parquet folder.

Both exporters are fed block by block (like the recording writers) so a large
file never has to fit in memory. The output folder holds one table per stream,
named after the stream (``tekscan_pressure.csv`` / ``.parquet``), with columns
``t_ns``, ``seq`` and the catalog channel names, plus ``meta.json`` with the
header, clock records, footer and any problems met while reading.
"""

from __future__ import annotations

import json
import os
from typing import Any

from .catalog import stream
from acq_common.errors import FormatError
from .frames import FrameBlock
from .meta import ClockRecord, Event, Footer, Header

TABLE_FORMATS = ("csv", "parquet")
META_NAME = "meta.json"


def table_name(stream_name: str, suffix: str) -> str:
    """File name of a stream's table: ``tekscan/pressure`` -> ``tekscan_pressure.csv``."""
    return stream_name.replace("/", "_") + suffix


class TableExporter:
    """Base of the CSV and Parquet exporters: one table per stream plus meta.json."""

    suffix = ""
    format = ""

    def __init__(self, folder: str | os.PathLike, header: Header) -> None:
        self.folder = os.fspath(folder)
        self.header = header
        self.clock: list[ClockRecord] = []
        self.events: list[Event] = []
        self.counts: dict[str, int] = {}
        if os.path.exists(self.folder) and not os.path.isdir(self.folder):
            raise FormatError(f"{self.folder}: exists and is not a folder ({self.format} output is a folder)")
        try:
            os.makedirs(self.folder, exist_ok=True)
        except OSError as exc:
            raise FormatError(f"{self.folder}: cannot create folder: {exc.strerror}") from exc

    def path_of(self, stream_name: str) -> str:
        return os.path.join(self.folder, table_name(stream_name, self.suffix))

    def write_block(self, block: FrameBlock) -> None:
        if len(block) == 0:
            return
        self._write(block)
        self.counts[block.stream] = self.counts.get(block.stream, 0) + len(block)

    def add_clock(self, record: ClockRecord) -> None:
        self.clock.append(record)

    def add_event(self, event: Event) -> None:
        self.events.append(event)

    def close(self, footer: Footer | None = None, problems: list[str] | None = None, source: str = "") -> None:
        """Close every table (empty streams get a header-only table) and write meta.json."""
        for name in self.header.streams:
            if name not in self.counts:
                self._write(FrameBlock(name, [], [], stream(name).empty(0)))
                self.counts[name] = 0
        self._close_tables()
        meta: dict[str, Any] = {
            "source": source,
            "header": self.header.to_dict(),
            "clock": [c.to_dict() for c in self.clock],
            "events": [e.to_dict() for e in self.events],
            "footer": footer.to_dict() if footer else None,
            "problems": list(problems or []),
            "tables": {n: table_name(n, self.suffix) for n in self.counts},
            "counts": dict(self.counts),
        }
        with open(os.path.join(self.folder, META_NAME), "w", encoding="utf-8") as f:
            json.dump(meta, f, indent=2)
            f.write("\n")

    # -- for subclasses -------------------------------------------------------
    def _frame(self, block: FrameBlock):
        import pandas as pd

        flat = block.values.reshape(len(block), -1)
        df = pd.DataFrame(flat, columns=list(block.spec.channels), copy=False)
        df.insert(0, "seq", block.seq)
        df.insert(0, "t_ns", block.t_ns)
        return df

    def _write(self, block: FrameBlock) -> None:
        raise NotImplementedError

    def _close_tables(self) -> None:
        raise NotImplementedError


class CsvExporter(TableExporter):
    """One CSV per stream (header row of column names, floats written round-trippable)."""

    suffix = ".csv"
    format = "csv"

    def __init__(self, folder: str | os.PathLike, header: Header) -> None:
        super().__init__(folder, header)
        self._files: dict[str, Any] = {}

    def _write(self, block: FrameBlock) -> None:
        f = self._files.get(block.stream)
        first = f is None
        if first:
            f = self._files[block.stream] = open(self.path_of(block.stream), "w", encoding="utf-8", newline="")
        self._frame(block).to_csv(f, header=first, index=False, float_format="%.9g", lineterminator="\n")

    def _close_tables(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()


class ParquetExporter(TableExporter):
    """One Parquet file per stream, written a row group per block."""

    suffix = ".parquet"
    format = "parquet"

    def __init__(self, folder: str | os.PathLike, header: Header) -> None:
        super().__init__(folder, header)
        self._writers: dict[str, Any] = {}

    def _write(self, block: FrameBlock) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(self._frame(block), preserve_index=False)
        w = self._writers.get(block.stream)
        if w is None:
            meta = {b"handle.stream": block.stream.encode(), b"handle.device": self.header.device.encode()}
            schema = table.schema.with_metadata({**(table.schema.metadata or {}), **meta})
            w = self._writers[block.stream] = pq.ParquetWriter(self.path_of(block.stream), schema)
        w.write_table(table.replace_schema_metadata(w.schema.metadata))

    def _close_tables(self) -> None:
        for w in self._writers.values():
            w.close()
        self._writers.clear()


def open_exporter(folder: str | os.PathLike, header: Header, fmt: str) -> TableExporter:
    """A table exporter for ``fmt`` (``csv`` or ``parquet``)."""
    if fmt == "csv":
        return CsvExporter(folder, header)
    if fmt == "parquet":
        return ParquetExporter(folder, header)
    raise FormatError(f"unknown table format {fmt!r}; use one of {', '.join(TABLE_FORMATS)}")
