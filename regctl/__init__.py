"""regctl: print-registration compensator design for rotogravure presses.

Data flows one way: ``plant`` (parameters) -> ``model`` (equations) ->
``simulate`` / ``linearize`` -> design -> closed-loop validation -> reports.
"""

import os as _os

# regctl's linear algebra works on small matrices (tens to a few hundred
# rows), where a multi-threaded BLAS only adds synchronisation: on a loaded
# 2-core machine a 110 x 110 product took 33 ms with OpenBLAS threads and
# 0.34 ms without.  Parallelism comes from processes (closed-loop runs).
# Set before numpy is imported; a user's explicit setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
