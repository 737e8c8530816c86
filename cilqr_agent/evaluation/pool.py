"""A process pool that outlives its workers: one that dies is replaced and its task given again.

``concurrent.futures.ProcessPoolExecutor`` breaks as a whole when one worker dies (``BrokenProcessPool``:
every pending task is lost), which a long evaluation cannot afford: a worker killed for memory must cost
one episode, not the run. Here each worker is a process of its own with a pipe, holding one task at a
time, so the parent always knows which task a dead worker had.

    run_supervised(fn, tasks, workers=2, on_done=print, on_death=lambda task, reason, attempts: ...)
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections import deque
from contextlib import contextmanager
from multiprocessing.connection import wait
from typing import Any, Callable, Iterable

RETRIES = 1  # a task whose worker died is given once more, to a new worker
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def run_supervised(fn: Callable[[Any], Any], tasks: Iterable[Any], workers: int,
                   on_done: Callable[[Any, Any, int], None], on_death: Callable[[Any, str, int], None],
                   retries: int = RETRIES) -> None:
    """Run ``fn(task)`` for every task in ``workers`` worker processes ("spawn": fresh interpreters).

    In the parent, as each task ends: ``on_done(task, result, attempts)``; when the worker running a task
    died ``retries + 1`` times: ``on_death(task, reason, attempts)``. ``fn`` and the tasks must be
    picklable; an exception escaping ``fn`` counts as a death (``fn`` should catch its own). On return or on
    an exception in the parent (e.g. ``KeyboardInterrupt``) every worker is stopped.
    """
    pending = deque((task, 1) for task in tasks)
    context = multiprocessing.get_context("spawn")  # fresh interpreters: safe beside threads and numba's state
    pool: list[_Worker] = []
    with _one_thread_per_worker():
        try:
            pool = [_Worker(context, fn) for _ in range(min(workers, len(pending)))]
            while pending or any(w.busy for w in pool):
                for k, worker in enumerate(pool):
                    if not worker.busy and pending:
                        if not worker.process.is_alive():  # a dead worker is replaced when there is work for it
                            worker.stop()
                            pool[k] = worker = _Worker(context, fn)
                        worker.give(*pending.popleft())
                busy = [w for w in pool if w.busy]
                ready = set(wait([w.conn for w in busy] + [w.process.sentinel for w in busy]))
                for worker in busy:
                    if worker.conn not in ready and worker.process.sentinel not in ready:
                        continue
                    task, attempt = worker.task, worker.attempt
                    result = worker.take()
                    if result is not _DIED:
                        on_done(task, result, attempt)
                    elif attempt <= retries:
                        worker.death()
                        pending.appendleft((task, attempt + 1))
                    else:
                        on_death(task, worker.death(), attempt)
        finally:
            for worker in pool:
                worker.stop()


_DIED = object()


class _Worker:
    """A worker process and the parent's end of its pipe; ``task`` is what it runs now (or None)."""

    def __init__(self, context, fn) -> None:
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_serve, args=(child, fn), daemon=True)
        self.process.start()
        child.close()  # the parent keeps its end only: a dead worker then reads as end-of-file
        self.task: Any = None
        self.attempt = 0

    @property
    def busy(self) -> bool:
        return self.task is not None

    def give(self, task, attempt: int) -> None:
        self.task, self.attempt = task, attempt
        try:
            self.conn.send(task)
        except (BrokenPipeError, EOFError, OSError):
            pass  # it died before taking the task: its sentinel says so next

    def take(self):
        """The result of its task, or ``_DIED`` when the worker died without sending one (what it sent before
        dying is still in the pipe, so a finished task is never taken for a death)."""
        try:
            if self.conn.poll():
                result = self.conn.recv()
                self.task = None
                return result
        except Exception:  # noqa: BLE001 - end of file, or a message cut short: it died while sending
            pass
        return _DIED

    def death(self) -> str:
        """Why the worker died (after waiting for its end); it holds no task any more."""
        self.process.join()
        code = self.process.exitcode
        self.task = None
        if code is not None and code < 0:
            name = signal.Signals(-code).name if -code in signal.valid_signals() else str(-code)
            return f"the worker process was killed by signal {name}"
        return f"the worker process exited with status {code} before sending its result"

    def stop(self) -> None:
        if self.process.is_alive() and not self.busy:
            try:
                self.conn.send(None)  # asks it to return
            except OSError:
                pass
            self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.conn.close()


def _serve(conn, fn) -> None:
    """A worker's loop: a task in, its result out, until told to stop or its parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the workers
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        conn.send(fn(task))


@contextmanager
def _one_thread_per_worker():
    """One thread per worker process (the episodes are the parallelism): the workers inherit the environment
    when they start, before they import numpy; the parent's own is restored afterwards."""
    saved = dict(os.environ)
    for var in THREAD_VARIABLES:
        os.environ.setdefault(var, "1")
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)
