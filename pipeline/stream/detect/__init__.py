"""The decay detector: where a passage starts and where its response has decayed.

A passage is the stretch from an onset to the decay of the response, the window over which the
time integrals are taken (docs/method.md §6.2). The detector runs ObsPy-style triggers with
on/off thresholds over the response channels' squared normalised deviation from a quiet
reference, and has a plain batch twin that the tests hold it to.

Modules: :mod:`.detector` (the streaming :class:`DecayDetector` and the batch
:func:`detect_passages`), :mod:`.types` (parameters, axle events, passage windows),
:mod:`.reference` and :mod:`.reference_store` (the quiet reference), :mod:`.characteristic`
(the characteristic functions) and :mod:`.stacking` (frames to stacked arrays).
"""

from pipeline.stream.detect.detector import DecayDetector, detect_passages
from pipeline.stream.detect.types import AxleEvent, DetectParams, PassageWindow, SampleCounts

__all__ = ["AxleEvent", "DecayDetector", "DetectParams", "PassageWindow", "SampleCounts",
           "detect_passages"]
