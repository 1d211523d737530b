"""An actor's envs, stepped together: in its own process (:class:`LocalEnvs`) or in worker processes (:class:`EnvWorkers`).

An actor steps its envs in lockstep, one batched policy call per step. Crafter is pure Python, so one process
steps its envs one after another on one core; with ``actor.env_workers`` > 0 the envs are shared out among that
many worker processes, which step their shares at the same time. Either way a step returns one :class:`EnvStep`
per env, with the episode already reset where it ended.

Workers are started with ``spawn`` before the actor opens its Zenoh session (a fork after a session is open
hangs: zenoh-notes), ignore SIGINT and SIGTERM (the actor closes them), and exit when their pipe to the actor
closes, so an actor killed with SIGKILL leaves none behind. Messages are pickled over that local pipe, between
the actor and its own children only; nothing from the network is unpickled.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import traceback
from dataclasses import dataclass

import numpy as np

from common.config import EnvConfig


@dataclass
class EnvStep:
    view_hwc: np.ndarray | None   # the frame before the step, rendered for people (only when asked for)
    obs_hwc: np.ndarray           # the next observation: the new episode's first when this one ended
    reward: float
    terminated: bool
    truncated: bool
    achievements: dict | None     # info["achievements"] at the end of an episode, else None


def step_env(env, action, want_view: bool) -> EnvStep:
    """One step of one env: view (if asked), step, and reset where the episode ended."""
    view = env.view() if want_view else None
    obs, reward, terminated, truncated, info = env.step(action)
    achievements = None
    if terminated or truncated:
        achievements = dict(info.get("achievements") or {})
        obs, _ = env.reset()
    return EnvStep(view, obs, float(reward), bool(terminated), bool(truncated), achievements)


class LocalEnvs:
    """Envs stepped one after another in this process."""

    def __init__(self, envs: list):
        if not envs:
            raise ValueError("LocalEnvs: no envs")
        self.envs = list(envs)
        self.action_space = self.envs[0].action_space

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, seeds: list[int]) -> list[np.ndarray]:
        return [env.reset(seed=seed)[0] for env, seed in zip(self.envs, seeds, strict=True)]

    def step(self, actions: list, want_view: list[bool]) -> list[EnvStep]:
        return [step_env(env, a, v) for env, a, v in zip(self.envs, actions, want_view, strict=True)]

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def worker_cpu_seconds(self) -> float:
        return 0.0     # no workers: the envs' CPU is the actor process's own


class EnvWorkerError(RuntimeError):
    """An env worker failed or exited; the message carries its traceback or exit code."""


def _serve(conn, env_cfg: EnvConfig, seeds: list[int]) -> None:
    """A worker's loop: make its envs, then answer ("reset", seeds) and ("step", actions, want_view) until
    ("close",) or the actor's end of the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # the actor stops its workers; a group signal must not
    signal.signal(signal.SIGTERM, signal.SIG_IGN)     # kill them under a round in progress
    envs = None
    try:
        envs = make_envs(env_cfg, seeds, workers=0)     # the worker's share, stepped as an actor would step it
        conn.send(("ok", envs.action_space))
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                break
            if msg[0] == "close":
                break
            conn.send(("ok", envs.reset(msg[1]) if msg[0] == "reset" else envs.step(msg[1], msg[2])))
    except Exception:
        try:
            conn.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass
    finally:
        if envs is not None:
            envs.close()


class EnvWorkers:
    """``len(seeds)`` envs made from ``env_cfg`` (env k with constructor seed ``seeds[k]``), shared out in
    contiguous slices among ``n_workers`` spawned processes that step their slices at the same time."""

    def __init__(self, env_cfg: EnvConfig, seeds: list[int], n_workers: int, start_timeout_s: float = 120.0):
        n_workers = max(1, min(n_workers, len(seeds)))
        bounds = np.linspace(0, len(seeds), n_workers + 1).round().astype(int)
        self._slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
        self._n = len(seeds)
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        try:
            for k, part in enumerate(self._slices):
                ours, theirs = ctx.Pipe()
                proc = ctx.Process(target=_serve, args=(theirs, env_cfg, seeds[part]), name=f"env-worker-{k}",
                                   daemon=True)
                proc.start()
                theirs.close()
                self._conns.append(ours)
                self._procs.append(proc)
            spaces = [self._receive(k, start_timeout_s) for k in range(len(self._conns))]
        except BaseException:
            self.close()
            raise
        self.action_space = spaces[0]

    def __len__(self) -> int:
        return self._n

    def reset(self, seeds: list[int]) -> list[np.ndarray]:
        return self._round("reset", [seeds[part] for part in self._slices])

    def step(self, actions: list, want_view: list[bool]) -> list[EnvStep]:
        return self._round("step", [(actions[part], want_view[part]) for part in self._slices])

    def _round(self, kind: str, parts: list) -> list:
        for k, (conn, part) in enumerate(zip(self._conns, parts)):   # every worker starts before any is waited for
            try:
                conn.send((kind, *part) if kind == "step" else (kind, part))
            except (BrokenPipeError, OSError):
                raise self._exited(k) from None
        return [item for k in range(len(self._conns)) for item in self._receive(k)]

    def _receive(self, k: int, timeout_s: float | None = None):
        conn = self._conns[k]
        try:
            if timeout_s is not None and not conn.poll(timeout_s):
                raise EnvWorkerError(f"env worker {k} did not start within {timeout_s:.0f} s")
            status, payload = conn.recv()
        except (EOFError, OSError):
            raise self._exited(k) from None
        if status != "ok":
            raise EnvWorkerError(f"env worker {k} failed:\n{payload}")
        return payload

    def worker_cpu_seconds(self) -> float:
        """CPU seconds the live workers used so far (user + system, from /proc; 0 where it cannot be read)."""
        total = 0
        for proc in self._procs:
            try:
                with open(f"/proc/{proc.pid}/stat") as f:
                    fields = f.read().rsplit(") ", 1)[1].split()
                total += int(fields[11]) + int(fields[12])    # utime, stime (stat fields 14 and 15)
            except (OSError, IndexError, ValueError):
                pass
        return total / os.sysconf("SC_CLK_TCK")

    def _exited(self, k: int) -> EnvWorkerError:
        self._procs[k].join(1.0)
        return EnvWorkerError(f"env worker {k} exited (code {self._procs[k].exitcode})")

    def close(self, timeout_s: float = 5.0) -> None:
        for conn in self._conns:
            try:
                conn.send(("close",))
            except (BrokenPipeError, OSError):
                pass
            conn.close()
        for proc in self._procs:
            proc.join(timeout_s)
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
        self._conns, self._procs = [], []


def make_envs(env_cfg: EnvConfig, seeds: list[int], workers: int) -> LocalEnvs | EnvWorkers:
    """An actor's envs: in this process when ``workers`` is 0, else in that many worker processes."""
    if workers <= 0:
        from common.envs import make_env
        return LocalEnvs([make_env(env_cfg, seed=seed) for seed in seeds])
    return EnvWorkers(env_cfg, seeds, workers)
