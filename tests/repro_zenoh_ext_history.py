"""Minimal reproduction, on loopback, of why bridgeid does not build catch-up on ``zenoh.ext``.

    .venv/bin/python tests/repro_zenoh_ext_history.py [ROUNDS]

An advanced publisher caches the last 21 of 30 messages (9..29). A late advanced subscriber with
``HistoryConfig()`` is declared, and 10 live messages (30..39) are published at once, as a
running acquisition does. What does the subscriber get? The cache's content *when the history
query reaches the publisher*: when the live puts got there first, they pushed 9..18 out of the
cache and the subscriber starts at 19, contiguous and without a miss reported. And the API has no
signal that the history is complete, so a consumer that merges history and live data in time
order can only wait and hope. Prints, per round, the first and last sequence number received
and the count; then how many rounds did not start at 9. Not collected by pytest (no ``test_``).
Measured with zenoh 1.10.2 on this 2-core machine (two test suites running beside): 36 of 40
rounds started at 10 to 19, most at 19 with 21 messages; through bridgeid's former transport,
whose Python work delayed the live puts, 1 to 2 rounds in 20.
Related upstream threads: eclipse-zenoh/zenoh#1753 (the advanced subscriber starts delivering
before its history query has completed once history_depth samples are pending) and
ros2/rmw_zenoh#263 (publication before subscriber discovery).
"""

from __future__ import annotations

import json
import socket
import sys
import threading

import zenoh
import zenoh.ext as zext


def _config(listen: list[str], connect: list[str]) -> zenoh.Config:
    conf = zenoh.Config()  # never used as is: loopback endpoints only, no multicast
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_round() -> list[int]:
    ep = f"tcp/127.0.0.1:{_free_port()}"
    pub_session = zenoh.open(_config([ep], []))
    sub_session = zenoh.open(_config([], [ep]))
    got: list[int] = []
    done = threading.Event()
    try:
        pub = zext.declare_advanced_publisher(
            pub_session, "repro/key", cache=zext.CacheConfig(21),
            sample_miss_detection=zext.MissDetectionConfig(heartbeat=None,
                                                           sporadic_heartbeat=None))
        for i in range(30):
            pub.put(str(i))
        pause = threading.Event()
        while not list(sub_session.info.peers_zid()):
            pause.wait(0.01)  # connected first: the history query reaches only connected nodes

        def on_sample(sample: zenoh.Sample) -> None:
            got.append(int(sample.payload.to_string()))
            if got[-1] == 39:
                done.set()

        sub = zext.declare_advanced_subscriber(sub_session, "repro/key", on_sample,
                                               history=zext.HistoryConfig())
        for i in range(30, 40):  # live, right away
            pub.put(str(i))
        done.wait(10)
        sub.undeclare()
        pub.undeclare()
    finally:
        sub_session.close()
        pub_session.close()
    return got


def main() -> int:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    late = 0
    for r in range(rounds):
        got = one_round()
        first = got[0] if got else None
        late += first != 9
        print(f"round {r + 1}: {len(got)} messages, {first} .. {got[-1] if got else None}")
    print(f"{late} of {rounds} rounds did not start at 9 (the oldest cached before subscribing)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
