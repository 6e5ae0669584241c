"""Shared pieces of the reliability tests: the demo site with test-sized options, a run of the
acquisition (this process, adapters chosen by the test) with the pipeline in a child process
(``bridgeid pipeline``) over Zenoh on loopback, and MCAP log readers that tolerate cut files."""

from __future__ import annotations

import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from importlib import resources
from pathlib import Path
from typing import Self

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from acquire.adapter import Adapter
from acquire.service import AcquisitionService
from pipeline.app.supervise import PipelineChild
from pipeline.core import wire
from pipeline.core.site.config import SiteConfig, parse_site
from pipeline.core.transport import ZenohSettings, free_port
from pipeline.service.recorder import LoggingSettings, McapRecorder

#: A 12 m single span crossed in under 4 s (passage to decay), one laser on a simulated serial
#: port at real-time pace: for tests that need wall-clock behaviour (unplug/replug) to be short.
SHORT_SPAN = """\
[site]
name = "short-span"

[structure]
spans = [12.0]
mass_per_length = 1000.0
EI_design = 1.0e9
damping_ratio = 0.03
elements_per_span = 12

[[sensors]]
id = "s1"
x = 6.0
quantity = "displacement"

[[vehicles]]
id = "T"
speed = 15.0
entry_time = 3.0
lateral_factor = 1.0
[[vehicles.axles]]
id = "Ta1"
load = 100000.0
offset = 0.0
[[vehicles.axles]]
id = "Ta2"
load = 150000.0
offset = 3.0

[[devices]]
id = "laser"
kind = "sim_serial"
protocol = "keyence"
rate_hz = 500.0
block_size = 25
pace = 1.0
[[devices.channels]]
name = "w:s1"
scale = 0.001
range = [-0.5, 0.5]

[identify]
pre_window = 1.0

[simulation]
rate_hz = 500.0
pre = 2.0
noise_std = 2.0e-6
passages = 3
interval = 5.0
seed = 3
"""

DEMO = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")


def site_text(*, passages: int = 3, pace: float = 50.0, pre: float = 14.0,
              laser_protocol: str = "keyence", extra: str = "", flush: float | None = None) -> str:
    """The demo site with the given number of passages, pace (× real time), quiet lead-in (s),
    laser protocol; ``extra`` TOML is appended (e.g. more devices); ``flush`` sets
    ``[logging] flush_interval_s``."""
    text = (DEMO.replace("passages = 3", f"passages = {passages}")
            .replace("pace = 20.0", f"pace = {pace}")
            .replace("pre = 6.0", f"pre = {pre}")
            .replace('protocol = "keyence"', f'protocol = "{laser_protocol}"'))
    if flush is not None:
        text += f"\n[logging]\nflush_interval_s = {flush}\nfsync = false\n"
    return text + extra


def specs_of(site: SiteConfig):
    return {s.id: s for s in list(site.devices)}


class Run:
    """Pipeline child + in-process acquisition with the given adapters (a context manager).

    ``start_acquisition()`` waits for the child to subscribe, then starts the adapters; results
    arrive in ``child.results``. The acquisition logs locally to ``acq_log`` (its own recorder).
    """

    def __init__(self, site: SiteConfig, text: str, adapters: Sequence[Adapter], workdir: Path,
                 *, passages: int | None = None, timeout: float = 120.0, port: int | None = None,
                 local_log: bool = True) -> None:
        self.site, self.text, self.adapters = site, text, list(adapters)
        self.workdir = Path(workdir)
        self.port = port or free_port()
        self.listen = f"tcp/127.0.0.1:{self.port}"
        self.passages, self.timeout = passages, timeout
        self.cfg = self.workdir / "site.toml"
        self.cfg.write_text(text, encoding="utf-8")
        self.pipe_log = self.workdir / "pipeline-log"
        self.acq_log = self.workdir / "acquisition-log"
        self.children: list[PipelineChild] = []
        self.recorder = (McapRecorder(self.acq_log, site.name + "-acq", text, "test",
                                      LoggingSettings(flush_interval_s=0.2, fsync=False))
                         if local_log else None)
        self.acq: AcquisitionService | None = None

    @property
    def child(self) -> PipelineChild:
        return self.children[-1]

    def start_child(self) -> PipelineChild:
        # No closed loop in these children: the tests check transport, logs and identification,
        # and a diagnosis (seconds of CPU each) only slows them on a loaded machine.
        child = PipelineChild(str(self.cfg), self.listen, log_dir=str(self.pipe_log),
                              passages=self.passages, timeout=self.timeout, diagnose=False)
        self.children.append(child)
        if not child.ready.wait(60.0):
            raise AssertionError("pipeline child not ready: " + " | ".join(child.lines[-5:]))
        return child

    def start_acquisition(self) -> AcquisitionService:
        self.acq = AcquisitionService(self.site, ZenohSettings(mode="peer", connect=(self.listen,)),
                                      adapters=self.adapters, recorder=self.recorder)
        first = self.acq.specs[0].channels[0].name
        assert self.acq.publisher.wait_for_subscribers("raw", first, timeout=20.0)
        self.acq.start()
        return self.acq

    def wait_results(self, n: int, timeout: float, child: PipelineChild | None = None) -> list:
        """The child's passage results (identification or abort; not the diagnoses that may
        follow an identification) once there are ``n`` of them or ``timeout`` s passed."""
        child = child or self.child
        deadline = time.monotonic() + timeout
        while (len(passage_results(child)) < n and time.monotonic() < deadline
               and not child.done.is_set()):
            child.changed.wait(0.5)
            child.changed.clear()
        return passage_results(child)

    def wait_until(self, pred: Callable[[], bool], timeout: float) -> bool:
        done = threading.Event()
        deadline = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > deadline:
                return False
            done.wait(0.1)  # polling a condition set by other threads, with a deadline
        return True

    def close(self) -> None:
        try:
            if self.acq is not None:
                self.acq.stop()
        finally:
            if self.recorder is not None:
                self.recorder.close()
            for c in self.children:
                c.stop()
                if c.proc.stdout is not None:
                    c.proc.stdout.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def passage_results(child: PipelineChild) -> list[dict]:
    """Results about passages (ok / timed_out / failed / aborted), without diagnoses."""
    return [r for r in child.results if r.get("stage") != "diagnosis"]


def read_messages(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log_time_ns, data) of every complete message of an MCAP file, cut or not."""
    out: list[tuple[str, int, bytes]] = []
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    out.append((channels[rec.channel_id], rec.log_time, rec.data))
        except (EndOfFile, McapError):
            pass  # a cut file: what came before the cut is what a recovery keeps
    return out


def logged_events(paths: Sequence[Path]) -> list:
    return [wire.decode_event(d) for p in paths for t, _, d in read_messages(p) if t == "/event"]


def logged_blocks(paths: Sequence[Path]) -> list:
    return [wire.decode_block(d) for p in paths for t, _, d in read_messages(p)
            if t.startswith("/raw/")]


def tmpdir() -> tempfile.TemporaryDirectory:
    return tempfile.TemporaryDirectory(prefix="bridgeid-rel-")


__all__ = ["Run", "logged_blocks", "logged_events", "parse_site", "read_messages", "site_text",
           "specs_of"]
