"""The one place that decides how the planner's hot loops are compiled.

Every kernel is compiled by numba in nopython mode with its on-disk cache, so that a new process
loads the machine code instead of compiling again. ``NUMBA_DISABLE_JIT=1`` turns the same functions
into plain Python (slow, but handy for debugging and coverage).

Numba checks a cached kernel against its own file only: a solver kernel that calls a cost kernel of
another file keeps its old machine code when only the cost's file changes. So the caches of this folder
are dropped whenever any of its sources changes (:func:`drop_stale_caches`, at import).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numba

CACHE_SUFFIXES = (".nbi", ".nbc")  # numba's cache index and data files
STAMP = "kernel-sources.sha256"   # the digest of the sources the caches were compiled from


def drop_stale_caches(folder: Path) -> bool:
    """Delete numba's caches in ``folder/__pycache__`` unless they were compiled from the ``*.py`` sources
    there now; returns whether it did. A folder that cannot be written (an installed package) is left alone."""
    digest = hashlib.sha256()
    for source in sorted(folder.glob("*.py")):
        digest.update(source.name.encode() + b"\0" + source.read_bytes())
    cache = folder / "__pycache__"
    stamp = cache / STAMP
    try:
        if stamp.exists() and stamp.read_text() == digest.hexdigest():
            return False
        for path in cache.glob("*"):
            if path.suffix in CACHE_SUFFIXES:
                path.unlink()
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest.hexdigest())
    except OSError:
        return False
    return True


drop_stale_caches(Path(__file__).parent)
njit = numba.njit(cache=True, nogil=True, fastmath=False)
# The small functions the solver's loops call once per stage (a cost term, a constraint, a model step): inlined into
# their callers in numba's own IR. A call numba leaves to LLVM passes its array arguments with their reference
# counts, which cost more than many of these functions' arithmetic; inlined, they are pruned.
njit_inline = numba.njit(cache=True, nogil=True, fastmath=False, inline="always")
