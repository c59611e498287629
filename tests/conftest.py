"""Settings for the whole test session.

MKL's default BLAS code paths depend on the memory alignment of their operands, so the same
episode run twice in one process can differ in the last bits (about 1e-14 after one tick, more
later) when allocations land differently. ``MKL_CBWR=COMPATIBLE`` makes the results independent
of alignment; it must be set before torch first calls MKL, hence here, before any test module
imports torch. Runs that need bit-identical repeats outside the tests set it the same way
(docs/episodes.md).
"""

import os

os.environ.setdefault("MKL_CBWR", "COMPATIBLE")
