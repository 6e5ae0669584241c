"""End to end: simulated serial sensor on a real pty and a simulated CAN node on
python-can's virtual bus → acquisition adapters → Zenoh → the pipeline in another process →
MCAP; then the log is re-identified, and the streaming result is checked against offline
identification of the same samples."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from pipeline.app.cli import main
from pipeline.app.supervise import run_with_child_pipeline
from pipeline.core.block import Event, SampleBlock
from pipeline.core.csvdata import write_csv
from pipeline.core.site.config import parse_site
from pipeline.sim.scenario import SimulationOptions
from pipeline.sim.streams import passage_series
from pipeline.stream.identifier import PassagePipeline, passage_arrays
from pipeline.stream.windows import assemble_passages
from replay.reader import open_log
from replay.reidentify import compare_results, reidentify
from tests.support.streamed_demo import demo_site, stream

T0_NS = 1_760_000_000_000_000_000


def demo_text(passages: int = 2, pace: float = 20.0) -> str:
    text = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
    return text.replace("passages = 3", f"passages = {passages}").replace(
        "pace = 20.0", f"pace = {pace}")


@pytest.fixture(scope="module")
def e2e(tmp_path_factory):
    """One run of acquisition (this process) + pipeline (child process) over Zenoh."""
    log_dir = tmp_path_factory.mktemp("log")
    text = demo_text()
    site = parse_site(text, "<demo>")
    series = passage_series(site)
    child, counters = run_with_child_pipeline(site, text, signals=series.signals,
                                              log_dir=str(log_dir), passages=2, timeout=120.0)
    logs = sorted(Path(log_dir).glob("*.mcap"))
    return site, series, child, counters, logs


def test_e2e_identifies_every_passage_within_tolerance(e2e):
    _, series, child, _, _ = e2e
    assert child.proc.returncode == 0, child.lines[-5:]
    results = [r for r in child.results if r["stage"] == "identify"]
    assert [r["status"] for r in results] == ["ok", "ok"], results
    loop = [r for r in child.results if r["stage"] == "diagnosis"]
    # The loop ran on each passage. The simulated site has no undeclared effect, and the two
    # devices' time bases agree (the serial laser's within its reads' least latency, tens of µs,
    # of the CAN node's): the loop adds nothing. A first-read anchor left them 0.4–1.8 ms apart,
    # which the loop found as time_lag or speed_profile.
    assert len(loop) == 2
    for d in loop:
        assert not d["unexplained"] and d["effects"] == [], d
        assert abs(d["EI_after"] / series.recording.EI - 1) < 5e-3
    for r in results:
        err = r["EI"] - series.recording.EI
        # Within the core tolerance: a noisy passage is within 3 reported σ and 0.5 %.
        assert abs(err) < 3 * r["EI_std"], (r["EI"], r["EI_std"])
        assert abs(err) / series.recording.EI < 5e-3
        # The axle detectors measured the speed (declared 5.5556 m/s).
        assert abs(r["vehicles"][0]["speed"] - 5.5556) < 0.05
        assert len(r["per_sensor"]) == 2


def test_the_demo_shows_three_passages_within_two_sigma():
    """``make demo``'s own seed (pipeline/sites/demo.toml), streamed in-process: three passages,
    each within 2 reported σ of the simulated EI. One seed is one draw (the demo's coverage over
    200 seeds is in ``python -m benchmarks demo_coverage``); this holds the demo to the draw
    its configuration states."""
    site = demo_site()
    series = passage_series(site)
    results = [r for r in stream(site, series).results if r["stage"] == "identify"]
    assert [r["status"] for r in results] == ["ok"] * 3
    z = [(r["EI"] - series.recording.EI) / r["EI_std"] for r in results]
    assert all(abs(v) < 2 for v in z), z


def test_e2e_every_published_block_is_logged(e2e):
    _, _, child, counters, logs = e2e
    assert logs, "no MCAP log written"
    seqs: dict[str, list[int]] = {}
    for path in logs:
        with open_log(path) as log:
            for msg in log.messages(kinds=("raw",)):
                seqs.setdefault(msg.decoded.channel, []).append(msg.decoded.seq)
    assert set(seqs) == set(counters.blocks), (set(seqs), set(counters.blocks))
    for ch, published in counters.blocks.items():
        # Sequence numbers complete: 0..n−1, each once, n = blocks published.
        assert sorted(seqs[ch]) == list(range(published)), ch
    assert child.summary["received"]["raw"] == sum(counters.blocks.values())


def test_e2e_time_bases_of_the_two_devices_agree(e2e):
    """Both simulated devices take sample 0 at the simulated world's start. The CAN node's frames
    carry their times (virtual bus, as socketcan's kernel stamps); the serial laser has no clock
    and is anchored on its reads' arrivals, the least of their latencies: tens of µs here. A
    tenth of the 5 ms sample period is the bound, well below what the loop could see."""
    *_, logs = e2e
    maps = {}
    with open_log(logs[0]) as log:
        for m in log.messages():
            if isinstance(m.decoded, Event) and m.decoded.kind == "clock_map":
                maps.setdefault(m.decoded.source, m.decoded.data)
    laser, node = maps["laser4"], maps["can-node"]
    assert laser["time_source"] == node["time_source"] == "host"
    assert 0 <= laser["host_ns"] - node["host_ns"] < 0.5e6, (laser, node)
    assert laser["anchor"]["reads"] > 10


def test_replay_reproduces_logged_results(e2e):
    _, _, child, _, logs = e2e
    re = reidentify(str(logs[0]))
    assert len(re.logged) == len(child.results) == 4  # identification + diagnosis per passage
    assert compare_results(re.results, re.logged) == 0.0
    # The CLI says the same.
    assert main(["identify", str(logs[0])]) == 0


def _blocks(signals: dict, rate: float, rng: np.random.Generator):
    """The channels cut into blocks of random sizes (1..400 samples), interleaved."""
    n = len(next(iter(signals.values())))
    out = []
    for ch, y in signals.items():
        i = seq = 0
        while i < n:
            k = int(rng.integers(1, 400))
            out.append(SampleBlock(ch, T0_NS + round(i * 1e9 / rate), rate, y[i:i + k], seq))
            i += k
            seq += 1
    order = sorted(range(len(out)), key=lambda j: (out[j].end_ns, out[j].channel))
    return [out[j] for j in order]


def test_streaming_equals_offline_identification(tmp_path):
    """Random block sizes through the streaming pipeline give exactly the result of offline
    identification (`bridgeid identify` on a CSV of the same samples and window)."""
    text = demo_text(passages=2)
    site = parse_site(text, "<demo>")
    # No axle detectors: the onset comes from the displacement itself, and the window opens up
    # to (sensor x)/(speed) ≈ 28 s earlier, so the record starts 36 s before the first entry.
    site = replace(site, axle_detectors=())
    series = passage_series(site, SimulationOptions(rate_hz=100.0, pre=36.0, noise_std=2e-5,
                                                    passages=2, interval=70.0, seed=3))
    signals = {k: v for k, v in series.signals.items() if k.startswith("w:")}
    pipe = PassagePipeline(site, diagnose=False)
    for b in _blocks(signals, series.rate_hz, np.random.default_rng(11)):
        pipe.feed_block(b)
    streamed = pipe.results
    assert [r["status"] for r in streamed] == ["ok", "ok"], streamed
    # The batch twin cuts the same passages from the whole record.
    batch = assemble_passages(T0_NS, series.rate_hz, signals, pipe.params)
    assert len(batch) == 2
    for k, (cp, r) in enumerate(zip(batch, streamed)):
        t, channels, window = passage_arrays(cp)
        csv = tmp_path / f"passage{k}.csv"
        write_csv(csv, t, channels)
        placed = PassagePipeline(site).passage_site(cp)
        toml = tmp_path / f"site{k}.toml"
        entry = placed.vehicles[0].entry_time
        detector = r'\[\[axle_detectors\]\]\nid = "\d"\nx = [^\n]*\n(fires = [^\n]*\n)?'
        toml.write_text(re.sub(detector, "",
                               text.replace("entry_time = 5.0", f"entry_time = {entry!r}")))
        out = tmp_path / f"r{k}.json"
        assert main(["identify", str(csv), "--config", str(toml), "--no-diagnose", "--window",
                     repr(window.start), repr(window.end), "--tail", repr(window.tail),
                     "--json", str(out)]) == 0
        offline = json.loads(out.read_text())
        assert abs(offline["EI"] - r["EI"]) <= 1e-12 * abs(r["EI"]), (offline["EI"], r["EI"])
        assert abs(offline["EI_std"] - r["EI_std"]) <= 1e-12 * r["EI_std"]


def test_axle_events_start_the_passage_before_the_vehicle_enters():
    """With axle detectors, the window opens at the first hit, before the entry."""
    site = parse_site(demo_text(passages=1), "<demo>")
    series = passage_series(site)
    rate = series.rate_hz
    pipe = PassagePipeline(site, diagnose=False)
    hits = np.nonzero(series.signals["axle:detectors"] >= 0)[0]
    for i in hits:
        pipe.feed_event(Event("axle", T0_NS + round(i * 1e9 / rate),
                              data={"detector": int(series.signals["axle:detectors"][i])}))
    signals = {k: v for k, v in series.signals.items() if k.startswith("w:")}
    for b in _blocks(signals, rate, np.random.default_rng(5)):
        pipe.feed_block(b)
    (r,) = pipe.results
    assert r["status"] == "ok"
    first_hit_ns = T0_NS + round(hits[0] * 1e9 / rate)
    pre = series.recording.t[0]  # the record starts `pre` s before t = 0 (negative)
    entry_ns = T0_NS + round((site.vehicles[0].entry_time - pre) * 1e9)
    assert r["window_ns"]["start"] <= first_hit_ns < entry_ns
    assert abs(r["EI"] / series.recording.EI - 1) < 3 * r["EI_std"] / r["EI"]


def test_hostile_events_are_rejected_and_counted_and_change_nothing():
    """Events anyone on the bus could publish: no entry time, speed 0 or "fast", times of 10⁴⁰
    ns or a day away. Each is rejected and counted; the passage is identified exactly as
    without them."""
    site = parse_site(demo_text(passages=1), "<demo>")
    series = passage_series(site)
    rate = series.rate_hz
    signals = {k: v for k, v in series.signals.items() if k.startswith("w:")}
    blocks = _blocks(signals, rate, np.random.default_rng(5))
    entry = T0_NS + round((site.vehicles[0].entry_time - series.recording.t[0]) * 1e9)
    hostile = [Event("vehicle", T0_NS, data={"speed": 5.0}),
               Event("vehicle", T0_NS, data={"speed": 0, "entry_time_ns": entry}),
               Event("vehicle", T0_NS, data={"speed": "fast", "entry_time_ns": entry}),
               Event("vehicle", T0_NS, data={"speed": 5.0, "entry_time_ns": 10**40}),
               Event("axle", 10**40, data={"detector": 0}),
               Event("axle", T0_NS + 86_400 * 10**9, data={"detector": 0})]
    hits = [Event("axle", T0_NS + round(i * 1e9 / rate),
                  data={"detector": int(series.signals["axle:detectors"][i])})
            for i in np.nonzero(series.signals["axle:detectors"] >= 0)[0]]
    results = []
    for events in ([], hostile):
        pipe = PassagePipeline(site, diagnose=False)
        pipe.feed_block(blocks[0])  # the data clock starts
        for e in events + hits:
            pipe.feed_event(e)
        for b in blocks[1:]:
            pipe.feed_block(b)
        assert pipe.counters.rejected_events == len(events)
        results.append(pipe.results)
    clean, attacked = results
    assert [r["status"] for r in attacked] == ["ok"]
    assert attacked[0]["EI"] == clean[0]["EI"] and attacked[0]["EI_std"] == clean[0]["EI_std"]
