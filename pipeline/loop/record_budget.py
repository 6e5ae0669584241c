"""The diagnosis of a long record on a time and memory budget: refused with a clear note.

The closed loop (:mod:`pipeline.loop.diagnose`) works on the whole record: its forward model
holds several (n_t, n_s) arrays and refits them for every candidate effect, so its cost grows
with the number of samples n_t and with what the data make it try. A five-million-row export
(50 s at 100 kHz) kept it busy for more than 300 s; the identification of the same record
takes about 3 s.

Averaging the record down for the loop was tried and is not done: on a simulated passage with
the declared model exactly (1 kHz, 2 sensors, no effect), the loop on the whole record adds no
effect, while on block means of 2, 5 or 10 samples, or on every 2nd or 5th sample, it adds a
``speed_profile`` (and at 5 and 10 a ``stiffness_loss``) — the loop's answer depends on the
rate it is given, so an averaged record would give a different diagnosis, not a cheaper one.
On 20 000 block means of two 5-million-row records it still took 20 and 77 s.

So a record over :data:`MAX_SAMPLES` samples is identified from every sample and the loop is not
run; the note says so and what to do (cut the record to the passage). Records up to the budget
(a 75 s passage at 200 Hz has 15 000) are diagnosed as before.
"""

from __future__ import annotations

__all__ = ["MAX_SAMPLES", "budget_note"]

#: Samples the loop is run on at most: 250 s at 200 Hz, 50 s at 1 kHz. The loop's cost on a
#: record of this size is tens of seconds to minutes (it grows with n_t and the candidates).
MAX_SAMPLES = 50_000


def budget_note(n_samples: int, max_samples: int = MAX_SAMPLES) -> str:
    """Why the loop is not run on a record of ``n_samples`` samples, or ``""`` when it is."""
    if n_samples <= max_samples:
        return ""
    return (f"diagnosis not run: the record has {n_samples} samples, over the loop's budget of "
            f"{max_samples} (its cost grows with the samples: minutes and gigabytes here); EI "
            "above is from every sample; to close the loop, cut the record to the passage")
