"""One execution layer for every batch job (the Monte Carlo evaluation, solves of many MDPs, the
calibration): a local process pool by default, or a Dask cluster.

* ``scheduler=None``: ``workers`` local processes (1: in this process);
* ``scheduler="local"``: a Dask ``LocalCluster`` sized to the machine (``workers`` processes of one
  thread each, default one per core);
* ``scheduler="tcp://HOST:PORT"``: an existing Dask cluster (``dask scheduler`` / ``dask worker`` on
  several machines, dask-jobqueue on SLURM, ...).  Its workers need this project installed and every
  file the tasks name (policies, the zoo folder) readable at the same path.

Results come back in the order of the inputs, whichever runs them, so the same jobs give the same
numbers.  A task whose Dask worker dies is run again on another worker (up to ``RETRIES`` times).
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import sys
import time
from concurrent.futures import CancelledError, ProcessPoolExecutor
from contextlib import contextmanager, suppress
from functools import partial
from typing import Any, Callable, Iterable, Iterator

#: the help text of every command's --scheduler
SCHEDULER_HELP = ("where the jobs run: the local process pool (default), 'local' (a Dask LocalCluster) or "
                  "tcp://HOST:PORT (a running Dask scheduler); the results are the same")
RETRIES = 3
CONNECT_TIMEOUT_S = 10
WAIT_REPORT_S = 5  # a Dask job waiting this long for a result says why, if no worker is connected


def _comm_errors() -> tuple[type[BaseException], ...]:
    from distributed.comm.core import CommClosedError

    return (CommClosedError,)


class SchedulerError(ValueError):
    """A Dask scheduler that cannot be reached or started (the message names the address)."""


def check_scheduler(text: str | None) -> str | None:
    """``None``, ``local`` or ``tcp://HOST:PORT`` (the value of every command's ``--scheduler``)."""
    if text in (None, "", "pool"):
        return None
    if text == "local" or text.startswith(("tcp://", "tls://")):
        if text != "local" and ":" not in text.split("://", 1)[1]:
            raise SchedulerError(f"--scheduler {text!r}: give the port too, e.g. tcp://{text.split('://', 1)[1]}:8786")
        return text
    raise SchedulerError(f"--scheduler {text!r}: expected 'local' or tcp://HOST:PORT")


class _Local:
    def __init__(self, workers: int, initializer: Callable | None, initargs: tuple, start: str | None) -> None:
        from .lifetime import init_worker, own_pool

        self.workers = workers
        own_pool()
        ctx = multiprocessing.get_context(start) if start else None
        if start == "forkserver":  # it ends with this process (and so do the workers it forks)
            ctx.set_forkserver_preload(["policy_tools._forkserver_preload"])
        self.pool = (ProcessPoolExecutor(workers, mp_context=ctx, initializer=init_worker,
                                         initargs=(initializer, *initargs)) if workers > 1 else None)
        if self.pool is None and initializer:
            initializer(*initargs)

    def map(self, fn: Callable, items: Iterable) -> Iterator[Any]:
        return self.pool.map(fn, items) if self.pool else map(fn, items)

    def close(self) -> None:
        if self.pool:
            self.pool.shutdown(cancel_futures=True)


class _Dask:
    def __init__(self, scheduler: str, workers: int | None, initializer: Callable | None, initargs: tuple) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise SchedulerError("--scheduler needs Dask distributed: pip install 'dask[distributed]'") from None
        # the client logs each lost connection with a traceback; what it means is said once, by map()
        for name in ["distributed", *[n for n in logging.root.manager.loggerDict if n.startswith("distributed.")]]:
            logging.getLogger(name).setLevel(logging.CRITICAL)
        self.cluster = None
        self.address = scheduler
        try:
            if scheduler == "local":
                self.cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                                            processes=True, dashboard_address=None, host="127.0.0.1",
                                            silence_logs=logging.WARNING)
                self.client = Client(self.cluster)
            else:
                self.client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as exc:
            if self.cluster is not None:
                self.cluster.close()
            raise SchedulerError(f"cannot reach the Dask scheduler at {scheduler} within {CONNECT_TIMEOUT_S} s "
                                 f"({type(exc).__name__}: {exc})") from None
        self.workers = len(self.client.scheduler_info().get("workers", {})) or (workers or 1)
        if initializer:
            self.client.register_worker_callbacks(partial(initializer, *initargs))

    def map(self, fn: Callable, items: Iterable) -> Iterator[Any]:
        futures = self.client.map(fn, list(items), pure=False, retries=RETRIES)
        t0 = time.monotonic()
        try:
            for f in futures:
                while True:
                    try:
                        yield f.result(timeout=WAIT_REPORT_S)
                        break
                    except TimeoutError:  # a wait that lasts: say what it waits for, if it is for workers
                        self._no_workers(time.monotonic() - t0)
                    except (OSError, CancelledError, *_comm_errors()) as exc:
                        why = " ".join(str(exc).split())  # one line
                        raise SchedulerError(f"the Dask scheduler at {self.address} went away mid-run "
                                             f"({type(exc).__name__}: {why})") from None
        finally:
            with suppress(Exception):
                self.client.cancel(futures)

    def _no_workers(self, waited: float) -> None:
        try:
            n = len(self.client.scheduler_info().get("workers", {}))
        except Exception:  # the scheduler is gone: the next result says so
            return
        if n == 0:
            print(f"policy-tools: waiting {waited:.0f} s for Dask workers: none is connected to {self.address}; "
                  f"start them with `dask worker {self.address}`", file=sys.stderr, flush=True)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


@contextmanager
def executor(scheduler: str | None = None, workers: int | None = None, initializer: Callable | None = None,
             initargs: tuple = (), start: str | None = None):
    """An object with ``map(fn, items)`` (results in input order) and ``workers``; see the module doc.
    ``start`` is the local pool's start method: ``forkserver`` for jobs that run numba's parallel
    (OpenMP) kernels, since a process that already ran them cannot safely fork; default ``fork``."""
    scheduler = check_scheduler(scheduler)
    ex = (_Local(workers or min(2, os.cpu_count() or 1), initializer, initargs, start) if scheduler is None
          else _Dask(scheduler, workers, initializer, initargs))
    try:
        yield ex
    finally:
        ex.close()
