"""An actor's envs in worker processes (common/envs/pool.py), on real Crafter and real spawned processes."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.config import EnvConfig
from common.envs.pool import EnvWorkerError, EnvWorkers, LocalEnvs, make_envs

ROOT = Path(__file__).resolve().parents[1]
NOOP = 0


def test_workers_step_every_env_render_views_where_asked_and_reset_where_an_episode_ends():
    """Three envs over two workers (an uneven split): the same first observations as envs stepped here, a view
    only for the env that asks, and a reset exactly where the length cap truncates each episode."""
    cfg = EnvConfig(max_episode_steps=20)
    workers = EnvWorkers(cfg, seeds=[5, 6, 7], n_workers=2)
    local = make_envs(cfg, seeds=[5, 6, 7], workers=0)
    try:
        assert isinstance(local, LocalEnvs) and len(workers) == 3
        assert workers.action_space == local.action_space
        first_workers, first_local = workers.reset([50, 51, 52]), local.reset([50, 51, 52])
        assert all((a == b).all() for a, b in zip(first_workers, first_local))
        assert not (first_workers[0] == first_workers[1]).all()         # each env has its own world
        cpu_before = workers.worker_cpu_seconds()
        for t in range(22):
            steps = workers.step([NOOP] * 3, [False, True, False])
            assert len(steps) == 3
            assert steps[0].view_hwc is None and steps[2].view_hwc is None
            assert steps[1].view_hwc.shape == (cfg.view_size, cfg.view_size, 3)
            assert all(s.obs_hwc.shape == (cfg.size, cfg.size, cfg.obs_channels) and s.obs_hwc.dtype == np.uint8 for s in steps)
            ended = [s.truncated for s in steps]
            assert ended == [t == 19] * 3, (t, ended)
            if t == 19:
                assert all(isinstance(s.achievements, dict) and "collect_wood" in s.achievements for s in steps)
            else:
                assert all(s.achievements is None for s in steps)
        assert workers.worker_cpu_seconds() > cpu_before and local.worker_cpu_seconds() == 0.0   # reset + 66 steps
    finally:
        workers.close()
        local.close()


def test_an_env_that_cannot_be_made_fails_at_start_with_the_workers_traceback():
    with pytest.raises(EnvWorkerError, match=r"env worker 0 failed(.|\n)*env.spec: cannot make 'NoSuchEnv-v0'"):
        EnvWorkers(EnvConfig(spec="NoSuchEnv-v0"), seeds=[0, 1], n_workers=2)


def test_a_worker_that_dies_is_named_in_the_error_of_the_next_step():
    workers = EnvWorkers(EnvConfig(), seeds=[0, 1], n_workers=2)
    try:
        workers.reset([0, 1])
        workers._procs[1].kill()
        workers._procs[1].join(5)
        with pytest.raises(EnvWorkerError, match="env worker 1 exited"):
            workers.step([NOOP, NOOP], [False, False])
    finally:
        workers.close()


def test_workers_ignore_a_group_sigterm_and_exit_when_their_actor_is_killed():
    """A SIGTERM to the process group (a supervisor stopping its actor) leaves the workers to the actor; a
    SIGKILL of the actor closes their pipes and they exit: none is left behind."""
    script = ("from common.config import EnvConfig\n"
              "from common.envs.pool import EnvWorkers\n"
              "import signal, sys, time\n"
              "if __name__ == '__main__':\n"
              "    signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
              "    w = EnvWorkers(EnvConfig(), seeds=[0, 1], n_workers=2)\n"
              "    print(' '.join(str(p.pid) for p in w._procs), flush=True)\n"
              "    time.sleep(600)\n")
    actor = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": str(ROOT)}, start_new_session=True)
    try:
        pids = [int(p) for p in actor.stdout.readline().split()]
        assert len(pids) == 2
        os.killpg(actor.pid, signal.SIGTERM)
        time.sleep(1.0)
        assert all(_alive(pid) for pid in pids), "a group SIGTERM killed an env worker"
        actor.kill()
        actor.wait(10)
        deadline = time.monotonic() + 15
        while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(pid) for pid in pids), "env workers outlived their actor"
    finally:
        if actor.poll() is None:
            actor.kill()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"     # a zombie has exited
    except FileNotFoundError:
        return False


def test_crafter_gives_the_same_episodes_for_the_same_seeds_and_actions():
    """crafter despawns a creature picked from a set of a chunk's objects (memory-address order); the env orders
    them as they entered the world, so evaluations on the same seeds compare like with like across processes."""
    from common.envs.crafter_env import CrafterEnv

    def frame_sums() -> list[int]:
        env, rng, sums = CrafterEnv(), np.random.default_rng(0), []
        for seed in range(6):
            env.reset(seed=seed)
            for _ in range(400):
                obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))   # moves and noops
                sums.append(int(obs.sum()))
                if terminated or truncated:
                    break
        return sums

    first = frame_sums()
    assert len(first) > 900 and frame_sums() == first   # six episodes: unordered, 4 of 4 tries differed
