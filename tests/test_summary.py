"""summary.json's rejected/dropped counters add up over a service's restarts (each process counts from 0)."""
from __future__ import annotations

from common.summary import StatsBoard
from common.transport import wait_for


def test_rejections_are_summed_over_restarts(bus):
    board = StatsBoard(bus.router, bus.cfg.run.name)
    try:
        first = bus.node("learner", "learner")
        first.counters.inc("rejected/traj/actor-0", 3)
        first.counters.inc("rejected_cause/traj/dtype", 3)
        first.counters.inc("env_steps", 100)
        first.publish_stats()
        assert wait_for(lambda: board.value("learner", "env_steps") == 100, 10)
        first.publish_stats()                                   # the same incarnation again: not added twice
        second = bus.node("learner", "learner")                 # the restarted learner, same node id
        second.counters.inc("rejected/traj/actor-0", 2)
        second.counters.inc("env_steps", 120)                   # restored from a checkpoint: not summed
        second.publish_stats()
        assert wait_for(lambda: board.value("learner", "env_steps") == 120, 10)
        first.publish_stats()                                   # a late message of the old process: ignored
        second.publish_stats(final=True)
        assert wait_for(lambda: board.nodes("learner")[0].final, 10)
        summary = board.summary(0.0)
        assert summary["rejected"] == {"traj/actor-0": 5}
        assert summary["rejected_by_cause"] == {"traj/dtype": 3}
        assert summary["env_steps"] == 120
    finally:
        board.close()
