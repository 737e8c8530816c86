"""The one place that decides how the planner's hot loops are compiled.

Every kernel is compiled by numba in nopython mode with its on-disk cache, so that a new process
loads the machine code instead of compiling again. ``NUMBA_DISABLE_JIT=1`` turns the same functions
into plain Python (slow, but handy for debugging and coverage).
"""

from __future__ import annotations

import numba

njit = numba.njit(cache=True, nogil=True, fastmath=False)
