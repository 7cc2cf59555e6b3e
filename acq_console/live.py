"""The Foxglove bridge: the lab's live samples served over the Foxglove WebSocket protocol.

``handle live --connect EP --foxglove HOST:PORT`` runs it; Foxglove (desktop or
browser) opens ``ws://HOST:PORT`` and, with ``docs/foxglove-layout.json``, shows
the whole lab. Channels (well-known Foxglove schemas where one fits, protobuf;
JSON with a JSON schema for plain values):

| topic | schema | from |
|---|---|---|
| ``/<client>/<device>/<signal>`` | JSON, values by name (plots) | every stream |
| ``/<client>/<device>/<signal>/image`` | ``foxglove.RawImage`` mono8 | Tekscan, cube and can taxels |
| ``/<client>/camera/<signal>/image`` | ``foxglove.CompressedImage`` JPEG | a camera's live thumbnails (no JSON topic) |
| ``/<client>/polhemus/pose/s<N>`` | ``foxglove.PoseInFrame`` (m) | each Liberty station with a pose |
| ``/<client>/polhemus/tf`` | ``foxglove.FrameTransforms`` | the stations as frames of ``<client>/source`` |
| ``/handle/log`` | ``foxglove.Log`` | run state, coverage warnings, notes, clients joining/lost |

A channel is advertised when its stream's first sample arrives. Message log
times are the samples' own ``t_ns``. Samples come from a :class:`LabFeed`
(newest per stream, at most ``rate_hz``); the Foxglove server keeps a bounded
queue per viewer and drops the oldest for a slow one, so nothing here ever
waits for a viewer, and the recording never waits for this bridge. A channel whose
subscription the Foxglove server refused (it advertises a channel before it has
registered it for the viewer: ``refusals.py``) is advertised again, with a new id.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from acq_common.extras import import_extra

from .feed import LabFeed, LiveSample
from .refusals import RefusedSubscriptions
from .views import CM_PER_M, IMAGE_STREAMS, POSE_STREAM, active_stations, image_of, json_schema, named
from .watch import LabWatch

log = logging.getLogger("handle.live")

LOG_TOPIC = "/handle/log"
LOG_NAME = "handle"
_LEVELS = {"info": "Info", "warning": "Warning", "error": "Error"}


def json_topic(cid: str, stream: str) -> str:
    return f"/{cid}/{stream}"


def image_topic(cid: str, stream: str) -> str:
    return f"/{cid}/{stream}/image"


def pose_topic(cid: str, station: int) -> str:
    return f"/{cid}/{POSE_STREAM}/s{station}"


def tf_topic(cid: str) -> str:
    return f"/{cid}/{POSE_STREAM.split('/', 1)[0]}/tf"


def source_frame(cid: str) -> str:
    return f"{cid}/source"


def station_frame(cid: str, station: int) -> str:
    return f"{cid}/s{station}"


def _stamp(t_ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


class FoxgloveBridge:
    """Serve a lab's live view on ``ws://host:port`` until :meth:`close`.

    ``make_feed(on_samples=, on_status=, on_presence=, on_coord=)`` makes the
    :class:`LabFeed` (not started); the bridge starts and closes it.
    """

    def __init__(self, make_feed, host: str = "127.0.0.1", port: int = 8765, *, name: str = "handle-acq") -> None:
        foxglove = import_extra("foxglove", "the Foxglove live view")

        self.watch = LabWatch()
        self.ctx = foxglove.Context()
        self._channels: dict[str, tuple[Any, Callable[[str], Any]]] = {}  # topic -> channel, its maker
        self._lock = threading.Lock()
        from foxglove.channels import LogChannel

        # made before the server starts: no viewer's subscription can meet its advertise (refusals.py)
        self._log = LogChannel(LOG_TOPIC, context=self.ctx)
        self._refused = RefusedSubscriptions().attach()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.ctx)
            try:
                self.feed: LabFeed = make_feed(on_samples=self.publish, on_status=self.watch.on_status,
                                               on_presence=self._presence, on_coord=self._coord)
                self.feed.start()
            except BaseException:
                self.server.stop()
                raise
        except BaseException:
            self._refused.detach()
            raise

    @property
    def port(self) -> int:
        return self.server.port

    def close(self) -> None:
        self.feed.close()
        self.server.stop()
        self._refused.detach()

    def __enter__(self) -> "FoxgloveBridge":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- samples -----------------------------------------------------------------------------
    def publish(self, samples: list[LiveSample]) -> None:
        """Send samples to every subscribed viewer (channels are made on first use)."""
        if self._refused:
            self._advertise_again()
        for s in samples:
            try:
                self._publish_one(s)
            except Exception:  # one bad sample must not end the live view
                log.exception("live sample of %s %s not published", s.cid, s.stream)

    def _publish_one(self, s: LiveSample) -> None:
        if s.picture is not None:
            self._picture(s)
            return
        self._json(s.cid, s.stream).log({"t_ns": s.t_ns, "seq": s.seq, **named(s.stream, s.values)},
                                        log_time=s.t_ns)
        if s.stream in IMAGE_STREAMS:
            self._image(s)
        elif s.stream == POSE_STREAM:
            self._poses(s)

    def _channel(self, topic: str, make: Callable[[str], Any]):
        made = self._channels.get(topic)
        if made is None:
            with self._lock:
                made = self._channels.get(topic)
                if made is None:
                    made = self._channels[topic] = (make(topic), make)
        return made[0]

    def _advertise_again(self) -> None:
        """Advertise anew each channel a viewer's subscription to was refused (refusals.py).

        The channel is closed (every viewer sees it unadvertised) and made again: a new id,
        advertised to every viewer, which subscribe again as they did to the first. Runs in
        the thread that publishes, so nothing logs to the closed channel."""
        for ch_id, viewer in self._refused.take().items():
            with self._lock:
                topic = next((t for t, (ch, _) in self._channels.items() if ch.id() == ch_id), None)
                if topic is None:  # not a channel of ours (a viewer's unknown id, or closed already)
                    continue
                old, make = self._channels[topic]
                old.close()  # first: the SDK hands back an open channel of the same topic and schema
                new = make(topic)
                self._channels[topic] = (new, make)
            log.warning("viewer %s: the Foxglove server refused its subscription to %s (channel %d, advertised "
                        "before the server had registered it); advertised again as channel %d",
                        viewer, topic, ch_id, new.id())

    def _json(self, cid: str, stream: str):
        import foxglove

        return self._channel(json_topic(cid, stream),
                             lambda t: foxglove.Channel(t, schema=json_schema(stream), context=self.ctx,
                                                        metadata={"client": cid, "stream": stream}))

    def _image(self, s: LiveSample) -> None:
        from foxglove.channels import RawImageChannel
        from foxglove.messages import RawImage

        img = image_of(s.stream, s.values)
        ch = self._channel(image_topic(s.cid, s.stream), lambda t: RawImageChannel(t, context=self.ctx))
        ch.log(RawImage(timestamp=_stamp(s.t_ns), frame_id=f"{s.cid}/{s.stream}", width=img.width,
                        height=img.height, encoding="mono8", step=img.width, data=img.data), log_time=s.t_ns)

    def _picture(self, s: LiveSample) -> None:
        from foxglove.channels import CompressedImageChannel
        from foxglove.messages import CompressedImage

        assert s.picture is not None
        ch = self._channel(image_topic(s.cid, s.stream), lambda t: CompressedImageChannel(t, context=self.ctx))
        ch.log(CompressedImage(timestamp=_stamp(s.t_ns), frame_id=f"{s.cid}/{s.stream}", data=s.picture.jpeg,
                               format="jpeg"), log_time=s.t_ns)

    def _poses(self, s: LiveSample) -> None:
        from foxglove.channels import FrameTransformsChannel, PoseInFrameChannel
        from foxglove.messages import FrameTransform, FrameTransforms, Pose, PoseInFrame, Quaternion, Vector3

        stamp = _stamp(s.t_ns)
        transforms = []
        for station, row in active_stations(s.values):
            x, y, z = (float(v) / CM_PER_M for v in row[:3])
            qw, qx, qy, qz = (float(v) for v in row[3:])
            pose = Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))
            ch = self._channel(pose_topic(s.cid, station), lambda t: PoseInFrameChannel(t, context=self.ctx))
            ch.log(PoseInFrame(timestamp=stamp, frame_id=source_frame(s.cid), pose=pose), log_time=s.t_ns)
            transforms.append(FrameTransform(
                timestamp=stamp, parent_frame_id=source_frame(s.cid), child_frame_id=station_frame(s.cid, station),
                translation=Vector3(x=x, y=y, z=z), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)))
        if transforms:
            ch = self._channel(tf_topic(s.cid), lambda t: FrameTransformsChannel(t, context=self.ctx))
            ch.log(FrameTransforms(transforms=transforms), log_time=s.t_ns)

    # -- run state, warnings, notes -------------------------------------------------------
    def _presence(self, cid: str, alive: bool) -> None:
        self.watch.on_presence(cid, alive)
        self._flush_events()

    def _coord(self, st: dict[str, Any] | None, error: str) -> None:
        self.watch.on_coord(st, error)
        self._flush_events()

    def _flush_events(self) -> None:
        from foxglove.messages import Log, LogLevel

        for e in self.watch.take_events():
            level = getattr(LogLevel, _LEVELS.get(e.level, "Info"))
            self._log.log(Log(timestamp=_stamp(e.t_ns), level=level, message=e.text, name=LOG_NAME), log_time=e.t_ns)

