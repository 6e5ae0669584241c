"""Reference implementations the optimised product code is tested (and benchmarked) against."""

from __future__ import annotations

from pipeline.stream.align import ChannelAligner


class FullScanAligner(ChannelAligner):
    """The aligner without its waiting-channels shortcut: every block scans every channel (the
    reference the shortcut is measured against here and tested against in the suite)."""

    @property
    def _waiting(self):
        return None

    @_waiting.setter
    def _waiting(self, value) -> None:
        pass
