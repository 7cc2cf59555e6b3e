"""The live views' feed over a real Zenoh router: a stream's samples reach the viewers one per
slot of device time however they bunch on the way (a Zenoh batch, a client that got the
processor late and sends the slots it missed together), and a second sample in a slot is
thinned, counted."""

from __future__ import annotations

import json
import threading

import numpy as np

from acq_common import messages
from acq_console.feed import MAILBOX, LabFeed
from formats.catalog import STREAMS
from tests.support.zenoh_router import router_endpoint, wait_until, zclient, zrouter  # noqa: F401 (fixtures)

STREAM = "cyberglove/joints"
RATE_HZ = 30.0
PERIOD_NS = round(1e9 / RATE_HZ)
T0 = 1_800_000_000 * 1_000_000_000 // PERIOD_NS * PERIOD_NS  # a slot's start


def _sample(t_ns: int, seq: int) -> str:
    values = np.full(STREAMS[STREAM].shape, seq % 200, STREAMS[STREAM].dtype)
    return json.dumps({"t_ns": t_ns, "seq": seq, "values": values.tolist()})


def test_samples_of_distinct_slots_pass_whole_when_they_bunch_and_a_second_in_a_slot_is_thinned(zrouter, zclient):
    keys = messages.Keys("handle")
    got: list[tuple[int, int]] = []
    lock = threading.Lock()

    def on_samples(samples):
        with lock:
            got.extend((s.seq, s.t_ns) for s in samples if s.stream == STREAM)

    feed = LabFeed(zrouter, keys, rate_hz=RATE_HZ, on_samples=on_samples).start()
    try:
        pub = zclient.declare_publisher(keys.live("glove", STREAM))
        # a client's missed slots, sent back to back: one sample in each of MAILBOX slots
        bunch = [(T0 + k * PERIOD_NS + 1_000_000, k) for k in range(MAILBOX)]
        # then two samples in one slot: the second is thinned
        later = T0 + (MAILBOX + 2) * PERIOD_NS
        wait_until(lambda: pub.matching_status.matching, 10, "the feed's subscriber known to the publisher")
        for t, seq in bunch:
            pub.put(_sample(t, seq))
        wait_until(lambda: any(seq == MAILBOX - 1 for seq, _ in list(got)), 10, "the bunch handed on")
        pub.put(_sample(later, 100))
        pub.put(_sample(later + PERIOD_NS // 3, 101))
        pub.put(_sample(later + PERIOD_NS, 102))  # the next slot: passes
        wait_until(lambda: any(seq == 102 for seq, _ in list(got)), 10, "the last sample handed on")
    finally:
        feed.close()
    seqs = [seq for seq, _ in got]
    assert seqs == [k for _, k in bunch] + [100, 102], seqs
    assert feed.stats.thinned >= 1

