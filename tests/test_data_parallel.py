"""Data-parallel learner (learner/data_parallel.py, learner/ranks.py): two real gloo ranks in separate
interpreters train one iteration that equals the single-process iteration on the same batch; ``launch.py learner
--world-size 2`` on a real router trains, resumes and stops with both ranks in step."""
from __future__ import annotations

import os
import subprocess
import sys
import time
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
            # Adam divides each step by the gradient's own size, so where a gradient is a near-cancelling sum of
            # the two chunks' parts (~1e-6 of ±1e-2 each) float rounding of that sum, which differs with how the
            # minibatch is split, moves a weight by a few % of lr. A wrong split or a missing average moves most
            # weights differently, by up to 2·lr: so nearly every weight must agree to 1e-5, and none be off by
            # more than 5 % of one step
            diffs = torch.cat([(value.float() - want[key].float()).abs().flatten() for key, value in got[name].items()])
            assert float(diffs.max()) <= 0.05 * learner_config().lr, f"rank {r} {name}: {float(diffs.max())}"
            assert float((diffs > 1e-5).float().mean()) < 1e-3, f"rank {r} {name}: {(diffs > 1e-5).sum()} differ"
    for name in ("policy", "critic"):   # the two ranks are bitwise equal
        assert all(torch.equal(ranks[0][name][k], ranks[1][name][k]) for k in ranks[0][name])


def test_launch_learner_world_size_2_trains_publishes_from_rank0_and_stops_together(bus):
    """``launch.py learner --world-size 2`` on a real router with a real Crafter actor: one publisher (rank 0),
    ranks in step after every iteration, checkpoints by rank 0; --resume restores both ranks; SIGTERM stops both."""
    from common.wire import Stats
    from learner import checkpoint
    from tests.test_learner_service import InProcessActor, _stats_counter, _wait, small_learner_setup

    run_dir, lc = small_learner_setup(bus)
    lc.reward, lc.batch_chunks, lc.minibatch_chunks, lc.threads = "env", 2, 2, 1
    lc.aux_every, lc.aux_epochs, lc.checkpoint_every, lc.max_policy_lag = 2, 1, 2, 100
    actor = InProcessActor(bus)
    stats = actor.node.subscribe(actor.node.keys.stats("learner", "learner"), Stats, when_full="drop_oldest")
    first = bus.spawn("learner", "--world-size", "2", "--max-env-steps", str(4 * 2 * 8), log_name="dp1")
    assert _wait(lambda: first.poll() is not None, 150, actor.send_chunk), bus.log("dp1")
    log1 = bus.log("dp1")
    assert first.returncode == 0, log1
    # version 4 is published as the learner exits, so the polling actor may not fetch it before it is gone
    assert actor.versions and actor.versions[-1] >= 3 and actor.versions == sorted(actor.versions)
    assert "rank 1 released after 4 iterations" in log1, log1        # rank 1 trained every iteration rank 0 did
    assert "parameters differ" not in log1
    assert checkpoint.list_checkpoints(run_dir)                       # rank 0 checkpointed

    second = bus.spawn("learner", "--world-size", "2", "--resume", log_name="dp2")
    assert _wait(lambda: (_stats_counter(stats, "learner_updates") or 0) >= 6, 150, actor.send_chunk), bus.log("dp2")
    assert _wait(lambda: _stats_counter(stats, "ranks_in_step") == 1, 10, lambda: time.sleep(0.3))
    assert _stats_counter(stats, "iterations_out_of_step") in (None, 0)
    second.terminate()                                                # rank 0 stops both ranks, saves, exits 0
    assert second.wait(timeout=60) == 0, bus.log("dp2")
    log2 = bus.log("dp2")
    assert "rank 1 released" in log2 and "parameters differ" not in log2, log2
    saved, _ = checkpoint.load_latest(run_dir)
    assert saved["learner"]["counters"]["iterations"] >= 6


def test_bad_rank_settings_fail_at_start_naming_the_setting():
    from types import SimpleNamespace

    from common.config import ConfigError, load_config
    cases = {"learner.world_size=0": "learner.world_size",
             "learner.world_size=3": "learner.minibatch_chunks",           # 4 chunks cannot split 3 ways evenly
             "learner.dist_backend=mpi": "learner.dist_backend",
             "learner.first_rank=2": "learner.first_rank"}
    for setting, named in cases.items():
        args = SimpleNamespace(config=None, overrides=[setting] + (["learner.world_size=2"] if "rank=" in setting
                                                                   else []))
        with pytest.raises(ConfigError, match=named):
            load_config(args)
    spans = SimpleNamespace(config=None, overrides=["learner.world_size=2", "learner.ranks_here=1"])
    with pytest.raises(ConfigError, match="learner.dist_address"):
        load_config(spans)
