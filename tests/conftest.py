"""Settings of the test process, made before any test module imports torch.

MKL (torch's BLAS on x86) picks its code paths by the operands' memory alignment, so one
episode run twice in one process may differ in the last bit (docs/episodes.md, throughput).
The tests that compare two runs in one process bit for bit need MKL's conditional numerical
reproducibility; ``COMPATIBLE`` gives it whatever the alignment (``AUTO`` does not here). It
is inherited by the worker processes the runner's tests spawn.
"""

import os

os.environ.setdefault("MKL_CBWR", "COMPATIBLE")
