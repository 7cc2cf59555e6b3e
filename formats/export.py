"""Export recordings to tables, and read the tables back: one CSV or one Parquet file.

A table export is one file that pandas reads directly (``pd.read_parquet``,
``pd.read_csv``): one row per sample, columns ``stream``, ``t_ns``, ``seq`` and
the catalog channel names of every stream of the recording (a channel name two
streams share is one column; a row leaves the other streams' channels empty).
The header, clock records, events, footer, problems and counts travel with it: in a
Parquet file as the file's key-value metadata (key ``handle.meta``, JSON), for
a CSV file in ``FILE.meta.json`` beside it. :func:`read_table` turns either
back into a :class:`formats.recording.Recording` with the catalog dtypes.

Both exporters are fed block by block (like the recording writers) so a large
file never has to fit in memory.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from acq_common.errors import FormatError
from acq_common.extras import import_extra

from .catalog import StreamSpec, stream
from .frames import FrameBlock
from .meta import ClockRecord, Event, Footer, Header
from .recording import Recording, StreamData

TABLE_FORMATS = ("csv", "parquet")
META_KEY = "handle.meta"
KEY_COLUMNS = ("stream", "t_ns", "seq")
PARQUET_MAGIC = b"PAR1"
CSV_HEADER_START = ",".join(KEY_COLUMNS) + ","


def csv_meta_path(path: str | os.PathLike) -> str:
    """Where a CSV export's metadata lives: ``FILE.meta.json`` beside it."""
    return os.fspath(path) + ".meta.json"


def table_columns(streams: list[str]) -> dict[str, np.dtype]:
    """Channel columns of a table of ``streams``, in catalog order, each with one dtype
    (the common dtype when two streams share a channel name)."""
    columns: dict[str, np.dtype] = {}
    for name in streams:
        spec = stream(name)
        for ch in spec.channels:
            columns[ch] = np.promote_types(columns[ch], spec.dtype) if ch in columns else np.dtype(spec.dtype)
    return columns


def table_format(path: str | os.PathLike) -> str | None:
    """``"parquet"`` or ``"csv"`` when ``path`` is a table export (by content), else ``None``."""
    try:
        with open(path, "rb") as f:
            start = f.read(len(CSV_HEADER_START))
    except OSError:
        return None
    if start.startswith(PARQUET_MAGIC):
        return "parquet"
    if start == CSV_HEADER_START.encode():
        return "csv"
    return None


class TableExporter:
    """Base of the CSV and Parquet exporters: one table file plus its metadata."""

    suffix = ""
    format = ""

    def __init__(self, path: str | os.PathLike, header: Header) -> None:
        self.path = os.fspath(path)
        self.header = header
        self.columns = table_columns(header.streams)
        self.clock: list[ClockRecord] = []
        self.events: list[Event] = []
        self.counts: dict[str, int] = {name: 0 for name in header.streams}
        if os.path.isdir(self.path):
            raise FormatError(f"{self.path}: is a folder ({self.format} output is one file)")

    def write_block(self, block: FrameBlock) -> None:
        if len(block) == 0:
            return
        self._write(block)
        self.counts[block.stream] = self.counts.get(block.stream, 0) + len(block)

    def add_clock(self, record: ClockRecord) -> None:
        self.clock.append(record)

    def add_event(self, event: Event) -> None:
        self.events.append(event)

    def meta(self, footer: Footer | None, problems: list[str] | None, source: str) -> dict[str, Any]:
        return {
            "source": source,
            "format": self.format,
            "header": self.header.to_dict(),
            "clock": [c.to_dict() for c in self.clock],
            "events": [e.to_dict() for e in self.events],
            "footer": footer.to_dict() if footer else None,
            "problems": list(problems or []),
            "counts": dict(self.counts),
        }

    def close(self, footer: Footer | None = None, problems: list[str] | None = None, source: str = "") -> None:
        """Finish the table and write the metadata (header, clock records, events, footer, problems)."""
        raise NotImplementedError

    def _write(self, block: FrameBlock) -> None:
        raise NotImplementedError

    def _channel_values(self, block: FrameBlock) -> dict[str, np.ndarray]:
        flat = block.values.reshape(len(block), -1)
        return {ch: flat[:, i] for i, ch in enumerate(block.spec.channels)}


class CsvExporter(TableExporter):
    """One CSV file (header row of column names, floats written round-trippable) and
    ``FILE.meta.json``. Integer columns stay integers; another stream's channels are empty."""

    suffix = ".csv"
    format = "csv"

    def __init__(self, path: str | os.PathLike, header: Header) -> None:
        super().__init__(path, header)
        try:
            self._file = open(self.path, "w", encoding="utf-8", newline="")
        except OSError as exc:
            raise FormatError(f"{self.path}: cannot create: {exc.strerror}") from exc
        self._file.write(",".join((*KEY_COLUMNS, *self.columns)) + "\n")

    def _write(self, block: FrameBlock) -> None:
        pd = import_extra("pandas", "the CSV export")

        n = len(block)
        own = self._channel_values(block)
        data: dict[str, Any] = {"stream": np.full(n, block.stream, dtype=object), "t_ns": block.t_ns, "seq": block.seq}
        for ch, dtype in self.columns.items():
            if ch in own:
                data[ch] = own[ch]
            else:
                data[ch] = pd.array([None] * n, dtype="Float64" if dtype.kind == "f" else "Int64")
        pd.DataFrame(data, copy=False).to_csv(self._file, header=False, index=False, lineterminator="\n")

    def close(self, footer: Footer | None = None, problems: list[str] | None = None, source: str = "") -> None:
        self._file.close()
        with open(csv_meta_path(self.path), "w", encoding="utf-8") as f:
            json.dump(self.meta(footer, problems, source), f, indent=2)
            f.write("\n")


class ParquetExporter(TableExporter):
    """One Parquet file, a row group per block; the metadata is the file's own
    key-value metadata (``handle.meta``), so the file is the whole export."""

    suffix = ".parquet"
    format = "parquet"

    def __init__(self, path: str | os.PathLike, header: Header) -> None:
        pa = import_extra("pyarrow", "the Parquet export")
        import pyarrow.parquet as pq

        super().__init__(path, header)
        fields = [pa.field("stream", pa.string(), nullable=False), pa.field("t_ns", pa.int64(), nullable=False),
                  pa.field("seq", pa.int64(), nullable=False)]
        fields += [pa.field(ch, pa.from_numpy_dtype(dt)) for ch, dt in self.columns.items()]
        self._schema = pa.schema(fields)
        try:
            self._writer = pq.ParquetWriter(self.path, self._schema)
        except OSError as exc:
            raise FormatError(f"{self.path}: cannot create: {exc}") from exc

    def _write(self, block: FrameBlock) -> None:
        import pyarrow as pa

        n = len(block)
        own = self._channel_values(block)
        arrays = [pa.array(np.full(n, block.stream, dtype=object), pa.string()),
                  pa.array(block.t_ns, pa.int64()), pa.array(block.seq, pa.int64())]
        for f in self._schema:
            if f.name in KEY_COLUMNS:
                continue
            arrays.append(pa.array(own[f.name], f.type) if f.name in own else pa.nulls(n, f.type))
        self._writer.write_table(pa.Table.from_arrays(arrays, schema=self._schema))

    def close(self, footer: Footer | None = None, problems: list[str] | None = None, source: str = "") -> None:
        self._writer.add_key_value_metadata({META_KEY: json.dumps(self.meta(footer, problems, source))})
        self._writer.close()


def open_exporter(path: str | os.PathLike, header: Header, fmt: str) -> TableExporter:
    """A table exporter writing ``path`` in ``fmt`` (``csv`` or ``parquet``)."""
    if fmt == "csv":
        return CsvExporter(path, header)
    if fmt == "parquet":
        return ParquetExporter(path, header)
    raise FormatError(f"unknown table format {fmt!r}; use one of {', '.join(TABLE_FORMATS)}")


# -- reading back ------------------------------------------------------------------
def read_table(path: str | os.PathLike) -> Recording:
    """A table export (CSV or Parquet, by content) as a :class:`Recording`: the same
    streams with their catalog dtypes and shapes, header, clock records, events, footer."""
    path = os.fspath(path)
    fmt = table_format(path)
    if fmt == "parquet":
        df, meta = _read_parquet(path)
    elif fmt == "csv":
        df, meta = _read_csv(path)
    else:
        raise FormatError(f"{path}: not a table export (its first columns are not {', '.join(KEY_COLUMNS)})")
    try:
        header = Header.from_dict(meta["header"])
        clock = [ClockRecord.from_dict(c) for c in meta.get("clock", [])]
        events = [Event.from_dict(e) for e in meta.get("events", [])]
        footer = Footer.from_dict(meta["footer"]) if meta.get("footer") else None
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(f"{path}: the export's metadata is incomplete or damaged ({exc})") from exc
    rec = Recording(path, fmt, header, clock, footer, problems=list(meta.get("problems", [])), events=events)
    for name in header.streams:
        rec.streams[name] = _stream_from(df, stream(name), path)
    return rec


def _read_parquet(path: str):
    pq = import_extra("pyarrow.parquet", "reading Parquet exports")

    try:
        raw = (pq.read_metadata(path).metadata or {}).get(META_KEY.encode())
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise FormatError(f"{path}: cannot read the Parquet file: {exc}") from exc
    if raw is None:
        raise FormatError(f"{path}: a Parquet file without handle-acq metadata ({META_KEY}); not an export of a recording")
    return table.to_pandas(), _json(raw, path)


def _read_csv(path: str):
    pd = import_extra("pandas", "reading CSV exports")

    meta_path = csv_meta_path(path)
    try:
        with open(meta_path, "rb") as f:
            meta = _json(f.read(), meta_path)
    except OSError as exc:
        raise FormatError(f"{path}: its metadata file {os.path.basename(meta_path)} cannot be read: "
                          f"{exc.strerror} (it is written beside the CSV)") from exc
    try:
        df = pd.read_csv(path, dtype={"stream": str})
    except (ValueError, OSError) as exc:
        raise FormatError(f"{path}: cannot read the CSV file: {exc}") from exc
    return df, meta


def _json(raw: bytes, where: str) -> dict[str, Any]:
    try:
        return json.loads(raw)
    except ValueError as exc:
        raise FormatError(f"{where}: the export's metadata is not valid JSON ({exc})") from exc


def _stream_from(df, spec: StreamSpec, path: str) -> StreamData:
    rows = df[df["stream"] == spec.name]
    missing = [ch for ch in spec.channels if ch not in rows.columns]
    if missing:
        raise FormatError(f"{path}: stream {spec.name} lacks columns {', '.join(missing[:5])}")
    n = len(rows)
    try:
        values = rows[list(spec.channels)].to_numpy(dtype=spec.dtype).reshape(n, *spec.shape)
    except (ValueError, TypeError) as exc:
        raise FormatError(f"{path}: stream {spec.name} has empty or non-numeric values ({exc})") from exc
    return StreamData(spec.name, rows["t_ns"].to_numpy(np.int64), rows["seq"].to_numpy(np.int64), values)
