"""The Foxglove bridge during a five-device run of the local lab, seen by a real WebSocket client.

`handle live` runs as its own process; the client speaks the Foxglove protocol
(subprotocol foxglove.sdk.v1) with the `websockets` package, subscribes to every
channel as it is advertised, and decodes each message with the schema the
channel advertised: protobuf schemas from their FileDescriptorSet, JSON ones
against their JSON schema's properties.
"""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from collections import defaultdict

import numpy as np
import pytest

from acq_console.layout import lab_layout
from acq_console.live import LOG_TOPIC, image_topic, json_topic, pose_topic, tf_topic
from formats.catalog import DEFAULT_STREAMS, DEVICES
from replay.lab import LocalLab
from tests.support.zenoh_router import Proc, free_port

pytestmark = pytest.mark.slow

websockets = pytest.importorskip("websockets", reason="the Foxglove tests need the 'websockets' package (test extras)")
descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2",
                                     reason="decoding protobuf schemas needs the 'protobuf' package (test extras)")
from google.protobuf import descriptor_pool, message_factory  # noqa: E402

MESSAGE_DATA = 1  # binary opcode of a message
EXPECTED = {  # topic -> schema name, for the default lab (client id = device name)
    image_topic("tekscan", "tekscan/pressure"): "foxglove.RawImage",
    json_topic("tekscan", "tekscan/pressure"): None,
    json_topic("cyberglove", "cyberglove/joints"): None,
    json_topic("polhemus", "polhemus/pose"): None,
    json_topic("polhemus", "polhemus/counters"): None,
    tf_topic("polhemus"): "foxglove.FrameTransforms",
    pose_topic("polhemus", 1): "foxglove.PoseInFrame",
    image_topic("rubik", "rubik/taxels"): "foxglove.RawImage",
    json_topic("rubik", "rubik/taxels"): None,
    json_topic("rubik", "rubik/accel"): None,
    image_topic("sensing_can", "sensing_can/taxels"): "foxglove.RawImage",
    json_topic("sensing_can", "sensing_can/taxels"): None,
    json_topic("sensing_can", "sensing_can/accel"): None,
    LOG_TOPIC: "foxglove.Log",
}


class Decoder:
    """Decodes a channel's messages with the schema it advertised."""

    def __init__(self, ch: dict) -> None:
        self.ch = ch
        if ch["encoding"] == "protobuf":
            assert ch["schemaEncoding"] == "protobuf"
            fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
            pool = descriptor_pool.DescriptorPool()
            for f in fds.file:
                pool.Add(f)
            self.cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch["schemaName"]))
        else:
            assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema", ch
            self.schema = json.loads(ch["schema"])

    def decode(self, payload: bytes):
        if self.ch["encoding"] == "protobuf":
            return self.cls.FromString(payload)
        doc = json.loads(payload)
        props = self.schema["properties"]
        assert set(doc) == set(props), (self.ch["topic"], set(doc) ^ set(props))
        for key, sub in props.items():
            if sub.get("type") == "object":
                assert set(doc[key]) == set(sub["properties"]), (self.ch["topic"], key)
        return doc


SILENT_BOUND_S = 30.0  # how long past its 8 s the watch waits for a topic that showed nothing yet


def _silent(channels: dict[int, dict], decoded: dict[str, list]) -> list[str]:
    """Advertised topics (the log's aside) that have shown nothing yet."""
    return [ch["topic"] for ch in channels.values() if ch["topic"] != LOG_TOPIC and not decoded.get(ch["topic"])]


async def _watch(port: int, lab: LocalLab, seconds: float) -> tuple[dict, dict]:
    """Subscribe to everything for ``seconds`` of a run (with a note in it); decoded messages by topic."""
    decoded: dict[str, list] = defaultdict(list)
    channels: dict[int, dict] = {}  # by channel id (= subscription id)
    decoders: dict[int, Decoder] = {}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=None) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        info = json.loads(await ws.recv())
        assert info["op"] == "serverInfo"
        started = await asyncio.to_thread(lab.coordinator.run_start, name="live", at_s=0.5)
        assert started["state"] == "running", started
        deadline = time.monotonic() + seconds
        # ... and on until every advertised topic has shown something (the event the test waits
        # for; a busy host delays a device's first live samples by seconds), within a bound
        give_up = deadline + SILENT_BOUND_S
        noted = False
        while time.monotonic() < deadline or (time.monotonic() < give_up and _silent(channels, decoded)):
            if not noted and time.monotonic() > deadline - seconds / 2:
                await asyncio.to_thread(lab.coordinator.note, "cube dropped")
                noted = True
            until = deadline if time.monotonic() < deadline else give_up
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.01, until - time.monotonic()))
            except asyncio.TimeoutError:
                if time.monotonic() >= give_up:
                    break
                continue
            if isinstance(msg, str):
                doc = json.loads(msg)
                if doc["op"] == "advertise":
                    subs = []
                    for ch in doc["channels"]:
                        channels[ch["id"]] = ch
                        decoders[ch["id"]] = Decoder(ch)
                        subs.append({"id": ch["id"], "channelId": ch["id"]})  # subscription id = channel id
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            assert msg[0] == MESSAGE_DATA
            sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
            decoded[channels[sub_id]["topic"]].append((log_time, decoders[sub_id].decode(msg[13:])))
        stopped = await asyncio.to_thread(lab.coordinator.run_stop, at_s=0.3)
        end = time.monotonic() + 5  # the run's end comes to the log from the next coordinator status
        while time.monotonic() < end and not any("stopped" in m.message for _, m in decoded.get(LOG_TOPIC, [])):
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=0.5)
            except asyncio.TimeoutError:
                continue
            if isinstance(msg, bytes):
                sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
                decoded[channels[sub_id]["topic"]].append((log_time, decoders[sub_id].decode(msg[13:])))
    return {ch["topic"]: ch for ch in channels.values()}, decoded, stopped


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with LocalLab(str(tmp_path_factory.mktemp("live-lab")), session="live") as lab:
        yield lab


def test_foxglove_client_decodes_every_device_during_a_run(lab, tmp_path):
    port = free_port()
    live = Proc(["live", "--connect", lab.endpoint, "--foxglove", f"127.0.0.1:{port}"], str(tmp_path / "live.log"))
    try:
        live.wait_log("live view for Foxglove on", timeout=30)
        advertised, decoded, stopped = asyncio.run(_watch(port, lab, seconds=8.0))
    finally:
        live.close()
    for line in live.log().splitlines():  # a refused subscription the bridge healed (docs/live.md)
        if "advertised again" in line:
            print(line)

    for topic, schema in EXPECTED.items():
        assert topic in advertised, f"{topic} never advertised (have {sorted(advertised)})"
        if schema:
            assert advertised[topic]["schemaName"] == schema
    silent = [t for t in advertised if not decoded.get(t)]
    assert not silent, f"advertised, subscribed, but nothing decoded: {silent}"
    devices_seen = {t.split("/")[1] for t in decoded if t != LOG_TOPIC}
    assert devices_seen == set(DEVICES)

    # what the messages hold, per device
    img = decoded[image_topic("tekscan", "tekscan/pressure")][-1][1]
    assert (img.width, img.height, img.encoding, len(img.data)) == (19, 19, "mono8", 361)
    cube = decoded[image_topic("rubik", "rubik/taxels")][-1][1]
    assert (cube.width, cube.height, len(cube.data)) == (9, 6, 54)
    can = decoded[image_topic("sensing_can", "sensing_can/taxels")][-1][1]
    assert (can.width, can.height, len(can.data)) == (10, 4, 40)
    pose = decoded[pose_topic("polhemus", 1)][-1][1]
    q = pose.pose.orientation
    assert abs(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2 - 1) < 1e-3 and pose.frame_id == "polhemus/source"
    tf = decoded[tf_topic("polhemus")][-1][1]
    assert tf.transforms and tf.transforms[0].child_frame_id == "polhemus/s1"
    joints = decoded[json_topic("cyberglove", "cyberglove/joints")][-1][1]
    assert 1 <= joints["thumb_mcp"] <= 254
    accel = decoded[json_topic("sensing_can", "sensing_can/accel")][-1][1]
    assert set(accel["p0"]) == {"x", "y", "z"}

    # live enough: consecutive samples shown at most ~1/30 s apart in device time (median)
    for stream_topic in (json_topic(d, DEFAULT_STREAMS[d][0]) for d in DEVICES):
        stamps = np.array([doc["t_ns"] for _, doc in decoded[stream_topic]])
        gap_ms = np.median(np.diff(stamps)) / 1e6
        assert gap_ms <= 50, f"{stream_topic}: median {gap_ms:.1f} ms between live samples"
        assert [lt for lt, _ in decoded[stream_topic]] == list(stamps)  # log time = the sample's time

    logs = [m.message for _, m in decoded[LOG_TOPIC]]
    assert any("run 1 'live' running" in m for m in logs), logs
    assert any("note on run 1: cube dropped" in m for m in logs), logs
    assert any(m.startswith("run 1 stopped") for m in logs), logs
    assert all(c.get("closed") == "clean" for c in stopped["clients"].values()), stopped


def test_shipped_layout_is_the_lab_layout_and_names_bridge_topics():
    import os

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "foxglove-layout.json")
    with open(path, encoding="utf-8") as f:
        shipped = f.read()
    assert shipped == lab_layout(), "docs/foxglove-layout.json is stale: rewrite it with 'handle live --write-layout'"
    for topic in (image_topic("tekscan", "tekscan/pressure"), pose_topic("polhemus", 1), LOG_TOPIC,
                  json_topic("cyberglove", "cyberglove/joints")):
        assert f'"{topic}' in shipped
