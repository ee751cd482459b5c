"""PEW data shards as Ray tasks: ``pew-nav train pew-data --ray [ADDRESS]`` (the CLI passes
:func:`make_shards` to ``training.pew.data.generate``).

A task makes one shard's arrays with the same function the local workers use
(``pew_data.shard_arrays``: seeded by (seed, world, shard), the world's sampler kept in the worker
process between tasks), and returns them; the driver writes the shard and the manifest. So the
workers need no shared file system, the shards are byte-identical to a local run's, and
resuming works exactly as locally: every finished shard is on disk and in the manifest.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from training.cluster.session import cluster_cpus, ray_session
from training.pew.data import Job, ShardPlan, shard_arrays
from training.pew.dataset import write_shard


def make_shards(jobs: list[Job], address: str, workers: int = 0) -> Iterator[ShardPlan]:
    """Yield each plan once its shard is written, in the order shards finish: with ``address``
    and ``workers`` bound, ``training.pew.data.generate``'s ``make_shards``.

    At most ``workers`` tasks are in flight (0 or less: one per cluster CPU), which also bounds
    the object store to that many shards.
    """
    if not jobs:
        return
    with ray_session(address) as ray:
        task = ray.remote(num_cpus=1, max_retries=2)(shard_arrays)
        limit = workers if workers > 0 else cluster_cpus(ray)
        pending = list(jobs)
        in_flight: dict = {}
        while pending or in_flight:
            while pending and len(in_flight) < limit:
                job = pending.pop(0)
                # The driver's output path means nothing on a worker: the task gets none.
                in_flight[task.remote(("", *job[1:]))] = job
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in ready:
                root, _, plan, _, _ = in_flight.pop(ref)
                write_shard(Path(root) / plan.file, **ray.get(ref))
                yield plan
