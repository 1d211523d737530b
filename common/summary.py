"""The newest stats of every node on the bus, and the run summary built from them."""
from __future__ import annotations

import threading
from collections import defaultdict

from common.wire import LABEL_CHOICES, Keys, Stats, WireError, decode


def table_4_1(by_choice: dict[str, int]) -> dict:
    """The thesis' table 4.1 from label counts by choice: one segment preferred (left or right), no preference
    (equal), incomparable, total — each with its count and percentage of the total."""
    rows = {"one_segment_preferred": by_choice.get("left", 0) + by_choice.get("right", 0),
            "no_preference": by_choice.get("equal", 0), "incomparable": by_choice.get("incomparable", 0)}
    total = sum(rows.values())
    out = {name: {"count": int(n), "percent": round(100.0 * n / total, 1) if total else 0.0} for name, n in rows.items()}
    out["total"] = {"count": int(total), "percent": 100.0 if total else 0.0}
    return out


def format_table_4_1(table: dict) -> list[str]:
    """Table 4.1 as text lines (preference type, count, percentage)."""
    names = {"one_segment_preferred": "One segment preferred", "no_preference": "No preference",
             "incomparable": "Incomparable", "total": "Total"}
    return [f"  {names[k]:<22} {row['count']:>7} {row['percent']:>6.1f} %" for k, row in table.items()]


CUMULATIVE = ("dropped", "rejected", "rejected_cause")   # counter kinds summed over a node's restarts


class StatsBoard:
    """Subscribes to ``stats/**`` on ``session`` and keeps each node's latest :class:`Stats`.

    A message counts only if it arrived on its own node's key (``stats/<service>/<node id>``). For the
    ``guarded`` services only the nodes announced with :meth:`expect` count, and only with an incarnation
    given them (``launch.py all`` hands one to each child it starts); anything else is dropped and counted
    in ``untrusted``, so a forged ``stats/learner/...`` neither ends a run nor enters its summary."""

    def __init__(self, session, run: str, guarded: tuple[str, ...] = ()):
        self.keys = Keys(run)
        self._lock = threading.Lock()
        self.latest: dict[tuple[str, str], Stats] = {}
        self.rejected = 0
        self.untrusted = 0
        self.guarded = tuple(guarded)
        self._expected: dict[tuple[str, str], set[str]] = {}
        self.carried: dict[tuple[str, str], dict[str, float]] = {}   # counts of earlier incarnations per node
        self._incarnations: dict[tuple[str, str], set[str]] = {}
        self._sub = session.declare_subscriber(self.keys.stats_all(), self._on_sample)

    def expect(self, service: str, node_id: str, incarnation: str) -> None:
        """Trust stats of ``service/node_id`` carrying ``incarnation`` (earlier incarnations stay trusted)."""
        with self._lock:
            self._expected.setdefault((service, node_id), set()).add(incarnation)

    def _trusted(self, key: str, msg: Stats) -> bool:
        try:
            own_key = self.keys.stats(msg.service, msg.node_id)
        except WireError:
            return False
        if key != own_key:
            return False
        return msg.service not in self.guarded or \
            msg.text.get("incarnation", "") in self._expected.get((msg.service, msg.node_id), ())

    def _on_sample(self, sample) -> None:
        try:
            msg = decode(Stats, sample.payload.to_bytes())
        except WireError:
            with self._lock:
                self.rejected += 1
            return
        with self._lock:
            if not self._trusted(str(sample.key_expr), msg):
                self.untrusted += 1
                return
            node, incarnation = (msg.service, msg.node_id), msg.text.get("incarnation", "")
            old = self.latest.get(node)
            seen = self._incarnations.setdefault(node, set())
            if old is not None and old.text.get("incarnation", "") != incarnation:
                if incarnation in seen:
                    return           # a late message of an earlier incarnation
                self._carry(node, old)   # a restarted process counts from 0: keep what its predecessor counted
                old = None
            seen.add(incarnation)
            if old is None or not old.final or msg.final:
                self.latest[node] = msg

    def _carry(self, node: tuple[str, str], old: Stats) -> None:
        carried = self.carried.setdefault(node, defaultdict(float))
        for name, n in old.counters.items():
            if name.partition("/")[0] in CUMULATIVE:
                carried[name] += n

    def nodes(self, service: str) -> list[Stats]:
        with self._lock:
            return [s for (svc, _), s in sorted(self.latest.items()) if svc == service]

    def value(self, service: str, counter: str) -> float:
        """Sum of ``counter`` over the nodes of ``service``."""
        return sum(s.counters.get(counter, 0.0) for s in self.nodes(service))

    def max_value(self, service: str, counter: str) -> float:
        """Largest ``counter`` over the nodes of ``service`` (0 when none reports it)."""
        return max((s.counters.get(counter, 0.0) for s in self.nodes(service)), default=0.0)

    def summary(self, wall_seconds: float, reason: str = "") -> dict:
        dropped, rejected, causes = defaultdict(int), defaultdict(int), defaultdict(int)
        with self._lock:
            stats = list(self.latest.values())
            carried = [dict(c) for c in self.carried.values()]
        for counters in [s.counters for s in stats] + carried:
            for name, n in counters.items():
                kind, _, key = name.partition("/")
                if kind == "dropped":
                    dropped[key] += int(n)
                elif kind == "rejected":
                    rejected[key] += int(n)
                elif kind == "rejected_cause":
                    causes[key] += int(n)
        return {
            "reason": reason,
            "env_steps": int(self.value("learner", "env_steps")),
            "env_steps_passed_over": int(self.value("learner", "env_steps_passed_over")),   # reward warm-up
            "learner_updates": int(self.value("learner", "learner_updates")),
            "policy_version": int(self.value("learner", "policy_version")),
            # newest reward model published, and the one the learner scored its last batch with
            "reward_version": int(self.max_value("reward", "reward_version")),
            "learner_reward_version": int(self.max_value("learner", "reward_version")),
            "segments_received": int(self.value("preference", "segments_received")),
            "pairs_served": int(self.value("preference", "pairs_served")),
            "labels_stored": int(self.value("preference", "labels_stored")),
            # thesis table 4.1 over every label in the database (the newest preference service's count)
            "table_4_1": table_4_1({c: int(self.max_value("preference", f"labels_total_{c}")) for c in LABEL_CHOICES}),
            "actors": [{"id": s.node_id, "policy_version": int(s.counters.get("policy_version", 0)),
                        "env_steps": int(s.counters.get("env_steps", 0)),
                        "mean_return_last20": s.counters.get("mean_return_last20", 0.0)} for s in self.nodes("actor")],
            "wall_seconds": round(wall_seconds, 2),
            "dropped": dict(dropped),                 # lost on the way (per key)
            "chunks_stale_dropped": int(self.value("learner", "chunks_stale_dropped")),  # older than max_policy_lag
            "rejected": dict(rejected),               # per key, summed over every restart of every node
            "rejected_by_cause": dict(causes),        # <key kind>/<cause>
            "stats_rejected": self.rejected,
            "stats_untrusted": self.untrusted,        # forged: wrong key, or not a process launch.py all started
            "nodes": {f"{s.service}/{s.node_id}": s.counters for s in stats},
        }

    def close(self) -> None:
        self._sub.undeclare()
