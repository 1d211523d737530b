"""Real small parts for the learner tests: a working GRU policy on the policy_api contract, a tiny
pixel environment, and an actor-style rollout that builds :class:`learner.replay.Chunk` objects the way
the actor service does (one step at a time, state at each chunk's start shipped as numpy arrays).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from common.models.policy_api import PolicyOutput, action_logp, sample_actions, state_to_arrays
from learner.replay import Chunk



def small_vpt_policy(n_actions: int = 4, size: int = 16, seed: int = 0, n_blocks: int = 1) -> nn.Module:
    """The real VPT-family policy (common.models.factory, arch vpt_small), sized down for tests; ``n_blocks=0``
    is its feed-forward member (no transformer, state ())."""
    import gymnasium as gym
    from types import SimpleNamespace

    from common.models.factory import make_policy
    torch.manual_seed(seed)
    cfg = SimpleNamespace(arch="vpt_small", img_size=size, impala_chans=[8, 8, 8], cnn_outsize=32, hidsize=32,
                          n_blocks=n_blocks, heads=2, memory_len=8, weights_file="")
    return make_policy(cfg, gym.spaces.Discrete(n_actions))


class GRUPolicy(nn.Module):
    """CNN → GRU cell (reset where ``first``) → categorical head + value head; state = tensor [B,H]."""

    def __init__(self, n_actions: int = 4, hidden: int = 32, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.hidden = hidden
        self.conv = nn.Sequential(nn.Conv2d(3, 8, 3, stride=2), nn.ReLU(), nn.AdaptiveAvgPool2d(2), nn.Flatten())
        self.embed = nn.Linear(32, hidden)
        self.cell = nn.GRUCell(hidden, hidden)
        self.pi_head = nn.Linear(hidden, n_actions)
        self.value_head = nn.Linear(hidden, 1)

    def initial_state(self, batch_size: int) -> torch.Tensor:
        return torch.zeros(batch_size, self.hidden)

    def forward(self, frames_bthwc: torch.Tensor, first_bt: torch.Tensor, state: torch.Tensor):
        b, t = first_bt.shape
        x = frames_bthwc.reshape(b * t, *frames_bthwc.shape[2:]).permute(0, 3, 1, 2).float() / 255.0
        x_btf = torch.relu(self.embed(self.conv(x))).reshape(b, t, -1)
        h, outs = state, []
        for step in range(t):
            h = h * (~first_bt[:, step].bool()).float()[:, None]     # no memory across an episode start
            h = self.cell(x_btf[:, step], h)
            outs.append(h)
        h_bth = torch.stack(outs, 1)
        logp = torch.log_softmax(self.pi_head(h_bth), -1)
        return PolicyOutput(logp={"action": logp}, value=self.value_head(h_bth).squeeze(-1)), h


class ColourEnv:
    """Frames show one of ``n`` colours (with noise); reward 1 when the action names the colour shown.

    Episodes last a random 5–20 steps, so episode ends fall inside chunks.
    """

    COLOURS = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]], np.uint8)

    def __init__(self, n: int = 4, size: int = 16, seed: int = 0):
        self.n, self.size = n, size
        self.rng = np.random.default_rng(seed)
        self.colour, self.steps_left = 0, 0

    def _frame(self) -> np.ndarray:
        base = np.broadcast_to(self.COLOURS[self.colour], (self.size, self.size, 3)).astype(np.int16)
        noise = self.rng.integers(-30, 31, base.shape)
        return np.clip(base + noise, 0, 255).astype(np.uint8)

    def reset(self) -> np.ndarray:
        self.steps_left = int(self.rng.integers(5, 21))
        self.colour = int(self.rng.integers(self.n))
        return self._frame()

    def step(self, action: int) -> tuple[np.ndarray, float, bool]:
        reward = float(action == self.colour)
        self.steps_left -= 1
        self.colour = int(self.rng.integers(self.n))
        return self._frame(), reward, self.steps_left <= 0


class Stream:
    """One actor env stream: env + recurrent state + chunk counter, stepped one step at a time."""

    def __init__(self, actor_id: str, env: ColourEnv, policy: nn.Module, seed: int = 0):
        self.actor_id, self.env, self.policy = actor_id, env, policy
        self.obs, self.first = env.reset(), True
        self.state = policy.initial_state(1)
        self.seq = 0
        self.generator = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def collect(self, length: int, policy_version: int = 0) -> Chunk:
        start_state = state_to_arrays(self.state)
        obs, first, actions, logps, rewards = [], [], [], [], []
        for _ in range(length):
            frame = torch.from_numpy(self.obs)[None, None]
            first_bt = torch.tensor([[self.first]])
            out, self.state = self.policy(frame, first_bt, self.state)
            action = sample_actions(out.logp, self.generator)
            obs.append(self.obs)
            first.append(self.first)
            actions.append(int(action["action"][0, 0]))
            logps.append(float(action_logp(out.logp, action)[0, 0]))
            self.obs, reward, done = self.env.step(actions[-1])
            rewards.append(reward)
            self.first = done
            if done:
                self.obs = self.env.reset()
        chunk = Chunk(actor_id=self.actor_id, seq=self.seq, policy_version=policy_version,
                      obs_thwc=np.stack(obs), first_t=np.array(first), actions={"action": np.array(actions)},
                      behaviour_logp_t=np.array(logps, np.float32), next_obs_hwc=self.obs.copy(),
                      next_first=bool(self.first), policy_state=start_state,
                      env_reward_t=np.array(rewards, np.float32))
        self.seq += 1
        return chunk


def make_streams(policy: nn.Module, n: int = 2, seed: int = 0, size: int = 16) -> list[Stream]:
    return [Stream(f"a{i}", ColourEnv(size=size, seed=seed + i), policy, seed=seed + i) for i in range(n)]


def collect_round(streams: list[Stream], length: int, policy_version: int = 0) -> list[Chunk]:
    return [s.collect(length, policy_version) for s in streams]


def train_on_colour_task(learner, streams: list[Stream], iterations: int,
                         length: int = 16) -> tuple[list[float], list[dict]]:
    """``iterations`` learner iterations, each on two rounds of chunks from every stream acted by the current
    version; returns each iteration's mean reward per step (before it trained) and its metrics."""
    means, metrics = [], []
    for _ in range(iterations):
        chunks = collect_round(streams, length, learner.counters.policy_version)
        chunks += collect_round(streams, length, learner.counters.policy_version)
        means.append(float(np.mean([c.env_reward_t.mean() for c in chunks])))
        metrics.append(learner.iteration(chunks, [c.env_reward_t for c in chunks]))
    return means, metrics
