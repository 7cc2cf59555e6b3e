"""Every stream that appears while a Foxglove viewer is connected reaches it.

A real router on loopback, a real ``handle live``, a real WebSocket viewer (subprotocol
``foxglove.sdk.v1``) that subscribes to each channel the moment it is advertised, as
Foxglove and the other live tests' viewers do. Streams start while the viewer is
connected: their first samples come back to back (a run's start), so the bridge makes
their channels at once while its Zenoh threads are busy handing samples on.

The Foxglove server sends a channel's ``advertise`` before it has registered the channel
for the viewer; a subscription that arrives in between is refused ("Unknown channel ID",
a status message to the viewer) and that topic would stay silent for the whole run. It
happens, if at all, mostly to the first channel a ``handle live`` process makes while a
viewer is connected, so the test starts the bridge afresh for each of a few rounds.
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time

import numpy as np
import pytest

from acq_common import messages
from acq_console.live import LOG_TOPIC, json_topic
from formats.catalog import STREAMS
from tests.support.zenoh_router import Proc, free_port, router_endpoint, zclient, zrouter  # noqa: F401 (fixtures)

pytestmark = pytest.mark.slow

websockets = pytest.importorskip("websockets", reason="the Foxglove tests need the 'websockets' package (test extras)")

STREAM = "cyberglove/joints"
CLIENTS = 64  # streams starting together (a lab's run start)
ROUNDS = 10  # fresh `handle live` processes, each with a viewer connected before the streams start
PERIOD_NS = round(1e9 / 30)  # the clients' live rate
DELIVERY_BOUND_S = 10.0  # how long an advertised topic may stay silent while its stream is sent
MESSAGE_DATA = 1


def _sample(t_ns: int, seq: int) -> str:
    values = np.full(STREAMS[STREAM].shape, seq % 200, STREAMS[STREAM].dtype)
    return json.dumps({"t_ns": t_ns, "seq": seq, "values": values.tolist()})


def _send_streams(zclient, keys: messages.Keys, stop: threading.Event) -> None:
    """Every client's stream at its live rate until ``stop``, the first samples back to back."""
    pubs = [zclient.declare_publisher(keys.live(f"glove{i}", STREAM)) for i in range(CLIENTS)]
    t0 = time.time_ns() // PERIOD_NS * PERIOD_NS
    seq = 0
    try:
        while not stop.is_set():
            for pub in pubs:
                pub.put(_sample(t0 + seq * PERIOD_NS, seq))
            seq += 1
            stop.wait(PERIOD_NS / 1e9)
    finally:
        for pub in pubs:
            pub.undeclare()


async def _view(port: int, started: threading.Event) -> tuple[dict[str, int], list[str]]:
    """Subscribe to each channel as it is advertised; messages by topic, and the server's statuses.

    Ends when every client's topic has delivered, or when DELIVERY_BOUND_S passed since the
    last advertise or a topic's first message."""
    channels: dict[int, str] = {}  # channel id (= subscription id) -> topic
    count: dict[str, int] = {}
    statuses: list[str] = []
    wanted = {json_topic(f"glove{i}", STREAM) for i in range(CLIENTS)}
    # close_timeout: the server, busy sending, may not answer the closing handshake at once
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None,
                                  close_timeout=1) as ws:
        assert json.loads(await ws.recv())["op"] == "serverInfo"
        started.set()
        quiet_until = time.monotonic() + DELIVERY_BOUND_S
        while not wanted <= {t for t, n in count.items() if n}:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.01, quiet_until - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(msg, bytes):
                assert msg[0] == MESSAGE_DATA
                (sub,) = struct.unpack_from("<I", msg, 1)
                if not count.get(channels[sub]):
                    quiet_until = time.monotonic() + DELIVERY_BOUND_S
                count[channels[sub]] = count.get(channels[sub], 0) + 1
                continue
            doc = json.loads(msg)
            if doc["op"] == "advertise":
                channels.update({ch["id"]: ch["topic"] for ch in doc["channels"]})
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": ch["id"], "channelId": ch["id"]} for ch in doc["channels"]]}))
                quiet_until = time.monotonic() + DELIVERY_BOUND_S
            elif doc["op"] == "status":
                statuses.append(doc["message"])
    return {t: count.get(t, 0) for t in set(channels.values()) if t != LOG_TOPIC}, statuses


def _round(zclient, endpoint: str, log_path: str) -> tuple[dict[str, int], list[str], str]:
    keys = messages.Keys("handle")
    port = free_port()
    live = Proc(["live", "--connect", endpoint, "--foxglove", f"127.0.0.1:{port}"], log_path)
    stop, started = threading.Event(), threading.Event()
    sender = threading.Thread(target=lambda: started.wait(30) and _send_streams(zclient, keys, stop), daemon=True)
    try:
        live.wait_log("live view for Foxglove on", timeout=30)
        sender.start()
        got, statuses = asyncio.run(_view(port, started))
    finally:
        stop.set()
        started.set()
        sender.join(10)
        live.close()
    return got, statuses, live.log()


def test_every_stream_started_while_a_viewer_is_connected_reaches_it(zrouter, zclient, router_endpoint, tmp_path):
    healed = 0
    for r in range(ROUNDS):
        got, statuses, log = _round(zclient, router_endpoint, str(tmp_path / f"live{r}.log"))
        wanted = {json_topic(f"glove{i}", STREAM) for i in range(CLIENTS)}
        assert wanted <= set(got), f"round {r}: never advertised: {sorted(wanted - set(got))}"
        silent = sorted(t for t in wanted if not got[t])
        assert not silent, (f"round {r}: advertised, subscribed, never delivered: {silent}; "
                            f"the server said {statuses}; bridge log:\n{log}")
        healed += log.count("advertised again")
    print(f"{ROUNDS} rounds of {CLIENTS} streams: every topic delivered; "
          f"{healed} refused subscriptions healed by advertising the channel again")
