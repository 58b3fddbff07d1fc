"""Where the jobs of a comparison run: a local process pool (one worker process per CPU,
each job's result sent back as it finishes; Ctrl-C keeps the finished ones) or a Ray
cluster (each job a Ray task, retried when its worker dies, kept once whatever the
retries). Both give the same rows: the backend never changes a result."""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import traceback
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evaluation.jobs import Job, run_job
from evaluation.results import JobResult

__all__ = ["RAY_MAX_RETRIES", "run_local", "run_ray"]


def _worker_init() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"


_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Have the kernel SIGKILL this worker when the parent dies (Linux ``prctl``), so a
    SIGKILL of compare leaves no orphans; the loop in :func:`_worker_main` also checks
    ``os.getppid()`` (other systems, and a parent that died before the ``prctl``)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(0)


def _worker_main(conn: Any, parent_pid: int) -> None:
    """A local worker: run the jobs the parent sends on ``conn`` until it sends ``None``.

    Ctrl-C goes to the whole process group: workers ignore it and the parent, which keeps
    the finished results, terminates them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker_init()
    _die_with_parent(parent_pid)
    while True:
        if not conn.poll(1.0):
            if os.getppid() != parent_pid:
                return
            continue
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        try:
            conn.send(("ok", run_job(job)))
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))


def _job_failed(job: Job, what: str) -> RuntimeError:
    return RuntimeError(
        f"job failed: {job.policy.name} on {job.scenario} {job.param}={job.value!r} "
        f"seed {job.seed}: {what}"
    )


def _run_local(jobs: Sequence[Job], workers: int, bar: Any) -> tuple[list[JobResult], bool]:
    """Run the jobs; returns the finished results and whether Ctrl-C cut the run short."""
    out: list[JobResult] = []
    if workers == 1 or len(jobs) == 1:
        try:
            for job in jobs:
                out.append(run_job(job))
                bar.update()
        except KeyboardInterrupt:
            return out, True
        return out, False
    ctx = multiprocessing.get_context("spawn")
    procs: list[Any] = []
    conns: list[Any] = []
    # Workers start with SIGINT blocked (the mask survives exec): a Ctrl-C during their
    # start-up neither kills them with a traceback nor is lost for the parent (it stays
    # pending here until unblocked).
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        for _ in range(min(workers, len(jobs))):
            parent_conn, child_conn = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(child_conn, os.getpid()), daemon=True)
            proc.start()
            child_conn.close()
            procs.append(proc)
            conns.append(parent_conn)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
    queue = deque(jobs)
    busy: dict[Any, Job] = {}
    interrupted = False
    try:
        for conn in conns:
            if queue:
                busy[conn] = queue.popleft()
                conn.send(busy[conn])
        sentinels = {p.sentinel: conn for p, conn in zip(procs, conns, strict=True)}
        while busy:
            ready = multiprocessing.connection.wait([*busy, *sentinels])
            for item in ready:
                if item in sentinels:  # a worker exited: fatal if it died on a job
                    conn = sentinels.pop(item)
                    if conn in busy and not conn.poll():
                        raise _job_failed(busy[conn], "the worker process died")
                    continue
                if item not in busy:
                    continue
                job = busy.pop(item)
                try:
                    msg = item.recv()
                except (EOFError, OSError):
                    raise _job_failed(job, "the worker process died") from None
                if msg[0] != "ok":
                    raise _job_failed(job, f"{msg[1]}\n{msg[2]}")
                out.append(msg[1])
                bar.update()
                if queue:
                    busy[item] = queue.popleft()
                    item.send(busy[item])
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if busy or interrupted:  # Ctrl-C or a failed job: stop the others now
            for proc in procs:
                proc.terminate()
        else:
            for conn in conns:
                with contextlib.suppress(OSError):
                    conn.send(None)
        for proc in procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
                proc.join()
        for conn in conns:
            conn.close()
    return out, interrupted


RAY_MAX_RETRIES = 3
"""How many times Ray reruns a job whose worker died (a node lost, the process killed, out
of memory) before the comparison fails; a job that raises is not rerun (it would again)."""


def _ray_run_job(job: Job, agent_files: bytes | None = None) -> JobResult:
    """A Ray task: :func:`run_job`, an agent read from the folder shipped with the job (the
    nodes of a cluster need not share a filesystem)."""
    if agent_files is not None and job.policy.path is not None:
        from evaluation.ray_cluster import materialized

        local = materialized(agent_files, Path(job.policy.path).name)
        job = dataclasses.replace(job, policy=dataclasses.replace(job.policy, path=str(local)))
    return run_job(job)


def _run_ray(
    jobs: Sequence[Job], address: str | None, n_workers: int, bar: Any
) -> tuple[list[JobResult], bool]:
    """The jobs as Ray tasks (one CPU each; Ray reruns one whose worker died, up to
    :data:`RAY_MAX_RETRIES` times); each job's result is kept once, whatever the retries."""
    from evaluation.ray_cluster import connected, pack_folder

    num_cpus = n_workers if address is None else None
    with connected(address, num_cpus) as ray:
        remote = ray.remote(num_cpus=1, max_retries=RAY_MAX_RETRIES, retry_exceptions=False)(
            _ray_run_job
        )
        agents = {
            job.policy.path: ray.put(pack_folder(Path(job.policy.path), top_level_only=True))
            for job in jobs
            if job.policy.kind == "agent" and job.policy.path is not None
        }
        pending = {remote.remote(job, agents.get(job.policy.path)): job for job in jobs}
        out: list[JobResult] = []
        seen: set[int] = set()
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    job = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except Exception as exc:
                        raise _job_failed(job, str(exc)) from exc
                    if result.index != job.index or result.index in seen:
                        raise _job_failed(job, f"Ray returned job {result.index} twice")
                    seen.add(result.index)
                    out.append(result)
                    bar.update()
        except KeyboardInterrupt:
            return out, True
        finally:
            for ref in pending:  # Ctrl-C or a failed job: stop the others now
                ray.cancel(ref, force=True)
    return out, False


run_local = _run_local
run_ray = _run_ray
