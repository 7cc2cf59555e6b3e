"""A whole XML recording's samples gathered per stream, without a concatenation at the end.

For each stream of fixed-width values the arrays are made once, as long as the file
could hold samples of that stream (its size over the shortest line a writer's sample can
have: only the pages written to cost memory). The reader decodes runs of sample lines
straight into them (:meth:`Collector.claim`); other blocks are copied in. A stream whose
samples outgrow the estimate (lines in a shorter spelling) is gathered as blocks and
concatenated instead. The values' pages are mapped in a little ahead of the writes by a
background thread (:mod:`.prefault`); :meth:`Collector.close` stops it.
"""

from __future__ import annotations

import numpy as np

from formats.catalog import StreamSpec
from formats.frames import FrameBlock
from formats.memory import empty_array
from formats.recording import StreamData

from . import codec as xml_codec
from .prefault import Prefault

_SHORTEST_HEAD = len(b'<s k="0" t="0" q="0">') + len(b"</s>\n")


class _Arrays:
    __slots__ = ("t", "q", "r", "values", "n")

    def __init__(self, spec: StreamSpec, rows: int) -> None:
        self.t, self.q, self.r = (empty_array((rows,), np.int64) for _ in range(3))
        self.values = empty_array((rows, spec.width), spec.dtype)
        self.n = 0


class Collector:
    """Samples per stream, for a file of ``size`` bytes."""

    def __init__(self, specs: list[StreamSpec], size: int) -> None:
        self._specs = {s.name: s for s in specs}
        self._size = size
        self._arrays: dict[str, _Arrays | None] = {}
        self._blocks: dict[str, list[FrameBlock]] = {s.name: [] for s in specs}
        self._prefault = Prefault()

    def close(self) -> None:
        """Stop mapping in memory ahead (the arrays stay)."""
        self._prefault.close()

    def _of(self, name: str) -> _Arrays | None:
        if name not in self._arrays:
            spec = self._specs.get(name)
            w = xml_codec.field_width(spec.dtype) if spec is not None else None
            self._arrays[name] = None if spec is None or w is None else _Arrays(spec, self._size // (_SHORTEST_HEAD + spec.width * (w + 1)) + 1)
        return self._arrays[name]

    def claim(self, name: str, rows: int) -> np.ndarray | None:
        """Where the next ``rows`` values of ``name`` go, (rows, width); None: decode elsewhere."""
        a = self._of(name)
        if a is None or self._blocks[name] or a.n + rows > len(a.t):
            return None
        self._prefault.claim((a.values, (a.n + rows) * a.values[0].nbytes))
        return a.values[a.n : a.n + rows]

    def add(self, block: FrameBlock) -> None:
        """Take the next samples of a stream (decoded into the claimed place, or anywhere)."""
        name, n = block.stream, len(block)
        a = self._of(name)
        if a is None or self._blocks.get(name) or a.n + n > len(a.t):
            if a is not None:  # outgrown: what is in place becomes the first block
                self._arrays[name] = None
                if a.n:
                    self._blocks[name].append(self._block(name, a))
            self._blocks.setdefault(name, []).append(block)
            return
        i = a.n
        self._prefault.claim(*((column, (i + n) * column.itemsize) for column in (a.t, a.q, a.r)))
        a.t[i : i + n], a.q[i : i + n], a.r[i : i + n] = block.t_ns, block.seq, block.t_read_ns
        flat = block.values.reshape(n, -1)
        if n and _address(flat) != _address(a.values[i:]):  # not decoded in place
            self._prefault.claim((a.values, (i + n) * a.values[0].nbytes))
            a.values[i : i + n] = flat
        a.n += n

    def _block(self, name: str, a: _Arrays) -> FrameBlock:
        shape = self._specs[name].shape
        return FrameBlock(name, a.t[: a.n], a.q[: a.n], a.values[: a.n].reshape(a.n, *shape), a.r[: a.n])

    def streams(self, names: list[str]) -> dict[str, StreamData]:
        """Every stream of ``names``, then any other that had samples."""
        out = {}
        for name in list(names) + [k for k, v in self._blocks.items() if v and k not in names]:
            a = self._arrays.get(name)
            if a is not None:
                b = self._block(name, a)
                out[name] = StreamData(name, b.t_ns, b.seq, b.values, b.t_read_ns)
            else:
                out[name] = StreamData.concat(name, self._blocks.get(name, []))
        return out


def _address(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]
