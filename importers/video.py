"""A camera recording as an MP4 video: ``handle convert cam.mcap out.mp4``.

The first colour stream is encoded to H.264 (PyAV's libx264; extra ``video``) with each
frame's presentation time its own ``t_ns`` (relative to the first frame, in 1/90000 s):
a dropped frame leaves a gap, not a shifted video. Beside it, ``out.mp4.t_ns.csv`` keeps
every frame's exact instant: ``frame,seq,t_ns`` (the MP4's frames in order), so a frame
of the video is tied back to the recording's clock.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from fractions import Fraction

from acq_common.errors import FormatError
from acq_common.extras import import_extra

from .frames import load_frames

TIME_BASE = Fraction(1, 90_000)  # MPEG's clock
CRF = 20


def sidecar_path(output: str) -> str:
    return output + ".t_ns.csv"


@dataclass
class VideoResult:
    stream: str
    frames: int
    output: str
    sidecar: str


def export_mp4(src: str | os.PathLike, output: str | os.PathLike, *, force: bool = False) -> VideoResult:
    """Write the first colour stream of camera recording ``src`` to ``output`` (MP4) and its sidecar."""
    av = import_extra("av", "writing MP4 video")
    src, output = os.fspath(src), os.fspath(output)
    for path in (output, sidecar_path(output)):
        if os.path.exists(path) and not force:
            raise FormatError(f"{path} exists (use --force to replace it)")
    streams = load_frames(src)
    colour = [s for name, s in streams.items() if name != "camera/depth"]
    if not colour or not len(colour[0]):
        raise FormatError(f"{src}: no colour frames to make a video of (depth is not written to MP4)")
    series = colour[0]
    part = output + ".part"
    first = series.picture(0)
    h, w = first.shape[:2]
    container = av.open(part, mode="w", format="mp4")
    try:
        video = container.add_stream("libx264", rate=30)
        video.width, video.height, video.pix_fmt = w - w % 2, h - h % 2, "yuv420p"
        video.time_base = video.codec_context.time_base = TIME_BASE  # not the rate's grid: each frame's own instant
        video.options = {"crf": str(CRF), "preset": "veryfast"}
        t0 = int(series.t_ns[0])
        for i, (t, picture) in enumerate(series):
            frame = av.VideoFrame.from_ndarray(picture[: h - h % 2, : w - w % 2], format="rgb24")
            frame.pts = round((t - t0) * 90_000 / 1e9)
            frame.time_base = TIME_BASE
            for packet in video.encode(frame):
                container.mux(packet)
        for packet in video.encode(None):
            container.mux(packet)
    except BaseException:
        container.close()
        os.remove(part)
        raise
    container.close()
    os.replace(part, output)
    with open(sidecar_path(output), "w", encoding="ascii") as f:
        f.write("frame,seq,t_ns\n")
        f.writelines(f"{i},{q},{t}\n" for i, (q, t) in enumerate(zip(series.seq.tolist(), series.t_ns.tolist())))
    return VideoResult(series.stream, len(series), output, sidecar_path(output))
