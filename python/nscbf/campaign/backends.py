"""Where a campaign's tasks run: a local process pool (default, all cores) or a Ray cluster (`--ray local`
starts one on this machine, `--ray ADDRESS` joins a running one). Both run the same task function and
yield its results as they complete; closing the generator cancels what has not started."""

from __future__ import annotations

import multiprocessing
import os
import signal
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterator, Sequence


def _ignore_sigint() -> None:
    """Workers leave Ctrl-C to the main process, which stops the campaign cleanly."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def local(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], workers: int) -> Iterator[Any]:
    """fn(*task) for every task on `workers` processes (spawned: nothing of the parent's state is shared),
    results in completion order. At most 2 x workers tasks are queued at once."""
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_ignore_sigint)
    pending: set[Future[Any]] = set()
    todo = iter(tasks)
    try:
        while True:
            for task in todo:
                pending.add(pool.submit(fn, *task))
                if len(pending) >= 2 * workers:
                    break
            if not pending:
                return
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                yield f.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def ray_cluster(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], address: str,
                workers: int | None) -> Iterator[Any]:
    """The same on Ray: `address` "local" starts a Ray instance on this machine with `workers` CPUs
    (default: all); anything else is passed to ray.init(address=...) ("auto", "ray://host:10001",
    "host:6379"). Every node needs this project installed (its .venv) at the same path."""
    import ray

    if address == "local":
        ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False, log_to_driver=False,
                 object_store_memory=256 * 1024**2, configure_logging=False)
    else:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        window = 2 * max(1, int(ray.cluster_resources().get("CPU", 1)))
        pending: list[Any] = []
        todo = iter(tasks)
        while True:
            for task in todo:
                pending.append(remote.remote(*task))
                if len(pending) >= window:
                    break
            if not pending:
                return
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        ray.shutdown()
