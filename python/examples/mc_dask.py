"""A Monte Carlo study of a calc model sharded over a Dask cluster.

Each of N shards runs whole blocks of trials on a worker (calc.mc_shard);
calc.mc_merge adds the blocks in order, so the report equals the
single-process ``calc mc`` run bit for bit, whatever N and whatever the
workers.

    python python/examples/mc_dask.py models/space_stable_18pos.cal --trials 64 --shards 4
    python python/examples/mc_dask.py MODEL --trials 10000 --shards 64 --scheduler tcp://HOST:8786

Without --scheduler the script starts a local cluster of --workers worker
processes and stops it at the end; with it, the same code runs on that
cluster's workers, which need calc installed and the model files at the
same path (a shared file system). docs/scale-out.md says more.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Optional

import calc


def run_sharded(
    client,
    model: str,
    trials: int,
    shards: int,
    seed: Optional[int] = None,
    stage: Optional[str] = None,
    set: Optional[dict] = None,
    threads: Optional[int] = None,
    timeout: Optional[float] = None,
) -> calc.McResult:
    """Runs the shards as tasks on ``client``'s cluster and merges them."""
    futures = [
        client.submit(
            calc.mc_shard, model, trials, (i, shards), seed=seed, stage=stage, threads=threads, set=set,
            key=f"calc-mc-shard-{i}-of-{shards}-{time.time_ns()}", pure=False,
        )
        for i in range(shards)
    ]
    parts = client.gather(futures) if timeout is None else [f.result(timeout=timeout) for f in futures]
    return calc.mc_merge(parts)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="the .cal model (the same path on every worker)")
    p.add_argument("--trials", type=int, required=True)
    p.add_argument("--shards", type=int, default=4)
    p.add_argument("--seed", type=int)
    p.add_argument("--stage", help="run the stages up to this one")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="override a constant")
    p.add_argument("--scheduler", help="address of a running Dask scheduler (default: start a local cluster)")
    p.add_argument("--workers", type=int, default=2, help="worker processes of the local cluster")
    p.add_argument("--threads", type=int, help="calc's threads per shard (default: one per core)")
    p.add_argument("--out", help="write the report as JSON here (default: a table on standard output)")
    a = p.parse_args(argv)
    overrides = dict(kv.split("=", 1) for kv in a.set)

    from dask.distributed import Client, LocalCluster

    if a.scheduler:
        client, cluster = Client(a.scheduler), None
    else:
        cluster = LocalCluster(n_workers=a.workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        start = time.monotonic()
        report = run_sharded(client, a.model, a.trials, a.shards, a.seed, a.stage, overrides or None, a.threads)
        took = time.monotonic() - start
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    if a.out:
        with open(a.out, "w", encoding="utf-8") as f:
            f.write(report.to_json())
    else:
        print(report.params[["stage", "name", "unit", "bias", "rms", "mean_sigma", "crlb", "efficiency"]].to_string())
    print(f"{a.trials} trials in {a.shards} shards: {took:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
