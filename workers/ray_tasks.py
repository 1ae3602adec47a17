"""Ray side: connect (or start a local Ray) and submit chunk tasks with fractional CPUs (and GPUs).

A chunk that trains or samples a torch model (`GPU_TASKS`) asks Ray for `$SCOTS_TASK_GPUS` of a GPU (the
service setting `task_gpus`) when the device the service runs with (`$SCOTS_DEVICE`, see `scots_core.device`)
is CUDA, or auto and the cluster has GPUs; every other chunk asks for none. Ray hides the GPUs from a task
that asked for none (CUDA_VISIBLE_DEVICES=""), so the task's own `resolve_device` lands where Ray put it.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from typing import Any

import ray

from scots_core.device import DEVICE_ENV, device_name
from workers.tasks import GPU_TASKS, run_task

log = logging.getLogger(__name__)


def run_task_on_node(name: str, kwargs: dict[str, Any], attempt: int = 1, fault: str | None = None) -> dict[str, Any]:
    """`run_task`, with the id of the node that ran it (for logs and the multi-node test)."""
    return {**run_task(name, kwargs, attempt, fault), "node": ray.get_runtime_context().get_node_id()}


run_task_on_node.__name__ = "run_task"  # the worker's process title while busy: ray::run_task
# Our dispatcher counts attempts and retries itself (it is the record); Ray must not retry behind its back.
_remote_run_task = ray.remote(max_retries=0)(run_task_on_node)


DEFAULT_WORKER_NICENESS = 0


def ensure_ray(
    address: str | None, num_cpus: float | None = None, worker_niceness: int = DEFAULT_WORKER_NICENESS
) -> bool:
    """Join `address` (a cluster) or start a local Ray once per process; True when this call connected (so
    its caller owns the connection and shuts it down), False when Ray was already initialised by someone else.

    A local Ray runs its worker processes at `worker_niceness`. Ray's own default is 15, which hands the cores
    to any other process on the machine: beside two busy training processes the demo's Ray tasks got 4 % of a
    core each and the job sat in its first stage for minutes. A joined cluster keeps its own setting.

    ray.init installs its own SIGTERM handler, which would stop uvicorn from shutting down cleanly: the
    handlers in place before the call are put back."""
    if ray.is_initialized():
        return False
    device_name()  # a bad $SCOTS_DEVICE fails here, at start-up, not at the first submission
    # the workers resolve their device from the same variable (on a joined cluster they do not inherit ours)
    device_env = {DEVICE_ENV: os.environ[DEVICE_ENV]} if os.environ.get(DEVICE_ENV) else {}
    in_main = threading.current_thread() is threading.main_thread()
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)} if in_main else {}
    if address:
        extra: dict[str, Any] = {"runtime_env": {"env_vars": device_env}} if device_env else {}
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False, **extra)
    else:
        # address="local": a new Ray of our own. Without it ray.init joins the cluster named in
        # /tmp/ray/ray_current_cluster (left by `ray start` or ray.cluster_utils.Cluster), which
        # rejects num_cpus; an unset address means "start a local Ray" in our settings.
        kwargs: dict[str, Any] = {
            "address": "local",
            "include_dashboard": False,
            "log_to_driver": False,
            "ignore_reinit_error": True,
        }
        if num_cpus is not None:
            kwargs["num_cpus"] = num_cpus
        kwargs["_system_config"] = {"worker_niceness": int(worker_niceness)}
        kwargs["runtime_env"] = {"env_vars": {"MUJOCO_GL": "egl", **device_env}}
        ray.init(**kwargs)
    for sig, handler in saved.items():
        signal.signal(sig, handler)
    log.info("ray: %s", ray.cluster_resources())
    return True


TASK_GPUS_ENV = "SCOTS_TASK_GPUS"
DEFAULT_TASK_GPUS = 0.25  # the service setting's default: four chunks share one GPU (small models)


def default_task_gpus() -> float:
    """`$SCOTS_TASK_GPUS` (the service's `task_gpus` setting), else `DEFAULT_TASK_GPUS`."""
    raw = os.environ.get(TASK_GPUS_ENV)
    try:
        value = float(raw) if raw else DEFAULT_TASK_GPUS
    except ValueError:
        value = -1.0
    if not 0 < value <= 1:
        raise ValueError(f"{TASK_GPUS_ENV}={raw}: expected a GPU share in (0, 1]")
    return value


def task_options(
    task: str, num_cpus: float, device: str | None, cluster_gpus: float, task_gpus: float
) -> dict[str, float]:
    """The `.options(...)` resources of one chunk: `num_cpus` always; `num_gpus` = `task_gpus` for a GPU task
    when `device` (None: `$SCOTS_DEVICE`, else auto) is cuda, or auto, and the cluster has GPUs. cuda on a
    cluster without GPUs asks for none: the task's `resolve_device('cuda')` then fails with a message that
    names the option, instead of the chunk waiting in Ray for a GPU that never comes."""
    options: dict[str, float] = {"num_cpus": num_cpus}
    if task in GPU_TASKS and device_name(device) != "cpu" and cluster_gpus > 0:
        options["num_gpus"] = task_gpus
    return options


def cluster_gpus() -> float:
    """GPUs the connected Ray cluster reports (0 on a CPU-only cluster)."""
    return float(ray.cluster_resources().get("GPU", 0.0))


def submit(
    task: str,
    kwargs: dict[str, Any],
    num_cpus: float,
    num_gpus: float | None = None,
    attempt: int = 1,
    fault: str | None = None,
) -> ray.ObjectRef:
    """Run chunk `task` on Ray; `num_gpus` is the GPU share of a GPU task (None: `default_task_gpus()`);
    `attempt` is the dispatcher's attempt number, `fault` the tests' fault injection (workers.tasks)."""
    gpus = cluster_gpus() if task in GPU_TASKS and device_name() != "cpu" else 0.0
    share = default_task_gpus() if num_gpus is None else num_gpus
    options = task_options(task, num_cpus, None, gpus, share)
    extra = (attempt, fault) if attempt != 1 or fault is not None else ()  # the defaults travel as defaults
    return _remote_run_task.options(**options).remote(task, kwargs, *extra)
