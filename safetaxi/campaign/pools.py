"""Where a campaign's cases run: a pool is anything with ``slots`` (how many cases it runs at
once) and ``submit(fn, *args) -> concurrent.futures.Future``, closed with ``close()``.

* :class:`LocalPool`: worker processes on this machine;
* :class:`RayPool`: tasks on a Ray cluster (``ray.init(address)``: ``auto`` for the cluster
  this machine belongs to, ``HOST:PORT`` for a head's GCS, ``ray://HOST:10001`` for Ray
  Client), each case one task with ``cpus_per_case`` CPUs reserved; Ray is the optional
  ``[cluster]`` extra. Every node needs the same ``safetaxi`` install (README, "On a Ray
  cluster").

A Ray Client head starts a server process for each connection; when that process fails to start
the head answers ``ConnectionAbortedError`` and a new connection gets a new one, so the pool tries
``CLIENT_ATTEMPTS`` times before it gives up (any other failure is final at once).

The runner and the cases are the same on either pool, so are the rows: a case's result
depends on its family, seed, method and fault file only.
"""
from __future__ import annotations

import os
import socket
import sys
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, Callable

CLIENT_ATTEMPTS = 3


class LocalPool:
    def __init__(self, workers: int) -> None:
        self.slots = max(1, int(workers))
        self._executor = ProcessPoolExecutor(self.slots)

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        return self._executor.submit(fn, *args)

    def close(self) -> None:
        self._executor.shutdown(cancel_futures=True)


class RayPool:
    def __init__(self, address: str, cpus_per_case: float = 1.0) -> None:
        try:
            import ray
        except ImportError as exc:
            raise ValueError("--ray needs Ray: pip install 'safetaxi[cluster]'") from exc
        self._ray = ray
        _reachable(address)
        for attempt in range(1, CLIENT_ATTEMPTS + 1):
            try:
                ray.init(address=address, logging_level="ERROR", log_to_driver=False)
                break
            except ConnectionAbortedError as exc:
                if attempt == CLIENT_ATTEMPTS:
                    raise ValueError(f"--ray {address}: the head failed {attempt} connections ({exc})") from exc
                print(f"--ray {address}: the head failed connection {attempt} of {CLIENT_ATTEMPTS} "
                      f"({str(exc).splitlines()[0]}), trying again", file=sys.stderr, flush=True)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise ValueError(f"--ray {address}: no Ray cluster there ({type(exc).__name__}: {exc})") from exc
        self.cpus_per_case = float(cpus_per_case)
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        self.slots = max(1, int(cpus // self.cpus_per_case))
        self._tasks: dict[Callable[..., Any], Any] = {}

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        task = self._tasks.get(fn)
        if task is None:
            task = self._tasks[fn] = self._ray.remote(num_cpus=self.cpus_per_case, max_retries=0)(fn)
        return task.remote(*args).future()

    def close(self) -> None:
        self._ray.shutdown()


def _reachable(address: str, timeout_s: float = 5.0) -> None:
    """A HOST:PORT address answers a TCP connect within ``timeout_s`` (``ray.init`` would retry an
    absent one for minutes); ``auto`` and ``ray://`` are Ray's to find."""
    if address == "auto" or "://" in address:
        return
    host, colon, port = address.rpartition(":")
    if not colon or not port.isdigit():
        raise ValueError(f"--ray {address}: use auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ValueError(f"--ray {address}: no Ray cluster there ({exc.strerror or exc})") from exc


def make_pool(ray_address: str | None, workers: int | None, cpus_per_case: float = 1.0) -> LocalPool | RayPool:
    """The Ray pool when given an address, else ``workers`` local processes (None: one per core
    divided by ``cpus_per_case``)."""
    if ray_address:
        return RayPool(ray_address, cpus_per_case)
    return LocalPool(workers or max(1, int((os.cpu_count() or 1) // cpus_per_case)))


__all__ = ["LocalPool", "RayPool", "make_pool"]
