"""One BLAS thread for the ``fusion`` command, set before NumPy loads.

The library's matrices are small (a few hundred columns at most), where BLAS threads gain
nothing, and on a busy machine they cost far more: a dot product of 30 000 numbers took
7.8 ms with OpenBLAS's threads competing for the 2 cores another process used, and 5 us on
one thread. OpenBLAS (NumPy's and SciPy's), OpenMP and MKL read these variables once, when
they load, so :mod:`fusion.cli` imports this module first. When the user set any of them,
none is touched: OpenBLAS reads its own before ``OMP_NUM_THREADS``, so setting only the
others would override the user's choice. Dask's worker processes start with one thread
each already (``distributed.nanny``).
"""

from __future__ import annotations

import os

THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

if not any(name in os.environ for name in THREAD_VARIABLES):
    os.environ.update(dict.fromkeys(THREAD_VARIABLES, "1"))
