"""Ray clusters for the engines: connecting or starting one, its resources, bounded dispatch, task memory, errors.

Ray is imported only inside these functions (and only by the Ray engines), so the rest of
the project loads without it.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import warnings
from collections import deque
from contextlib import contextmanager
from typing import Any, Callable, Iterator

from datasets4d.errors import D4DError

#: Environment variables forwarded to Ray workers: object-store credentials and Lance settings.
FORWARDED_ENV = (
    "AWS_ENDPOINT_URL",
    "AWS_ENDPOINT",
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "AWS_SESSION_TOKEN",
    "AWS_REGION",
    "AWS_DEFAULT_REGION",
    "GOOGLE_APPLICATION_CREDENTIALS",
    "AZURE_STORAGE_ACCOUNT_NAME",
    "AZURE_STORAGE_ACCOUNT_KEY",
    "LANCE_LOG",
    "HF_HUB_OFFLINE",
    "TRANSFORMERS_OFFLINE",
)
#: Ray retries a task (or restarts an actor) this many times after its worker process died.
DEFAULT_MAX_RETRIES = 3


#: Settings for a cluster this process starts itself, read by Ray from the environment (the raylet
#: inherits it). RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 (read at import): listen on 127.0.0.1 only, Ray's
#: single-machine mode, as Ray has no authentication. RAY_kill_idle_workers_interval_ms=0: the raylet
#: does not retire idle workers during a run; a worker exiting gracefully can hang for minutes with
#: gRPC's thread-pool "lifeguard" thread spinning at 100 % CPU (seen here: two such workers starved a
#: 2-core machine; gRPC fixed the busy loop upstream, grpc/grpc#39258), and idle workers are reused anyway.
LOCAL_CLUSTER_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_kill_idle_workers_interval_ms": "0"}


def _import_ray(local: bool = False):
    """Import Ray; for a cluster this process starts itself, set up as LOCAL_CLUSTER_ENV says."""
    if local and "ray" not in sys.modules:
        for k, v in LOCAL_CLUSTER_ENV.items():
            os.environ.setdefault(k, v)
    try:
        import ray
    except ImportError:  # pragma: no cover - ray is a dependency; a trimmed install may lack it
        raise D4DError("--engine ray needs Ray: pip install 'ray[data]'") from None
    return ray


@contextmanager
def cluster(address: str | None = None, num_cpus: int | None = None, num_gpus: int | None = None) -> Iterator[Any]:
    """Use the Ray cluster this process is connected to, or connect to `address`, or start a local one.

    A cluster started or connected here is shut down (disconnected) on exit; one that was
    already initialised (e.g. by a test fixture or a notebook) is left running.
    """
    ray = _import_ray(local=address is None)
    if ray.is_initialized():
        yield ray
        return
    env = {k: os.environ[k] for k in FORWARDED_ENV if os.environ.get(k)}
    kwargs: dict[str, Any] = {"logging_level": logging.WARNING, "runtime_env": {"env_vars": env} if env else None}
    if address:
        _check_reachable(address)
        kwargs["address"] = address
    else:
        kwargs.update(num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=False)
    try:
        with (
            warnings.catch_warnings()
        ):  # Ray starts its daemons with fork+exec, which lance's fork hook flags needlessly
            warnings.filterwarnings("ignore", message="lance is not fork-safe")
            ray.init(**kwargs)
    except ConnectionError as e:
        raise D4DError(f"cannot connect to the Ray cluster at {address}: {str(e).splitlines()[0]}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast on a ``host:port`` nobody listens on (Ray itself retries such an address for ever)."""
    host, sep, port = address.rpartition(":")
    if "://" in address or not sep or not port.isdigit():
        return  # "auto", ray://... : Ray resolves those itself
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise D4DError(
            f"cannot reach the Ray cluster at {address} ({e.strerror or e}); start one with "
            f"`ray start --head` and pass the address it prints"
        ) from None


def cluster_resources(ray) -> dict[str, float]:
    """CPUs and GPUs of the connected cluster."""
    res = ray.cluster_resources()
    return {"CPU": float(res.get("CPU", 0)), "GPU": float(res.get("GPU", 0))}


def bounded_map(
    ray,
    submit: Callable[[Any, Any], Any],
    items: list,
    targets: list,
    per_target: int,
    may_submit: Callable[[Any], bool] | None = None,
) -> Iterator[tuple[Any, Any, Exception | None]]:
    """Run ``submit(target, item)`` for every item with at most `per_target` calls in flight per target.

    Yields ``(item, result, None)`` or ``(item, None, error)`` in completion order. This
    window is the engine's backpressure: results are consumed (and committed) as they
    arrive, so the driver never holds more than ``len(targets) * per_target`` of them.
    `may_submit(item)` may hold back the next item (e.g. while results wait to be
    committed in order); with nothing in flight the next item always goes. Calls still
    running when the consumer stops are cancelled.
    """
    load = [0] * len(targets)
    running: dict[Any, tuple[Any, int]] = {}
    queue = deque(items)
    try:
        while queue or running:
            while queue:
                t = min(range(len(targets)), key=load.__getitem__)
                if load[t] >= per_target or (running and may_submit is not None and not may_submit(queue[0])):
                    break
                item = queue.popleft()
                running[submit(targets[t], item)] = (item, t)
                load[t] += 1
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                item, t = running.pop(ref)
                load[t] -= 1
                try:
                    yield item, ray.get(ref), None
                except ray.exceptions.RayError as e:
                    yield item, None, e
    finally:
        for ref in running:
            try:
                ray.cancel(ref)
            except Exception:  # already finished, or an actor call that cannot be cancelled
                pass


def ray_error_message(err: Exception) -> str:
    """One line for a Ray failure (a worker that died more often than retried, a crashed actor)."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[-1] if text else ''}"[:300]


def _status_mb(key: str) -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def task_memory_start() -> float:
    """Reset this process's peak-RSS mark (Linux) and return its RSS in MB: a task's memory starts here."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    return _status_mb("VmRSS")


def task_memory_peak() -> float:
    """Peak RSS in MB since :func:`task_memory_start` (Linux; 0 elsewhere)."""
    return _status_mb("VmHWM")
