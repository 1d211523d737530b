"""One rank of the 2-rank equivalence test (tests/test_data_parallel.py), run as its own interpreter.

``python -m tests.data_parallel_probe RANK WORLD ADDRESS OUT``: every rank builds the same learner, rank 0 the
chunks; the ranks run one data-parallel iteration and each writes its parameters, its averaged test gradient and
``ranks_in_step`` to ``OUT/rank-R.pt``.
"""
from __future__ import annotations

import sys

import torch
import torch.distributed as dist

from learner.data_parallel import DataParallelPPG, init_group
from tests.data_parallel_case import build_models, learner_config, make_chunks


def main(rank: int, world: int, address: str, out: str) -> None:
    torch.set_num_threads(1)
    init_group(rank, world, address, "gloo")
    policy, critic = build_models()
    learner = DataParallelPPG(policy, critic, learner_config(), rank=rank, world_size=world)
    if rank != 0:   # start from different weights: sync_from_rank0 must make them rank 0's
        with torch.no_grad():
            for p in learner.policy.parameters():
                p.add_(1.0)
    learner.sync_from_rank0()
    # gradient averaging on its own: rank r's gradient is r + 1 everywhere
    probe = torch.nn.Parameter(torch.zeros(3))
    probe.grad = torch.full((3,), float(rank + 1))
    learner.reduce_gradients([probe])
    if rank == 0:
        chunks = make_chunks(policy)
        learner.iteration(chunks, [c.env_reward_t for c in chunks])
    else:
        learner.iteration(None, None)
    torch.save({"policy": learner.policy.state_dict(), "critic": learner.critic.state_dict(),
                "probe_grad": probe.grad.clone(), "ranks_in_step": learner.ranks_in_step,
                "counters": dict(vars(learner.counters))}, f"{out}/rank-{rank}.pt")
    if rank == 0:
        learner.release_ranks()
    else:
        from learner.data_parallel import RanksReleased
        try:
            learner.iteration(None, None)
        except RanksReleased:
            pass
        else:
            raise SystemExit("rank > 0 was not released")
    dist.barrier()                 # nothing in flight on either rank before the sockets close (else gloo may abort)
    dist.destroy_process_group()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4])
