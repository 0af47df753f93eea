"""Run one function over many frames: inline, on local processes, or on Ray.

Results come back in input order whatever the executor, so a run is reproducible.
The function and its items must be picklable (module-level function, or a
functools.partial of one).
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterable

from tqdm.auto import tqdm

from .errors import ConfigError

EXECUTORS = ("local", "ray")


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def map_frames(fn: Callable, items: Iterable, *, workers: int | None = None, executor: str = "local",
               ray_address: str | None = None, desc: str | None = None, progress: bool = True) -> list:
    """Return ``[fn(item) for item in items]``, computed by the chosen executor.

    workers : processes (local) or CPUs to ask Ray for; None = all cores; 1 = inline.
    """
    items = list(items)
    if executor not in EXECUTORS:
        raise ConfigError(f"The 'executor' parameter must be one of {EXECUTORS}. Got {executor!r} instead.")
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ConfigError(f"The 'workers' parameter must be an int >= 1. Got {workers!r} instead.")
    bar = tqdm(total=len(items), desc=desc, unit="frame", disable=not progress or not items,
               dynamic_ncols=True, leave=False)
    try:
        if executor == "ray":
            return _map_ray(fn, items, workers, ray_address, bar)
        if workers == 1 or len(items) <= 1:
            out = []
            for it in items:
                out.append(fn(it))
                bar.update()
            return out
        with ProcessPoolExecutor(max_workers=min(workers, len(items))) as pool:
            out = []
            for r in pool.map(fn, items, chunksize=max(1, len(items) // (workers * 8))):
                out.append(r)
                bar.update()
            return out
    finally:
        bar.close()


def _map_ray(fn, items, workers, address, bar):
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'modest-bench[ray]'") from None
    started = False
    if not ray.is_initialized():
        kwargs = {"address": address} if address else {"num_cpus": workers}
        ray.init(ignore_reinit_error=True, log_to_driver=False, include_dashboard=False, **kwargs)
        started = True
    try:
        remote = ray.remote(_call)
        refs = [remote.remote(fn, it) for it in items]
        index = {r: i for i, r in enumerate(refs)}
        out = [None] * len(refs)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for r in done:
                try:
                    out[index[r]] = ray.get(r)
                except ray.exceptions.RayTaskError as e:
                    # Keep the expected-failure class so the CLI still prints one line.
                    cause = getattr(e, "cause", None)
                    raise (cause if isinstance(cause, Exception) else e) from None
                bar.update()
        return out
    finally:
        if started:
            ray.shutdown()


def _call(fn, item):
    return fn(item)
