"""Executors: run one function over many items on local processes or on Ray.

One interface, :class:`Executor`, serves the sweep (``continuum-servo sweep``) and the
study (``continuum-servo reproduce --engine ray``)::

    with make_executor("ray", jobs=2) as ex:
        for done in ex.imap_unordered(run_sweep_trial, trials):
            done.index, done.value, done.error  # one per item, in completion order

Every item is delivered exactly once: a worker that dies while it runs an item (a killed
process, a lost Ray node) costs a retry of that item, at most ``max_retries`` times, and
never a lost or a second result. Items that raise are reported with their error and not
retried (a bug or bad input fails the same way again).

- :class:`LocalExecutor`: spawned worker processes, one pipe each, one item at a time.
  A worker's death closes its pipe; its item goes back to the queue and a new worker
  starts. Workers outlive one :meth:`~Executor.imap_unordered` call: the next call (the
  next round of a sweep run in rounds) reuses them, imports and per-process caches
  included, until :meth:`~Executor.close`.
- :class:`RayExecutor`: Ray remote tasks (``max_retries`` system-failure retries, done
  by Ray itself). Without an address it starts a local Ray bound to 127.0.0.1 only,
  without a dashboard; ``address="auto"`` joins the cluster of this machine and
  ``"ray://host:port"`` a remote cluster through Ray Client (docs/robustness.md).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import socket
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any, Literal
from urllib.parse import urlsplit

from continuum_servo.errors import InputError, mention

__all__ = [
    "ENGINES",
    "Completed",
    "Executor",
    "LocalExecutor",
    "RayExecutor",
    "check_ray_address",
    "loopback_ray",
    "make_executor",
]

ENGINES = ("local", "ray")
Engine = Literal["local", "ray"]


@dataclass(frozen=True)
class Completed:
    """One item's outcome: ``value`` if it returned, else ``error`` (one line)."""

    index: int
    value: Any = None
    error: str | None = None
    attempts: int = 1


class Executor(ABC):
    """Runs ``fn(item)`` for every item, each delivered once (module docstring)."""

    jobs: int

    @abstractmethod
    def imap_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Completed]:
        """Yield one :class:`Completed` per item as items finish (any order).

        ``fn`` must be a module-level function (it is pickled by reference); items and
        values must pickle. Closing the generator early stops the work under way.
        """

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the engine's resources."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- local


def _pipe_worker(conn: Connection) -> None:
    """Worker process: answer each ``(index, fn, item)`` on ``conn`` until None or EOF.

    ``fn`` comes with every item (pickled by reference: a name), so one worker serves
    any number of calls with any functions.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us on Ctrl-C
    import cv2

    cv2.setNumThreads(1)  # one item per core: OpenCV's own threads would oversubscribe
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        index, fn, item = msg
        try:
            reply = (index, fn(item), None)
        except Exception as exc:  # reported to the parent; the worker goes on
            reply = (index, None, f"{type(exc).__name__}: {exc}")
        conn.send(reply)


class LocalExecutor(Executor):
    """Spawned worker processes on this machine (``jobs`` of them).

    Parameters
    ----------
    jobs : int, optional
        Worker processes; default the number of cores.
    max_retries : int
        Retries of an item whose worker died under it.
    """

    def __init__(self, jobs: int | None = None, *, max_retries: int = 3) -> None:
        self.jobs = max(1, jobs or os.cpu_count() or 1)
        self.max_retries = max_retries
        self._ctx = mp.get_context("spawn")  # no fork: OpenCV's threads do not survive it
        self.worker_pids: list[int] = []  # every worker started
        self.busy_pids: tuple[int, ...] = ()  # workers running an item now (replaced whole)
        self._parked: dict[Connection, Any] = {}  # idle workers kept for the next call

    def _start(self) -> tuple[Connection, Any]:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_pipe_worker, args=(child,), daemon=True)
        proc.start()
        child.close()  # the worker's death must close the pipe's last write end
        assert proc.pid is not None
        self.worker_pids.append(proc.pid)
        return parent, proc

    def imap_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Completed]:
        """See :meth:`Executor.imap_unordered`."""
        todo = deque(range(len(items)))
        attempts = [0] * len(items)
        workers: dict[Connection, Any] = {}
        busy: dict[Connection, int] = {}
        finished = False

        def mark() -> None:
            self.busy_pids = tuple(workers[c].pid for c in busy if c in workers)

        def feed(conn: Connection) -> None:
            if todo:
                i = todo.popleft()
                attempts[i] += 1
                busy[conn] = i
                try:
                    conn.send((i, fn, items[i]))
                except OSError:  # died since its last answer: recv sees EOF, i is retried
                    pass
            mark()

        try:
            for _ in range(min(self.jobs, len(items))):
                conn, proc = self._take()
                workers[conn] = proc
                feed(conn)
            while busy:
                for conn in wait(list(busy)):
                    assert isinstance(conn, Connection)
                    i = busy.pop(conn)
                    mark()
                    try:
                        index, value, error = conn.recv()
                    except (EOFError, OSError):  # the worker died under item i
                        workers.pop(conn).join(timeout=1.0)
                        conn.close()
                        if attempts[i] > self.max_retries:
                            yield Completed(i, error="worker died on every attempt", attempts=0)
                        else:
                            todo.appendleft(i)
                        if todo:
                            conn, proc = self._start()
                            workers[conn] = proc
                            feed(conn)
                        continue
                    # the worker's next item first: it runs while the caller handles
                    # this result (a sweep appends and fsyncs its row, a few ms)
                    feed(conn)
                    yield Completed(index, value, error, attempts[index])
            finished = True
        finally:
            self.busy_pids = ()
            if finished:  # every worker is idle: keep them for the next call
                self._parked.update(workers)
            else:  # stopped early (closed, Ctrl-C): stop the items under way
                self._stop(workers)

    def _take(self) -> tuple[Connection, Any]:
        """A parked worker that is still alive, else a new one."""
        while self._parked:
            conn, proc = self._parked.popitem()
            if proc.is_alive():
                return conn, proc
            proc.join(timeout=1.0)
            conn.close()
        return self._start()

    def close(self) -> None:
        """Stop the parked workers."""
        parked, self._parked = self._parked, {}
        self._stop(parked)

    @staticmethod
    def _stop(workers: dict[Connection, Any]) -> None:
        for conn in workers:
            try:
                conn.send(None)
            except (OSError, ValueError):
                pass
        for conn, proc in workers.items():
            proc.join(timeout=2.0)
            if proc.is_alive():  # stopped mid-item (Ctrl-C, generator closed)
                proc.terminate()
                proc.join(timeout=5.0)
            conn.close()


# --------------------------------------------------------------------------- Ray


def loopback_ray() -> Any:
    """Import Ray so that a local Ray started from here uses 127.0.0.1 as its node IP.

    Ray resolves the node IP to this machine's routable address unless multi-node
    support is off (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``); with it off, every server
    of a local Ray binds to the loopback interface only.
    """
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    import ray
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False  # in case Ray was imported before
    return ray


def check_ray_address(address: str, *, timeout_s: float = 3.0) -> str:
    """Validate ``--address`` (``auto`` or ``ray://host:port``) and that it answers.

    Raises
    ------
    InputError
        A malformed address, or a ``ray://`` host and port that refuse a TCP connection
        within ``timeout_s`` (checked before Ray tries for minutes).
    """
    if address == "auto":
        return address
    parts = urlsplit(address)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme != "ray" or not parts.hostname or port is None:
        raise InputError(f"expected 'auto' or ray://HOST:PORT, got {address!r}", field="address")
    try:
        with socket.create_connection((parts.hostname, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise InputError(
            f"{address} is unreachable ({exc.strerror or exc})", field="address"
        ) from None
    return address


class RayExecutor(Executor):
    """Ray remote tasks, one CPU each.

    Parameters
    ----------
    jobs : int, optional
        CPUs of the local Ray (default all cores); ignored with ``address``, where the
        cluster's CPUs decide.
    address : str, optional
        ``"auto"`` or ``"ray://host:port"``; None starts a local Ray on 127.0.0.1.
    max_retries : int
        Ray's retries of a task whose worker or node died.
    """

    def __init__(
        self, jobs: int | None = None, *, address: str | None = None, max_retries: int = 3
    ) -> None:
        self.max_retries = max_retries
        self.dashboard_url: str | None = None
        if address is not None:
            check_ray_address(address)
            import ray

            try:
                ray.init(address=address, log_to_driver=False)
            except (ConnectionError, RuntimeError) as exc:
                raise InputError(f"cannot join Ray at {address}: {exc}", field="address") from None
            self._owned = False
        else:
            ray = loopback_ray()
            if ray.is_initialized():  # someone (a test's cluster) already connected us
                self._owned = False
            else:
                context = ray.init(
                    address="local",  # a new Ray of our own, never one found on the machine
                    num_cpus=max(1, jobs or os.cpu_count() or 1),
                    include_dashboard=False,
                    log_to_driver=False,
                    configure_logging=False,
                )
                self._owned = True
                self.dashboard_url = context.dashboard_url  # "" without a dashboard
            ip = ray.util.get_node_ip_address()
            if not ip.startswith("127."):
                self.close()
                raise RuntimeError(f"local Ray came up on {ip}, not the loopback interface")
        self._ray = ray
        self.jobs = max(1, int(ray.cluster_resources().get("CPU", 1)))

    def imap_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Completed]:
        """See :meth:`Executor.imap_unordered`."""
        ray = self._ray
        remote = ray.remote(num_cpus=1, max_retries=self.max_retries)(_ray_call)
        refs = {remote.remote(fn, item): i for i, item in enumerate(items)}
        try:
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1)
                i = refs.pop(done[0])
                try:
                    value, error = ray.get(done[0])
                except ray.exceptions.RayError as exc:  # retries exhausted, node lost for good
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                    value, error = None, f"{type(exc).__name__}: {first}"
                yield Completed(i, value, error)
        finally:
            for ref in refs:  # stopped early: cancel what is still queued or running
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # already finished or its worker gone: nothing to stop
                    pass

    def close(self) -> None:
        """Shut the local Ray down (a joined cluster is left running)."""
        if getattr(self, "_owned", False):
            self._ray.shutdown()
            self._owned = False


def _ray_call(fn: Callable[[Any], Any], item: Any) -> tuple[Any, str | None]:
    """Run ``fn(item)`` in a Ray worker; an exception comes back as its one-line text."""
    import cv2

    cv2.setNumThreads(1)
    try:
        return fn(item), None
    except Exception as exc:  # an item's own failure is not retried
        return None, f"{type(exc).__name__}: {exc}"


def make_executor(engine: str, *, jobs: int | None = None, address: str | None = None) -> Executor:
    """The executor of ``--engine`` (``local`` or ``ray``); bad input: InputError."""
    if engine not in ENGINES:
        raise InputError(f"expected one of {', '.join(ENGINES)}, got {engine!r}", field="engine")
    if address is not None and engine != "ray":
        raise InputError(f"applies to {mention('engine')} ray only", field="address")
    if engine == "local":
        return LocalExecutor(jobs)
    return RayExecutor(jobs, address=address)
