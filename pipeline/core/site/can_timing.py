"""CAN channels' loss detection, checked when the site file is read: a ``counter`` signal or a
``period_ms`` per sample message (one value per message, none on event messages), agreeing with
the DBC through :func:`pipeline.core.dbc.message_timing` — the rule the CAN adapter applies.

``ctx`` is the device's :class:`~pipeline.core.site.table.Table` (``ctx.error(key_path,
reason)`` returns the ConfigError to raise); ``channels`` the device's ChannelSpecs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def check_timing_keys(ctx: Any, channels: Sequence[Any], path: str) -> None:
    """``counter``/``period_ms`` belong to sample messages, one value per message."""
    stated: dict[tuple[str, str], tuple[object, int]] = {}
    for j, ch in enumerate(channels):
        for key, value in (("counter", ch.counter), ("period_ms", ch.period_ms)):
            if value in ("", None):
                continue
            if ch.is_event:
                raise ctx.error(f"{path}.channels[{j}].{key}", "event messages are sent when "
                               "they happen: no counter or period to check")
            first = stated.setdefault((ch.message, key), (value, j))
            if first[0] != value:
                raise ctx.error(f"{path}.channels[{j}].{key}",
                               f"message {ch.message!r} has {key} {first[0]!r} "
                               f"(channels[{first[1]}]), not {value!r}")


def check_timing(ctx: Any, db: Any, channels: Sequence[Any], path: str,
                      rate_hz: float) -> None:
    """Every sample message has a counter or a period (``pipeline.core.dbc.message_timing``)."""
    from pipeline.core.dbc import TimingError, message_timing

    for message in dict.fromkeys(ch.message for ch in channels if not ch.is_event):
        own = [(j, ch) for j, ch in enumerate(channels) if ch.message == message]
        counter = next((ch.counter for _, ch in own if ch.counter), "")
        period = next((ch.period_ms for _, ch in own if ch.period_ms is not None), None)
        try:
            message_timing(db.get_message_by_name(message), rate_hz, counter, period)
        except TimingError as exc:
            j = next((j for j, ch in own if exc.key != "message"
                      and getattr(ch, exc.key) not in ("", None)), own[0][0])
            raise ctx.error(f"{path}.channels[{j}].{exc.key}", str(exc)) from None
