"""Streaming stages: alignment, running integrals, baseline/noise, passage detection, assembly.

Each stage is an object owning explicit state (``update(...) -> self`` and named results) with a
pure batch twin, and gives the batch result whatever the block sizes (see tests/test_stream_*.py).
"""

from pipeline.stream.align import AlignedFrame, ChannelAligner, Gap
from pipeline.stream.baseline import Baseline, fit_baseline, integral_std
from pipeline.stream.detect import (
    ActivePassage,
    AxleEvent,
    DecayDetector,
    DetectParams,
    PassageWindow,
    detect_passages,
    detect_passages_reference,
)
from pipeline.stream.integrator import IntegralResult, RunningIntegrator, integrate
from pipeline.stream.windows import (
    AbortedPassage,
    CompletedPassage,
    PassageAssembler,
    assemble_passages,
)

__all__ = [
    "AbortedPassage", "ActivePassage", "AlignedFrame", "AxleEvent", "Baseline", "ChannelAligner",
    "CompletedPassage", "DecayDetector", "DetectParams", "Gap", "IntegralResult",
    "PassageAssembler", "PassageWindow", "RunningIntegrator", "assemble_passages",
    "detect_passages", "detect_passages_reference", "fit_baseline", "integral_std", "integrate",
]
