"""Run one function over many frames: inline, on local processes, or on Ray.

Results come back in input order whatever the executor, so a run is reproducible.
The function and its items must be picklable (module-level function, or a
functools.partial of one).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterable

from tqdm.auto import tqdm

from .errors import ConfigError

EXECUTORS = ("local", "ray")


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def map_frames(fn: Callable, items: Iterable, *, workers: int | None = None, executor: str = "local",
               ray_address: str | None = None, desc: str | None = None, progress: bool = True,
               weight: Callable | None = None) -> list:
    """Return ``[fn(item) for item in items]``, computed by the chosen executor.

    workers : processes (local) or CPUs to ask Ray for; None = all cores; 1 = inline.
    weight : frames in one item (e.g. ``len`` for runs of frames), so that the progress
        bar counts frames whatever the items are.
    """
    items = list(items)
    sizes = [int(weight(it)) for it in items] if weight is not None else [1] * len(items)
    if executor not in EXECUTORS:
        raise ConfigError(f"The 'executor' parameter must be one of {EXECUTORS}. Got {executor!r} instead.")
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ConfigError(f"The 'workers' parameter must be an int >= 1. Got {workers!r} instead.")
    bar = tqdm(total=sum(sizes), desc=desc, unit="frame", disable=not progress or not items,
               dynamic_ncols=True, leave=False)
    try:
        if executor == "ray":
            return _map_ray(fn, items, workers, ray_address, bar, sizes)
        if workers == 1 or len(items) <= 1:
            out = []
            for it, n in zip(items, sizes):
                out.append(fn(it))
                bar.update(n)
            return out
        with ProcessPoolExecutor(max_workers=min(workers, len(items)), initializer=_die_with_parent,
                                 initargs=(os.getpid(),)) as pool:
            out = []
            for r, n in zip(pool.map(fn, items, chunksize=max(1, len(items) // (workers * 8))), sizes):
                out.append(r)
                bar.update(n)
            return out
    finally:
        bar.close()


def _die_with_parent(parent: int) -> None:
    """Worker initializer: end this worker when the parent dies (a kill -9 runs no
    cleanup, and an orphaned worker would compute on for nobody). Linux delivers SIGKILL
    through PR_SET_PDEATHSIG; a watch thread covers other systems and the window before."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:
        os._exit(1)

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _map_ray(fn, items, workers, address, bar, sizes):
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'modest-bench[ray]'") from None
    started = False
    if not ray.is_initialized():
        kwargs = {"address": address} if address else {"num_cpus": workers}
        # the cluster's own log lines (raylet, a dead node's workers) stay in Ray's log
        # folder; the user's terminal shows our progress bar and one-line errors only
        ray.init(ignore_reinit_error=True, log_to_driver=False, include_dashboard=False,
                 logging_level=logging.ERROR, configure_logging=True, **kwargs)
        started = True
    restore = _quiet_raylet_messages()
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
                bar.update(sizes[index[r]])
        return out
    finally:
        restore()
        if started:
            ray.shutdown()


def _quiet_raylet_messages():
    """Send the raylet's messages (a worker or node died, a task is retried) to the
    ``modest_bench.ray`` logger instead of the terminal. Ray prints them from a driver
    thread whatever ``log_to_driver`` says, through the module function patched here;
    they stay in Ray's own logs too. Returns the function that undoes the patch."""
    try:
        import ray._private.worker as rw
    except ImportError:
        return lambda: None
    original = getattr(rw, "print_to_stdstream", None)
    if original is None:
        return lambda: None
    log = logging.getLogger("modest_bench.ray")

    def to_log(data, ignore_prefix):
        if data.get("pid") == "raylet":
            for line in data.get("lines", []):
                log.info("(raylet) %s", line)
        else:
            original(data, ignore_prefix)

    rw.print_to_stdstream = to_log

    def restore():
        rw.print_to_stdstream = original

    return restore


def _call(fn, item):
    return fn(item)
