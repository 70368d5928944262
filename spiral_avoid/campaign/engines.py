"""Execution engines for a campaign: local processes (default) or a Ray cluster.

Every encounter carries its own seed, so an encounter's result depends only on the encounter and
the parameters, never on which worker flew it: results are sorted by index and are identical
whichever engine and worker count ran them.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from spiral_avoid.campaign.encounter_run import EncounterResult, EncounterRunner
from spiral_avoid.sim.encounters import Encounter

Job = tuple[dict[str, Any], bool]  # (encounter dict, avoidance)

_RUNNER: EncounterRunner | None = None


def _init_worker(params: Mapping[str, Mapping[str, Any]]) -> None:
    global _RUNNER
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _RUNNER = EncounterRunner(params)


def _run_job(job: Job) -> EncounterResult:
    assert _RUNNER is not None
    enc_dict, avoidance = job
    return _RUNNER.run(Encounter.from_dict(enc_dict), avoidance=avoidance)


def jobs_for(encounters: Sequence[Encounter], *, baseline: bool) -> list[Job]:
    """Avoidance runs first (the long ones), then the cheap baseline runs."""
    jobs: list[Job] = [(e.to_dict(), True) for e in encounters]
    if baseline:
        jobs += [(e.to_dict(), False) for e in encounters]
    return jobs


def run_local(
    jobs: Sequence[Job], params: Mapping[str, Mapping[str, Any]], *, workers: int
) -> Iterator[EncounterResult]:
    """Yield results as they finish (unordered) using ``workers`` processes (1 = in this process)."""
    if workers <= 1:
        _init_worker(params)
        for job in jobs:
            yield _run_job(job)
        return
    ctx = mp.get_context("spawn" if os.name != "posix" else "fork")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(params,)) as pool:
        yield from pool.imap_unordered(_run_job, jobs, chunksize=1)


def run_ray(
    jobs: Sequence[Job],
    params: Mapping[str, Mapping[str, Any]],
    *,
    workers: int,
    address: str | None,
    on_start: Callable[[str], None] | None = None,
) -> Iterator[EncounterResult]:
    """Yield results from a Ray cluster (``address`` None starts a local one) with ``workers`` actors."""
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - ray is in requirements.txt
        raise RuntimeError("--engine ray needs the 'ray' package (pip install ray)") from exc
    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR"}
        if address:
            kwargs["address"] = address
        else:
            kwargs["num_cpus"] = max(1, workers)
        ray.init(**kwargs)
    if on_start is not None:
        on_start(f"ray cluster with {int(ray.cluster_resources().get('CPU', 0))} CPUs")

    @ray.remote(num_cpus=1)
    class Worker:
        def __init__(self, p: Mapping[str, Mapping[str, Any]]) -> None:
            _init_worker(p)

        def run(self, job: Job) -> EncounterResult:
            return _run_job(job)

    try:
        actors = [Worker.remote(params) for _ in range(max(1, workers))]  # type: ignore[attr-defined]
        pending: dict[Any, int] = {}
        queue = list(range(len(jobs)))
        for actor in actors:
            if queue:
                i = queue.pop(0)
                pending[actor.run.remote(jobs[i])] = actors.index(actor)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            a = pending.pop(ref)
            yield ray.get(ref)
            if queue:
                i = queue.pop(0)
                pending[actors[a].run.remote(jobs[i])] = a
    finally:
        if started_here:
            ray.shutdown()
