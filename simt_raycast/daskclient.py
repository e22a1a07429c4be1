"""The Dask client that a sweep and a table or run on a cluster (``--scheduler``) submit their cells to."""

from __future__ import annotations

import contextlib
import os
import signal
import threading


class ClusterError(ValueError):
    """A Dask scheduler that cannot be reached, or a LocalCluster that cannot be started as asked."""


def connect(scheduler, workers, in_process):
    """A Dask client: of a running scheduler, or of a LocalCluster of single-threaded workers started here.

    Args:
        scheduler: the address of a running Dask scheduler, or None for a LocalCluster.
        workers: the LocalCluster's worker processes (default: one a core).
        in_process: one worker thread in this process instead of worker processes.

    Returns:
        ``(client, cluster)``: the cluster is None for a scheduler's client, else the caller closes it.

    Raises:
        ClusterError: an unreachable scheduler or a worker count below 1, named as the option it came from.
    """
    import logging

    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler), None
        except (OSError, ValueError, TypeError) as exc:  # unreachable, or not an address
            raise ClusterError(f"--scheduler {scheduler}: cannot connect to a Dask scheduler there ({exc})") from None
    if in_process:
        # One worker thread in this process: the traversal keeps per-process trace buffers,
        # so two runs must not share a process; nothing to spawn, so it starts in a second.
        cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0",
                               silence_logs=logging.ERROR)
    else:
        n = (os.cpu_count() or 1) if workers is None else int(workers)
        if n < 1:
            raise ClusterError(f"--workers must be at least 1, got {n}")
        # one single-threaded worker process per core (see above why one thread a process)
        with sigint_ignored():
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                                   silence_logs=logging.ERROR)
    return Client(cluster), cluster


@contextlib.contextmanager
def sigint_ignored():
    """Ignore SIGINT while worker processes are started, so that they inherit its being ignored.

    A terminal's Ctrl-C goes to the whole process group: without this every worker
    process would print its own KeyboardInterrupt traceback while the client, which
    alone handles the interruption, closes the cluster (and with it the workers).
    A Python process whose parent ignores SIGINT keeps ignoring it, and asyncio
    then installs no handler of its own.
    """
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may change signal handlers; workers then keep the default
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
