"""faults: kill -9 each service of a running system in turn, and the router, and measure the recovery.

Services run under ``launch.py all`` (its supervisor restarts them). The router lives inside the supervisor's
process there, so the router fault runs the same services as separate processes (``launch.py router`` plus
``launch.py <service> --connect``), kills the router and starts it again on the same port. A probe session on the
router follows every node's stats; the preference database is read directly.

Per fault one JSON line:
- recovered (yes/no) and seconds_to_recover: from the kill until the killed service is alive again, the learner
  trains past the env steps it had reported before the kill, labels are stored again, and the reward service has
  trained on every preference stored before the kill;
- labels_lost (target 0): labels acked to the labeller that are not in the database, plus preferences in the
  database that the reward service has not taken once the system settled;
- env_steps_lost: the learner's env steps reported before the kill minus the first value it reports after
  (a restarted learner resumes from its newest checkpoint);
- reward_steps_after / reward_prefs_after: reward training steps and preferences trained in the
  ``--after`` seconds after recovery (training goes on).

``python benchmarks/faults.py`` kills learner, reward, preference, actor-0, labeller and the router;
``--quick`` kills reward, preference and the router with shorter windows; ``--faults a,b`` chooses.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.config import Config, dump_toml  # noqa: E402
from common.summary import StatsBoard  # noqa: E402
from common.transport import alive_nodes, free_port, open_session, wait_for  # noqa: E402
from common.wire import Keys  # noqa: E402
from _systems import stop_all  # noqa: E402

LAUNCH = str(REPO / "launch.py")
SERVICE_FAULTS = ("learner", "reward", "preference", "actor-0", "labeller")
ALIVE = {"learner": "alive/learner/learner", "reward": "alive/reward/reward-0",
         "preference": "alive/preference/preference-0", "actor-0": "alive/actor/actor-0",
         "labeller": "alive/label/synthetic-0"}


def small_config(run_dir: Path, run_name: str) -> Config:
    cfg = Config()
    cfg.run.name, cfg.run.run_dir = run_name, str(run_dir)
    cfg.transport.stats_every_s = 0.5
    cfg.actor.num_actors, cfg.actor.chunk_len, cfg.actor.segment_len, cfg.actor.segment_every = 2, 16, 10, 40
    pc = cfg.policy
    pc.impala_chans, pc.cnn_outsize, pc.hidsize, pc.n_blocks, pc.heads, pc.memory_len = [8, 8, 8], 32, 32, 1, 2, 16
    lc = cfg.learner
    lc.batch_chunks, lc.minibatch_chunks, lc.aux_every, lc.aux_epochs, lc.threads = 4, 2, 2, 1, 1
    lc.checkpoint_every, lc.checkpoint_every_s = 5, 10.0
    lc.reward_warmup_labels = 10     # a fault run tests recovery, not the reward warm-up (250 labels: ~250 s here)
    rc = cfg.reward
    rc.arch, rc.arch_kwargs = "small", json.dumps({"input_hw": 64, "channels": [8, 16], "hidden": 32, "dropout": 0.0})
    rc.min_prefs, rc.batch_size, rc.publish_every, rc.checkpoint_every_s, rc.threads = 4, 8, 20, 5.0, 1
    cfg.label.synthetic, cfg.label.delay_s = "oracle", 0.3
    return cfg


class Probe:
    """Stats of every node (over restarts), liveliness, and the preference database of one run."""

    def __init__(self, cfg: Config, endpoint: str):
        tc = cfg.transport
        tc.connect = [endpoint]
        self.session = open_session(tc)
        self.keys = Keys(cfg.run.name)
        self.board = StatsBoard(self.session, cfg.run.name)
        self.db_path = Path(cfg.run.run_dir) / "preference" / "preferences.sqlite"
        self._acked: dict[str, float] = {}            # labeller incarnation -> labels_acked
        self._learner_seen: list[tuple[str, float]] = []   # (incarnation, env_steps) in arrival order
        self._incarnation: dict[str, str] = {}             # service -> incarnation of its newest stats
        self.session.declare_subscriber(self.keys.stats_all(), self._on_stats)

    def _on_stats(self, sample) -> None:
        from common.wire import Stats, WireError, decode
        try:
            msg = decode(Stats, sample.payload.to_bytes())
        except WireError:
            return
        incarnation = msg.text.get("incarnation", "")
        self._incarnation[msg.service] = incarnation
        if msg.service == "label":
            self._acked[incarnation] = max(self._acked.get(incarnation, 0.0), msg.counters.get("labels_acked", 0.0))
        if msg.service == "learner":
            self._learner_seen.append((incarnation, msg.counters.get("env_steps", 0.0)))

    def value(self, service: str, counter: str) -> float:
        return self.board.value(service, counter)

    def acked(self) -> int:
        return int(sum(self._acked.values()))

    def incarnation(self, service: str) -> str:
        return self._incarnation.get(service, "")

    def learner_incarnation(self) -> str:
        return self._learner_seen[-1][0] if self._learner_seen else ""

    def first_learner_steps_of(self, incarnation_not: str) -> float | None:
        for inc, steps in self._learner_seen:
            if inc != incarnation_not:
                return steps
        return None

    def alive(self) -> set[str]:
        try:
            return set(alive_nodes(self.session, self.keys, timeout=1.0))
        except Exception:
            return set()

    def db(self) -> tuple[int, int]:
        """(labels stored, highest preference seq)."""
        try:
            with sqlite3.connect(f"file:{self.db_path}?mode=ro", uri=True, timeout=5) as db:
                labels = db.execute("SELECT COUNT(*) FROM labels").fetchone()[0]
                seq = db.execute("SELECT COALESCE(MAX(seq), 0) FROM prefs").fetchone()[0]
            return int(labels), int(seq)
        except sqlite3.Error:
            return 0, 0

    def close(self) -> None:
        self.board.close()
        self.session.close()


def pid_of(run_dir: Path, service: str) -> int | None:
    """The pid of ``launch.py <service>`` of this run (found by its command line)."""
    command, node_id = {"learner": ("learner", None), "reward": ("reward", None), "preference": ("preference", None),
                        "actor-0": ("actor", "actor-0"), "labeller": ("label", None)}[service]
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if LAUNCH in argv and str(run_dir) in " ".join(argv):
            rest = argv[argv.index(LAUNCH) + 1:]
            if rest and rest[0] == command and (node_id is None or node_id in rest):
                return int(entry.name)
    return None


def warm(probe: Probe, timeout: float) -> bool:
    return wait_for(lambda: probe.value("learner", "learner_updates") >= 2 and probe.db()[0] >= 5
                    and probe.value("reward", "reward_version") >= 1, timeout, interval=0.5)


def one_fault(name: str, probe: Probe, kill, expect_alive: list[str], timeout: float, after: float) -> dict:
    steps_before = probe.value("learner", "env_steps")
    labels_before, seq_before = probe.db()
    learner_inc, reward_inc = probe.learner_incarnation(), probe.incarnation("reward")
    killed_at = time.monotonic()
    kill()

    def recovered() -> bool:
        alive = probe.alive()
        # a killed reward service's last stats still stand until its successor reports: read the successor's
        reward_restarted = name != "reward" or probe.incarnation("reward") != reward_inc
        return (all(ALIVE[s] in alive for s in expect_alive) and probe.value("learner", "env_steps") > steps_before
                and probe.db()[0] > labels_before and reward_restarted
                and probe.value("reward", "last_seq") >= seq_before)
    ok = wait_for(recovered, timeout, interval=0.5)
    seconds = time.monotonic() - killed_at
    reward_steps, reward_prefs = probe.value("reward", "train_steps"), probe.value("reward", "prefs_trained")
    time.sleep(after)
    reward_steps_after = probe.value("reward", "train_steps") - reward_steps
    reward_prefs_after = probe.value("reward", "prefs_trained") - reward_prefs
    # Count what is missing. Labels keep coming while we count, so each side is read in the order that can only
    # under-state a loss that is not there: acks first, then the database (a label is acked after its commit);
    # the highest stored seq first, then wait for the reward service to take up to it.
    acked = probe.acked()
    labels, seq = probe.db()
    wait_for(lambda: probe.value("reward", "last_seq") >= seq, 30, interval=0.5)
    labels_unstored = max(0, acked - labels)
    prefs_untaken = max(0, seq - int(probe.value("reward", "last_seq")))
    lost = labels_unstored + prefs_untaken
    first_after = probe.first_learner_steps_of(learner_inc) if name in ("learner",) else None
    steps_lost = max(0.0, steps_before - first_after) if first_after is not None else 0.0
    return {"fault": name, "recovered": "yes" if ok else "no", "seconds_to_recover": round(seconds, 1),
            "labels_lost": lost, "labels_unstored": labels_unstored, "prefs_untaken": prefs_untaken,
            "env_steps_lost": int(steps_lost), "reward_steps_after": int(reward_steps_after),
            "reward_prefs_after": int(reward_prefs_after), "labels_in_db": labels, "env_steps": int(
                probe.value("learner", "env_steps"))}


def run_supervised(faults: list[str], root: Path, timeout: float, after: float) -> list[dict]:
    port = free_port()
    cfg = small_config(root / "all", "faults-all")
    base = root / "base.toml"
    base.write_text(dump_toml(cfg))
    log = open(root / "all.log", "wb")
    sup = subprocess.Popen([sys.executable, LAUNCH, "all", "--config", str(base), "--port", str(port),
                            "--labeller", "synthetic"], stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    results = []
    probe = None
    try:
        wait_for(lambda: _port_open(port) or sup.poll() is not None, 120, interval=0.3)
        probe = Probe(cfg, f"tcp/127.0.0.1:{port}")
        if not warm(probe, 300):
            return [{"fault": f, "recovered": "no", "error": "the system did not warm up in 300 s"} for f in faults]
        for name in faults:
            pid = pid_of(Path(cfg.run.run_dir), name)
            if pid is None:
                results.append({"fault": name, "recovered": "no", "error": "process not found"})
                continue
            results.append(one_fault(name, probe, lambda: os.kill(pid, signal.SIGKILL), [name], timeout, after))
            print(json.dumps(results[-1]), flush=True)
    finally:
        if probe is not None:
            probe.close()
        stop_all(sup, timeout=30)
        log.close()
    return results


def run_router_fault(root: Path, timeout: float, after: float) -> dict:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = small_config(root / "router", "faults-router")
    cfg.transport.connect = [endpoint]
    config = root / "router.toml"
    config.write_text(dump_toml(cfg))
    logs = root / "router-logs"
    logs.mkdir(exist_ok=True)

    def start(name: str, *argv: str) -> subprocess.Popen:
        out = open(logs / f"{name}.log", "ab")
        return subprocess.Popen([sys.executable, LAUNCH, *argv], stdout=out, stderr=subprocess.STDOUT, cwd=REPO)

    def router() -> subprocess.Popen:
        proc = start("router", "router", "--config", str(config), "--listen", endpoint)
        wait_for(lambda: _port_open(port), 30, interval=0.2)
        return proc

    procs = [router()]
    probe = None
    try:
        procs += [start(name, *argv, "--config", str(config)) for name, argv in (
            ("preference", ["preference"]), ("reward", ["reward"]), ("learner", ["learner"]),
            ("actor-0", ["actor", "--id", "actor-0"]), ("actor-1", ["actor", "--id", "actor-1"]),
            ("labeller", ["label", "--synthetic", "oracle", "--id", "synthetic-0"]))]
        probe = Probe(cfg, endpoint)
        if not warm(probe, 300):
            return {"fault": "router", "recovered": "no", "error": "the system did not warm up in 300 s"}

        def kill_and_restart() -> None:
            procs[0].kill()
            procs[0].wait()
            time.sleep(1.0)
            procs[0] = router()
        result = one_fault("router", probe, kill_and_restart, list(SERVICE_FAULTS), timeout, after)
        dead = [p.args[2] for p in procs[1:] if p.poll() is not None]
        result["services_exited"] = dead
        return result
    finally:
        if probe is not None:
            probe.close()
        stop_all(*procs[1:], procs[0], timeout=20)


def _port_open(port: int) -> bool:
    import socket
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="reward, preference and router; short windows")
    parser.add_argument("--faults", default="", help="comma-separated subset of " + ",".join(SERVICE_FAULTS)
                        + ",router")
    parser.add_argument("--timeout", type=float, default=None, help="seconds a fault may take to recover")
    parser.add_argument("--after", type=float, default=None, help="seconds of training measured after recovery")
    parser.add_argument("--keep", action="store_true", help="keep the run directories and logs")
    args = parser.parse_args(argv)
    known = list(SERVICE_FAULTS) + ["router"]
    faults = [f for f in args.faults.split(",") if f] if args.faults else (
        ["reward", "preference", "router"] if args.quick else known)
    unknown = [f for f in faults if f not in known]
    if unknown:
        parser.error(f"--faults: unknown {unknown}; choose from {known}")
    timeout = args.timeout or (90.0 if args.quick else 180.0)
    after = args.after if args.after is not None else (5.0 if args.quick else 20.0)
    if timeout <= 0 or after < 0:
        parser.error("--timeout must be > 0 and --after >= 0")
    root = Path(tempfile.mkdtemp(prefix="hppg-faults-"))
    results = []
    services = [f for f in faults if f != "router"]
    if services:
        results += run_supervised(services, root, timeout, after)
    if "router" in faults:
        results.append(run_router_fault(root, timeout, after))
        print(json.dumps(results[-1]), flush=True)
    ok = all(r.get("recovered") == "yes" and r.get("labels_lost", 1) == 0 for r in results)
    print(json.dumps({"benchmark": "faults", "faults": len(results), "all_recovered_no_label_lost": ok,
                      "run_dir": str(root) if args.keep else None}), flush=True)
    if not args.keep:
        import shutil
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
