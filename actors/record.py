"""``launch.py record``: play Crafter episodes and write them as discrete-action demonstrations.

    python launch.py record --policy tree-chopper --episodes 40 --out demos/trees
    python launch.py record --model runs/bc/bc.model --checkpoint runs/bc/bc.weights --episodes 20 --out eval/bc

Each episode becomes ``<out>/<prefix>-<seed>-<i>.mp4`` + ``.jsonl`` (one ``{"action": k}`` per frame, the
format ``launch.py bc`` reads), and an entry in ``<out>/record_summary.json`` with its length, true return,
wood collected and achievements. A summary JSON line (mean wood, share of episodes that collected wood, mean
return) is printed at the end, so recording from a checkpoint doubles as a quick evaluation.

Policies: ``tree-chopper`` (scripted: walks to the nearest tree in view and chops it, explores otherwise),
``random``, or a checkpoint (``--checkpoint W.weights|W.safetensors`` with ``--model M.model``; without
``--model`` the config's default policy is built and the weights loaded into it).
"""
from __future__ import annotations

import json
import sys
from collections import deque
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.config import ConfigError, build_arg_parser, load_config, save_resolved
from common.data.crafter_demos import DEFAULT_FOURCC, DiscreteEpisodeWriter
from common.fsutil import atomic_write

NOOP, LEFT, RIGHT, UP, DOWN, DO = 0, 1, 2, 3, 4, 5
MOVES = {(-1, 0): LEFT, (1, 0): RIGHT, (0, -1): UP, (0, 1): DOWN}
WALKABLE = ("grass", "sand", "path")
VIEW_HALF = (4, 3)   # Crafter's local view is 9×7 cells around the player: the scripted policy uses no more


class TreeChopper:
    """Scripted Crafter policy: chop the tree it faces; else walk (BFS) to a tree in view; else explore.

    It reads the world from the underlying crafter env but only within the 9×7 cells the agent sees, so its
    behaviour is a function of what is on screen (clonable). ``epsilon`` of the steps are random moves.
    """

    def __init__(self, seed: int = 0, epsilon: float = 0.05, max_search: int = 8):
        self.rng = np.random.default_rng(seed)
        self.epsilon, self.max_search = epsilon, max_search
        self.explore_dir = (1, 0)
        self.last_pos = None

    def reset(self) -> None:
        self.explore_dir = tuple(self._random_dir())
        self.last_pos = None

    def _random_dir(self):
        return list(MOVES)[self.rng.integers(4)]

    def act(self, env) -> int:
        crafter_env = env.unwrapped._env
        world, player = crafter_env._world, crafter_env._player
        pos = tuple(int(v) for v in player.pos)
        stuck = self.last_pos == pos
        self.last_pos = pos
        if self.rng.random() < self.epsilon:
            return MOVES[self._random_dir()]
        facing = tuple(int(v) for v in player.facing)
        if world[(pos[0] + facing[0], pos[1] + facing[1])][0] == "tree":
            return DO
        step = self._path_to_tree(world, pos)
        if step is not None:
            return MOVES[step]
        if stuck or self.rng.random() < 0.08:
            self.explore_dir = self._random_dir()
        return MOVES[self.explore_dir]

    def _in_view(self, pos, cell) -> bool:
        return abs(cell[0] - pos[0]) <= VIEW_HALF[0] and abs(cell[1] - pos[1]) <= VIEW_HALF[1]

    def _path_to_tree(self, world, pos):
        """First move of a shortest walk to a cell next to a visible tree, or a turn to face an adjacent one."""
        for d in MOVES:
            if world[(pos[0] + d[0], pos[1] + d[1])][0] == "tree":
                return d   # moving into a tree only turns the player to face it
        frontier, first_move = deque([pos]), {pos: None}
        while frontier:
            cell = frontier.popleft()
            for d in MOVES:
                nxt = (cell[0] + d[0], cell[1] + d[1])
                if nxt in first_move or not self._in_view(pos, nxt):
                    continue
                material, obj = world[nxt]
                if material == "tree" and cell != pos:
                    return first_move[cell]
                if material in WALKABLE and obj is None:
                    first_move[nxt] = first_move[cell] or d
                    frontier.append(nxt)
        return None


class RandomPolicy:
    def __init__(self, n_actions: int, seed: int = 0):
        self.rng, self.n = np.random.default_rng(seed), n_actions

    def reset(self) -> None:
        pass

    def act(self, env) -> int:
        return int(self.rng.integers(self.n))


class CheckpointPolicy:
    """A policy_api policy stepped one frame at a time with its recurrent state."""

    def __init__(self, policy, seed: int = 0, deterministic: bool = False):
        import torch
        self.torch, self.policy, self.deterministic = torch, policy.eval(), deterministic
        self.generator = torch.Generator().manual_seed(seed)
        self.state, self.first = None, True

    def reset(self) -> None:
        self.state, self.first = self.policy.initial_state(1), True

    def act(self, env, obs) -> int:
        from common.models.policy_api import sample_actions
        torch = self.torch
        with torch.no_grad():
            frames = torch.from_numpy(np.ascontiguousarray(obs))[None, None]
            first = torch.tensor([[self.first]])
            out, self.state = self.policy(frames, first, self.state)
            action = sample_actions(out.logp, self.generator, self.deterministic)["action"]
        self.first = False
        return int(action[0, 0])


def load_checkpoint_policy(cfg, model: str | None, weights: str, action_space):
    """--model M.model: load_vpt(M, W). Without: the config's default policy with W loaded."""
    if model:
        from common.models.vpt import load_vpt
        return load_vpt(model, weights)
    from common.models.factory import make_policy
    from common.models.vpt import load_state_dict_checked
    from common.models.vpt_files import read_weights
    policy = make_policy(cfg.policy, action_space)
    load_state_dict_checked(policy, read_weights(weights), source=weights)
    return policy


def record(env, policy, out_dir: Path, episodes: int, max_steps: int, seed: int, prefix: str,
           fourcc: str = DEFAULT_FOURCC, progress: bool = True) -> dict:
    """Play and write ``episodes`` episodes; returns the summary (also written to record_summary.json)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    bar = tqdm(total=episodes * max_steps, desc="record", unit="step", disable=not progress)
    for i in range(episodes):
        obs, _ = env.reset(seed=seed * 100_000 + i)
        policy.reset()
        writer = DiscreteEpisodeWriter(out_dir / f"{prefix}-{seed}-{i:04d}", fourcc=fourcc)
        ret, wood, info = 0.0, 0, {}
        for t in range(max_steps):
            action = policy.act(env, obs) if isinstance(policy, CheckpointPolicy) else policy.act(env)
            writer.add(obs[..., :3], action)   # the RGB frame (env.event_memory's channels are the reward net's)
            obs, reward, terminated, truncated, info = env.step(action)
            ret += reward
            wood = max(wood, int(info.get("inventory", {}).get("wood", 0)))
            bar.update(1)
            if terminated or truncated:
                break
        writer.close()
        achievements = sorted(k for k, v in info.get("achievements", {}).items() if v > 0)
        row = dict(episode=writer.stem.name, steps=len(writer), env_return=round(ret, 3),
                   max_wood=wood, collect_wood=int(info.get("achievements", {}).get("collect_wood", 0)),
                   achievements=achievements)
        rows.append(row)
    bar.close()
    summary = dict(episodes=len(rows), mean_steps=float(np.mean([r["steps"] for r in rows])),
                   mean_return=float(np.mean([r["env_return"] for r in rows])),
                   mean_wood_collected=float(np.mean([r["collect_wood"] for r in rows])),
                   share_with_wood=float(np.mean([r["collect_wood"] > 0 for r in rows])))
    index = out_dir / "record_summary.json"   # not .jsonl, so `launch.py bc` does not take it for an episode
    earlier = json.loads(index.read_text())["episodes"] if index.is_file() else []
    atomic_write(index, json.dumps({"summary": summary, "episodes": earlier + rows}, indent=1))
    return summary


def build_parser():
    parser = build_arg_parser("launch.py record", __doc__)
    parser.add_argument("--out", required=True, help="folder for the episodes (mp4 + jsonl) and record_summary.json")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to record (default 10)")
    parser.add_argument("--max-steps", type=int, default=200, help="steps per episode at most (default 200)")
    parser.add_argument("--policy", default="tree-chopper", choices=("tree-chopper", "random", "checkpoint"),
                        help="who plays (default tree-chopper; 'checkpoint' is implied by --checkpoint)")
    parser.add_argument("--checkpoint", help="policy weights (.weights or .safetensors) to play")
    parser.add_argument("--model", help="VPT-format .model file describing --checkpoint's policy")
    parser.add_argument("--seed", type=int, default=None, help="episode seeds start here (default run.seed)")
    parser.add_argument("--epsilon", type=float, default=0.05, help="tree-chopper: share of random moves")
    parser.add_argument("--deterministic", action="store_true", help="checkpoint: argmax instead of sampling")
    parser.add_argument("--prefix", default="", help="file name prefix (default: the policy name)")
    parser.add_argument("--fourcc", default=DEFAULT_FOURCC, help="video codec (FFV1 lossless, mp4v lossy)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = load_config(args)
    except ConfigError as exc:
        print(f"launch.py record: {exc}", file=sys.stderr)
        return 2
    if cfg.env.spec != "crafter" and args.policy == "tree-chopper" and not args.checkpoint:
        print("launch.py record: the tree-chopper plays Crafter only (env.spec=crafter)", file=sys.stderr)
        return 2
    from common.envs import make_env
    seed = cfg.run.seed if args.seed is None else args.seed
    env = make_env(cfg.env, seed=seed)
    if args.checkpoint:
        policy = CheckpointPolicy(load_checkpoint_policy(cfg, args.model, args.checkpoint, env.action_space),
                                  seed=seed, deterministic=args.deterministic)
        name = "checkpoint"
    elif args.policy == "random":
        policy, name = RandomPolicy(env.action_space.n, seed), "random"
    elif args.policy == "checkpoint":
        print("launch.py record: --policy checkpoint needs --checkpoint W", file=sys.stderr)
        return 2
    else:
        policy, name = TreeChopper(seed, args.epsilon), "trees"
    out = Path(args.out)
    save_resolved(cfg, out, "record")
    summary = record(env, policy, out, args.episodes, args.max_steps, seed, args.prefix or name, args.fourcc,
                     progress=not args.no_progress)
    env.close()
    print(json.dumps({"record": str(out), "policy": args.checkpoint or name, **summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
