"""Data-parallel learner (learner/data_parallel.py): two real gloo ranks in separate interpreters train one
iteration that equals the single-process iteration on the same batch."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from common.transport import free_port
from learner.ppg import PPGLearner
from tests.data_parallel_case import build_models, learner_config, make_chunks

ROOT = Path(__file__).resolve().parent.parent


def run_ranks(world: int, out: Path, timeout: float = 120) -> list[dict]:
    address = f"127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    procs = [subprocess.Popen([sys.executable, "-m", "tests.data_parallel_probe", str(r), str(world), address,
                               str(out)], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
             for r in range(world)]
    try:
        logs = [p.communicate(timeout=timeout)[0].decode(errors="replace") for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    for r, (p, log) in enumerate(zip(procs, logs)):
        assert p.returncode == 0, f"rank {r} exited {p.returncode}:\n{log}"
    return [torch.load(out / f"rank-{r}.pt", weights_only=True) for r in range(world)]


def test_two_rank_iteration_equals_single_process(tmp_path):
    torch.set_num_threads(1)
    policy, critic = build_models()
    single = PPGLearner(policy, critic, learner_config())
    chunks = make_chunks(policy)
    metrics = single.iteration(chunks, [c.env_reward_t for c in chunks])
    assert single.counters.aux_phases == 1 and "aux_joint_loss" in metrics   # the aux phase ran too

    ranks = run_ranks(2, tmp_path)
    for r, got in enumerate(ranks):
        torch.testing.assert_close(got["probe_grad"], torch.full((3,), 1.5))   # (1 + 2) / 2: averaged
        assert got["ranks_in_step"], f"rank {r} saw the ranks' parameters differ"
        assert got["counters"] == dict(vars(single.counters))
        for name, model in (("policy", single.policy), ("critic", single.critic)):
            want = model.state_dict()
            moved = max(float((want[k].float() - v.float()).abs().max()) for k, v in
                        build_models()[0 if name == "policy" else 1].state_dict().items())
            assert moved > 1e-3, "the iteration must have changed the parameters"
            for key, value in got[name].items():
                torch.testing.assert_close(value, want[key], atol=1e-5, rtol=0, msg=f"rank {r} {name}.{key}")
    for name in ("policy", "critic"):   # the two ranks are bitwise equal
        assert all(torch.equal(ranks[0][name][k], ranks[1][name][k]) for k in ranks[0][name])
