"""Starting the data-parallel learner's ranks (``learner.world_size`` > 1; see learner/data_parallel.py).

``launch.py learner --world-size N`` on one host: the process started is rank 0 (the learner service, the only
rank on Zenoh); it starts ranks 1…N−1 as fresh interpreters (``python -m learner.ranks``, never a fork of a
process with Zenoh open) on the resolved config, and they join rank 0's TCP rendezvous at
``learner.dist_address`` (default 127.0.0.1 and a free port). Across hosts each host runs ``launch.py learner``
with its own ``learner.first_rank`` and ``learner.ranks_here`` and the same ``learner.dist_address``; a host
without rank 0 opens no Zenoh session (docs/deploy.md).

Ranks other than rank 0 ignore SIGINT/SIGTERM: rank 0 decides when to stop (a stop mid-iteration is agreed at
the next optimiser step, then rank 0 checkpoints and releases them). They exit when rank 0's process group
breaks (a collective fails) or when the process that started them is gone.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from common.transport import free_port

log = logging.getLogger("hppg.learner.ranks")
PARENT_ENV = "HPPG_RANK_PARENT_PID"
ROOT = Path(__file__).resolve().parent.parent


@dataclass
class RankPlan:
    world_size: int
    first_rank: int        # lowest rank on this host
    ranks_here: int
    address: str           # host:port of rank 0's rendezvous
    backend: str
    device: str            # learner.device as configured

    @property
    def local_ranks(self) -> range:
        return range(self.first_rank, self.first_rank + self.ranks_here)

    def device_of(self, rank: int) -> str:
        """``cuda`` means one GPU per rank on this host: cuda:<local rank>; anything else is used as given."""
        return f"cuda:{rank - self.first_rank}" if self.device == "cuda" else self.device


def plan_for(lc) -> RankPlan:
    from learner.data_parallel import backend_for
    here = lc.ranks_here or lc.world_size - lc.first_rank
    address = lc.dist_address or f"127.0.0.1:{free_port()}"
    return RankPlan(lc.world_size, lc.first_rank, here, address, backend_for(lc.device, lc.dist_backend), lc.device)


def start_helpers(plan: RankPlan, config_path: Path, ranks: range) -> list[subprocess.Popen]:
    """Start ``ranks`` on this host as ``python -m learner.ranks`` processes (output to the parent's)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})
    return [subprocess.Popen([sys.executable, "-m", "learner.ranks", "--config", str(config_path), "--rank", str(r),
                              "--address", plan.address], cwd=ROOT, env=env) for r in ranks]


def stop_helpers(helpers: list[subprocess.Popen], grace_s: float = 30.0) -> None:
    """Wait for released helpers to exit; kill those that do not within ``grace_s``."""
    deadline = time.monotonic() + grace_s
    for proc in helpers:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("rank helper pid %d did not exit after release: killing it", proc.pid)
            proc.kill()
            proc.wait()


def _exit_when_parent_gone(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            log.error("the process that started this rank (pid %d) is gone: exiting", parent)
            logging.shutdown()
            os._exit(1)
        time.sleep(1.0)


def run_rank(cfg, plan: RankPlan, rank: int) -> None:
    """A rank > 0: join the group, take rank 0's state, train every batch rank 0 broadcasts until released."""
    from learner.data_parallel import DataParallelPPG, RanksReleased, init_group
    from learner.ppg import IterationInterrupted
    from learner.service import build_learner, learner_seed
    init_group(rank, plan.world_size, plan.address, plan.backend)
    learner, _ = build_learner(cfg, seed=learner_seed(cfg), make=DataParallelPPG, rank=rank,
                               world_size=plan.world_size, device=plan.device_of(rank))
    learner.sync_from_rank0()
    log.info("rank %d/%d up on %s (%s): version %d", rank, plan.world_size, plan.device_of(rank), plan.backend,
             learner.counters.policy_version)
    while True:
        try:
            learner.iteration(None, None)
        except IterationInterrupted:
            continue                      # rank 0 stopped mid-iteration: it checkpoints, then releases us
        except RanksReleased:
            break
    log.info("rank %d released after %d iterations", rank, learner.counters.iterations)


def main_data_parallel(cfg, config_path: Path, serve: Callable) -> int:
    """``launch.py learner`` with ``learner.world_size`` > 1: start this host's other ranks, then be the lowest
    rank here: rank 0 runs ``serve(learner, obs_shape)`` (the learner service) and releases the ranks after it."""
    import torch.distributed as dist

    from learner.data_parallel import DataParallelPPG, init_group
    from learner.service import build_learner, learner_seed
    plan = plan_for(cfg.learner)
    log.info("data-parallel learner: world size %d, ranks %s on this host, %s at %s", plan.world_size,
             list(plan.local_ranks), plan.backend, plan.address)
    helpers = start_helpers(plan, config_path, plan.local_ranks[1:])
    try:
        if plan.first_rank != 0:
            run_rank(cfg, plan, plan.first_rank)      # a host without rank 0: no Zenoh here
        else:
            init_group(0, plan.world_size, plan.address, plan.backend)
            learner, obs_shape = build_learner(cfg, seed=learner_seed(cfg), make=DataParallelPPG, rank=0,
                                               world_size=plan.world_size, device=plan.device_of(0))
            serve(learner, obs_shape)
            learner.release_ranks()
        stop_helpers(helpers)
    finally:
        for proc in helpers:            # an error above: ranks blocked in a collective never return by themselves
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if dist.is_initialized():
            dist.destroy_process_group()
    return 0


def rank_stats(learner) -> dict:
    """Stats of a data-parallel learner (none for a single process)."""
    if not hasattr(learner, "world_size"):
        return {}
    return {"world_size": learner.world_size, "ranks_in_step": int(learner.ranks_in_step),
            "iterations_out_of_step": learner.iterations_out_of_step}


def main(argv: list[str]) -> int:
    from common.config import load_config
    parser = argparse.ArgumentParser(prog="python -m learner.ranks", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True)
    parser.add_argument("--rank", type=int, required=True)
    parser.add_argument("--address", required=True)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s learner-rank{args.rank} %(levelname)s %(message)s")
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)           # rank 0 decides when to stop
    parent = os.environ.get(PARENT_ENV, "")
    if parent.isdigit():
        threading.Thread(target=_exit_when_parent_gone, args=(int(parent),), daemon=True).start()
    cfg = load_config(args)
    torch.set_num_threads(cfg.learner.threads or max(1, (os.cpu_count() or 2) // 2))
    plan = plan_for(cfg.learner)
    plan.address = args.address
    run_rank(cfg, plan, args.rank)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
