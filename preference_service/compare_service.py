"""``launch.py compare``: people judge checkpoints side by side, as the thesis (§4.2, ten rounds of foundation vs
fine-tuned videos) and BASALT (human comparisons ranked by TrueSkill) judged agents.

    python launch.py compare --a runs/bc/bc.weights --b runs/hppg --episodes 5          # a person, in the browser
    python launch.py compare --a runs/x --b random --episodes 3 --labeller synthetic    # a simulated teacher

Each agent (a run dir, a learner ``.pt``, a ``.weights``/``.safetensors`` policy or ``random``; up to six, --a to
--f) plays ``--episodes`` episodes from the same seeds; matching clips are cut (``compare.py``) and served as pairs
by an evaluation preference core (``<run_dir>/compare/<name>/preference/``): every offer is marked as evaluation
and no label ever becomes a preference, so nothing said here trains a reward model. The pairs are served on keys
of run ``<run.name>-compare`` through this command's own router (or ``--connect``'s), to the same labelling
client: ``launch.py label --connect ... --run-name <run.name>-compare``. With ``--labeller synthetic`` a simulated
teacher (``launch.py label --synthetic``) answers from the clips' true rewards.

When every pair is labelled (or on Ctrl-C, or after ``--max-wait-s``) it writes ``compare.json`` (win rates with
95 % Wilson intervals for every two agents, TrueSkill ratings with more than two, table 4.1 of the answers) and
prints one summary JSON line. Run it again with the same ``--name`` to continue labelling what is left.
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from common.config import build_arg_parser, parse_config, save_resolved
from common.envs import make_env
from common.summary import table_4_1
from common.transport import Node, free_port, open_router
from common.wire import Keys, LabelSubmit, PairRequest
from learner.eval_rollout import AgentError, load_agent, rollout
from preference_service.compare import ClipPlan, cut_segments, plan_pairs, results
from preference_service.core import PreferenceCore
from preference_service.tasks import task_text
from preference_service.teachers import PRESETS

log = logging.getLogger("hppg.compare")
LAUNCH = str(Path(__file__).resolve().parent.parent / "launch.py")
AGENT_FLAGS = "abcdef"


def build_parser():
    parser = build_arg_parser("launch.py compare", __doc__)
    for letter in AGENT_FLAGS:
        parser.add_argument(f"--{letter}", metavar="CKPT", help=f"agent {letter.upper()}: run dir, .pt, .weights, "
                                                                 f"or random" + (" (required)" if letter in "ab" else ""))
    parser.add_argument("--episodes", type=int, default=5, help="episodes per agent, from the same seeds")
    parser.add_argument("--seed", type=int, default=777, help="episode k starts from seed --seed + k")
    parser.add_argument("--clip-len", type=int, help="steps per clip (default actor.segment_len)")
    parser.add_argument("--clips-per-episode", type=int, default=4)
    parser.add_argument("--name", help="this comparison's folder under <run_dir>/compare/ (default: the time)")
    parser.add_argument("--labeller", choices=["browser", "synthetic"], default="browser",
                        help="browser: wait for people (launch.py label); synthetic: start a simulated teacher")
    parser.add_argument("--synthetic", default="oracle", choices=sorted(PRESETS), help="the simulated teacher's kind")
    parser.add_argument("--host", default="127.0.0.1", help="address of this command's router (0.0.0.0: other hosts)")
    parser.add_argument("--port", type=int, default=0, help="port of this command's router (default: a free one)")
    parser.add_argument("--max-wait-s", type=float, default=0.0, help="stop waiting for labels after this (0: never)")
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args, cfg = parse_config(parser, argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s compare %(levelname)s %(message)s")
    specs = {letter.upper(): getattr(args, letter) for letter in AGENT_FLAGS if getattr(args, letter)}
    if not (args.a and args.b):
        parser.error("--a and --b are required (two checkpoints to compare)")
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    try:
        plan = ClipPlan(args.clip_len or cfg.actor.segment_len, args.clips_per_episode, cfg.env.max_episode_steps)
    except ValueError as exc:
        parser.error(str(exc))
    torch.set_num_threads(1)   # one frame at a time, as the actors step: more threads only contend
    env = make_env(cfg.env, seed=args.seed)
    try:   # each agent samples from a generator of its own: same worlds, independent choices
        agents = {name: load_agent(spec, env, cfg, args.seed + 1000 * (i + 1), name=name)
                  for i, (name, spec) in enumerate(specs.items())}
    except AgentError as exc:
        parser.error(str(exc))
    out = Path(cfg.run.run_dir) / "compare" / (args.name or time.strftime("%Y%m%d-%H%M%S"))
    core = PreferenceCore(out, cfg.preference, task_text(cfg.env.spec, cfg.preference.task_text),
                          rng=np.random.default_rng(args.seed), evaluation=True)
    try:
        if core.open_pairs() == 0 and not core.games():
            made = roll_out_and_pair(core, env, agents, plan, args.episodes, args.seed)
            log.info("%d evaluation pairs of %d agents in %s", made, len(specs), out)
        else:
            log.info("continuing %s: %d pairs still open", out, core.open_pairs())
        if core.open_pairs():
            serve_until_labelled(core, cfg, args, out)
        report = {"compare": str(out), "agents": specs, "episodes": args.episodes, "seed": args.seed,
                  "clip_len": plan.clip_len, "open_pairs": core.open_pairs(),
                  **results(list(specs), core.games()),
                  "table_4_1": table_4_1({c: n for c, n in core.store.count_labels_by_choice().items()})}
    finally:
        core.close()
        env.close()
    (out / "compare.json").write_text(json.dumps(report, indent=1))
    print(json.dumps({k: v for k, v in report.items() if k != "table_4_1"}))
    return 0


def roll_out_and_pair(core: PreferenceCore, env, agents: dict, plan: ClipPlan, episodes: int, seed: int) -> int:
    """Every agent plays every episode; matching clips go into the core, then the pairs. Returns pairs made."""
    starts_by_episode = {}
    for k in range(episodes):
        records = {name: rollout(env, agent, seed + k, plan.max_steps, keep_view=plan.in_clip)
                   for name, agent in agents.items()}
        common_len = min(r.length for r in records.values())
        for name, record in records.items():
            for seg in cut_segments(name, k, record, plan, common_len, core.cfg.clip_fps):
                core.add_segment(seg)
        starts_by_episode[k] = [s for s in plan.starts() if s + plan.clip_len <= common_len]
        log.info("episode %d: %s; %d clip positions", k, ", ".join(f"{n} return {r.total:.1f}"
                                                                for n, r in records.items()),
                 len(starts_by_episode[k]))
    pairs = plan_pairs(list(agents), episodes, starts_by_episode, core.rng)
    for left, right in pairs:
        core.add_pair(left, right)
    return len(pairs)


def serve_until_labelled(core: PreferenceCore, cfg, args, out: Path) -> None:
    """Serve ``pairs/next`` and ``labels`` of run ``<run.name>-compare`` until no pair is open (or stopped)."""
    router = None
    cfg.run.name = f"{cfg.run.name}-compare"
    if not cfg.transport.connect:
        listen = f"tcp/{args.host}:{args.port or free_port()}"
        router = open_router(cfg.transport, [listen])
        connect_host = "127.0.0.1" if args.host in ("0.0.0.0", "[::]") else args.host
        cfg.transport.connect = [listen.replace(args.host, connect_host, 1)]
    config_path = save_resolved(cfg, out, "compare")
    node = Node(cfg, "compare", "compare-0", extra_stats=core.stats)
    teacher = None
    try:
        def next_pair(request: PairRequest, key: str):
            Keys.check_labeller(key, request.labeller)   # a labeller asks on its own key only
            return core.next_pair(request)

        def submit_label(label: LabelSubmit, key: str):
            Keys.check_labeller(key, label.labeller)
            return core.submit_label(label)[0]
        node.serve(node.keys.pairs_next_all(), PairRequest, next_pair)
        node.serve(node.keys.labels_all(), LabelSubmit, submit_label)
        print(f"comparison pairs: {core.open_pairs()}; labellers connect with:  python launch.py label --connect "
              f"{cfg.transport.connect[0]} --run-name {cfg.run.name}", flush=True)
        if args.labeller == "synthetic":
            (out / "logs").mkdir(exist_ok=True)
            teacher_log = open(out / "logs" / "label.log", "ab")
            teacher = subprocess.Popen([sys.executable, LAUNCH, "label", "--synthetic", args.synthetic,
                                        "--labeller", f"compare-{args.synthetic}", "--config", str(config_path),
                                        "--max-labels", str(core.open_pairs())],
                                       stdout=teacher_log, stderr=subprocess.STDOUT,
                                       env=dict(os.environ, PYTHONUNBUFFERED="1"))
        deadline = time.monotonic() + args.max_wait_s if args.max_wait_s > 0 else None
        while core.open_pairs() and not node.stop.wait(0.3):
            if deadline and time.monotonic() > deadline:
                log.warning("stopped waiting after %.0f s with %d pairs open", args.max_wait_s, core.open_pairs())
                break
            if teacher is not None and teacher.poll() is not None and core.open_pairs():
                log.warning("the simulated teacher exited (code %s) with %d pairs open; see %s", teacher.returncode,
                            core.open_pairs(), out / "logs" / "label.log")
                break
    finally:
        if teacher is not None:
            if teacher.poll() is None:
                teacher.terminate()
            try:
                teacher.wait(timeout=15)
            except subprocess.TimeoutExpired:
                teacher.kill()
                teacher.wait()
        node.close()
        if router is not None:
            router.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
