"""Pure computation of the racing stack: tracks, planner model and cost, solvers, planners. No I/O but config files.

Importing this package limits BLAS and OpenMP to one thread (``RACING_BLAS_THREADS`` overrides): the planners'
matrices are small, and on two cores a second BLAS thread made a 240-variable Newton step ~10x slower, made
seeded races non-reproducible (multi-threaded sums vary) and hid compute time from the thread CPU time that the
asynchronous execution mode measures.
"""

import os as _os

from threadpoolctl import threadpool_limits as _threadpool_limits

_threadpool_limits(limits=int(_os.environ.get("RACING_BLAS_THREADS", "1")))
