"""Run inside a network namespace by test_multihost: play the learner's part for a remote actor.

Publishes policy weights, waits for the actor's first trajectory chunk, prints one JSON line.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.config import Config  # noqa: E402
from common.envs import make_env  # noqa: E402
from common.models.factory import make_policy  # noqa: E402
from common.transport import Node, WeightsPublisher  # noqa: E402
from common.weights_blob import pack_state  # noqa: E402
from common.wire import TrajChunk  # noqa: E402


def main(endpoint: str, timeout: float) -> int:
    cfg = Config()
    cfg.run.name = "netns"
    cfg.transport.connect = [endpoint]
    node = Node(cfg, "learner", "probe", handle_signals=False)
    try:
        chunks = node.subscribe(node.keys.traj_all(), TrajChunk)
        policy = make_policy(cfg.policy, make_env(cfg.env).action_space)
        WeightsPublisher(node, "policy").publish(5, pack_state(policy.state_dict(), {"version": "5"}))
        item = chunks.get(timeout=timeout)
        result = {"ok": item is not None}
        if item is not None:
            result.update(key=item[0], policy_version=item[1].policy_version, steps=int(item[1].obs_thwc.shape[0]))
        print(json.dumps(result), flush=True)
        return 0 if item is not None else 1
    finally:
        node.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], float(sys.argv[2])))
