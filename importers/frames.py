"""Camera frames by time, read lazily: ``importers.frames.load_frames(path)``.

A camera recording's frames are not loaded into memory: :func:`load_frames` reads only
where each frame is (from the MCAP file holding the bytes; an XML index names it), and
:meth:`FrameSeries.frame_at` reads and decodes the one frame showing an instant, as a
numpy array (``H x W x 3`` uint8 colour, ``H x W`` uint16 depth). Iterating a series
decodes one frame at a time. H.264 frames are decoded from the key frame before them.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

from acq_common.errors import FormatError
from formats.camera.files import sniff
from formats.camera.mcap_read import FramesMcapReader
from formats.camera.xml_index import FramesXmlReader

if TYPE_CHECKING:
    import av


class FrameSeries:
    """One stream's frames: ``t_ns``, ``seq`` (arrays), ``frame_at(t_ns)``, iteration."""

    def __init__(self, reader: FramesMcapReader, stream: str, places: list[tuple[int, int, int, int]]) -> None:
        self.stream = stream
        self._reader = reader
        places.sort()
        self.t_ns = np.array([p[0] for p in places], np.int64)
        self.seq = np.array([p[1] for p in places], np.int64)
        self._at = [(p[2], p[3]) for p in places]
        self._h264: tuple[av.VideoCodecContext, int] | None = None  # (decoder, index of the last frame it decoded)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def clock(self) -> list:
        """The recording's clock records (``ClockRecord``: NTP status, offsets to the coordinator)."""
        return self._reader.clock

    def index_at(self, t_ns: int) -> int:
        """The frame showing instant ``t_ns``: the last one taken at or before it."""
        i = int(np.searchsorted(self.t_ns, int(t_ns), side="right")) - 1
        if i < 0:
            raise KeyError(f"{self.stream}: no frame at or before {t_ns} (the first is at {self.t_ns[0]})"
                           if len(self) else f"{self.stream}: no frames")
        return i

    def encoded(self, i: int):
        """Frame ``i`` as recorded (an EncodedFrame with its bytes)."""
        return self._reader.frame_at_place(*self._at[i])

    def picture(self, i: int) -> np.ndarray:
        """Frame ``i`` decoded."""
        f = self.encoded(i)
        if f.encoding != "h264":
            from PIL import Image

            return np.asarray(Image.open(io.BytesIO(f.data)))
        return self._h264_picture(i)

    def frame_at(self, t_ns: int) -> np.ndarray:
        """The picture showing instant ``t_ns`` (client clock), decoded."""
        return self.picture(self.index_at(t_ns))

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        """``(t_ns, picture)`` of every frame, decoding one at a time."""
        for i in range(len(self)):
            yield int(self.t_ns[i]), self.picture(i)

    def _h264_picture(self, i: int) -> np.ndarray:
        import av

        state = self._h264
        if state is None or state[1] >= i or state[1] < self._key_before(i) - 1:
            state = (av.CodecContext.create("h264", "r"), self._key_before(i) - 1)
        decoder, last = state
        picture = None
        for k in range(last + 1, i + 1):
            got = decoder.decode(av.Packet(self.encoded(k).data))
            picture = got[-1] if got else picture
        self._h264 = (decoder, i)
        if picture is None:
            raise FormatError(f"{self.stream}: frame {i} does not decode (no key frame before it)")
        return picture.to_ndarray(format="rgb24")

    def _key_before(self, i: int) -> int:
        for k in range(i, -1, -1):
            if self.encoded(k).key:
                return k
        raise FormatError(f"{self.stream}: no key frame at or before frame {i}: it cannot be decoded")


class CameraRecording:
    """A camera recording read lazily: ``streams`` (stream name -> :class:`FrameSeries`), and the
    file's ``path``, ``device``, ``header``, ``clock`` records, ``events``, ``footer`` (None: the file
    was cut) and ``problems`` (what a lenient read skipped)."""

    def __init__(self, path: str, reader: FramesMcapReader, streams: dict[str, FrameSeries]) -> None:
        self.path = path
        self.streams = streams
        self.header = reader.header
        self.device = reader.header.device
        self.clock = reader.clock
        self.events = reader.events
        self.footer = reader.footer
        self.problems = reader.problems

    def __repr__(self) -> str:
        return f"CameraRecording({self.path!r}, {', '.join(f'{n}: {len(s)} frames' for n, s in self.streams.items())})"


def load_camera(path: str | os.PathLike, *, strict: bool = True) -> CameraRecording:
    """A camera recording (its MCAP file, or the XML index beside it), its frames read lazily."""
    path = os.fspath(path)
    kind = sniff(path)
    if kind == "frames-xml":
        index = FramesXmlReader(path, strict=strict)
        path = os.path.join(os.path.dirname(path), index.bytes_file)
        if not os.path.exists(path):
            raise FormatError(f"{path}: the frames' bytes file named by the index is missing")
    elif kind != "frames-mcap":
        raise FormatError(f"{path}: not a camera recording (importers.load reads sample recordings)")
    reader = FramesMcapReader(path, strict=strict)
    per: dict[str, list[tuple[int, int, int, int]]] = {n: [] for n in reader.header.streams}
    for stream, t_ns, seq, offset, length in reader.places():
        per.setdefault(stream, []).append((t_ns, seq, offset, length))
    return CameraRecording(path, reader, {name: FrameSeries(reader, name, places) for name, places in per.items()})


def load_frames(path: str | os.PathLike, *, strict: bool = True) -> dict[str, FrameSeries]:
    """Each frame stream of a camera recording (its MCAP file, or the XML index beside it)."""
    return load_camera(path, strict=strict).streams
