"""Ray side: connect (or start a local Ray) and submit chunk tasks with fractional CPUs."""

from __future__ import annotations

import logging
import signal
import threading
from typing import Any

import ray

from workers.tasks import run_task

log = logging.getLogger(__name__)


def run_task_on_node(name: str, kwargs: dict[str, Any]) -> dict[str, Any]:
    """`run_task`, with the id of the node that ran it (for logs and the multi-node test)."""
    return {**run_task(name, kwargs), "node": ray.get_runtime_context().get_node_id()}


run_task_on_node.__name__ = "run_task"  # the worker's process title while busy: ray::run_task
# Our dispatcher counts attempts and retries itself (it is the record); Ray must not retry behind its back.
_remote_run_task = ray.remote(max_retries=0)(run_task_on_node)


def ensure_ray(address: str | None, num_cpus: float | None = None) -> None:
    """Join `address` (a cluster) or start a local Ray once per process.

    ray.init installs its own SIGTERM handler, which would stop uvicorn from shutting down cleanly: the
    handlers in place before the call are put back."""
    if ray.is_initialized():
        return
    in_main = threading.current_thread() is threading.main_thread()
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)} if in_main else {}
    if address:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    else:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "ignore_reinit_error": True}
        if num_cpus is not None:
            kwargs["num_cpus"] = num_cpus
        kwargs["runtime_env"] = {"env_vars": {"MUJOCO_GL": "egl"}}
        ray.init(**kwargs)
    for sig, handler in saved.items():
        signal.signal(sig, handler)
    log.info("ray: %s", ray.cluster_resources())


def submit(task: str, kwargs: dict[str, Any], num_cpus: float) -> ray.ObjectRef:
    return _remote_run_task.options(num_cpus=num_cpus).remote(task, kwargs)
