"""Logs the log-damage tests make: one written by the recorder, and the golden log rewritten
record by record with an edit."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pipeline.core.block import SampleBlock
from pipeline.service.recorder import LoggingSettings, McapRecorder

#: ``(topic, log_time, publish_time, data) -> (log_time, publish_time, data)``, ns and bytes
MessageEdit = Callable[[str, int, int, bytes], tuple[int, int, bytes]]
#: ``(name, data) -> data`` of an attachment
AttachmentEdit = Callable[[str, bytes], bytes]


def recorded_log(directory: Path, site_text: str, *, blocks: int, rate_hz: float,
                 samples: int, seed: int = 11) -> Path:
    """A log of ``blocks`` blocks of channel ``w:s1`` (``samples`` samples of 1 µm noise each,
    at ``rate_hz`` Hz, 0.1 s apart) written by the recorder in zstd chunks of 16 KiB.

    Returns
    -------
    Path
        The log file, closed.
    """
    rng = np.random.default_rng(seed)
    with McapRecorder(directory, "short-span", site_text, "test",
                      LoggingSettings(chunk_size=16 * 1024)) as rec:
        for i in range(blocks):
            b = SampleBlock("w:s1", 10**9 + i * 10**8, rate_hz,
                            1e-6 * rng.standard_normal(samples), i)
            rec.write_block(b, log_time_ns=b.end_ns)
        return rec.current_path


def message_time_span(path: Path) -> tuple[int, int]:
    """The first and last message log times of a log (ns), from its summary."""
    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    return stats.message_start_time, stats.message_end_time


def rewrite_log(source: Path, out: Path, *, message: MessageEdit | None = None,
                attachment: AttachmentEdit | None = None) -> Path:
    """``source`` copied record by record through mcap's Writer (schemas, channels, metadata,
    attachments, messages in file order), each message and attachment passed through its edit.

    Returns
    -------
    Path
        ``out``.
    """
    with open(source, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        with open(out, "wb") as g:
            w = Writer(g, compression=CompressionType.ZSTD)
            h = r.get_header()
            w.start(profile=h.profile, library=h.library)
            sm = {sc.id: w.register_schema(sc.name, sc.encoding, sc.data)
                  for sc in s.schemas.values()}
            cm = {ch.id: w.register_channel(ch.topic, ch.message_encoding,
                                            sm.get(ch.schema_id, 0), dict(ch.metadata))
                  for ch in s.channels.values()}
            for m in r.iter_metadata():
                w.add_metadata(m.name, dict(m.metadata))
            for a in r.iter_attachments():
                data = attachment(a.name, a.data) if attachment else a.data
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, data)
            for _, ch, m in r.iter_messages(log_time_order=False):
                t, pt, data = (message(ch.topic, m.log_time, m.publish_time, m.data) if message
                               else (m.log_time, m.publish_time, m.data))
                w.add_message(cm[ch.id], t, data, pt, m.sequence)
            w.finish()
    return out
