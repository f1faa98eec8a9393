"""Running the benchmark's chunks: in this process, or sharded over a ``dask.distributed`` cluster.

An executor maps a chunk function over tasks ``(context_key, xy, seeds)`` and yields
``(task index, result)`` as chunks finish; the caller keeps one progress bar over windows and
puts the results back in window order, so the numbers do not depend on the executor, the number
of workers or the chunk size (every window's random streams are its own).

* :class:`InProcessExecutor`: the chunks one after the other, here.
* :class:`DaskExecutor`: ``--workers N`` starts a local cluster of ``N`` single-threaded worker
  processes; ``--scheduler ADDRESS`` connects to an existing cluster (whose workers must have
  ``navintent_torch`` installed, and the TTR table cached or the time to build it). Each scene's
  context (the fitted CV spread and the human model, with its TTR table) is submitted once as a
  task of its own, so a worker receives it once and reuses it for every chunk; chunks are tasks
  that depend on it. A worker that dies loses only the chunks it was running: the scheduler
  runs them again on another worker (up to ``allowed_failures`` deaths of a chunk, dask's
  ``distributed.scheduler.allowed-failures``; and ``retries`` reruns of a chunk that raised),
  and a context lost with its worker is rebuilt from its task.

Dask is optional (``pip install navintent_torch[distributed]``); :func:`require_dask` says so
clearly where it is missing.
"""

from __future__ import annotations

import os

__all__ = ["InProcessExecutor", "DaskExecutor", "require_dask", "DaskUnavailable", "DASK_MISSING"]

DASK_MISSING = (
    "--workers and --scheduler need dask.distributed, which is not installed: "
    "pip install 'navintent_torch[distributed]' (or pip install 'dask[distributed]')"
)


class DaskUnavailable(RuntimeError):
    """``dask.distributed`` is not installed (the message gives the install line)."""


def require_dask():
    """Import ``dask.distributed``; raise :class:`DaskUnavailable` with the install line where it is missing."""
    try:
        import distributed  # noqa: F401
        from dask import distributed as dd
    except ImportError as exc:
        raise DaskUnavailable(DASK_MISSING) from exc
    return dd


def _identity(x):
    return x


class InProcessExecutor:
    """Runs the chunks here, one after the other."""

    description = "in-process"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def info(self) -> dict:
        return {"executor": "in-process", "workers": 1, "pid": os.getpid()}

    def run(self, fn, contexts: dict, tasks: list):
        """Yield ``(i, fn(xy, seeds, contexts[key]))`` for the tasks ``(key, xy, seeds)`` in order."""
        for i, (key, xy, seeds) in enumerate(tasks):
            yield i, fn(xy, seeds, contexts[key])


class DaskExecutor:
    """Runs the chunks on a ``dask.distributed`` cluster.

    Args:
        workers: start a local cluster of this many single-threaded worker processes.
        scheduler: or connect to the scheduler at this address (``tcp://host:8786``).
        retries: reruns of a chunk whose function raised.
        worker_threads: torch threads per local worker (1: the cores are shared by processes).
    """

    description = "dask"

    def __init__(
        self, workers: int | None = None, scheduler: str | None = None, retries: int = 2, worker_threads: int = 1
    ):
        if (workers is None) == (scheduler is None):
            raise ValueError("give exactly one of workers (a local cluster) or scheduler (an existing cluster)")
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise ValueError(f"workers must be a positive int, got {workers!r}")
        self.dd = require_dask()
        self.workers, self.scheduler, self.retries = workers, scheduler, int(retries)
        self.worker_threads = int(worker_threads)
        self.cluster = self.client = None

    def __enter__(self):
        dd = self.dd
        if self.scheduler is not None:
            self.client = dd.Client(self.scheduler)
        else:
            env = {"OMP_NUM_THREADS": str(self.worker_threads), "MKL_NUM_THREADS": str(self.worker_threads)}
            self.cluster = dd.LocalCluster(
                n_workers=self.workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",
                host="127.0.0.1",
                env=env,
            )
            self.client = dd.Client(self.cluster)
        return self

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None
        return False

    def info(self) -> dict:
        workers = self.client.scheduler_info().get("workers", {}) if self.client is not None else {}
        return {
            "executor": "dask",
            "scheduler": self.scheduler or "local cluster",
            "workers": len(workers),
            "threads_per_worker": 1 if self.scheduler is None else None,
        }

    def run(self, fn, contexts: dict, tasks: list):
        """Submit every chunk, yield ``(i, result)`` as they finish."""
        if self.client is None:
            raise RuntimeError("DaskExecutor.run outside its with-block")
        dd = self.dd
        import warnings

        with warnings.catch_warnings():  # a context holds the TTR table (~11 MB): sent once per scene, on purpose
            warnings.filterwarnings("ignore", message="Sending large graph", category=UserWarning)
            ctx_futures = {
                k: self.client.submit(_identity, v, key=f"navintent-context-{k}", pure=False)
                for k, v in contexts.items()
            }
        futures = {}
        for i, (key, xy, seeds) in enumerate(tasks):
            f = self.client.submit(
                fn, xy, seeds, ctx_futures[key], key=f"navintent-chunk-{key}-{i}", retries=self.retries, pure=False
            )
            futures[f] = i
        try:
            for f in dd.as_completed(list(futures)):
                yield futures[f], f.result()
        finally:
            for f in list(futures) + list(ctx_futures.values()):
                f.release()
