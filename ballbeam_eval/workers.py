"""A pool of worker processes that isolates each item and never outlives its parent.

:class:`Workers` runs a function over items in ``jobs`` processes of its own (not a
``concurrent.futures`` pool, where one dead worker breaks every pending item), or in this
process with ``jobs == 0`` (for a debugger, or for tests that patch this process):

- a worker that dies (``os._exit``, a signal, out of memory, a crash in native code) costs
  only the item it was running: ``on_death(item, message)`` gives that item's result (or
  :class:`WorkerDied` is raised without it), and a new worker takes its place;
- workers die with the parent, always: each holds the read end of a *lifeline* pipe whose only
  write end is the parent's, and a watchdog thread ends the worker when it reads EOF (the
  parent exited, was killed or ran out of memory); on Linux ``PR_SET_PDEATHSIG`` also kills the
  worker when the process that forked it (the fork server) dies
  (:func:`ballbeam_env.processes.die_with_parent`). The fork server exits when
  the parent does, and the resource tracker once nobody holds its pipe, so nothing lingers
  holding the caller's stdout;
- workers ignore SIGINT: the parent decides, and leaving the context manager (on any
  exception, ``KeyboardInterrupt`` included) stops them.
"""

from __future__ import annotations

import os
import signal
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import Connection, wait
from typing import Any

from ballbeam_env.processes import die_with_parent, sigint_ignored

__all__ = ["WorkerDied", "Workers", "usable_cores"]

# Imported once by the fork server (a missing one is skipped); torch is left out on purpose.
PRELOAD = [
    "__main__",
    "gymnasium",
    "ballbeam_env",
    "agents",
    "agents.classical",
    "agents.safety",
    "ballbeam_eval.runner",
    "ballbeam_eval.plots",
    "matplotlib.pyplot",
]


def usable_cores() -> int:
    """The cores this process may use (its CPU affinity where the OS tells it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


class WorkerDied(RuntimeError):
    """A worker process ended without a result (killed, out of memory, a crash in native code)."""


def _pool_context():
    import multiprocessing as mp

    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    # forkserver: workers start from a clean process (no torch threads or open files inherited),
    # forked from a server that has imported the env, the agents and matplotlib once (not torch).
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    return ctx


def _worker_main(conn: Connection, lifeline: Connection) -> None:
    """A worker: receive ``(fn, item)``, send back ``("ok", result)`` or ``("raised", exc)``."""
    die_with_parent(lifeline=lifeline)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one thread per worker for torch policies
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        fn, item = job
        try:
            reply: tuple[str, Any] = ("ok", fn(item))
        except BaseException as exc:  # noqa: BLE001 - sent to the parent, which decides
            reply = ("raised", exc)
        try:
            conn.send(reply)
        except Exception as exc:  # noqa: BLE001 - an unpicklable result or exception
            conn.send(("raised", RuntimeError(f"the worker could not send its result back: {exc!r}")))


class _Worker:
    def __init__(self, ctx: Any, lifeline: Connection):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, lifeline), daemon=True)
        self.proc.start()
        child.close()
        self.job: tuple[int, Any] | None = None  # (position, item) in progress

    def give(self, fn: Callable[[Any], Any], todo: deque) -> None:
        """Send the next item of ``todo`` (it stays there if this worker is gone)."""
        if not todo or not self.proc.is_alive():
            return
        position, item = todo[0]
        try:
            self.conn.send((fn, item))
        except OSError:  # died in the meantime: another worker takes the item
            return
        todo.popleft()
        self.job = (position, item)

    def death_notice(self) -> str:
        self.proc.join(timeout=5)
        code = self.proc.exitcode
        if code is not None and code < 0:
            how = f"killed by {signal.Signals(-code).name}"
        elif code is not None:
            how = f"exit code {code}"
        else:
            how = "no exit status"
        return (
            f"the worker process died without finishing its run ({how}: os._exit, a signal, out of "
            "memory or a crash in native code)"
        )

    def stop(self, wait_s: float = 5.0) -> None:
        try:
            if self.job is None:
                self.conn.send(None)
            self.conn.close()
        except OSError:
            pass
        if self.job is not None and self.proc.is_alive():
            self.proc.terminate()
        self.proc.join(timeout=wait_s)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=wait_s)


class Workers:
    """Runs functions over items in a pool of ``jobs`` processes, or in this process (``jobs == 0``).

    Use as a context manager; leaving it stops the workers, also on an exception. Functions,
    items and results must be picklable when ``jobs >= 1``; one worker (``jobs == 1``) isolates
    the items as well as many. With ``jobs == 0`` the items run in this process: an item that
    ends the process ends the caller too.
    """

    def __init__(self, jobs: int = 1):
        self.jobs = max(0, int(jobs))
        self._ctx: Any = None
        self._lifeline: tuple[Connection, Connection] | None = None
        self._pool: list[_Worker] = []
        self.replaced = 0  # workers started again after one died
        self.peak = 0  # the most worker processes that ran at once (at most jobs, and the items)

    def __enter__(self) -> Workers:
        return self

    def _spawn(self) -> _Worker:
        if self._ctx is None:
            self._ctx = _pool_context()
            self._lifeline = self._ctx.Pipe(duplex=False)  # (read end for workers, our write end)
        assert self._lifeline is not None
        with sigint_ignored():  # the fork server too, started by the first worker
            return _Worker(self._ctx, self._lifeline[0])

    def imap_unordered(
        self,
        fn: Callable[[Any], Any],
        items: Sequence[Any],
        on_death: Callable[[Any, str], Any] | None = None,
    ) -> Iterator[Any]:
        """Yield ``fn(item)`` for every item as each finishes (in any order when ``jobs > 1``;
        in this process, in order, when ``jobs == 0``).

        An exception raised by ``fn`` in a worker is raised here. A worker that dies yields
        ``on_death(item, message)`` for its item, or raises :class:`WorkerDied` if ``on_death``
        is None.
        """
        if self.jobs == 0 or not items:
            for item in items:
                yield fn(item)
            return
        todo = deque(enumerate(items))
        while len(self._pool) < min(self.jobs, len(items)):
            self._pool.append(self._spawn())
        self.peak = max(self.peak, len(self._pool))
        for w in self._pool:
            w.give(fn, todo)
        idle_deaths = 0
        while todo or any(w.job is not None for w in self._pool):
            for i, w in enumerate(self._pool):  # replace the dead, give them work
                if w.job is None and not w.proc.is_alive():
                    w.stop()
                    idle_deaths += 1
                    if idle_deaths > 3 * self.jobs:
                        raise WorkerDied(f"worker processes keep dying before any work ({w.death_notice()})")
                    self._pool[i] = w = self._spawn()
                    self.replaced += 1
                if w.job is None:
                    w.give(fn, todo)
            busy = [w for w in self._pool if w.job is not None]
            if not busy:
                continue
            ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy]))
            for w in busy:
                if w.conn in ready or w.proc.sentinel in ready:
                    result = self._collect(w, on_death)
                    idle_deaths = 0
                    w.give(fn, todo)
                    yield result

    def _collect(self, w: _Worker, on_death: Callable[[Any, str], Any] | None) -> Any:
        """The result of ``w``'s job (raising what ``fn`` raised), or its death notice."""
        assert w.job is not None
        item = w.job[1]
        try:
            if not w.conn.poll():
                raise EOFError
            kind, value = w.conn.recv()
        except (EOFError, OSError):
            w.job = None
            message = w.death_notice()
            if on_death is None:
                raise WorkerDied(message) from None
            return on_death(item, message)
        w.job = None
        if kind == "raised":
            raise value
        return value

    def __exit__(self, *exc: Any) -> None:
        pool, self._pool = self._pool, []
        for w in pool:  # runs in progress too: the caller has what it wanted, or gave up
            if w.job is not None and w.proc.is_alive():
                w.proc.terminate()
        for w in pool:
            w.stop()
        if self._lifeline is not None:
            for end in self._lifeline:
                end.close()
            self._lifeline = None
