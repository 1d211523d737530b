"""Agents to evaluate and the one rollout loop ``launch.py eval`` and ``launch.py compare`` share.

An agent spec names what to run: ``random`` (uniform actions), a run directory (its newest learner checkpoint),
a learner checkpoint file (``.pt``) or a policy file (``.weights`` / ``.safetensors``, e.g. BC's output). A
policy is built from the config saved next to it (``config.learner.toml``, else ``config.bc.toml``, in its run
directory), so each checkpoint gets the architecture it was trained with; without one, the given config's
``policy`` section. Actions are sampled (stochastic policy), one env, one step at a time, carrying state.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from common.config import Config, ConfigError, load_config
from common.models.factory import make_policy
from common.models.policy_api import sample_actions
from learner import checkpoint
from learner.eval_metrics import blocks_placed, unlocked

SAVED_CONFIGS = ("config.learner.toml", "config.bc.toml")


class AgentError(ValueError):
    """An agent spec names nothing loadable (no checkpoint, unreadable file, config mismatch)."""


def saved_config(run_dir: Path, fallback: Config) -> tuple[Config, Path | None]:
    """The config a learner (or BC) saved in ``run_dir``, else ``fallback``."""
    for name in SAVED_CONFIGS:
        path = run_dir / name
        if path.is_file():
            try:
                return load_config(argparse.Namespace(config=str(path), overrides=[])), path
            except ConfigError as exc:
                raise AgentError(f"{path}: {exc}") from None
    return fallback, None


class Agent:
    """``reset()`` at each episode start, then ``act(obs_hwc, first)`` per step."""

    def __init__(self, name: str, source: str, act: Callable, reset: Callable[[], None]):
        self.name, self.source, self._act, self._reset = name, source, act, reset

    def reset(self) -> None:
        self._reset()

    def act(self, obs_hwc: np.ndarray, first: bool):
        return self._act(obs_hwc, first)


def random_agent(action_space, seed: int, name: str = "random") -> Agent:
    action_space.seed(seed)
    return Agent(name, "random", lambda obs, first: _plain(action_space.sample()), lambda: None)


def policy_agent(policy: torch.nn.Module, name: str, source: str, seed: int) -> Agent:
    policy = policy.eval()
    generator = torch.Generator().manual_seed(seed)
    holder = {"state": policy.initial_state(1)}

    def reset() -> None:
        holder["state"] = policy.initial_state(1)

    @torch.no_grad()
    def act(obs_hwc, first):
        out, holder["state"] = policy(torch.from_numpy(obs_hwc)[None, None], torch.tensor([[first]]), holder["state"])
        actions = {head: int(a[0, 0]) for head, a in sample_actions(out.logp, generator).items()}
        return actions["action"] if list(actions) == ["action"] else actions

    return Agent(name, source, act, reset)


def load_agent(spec: str, env, cfg: Config, seed: int, name: str | None = None) -> Agent:
    """The agent ``spec`` names (see the module docstring); raises AgentError naming what is missing."""
    name = name or ("random" if spec == "random" else Path(spec).name)
    if spec == "random":
        return random_agent(env.action_space, seed, name)
    path = Path(spec)
    if path.is_dir():
        found = checkpoint.load_latest(path)
        if found is None:
            raise AgentError(f"no learner checkpoint in {checkpoint.checkpoint_dir(path)}")
        state, ckpt_path = found
        state_dict, run_dir, source = _learner_policy(state, ckpt_path), path, str(ckpt_path)
    elif path.suffix == ".pt" and path.is_file():
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise AgentError(f"{path}: unreadable learner checkpoint: {exc}") from None
        state_dict, run_dir, source = _learner_policy(state, path), path.parent.parent, str(path)
    elif path.suffix in (".weights", ".safetensors") and path.is_file():
        from common.models.vpt_files import ModelFileError, read_weights
        try:
            state_dict = read_weights(path)
        except ModelFileError as exc:
            raise AgentError(str(exc)) from None
        run_dir, source = path.parent, str(path)
    else:
        raise AgentError(f"agent {spec!r}: expected 'random', a run directory, a learner .pt checkpoint or a "
                         f".weights/.safetensors policy file")
    policy_cfg = saved_config(run_dir, cfg)[0].policy
    policy = make_policy(policy_cfg, env.action_space)
    from common.models.vpt import load_state_dict_checked
    try:
        load_state_dict_checked(policy, state_dict, source=source)
    except (RuntimeError, ValueError) as exc:
        raise AgentError(f"{source} does not fit the policy of its config: {exc}") from None
    return policy_agent(policy, name, source, seed)


def _learner_policy(state: dict, path: Path) -> dict:
    try:
        return state["learner"]["policy"]
    except (KeyError, TypeError):
        raise AgentError(f"{path}: not a learner checkpoint (no learner.policy)") from None


def _plain(action):
    if isinstance(action, dict):
        return {k: int(np.asarray(v).reshape(())) for k, v in action.items()}
    return int(np.asarray(action).reshape(()))


@dataclass
class EpisodeRecord:
    seed: int
    rewards_t: np.ndarray          # float32 [T], the true reward of each step
    obs_thwc: np.ndarray           # uint8 model-input frame o_t each step acted on
    views: dict[int, np.ndarray]   # uint8 viewing frame [H,W,3] of each step asked for (keep_view)
    unlocked: list[str]            # Crafter achievements unlocked this episode ([] elsewhere)
    achievement_steps: dict[str, list[int]]   # Crafter: the steps at which each achievement's count rose
    blocks_placed: int | None      # MineRL: eval_metrics.blocks_placed; None elsewhere

    @property
    def total(self) -> float:
        return float(self.rewards_t.sum())

    @property
    def length(self) -> int:
        return len(self.rewards_t)


def rollout(env, agent: Agent, seed: int, max_steps: int, keep_view: Callable[[int], bool] | None = None,
            on_view: Callable[[np.ndarray], None] | None = None) -> EpisodeRecord:
    """One episode from ``env.reset(seed=seed)``. ``keep_view(t)`` says which steps' viewing frames to keep (for
    clips; a whole long episode at viewing size would not fit in memory); ``on_view`` gets every viewing frame
    (for a streamed video)."""
    obs, _ = env.reset(seed=seed)
    agent.reset()
    obs_list, rewards = [], []
    views: dict[int, np.ndarray] = {}
    uses: list[bool] = []
    minerl = hasattr(env, "minerl_action")
    first = True
    achievement_steps: dict[str, list[int]] = {}
    counts: dict = {}   # the newest achievement counts the env reported
    for t in range(max_steps):
        keep = keep_view is not None and keep_view(t)
        if keep or on_view is not None:
            view = env.view()
            if keep:
                views[t] = view
            if on_view is not None:
                on_view(view)
        action = agent.act(obs, first)
        if minerl:
            uses.append(bool(env.minerl_action(action).get("use", 0)))
        obs_list.append(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(float(reward))
        counts_now = info.get("achievements") if isinstance(info, dict) else None
        if isinstance(counts_now, dict):
            for name, count in counts_now.items():
                if int(count) > int(counts.get(name, 0)):
                    achievement_steps.setdefault(name, []).append(t)
            counts = dict(counts_now)
        first = False
        if terminated or truncated:
            break
    return EpisodeRecord(seed, np.asarray(rewards, np.float32), np.stack(obs_list).astype(np.uint8),
                         views, unlocked(counts), achievement_steps, blocks_placed(uses) if minerl else None)
