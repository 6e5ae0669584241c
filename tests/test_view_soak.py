"""Soak (≤ 60 s): the demo's simulated devices through the pipeline child, its live view under
a hostile client (subscriptions to unknown ids, garbage, reconnecting each time the guard
drops it) while a fresh client connects every second. Every fresh client is served, every passage
identified, the log complete."""

from __future__ import annotations

import queue
import threading
import time
from importlib import resources

import pytest

from pipeline.app.supervise import run_with_child_pipeline
from pipeline.core.site.config import parse_site
from pipeline.core.site.live_view import LiveViewRequest
from pipeline.core.transport import free_port
from pipeline.sim.streams import passage_series
from replay.reader import open_log
from tests.support.foxglove_client import FoxgloveClient, hostile_session

pytestmark = pytest.mark.timeout(240)
DEMO_TOML = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
PASSAGES = 2  # the run ≈ 20 s of simulated devices at 20 × real time
TEXT = DEMO_TOML.replace("passages = 3", f"passages = {PASSAGES}")
#: the devices run for ≈ 6–9 s of wall time (their pace, not the machine's speed, sets it): a
#: fresh client each second gives several in any run
FRESH_EVERY_S = 1.0


def test_view_under_a_hostile_client_serves_every_fresh_one(tmp_path) -> None:
    site = parse_site(TEXT, "<demo>")
    series = passage_series(site)
    port = free_port()
    url = f"ws://127.0.0.1:{port}"
    children: queue.Queue = queue.Queue()
    outcome: dict = {}
    done = threading.Event()

    def run() -> None:
        try:
            outcome["run"] = run_with_child_pipeline(
                site, TEXT, signals=series.signals, log_dir=str(tmp_path), passages=PASSAGES,
                timeout=120.0, on_child=children.put,
                view=LiveViewRequest("127.0.0.1", port, 100.0, True))
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            outcome["error"] = exc
        finally:
            done.set()

    def hostile() -> None:
        while not done.is_set():
            try:
                hostile_session(url)
            except Exception:  # noqa: BLE001, S110 - refused (503, closed) while the run ends
                pass

    fresh: list[tuple[bool, str]] = []  # (served, how long it took or why not)
    started: queue.Queue = queue.Queue()

    def visitors() -> None:
        child = started.get()
        # until the last passage's last result: the child closes its view a second or more
        # after it (once drained), so a client refused before then was refused for real
        def running() -> bool:
            return not done.is_set() and child.finished_passages() < PASSAGES

        def visit() -> None:
            t0 = time.monotonic()
            try:
                c = FoxgloveClient(url, open_timeout=5)
            except Exception as exc:  # noqa: BLE001 - not let in: a failure unless the run ended
                if running():
                    fresh.append((False, f"not let in: {exc!r}"))
                return
            got = c.wait_for(lambda: bool(c.messages.get("/bridgeid/status")), 10)
            took = time.monotonic() - t0
            c.close()
            if got or running():
                fresh.append((got, f"{took:.1f} s" if got else
                              f"no status in 10 s; channels {len(c.channels)}, "
                              f"closed {c.closed.is_set()}"))

        # one fresh client every FRESH_EVERY_S, each on its own thread: a slow one does not
        # delay the next
        visits = []
        while not done.wait(FRESH_EVERY_S) and running():
            visits.append(threading.Thread(target=visit, daemon=True))
            visits[-1].start()
        for v in visits:
            v.join(20)

    runner = threading.Thread(target=run, daemon=True)
    runner.start()
    child = children.get(timeout=60)
    assert child.ready.wait(60), child.lines[-5:]
    started.put(child)
    threads = [threading.Thread(target=f, daemon=True) for f in (hostile, visitors)]
    for t in threads:
        t.start()
    runner.join(180)
    for t in threads:
        t.join(30)
    assert "error" not in outcome, outcome
    child, counters = outcome["run"]
    view = child.summary["view"]
    print(f"\nfresh clients: {fresh}; view: {view}")
    assert len(fresh) >= 4 and all(ok for ok, _ in fresh), fresh
    assert view["refused"]["clients dropped (over a limit)"] >= 3
    identified = [r for r in child.results if r["stage"] == "identify"]
    assert [r["status"] for r in identified] == ["ok"] * PASSAGES
    (log_file,) = tmp_path.glob("*.mcap")
    with open_log(log_file) as log:
        raw = sum(1 for _ in log.messages(kinds=("raw",)))
        results = [m.decoded for m in log.messages(kinds=("result",))]
    assert raw == sum(counters.blocks.values())  # every block published is in the log
    assert results == child.results
