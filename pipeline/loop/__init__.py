"""Closing the loop (docs/method.md §7, §8): after an identification, compare the model with the
measurement in every form (W₀, the low-passed time history, the quiet windows), trace a
significant residual to an effect the declared model lacks, add it only when the evidence (BIC)
says so and it is identifiable, and report EI before and after — or say that the residual is
unexplained and EI unreliable.

Modules: forward (the passage's forward model), residuals, effects (the library), diagnose (model
selection), trend (across passages: environmental trend, linearity), report (Markdown + PNG).
The before/after table and the timing are in ``benchmarks/``; the simulated scenarios with
undeclared effects that they and the tests use are in ``tests/support/scenarios.py``.
"""

from pipeline.loop.diagnose import Diagnosis, diagnose

__all__ = ["Diagnosis", "diagnose"]
