"""``launch.py all``: a router plus every service as its own process on this machine, supervised.

The router runs inside this process; each service is a fresh interpreter (never a fork of a process with
Zenoh open) in its own process group, so a Ctrl-C on the terminal reaches only this supervisor, which
stops the services in order. A child that dies is restarted with exponential backoff (logged); a restarted
learner resumes from its newest checkpoint, and ``--resume`` continues a stopped run the same way; a run
directory that holds a run needs ``--resume`` or ``--fresh`` (``common/run_dir.py``). The run ends when the
learner has trained on ``--max-env-steps`` env steps (or on Ctrl-C/SIGTERM): children get SIGTERM and a
grace period to save their state, then SIGKILL; a second Ctrl-C makes them exit at once, a third kills
them. ``<run-dir>/summary.json`` is written from the services' final stats in every case.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.config import PASSWORD_ENV, build_arg_parser, parse_config, save_resolved
from common.fsutil import atomic_write
from common.progress import RunProgress
from common.run_dir import RunDirInUse, check_run_dir
from common.stop_signals import SUPERVISOR_PID_ENV, StopSignals
from common.summary import StatsBoard
from common.transport import INCARNATION_ENV, free_port, open_router

log = logging.getLogger("hppg.all")
LAUNCH = str(Path(__file__).resolve().parent.parent / "launch.py")
# only the processes started here count for these services (their stats carry the incarnation given them):
# a forged stats/learner/... with env_steps 1e9 must not end the run or write the summary
SUPERVISED_SERVICES = ("learner", "reward", "preference", "actor")
STOP_GRACE_S = 15.0   # SIGTERM → SIGKILL: room for a training step and a checkpoint on a loaded 2-core machine


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    next_start: float = 0.0
    finished: bool = False
    restart_argv: list[str] = field(default_factory=list)   # added on restarts (the learner's --resume)
    log_file: object = field(default=None, repr=False)
    node: tuple[str, str] = ("", "")        # (service, node id) its stats arrive as
    board: StatsBoard | None = field(default=None, repr=False)

    def start(self, restart: bool = False) -> None:
        if self.log_file:
            self.log_file.close()
        self.log_file = open(self.log_path, "ab")
        incarnation = os.urandom(8).hex()   # the board counts only stats carrying this (forged ones are dropped)
        if self.board is not None:
            self.board.expect(*self.node, incarnation)
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{SUPERVISOR_PID_ENV: str(os.getpid()),
                                                        INCARNATION_ENV: incarnation})
        argv = self.argv + [a for a in self.restart_argv if restart and a not in self.argv]
        # its own process group: a terminal's Ctrl-C goes to the supervisor alone, which stops children in order
        self.proc = subprocess.Popen([sys.executable, LAUNCH, *argv], stdout=self.log_file,
                                     stderr=subprocess.STDOUT, env=env, process_group=0)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def build_children(cfg, config_path: Path, labeller: str, logs: Path, resume: bool = False) -> list[Child]:
    """The services of one run. A restarted learner always resumes from its newest checkpoint; with ``resume``
    its first start does too (the reward and preference services always continue from their run dir)."""
    common = ["--config", str(config_path)]
    labels_used = not (labeller == "none" and cfg.learner.reward != "model")   # true-reward baselines: nothing labels
    specs = [("preference", ["preference", "--id", "preference-0"]),
             ("reward", ["reward", "--id", "reward-0"])] if labels_used else []
    specs += [("learner", ["learner", "--id", "learner"] + (["--resume"] if resume else []))]
    specs += [(f"actor-{i}", ["actor", "--id", f"actor-{i}"]) for i in range(cfg.actor.num_actors)]
    if labeller == "synthetic":
        specs.append(("labeller", ["label", "--synthetic", cfg.label.synthetic or "oracle", "--id", "synthetic-0"]))
    return [Child(name, argv + common, logs / f"{name}.log", restart_argv=["--resume"] if name == "learner" else [],
                  node=(argv[0], argv[argv.index("--id") + 1]))
            for name, argv in specs]


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py all", __doc__)
    parser.add_argument("--port", type=int, default=0, help="router port (default: a free one)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address the router listens on; 0.0.0.0 lets labellers on other hosts connect")
    parser.add_argument("--labeller", choices=["synthetic", "browser", "none"], default="synthetic",
                        help="synthetic: start a simulated teacher (label.synthetic, default oracle); "
                             "browser/none: start none (connect `launch.py label` yourself); none with "
                             "learner.reward=env (or env-sign) starts no reward or preference service either")
    parser.add_argument("--max-env-steps", type=int, default=None, help="stop after the learner trained on N steps")
    parser.add_argument("--num-actors", type=int, default=None, help="actor processes (actor.num_actors)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --run-dir: the learner from its newest checkpoint (env steps count "
                             "on from there), the reward model and the labels as always")
    parser.add_argument("--fresh", action="store_true",
                        help="start a new run in a --run-dir that holds one; its files move to <run-dir>/previous/")
    args, cfg = parse_config(parser, argv, {"max_env_steps": "learner.max_env_steps",
                                            "num_actors": "actor.num_actors"})
    logging.basicConfig(level=logging.INFO, format="%(asctime)s all %(levelname)s %(message)s")
    try:
        moved = check_run_dir(cfg.run.run_dir, args.resume, args.fresh)
    except RunDirInUse as exc:
        print(f"launch.py all: {exc}", file=sys.stderr)
        return 2
    if moved is not None:
        print(f"--fresh: the previous run in {cfg.run.run_dir} moved to {moved}", flush=True)
    return Supervisor(cfg, args.host, args.port or free_port(), args.labeller, args.resume).run()


class Supervisor:
    def __init__(self, cfg, host: str, port: int, labeller: str, resume: bool = False):
        self.cfg, self.host, self.port, self.labeller, self.resume = cfg, host, port, labeller, resume
        self.run_dir = Path(cfg.run.run_dir)
        self.stop = threading.Event()
        self.reason = ""
        self.stop_stage = 0        # 1: stop cleanly, 2: children exit now, 3: kill them (one per Ctrl-C)
        self._stage_lock = threading.Lock()

    def run(self) -> int:
        started = time.time()
        StopSignals(self._on_signal)   # the handler only records; _on_signal runs on a watcher thread
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        listen = f"tcp/{self.host}:{self.port}"
        connect_host = "127.0.0.1" if self.host in ("0.0.0.0", "[::]") else self.host
        self.cfg.transport.connect = [f"tcp/{connect_host}:{self.port}"]
        config_path = save_resolved(self.cfg, self.run_dir)   # without the password: children get it by env
        if self.cfg.transport.user:
            os.environ[PASSWORD_ENV] = self.cfg.transport.resolved_password()
        router = open_router(self.cfg.transport, [listen])
        if self.host not in ("127.0.0.1", "localhost", "::1"):
            log.warning("the router listens on %s with no TLS, passwords or ACL: anyone who reaches it can take "
                        "the run over; across hosts use launch.py router --secure (docs/security.md)", listen)
        board = StatsBoard(router, self.cfg.run.name, guarded=SUPERVISED_SERVICES)
        print(f"router on {listen}; labellers connect with:  python launch.py label --connect {listen}"
              f" --run-name {self.cfg.run.name}", flush=True)
        children = build_children(self.cfg, config_path, self.labeller, logs, self.resume)
        for child in children:
            child.board = board
        try:
            self._supervise(children, board)
        finally:
            self._stop_children(children)
            time.sleep(0.5)  # let the last final stats arrive
            summary = board.summary(wall_seconds=time.time() - started, reason=self.reason)
            summary["restarts"] = {c.name: c.restarts for c in children}
            atomic_write(self.run_dir / "summary.json", json.dumps(summary, indent=2))
            board.close()
            router.close()
        warmup = summary.get("env_steps_passed_over", 0)
        held = f" ({warmup} of them passed over in the reward warm-up, learner.reward_warmup_labels)" if warmup else ""
        print(f"{self.reason}{held}; summary in {self.run_dir / 'summary.json'}", flush=True)
        return 0 if self.reason.startswith("trained") else (0 if self.reason == "interrupted" else 1)

    def _request_stop(self, reason: str, escalate: bool = False) -> int:
        """Record the first reason; ``escalate`` (each signal) moves one stage on, else at least stage 1."""
        with self._stage_lock:
            self.reason = self.reason or reason
            self.stop_stage = min(3, self.stop_stage + 1) if escalate else max(1, self.stop_stage)
            self.stop.set()
            return self.stop_stage

    def _on_signal(self, _count: int, signum: signal.Signals) -> None:
        stage = self._request_stop("interrupted" if signum == signal.SIGINT else signum.name, escalate=True)
        what = {1: f"stopping: the services get {STOP_GRACE_S:.0f} s to save their state "
                   "(Ctrl-C again: they exit now; a third time: they are killed)",
                2: "stopping now: the services exit without saving (Ctrl-C again kills them)",
                3: "killing the services"}[stage]
        print(f"{signum.name}: {what}", file=sys.stderr, flush=True)

    def _supervise(self, children: list[Child], board: "StatsBoard") -> None:
        target = self.cfg.learner.max_env_steps
        for child in children:
            if self.stop.is_set():
                return
            child.start()
            log.info("started %s (pid %d)", child.name, child.proc.pid)
        progress = RunProgress(board, target)
        try:
            self._watch(children, board, progress, target)
        finally:
            progress.close()

    def _watch(self, children: list[Child], board: "StatsBoard", progress: RunProgress, target: int) -> None:
        while not self.stop.wait(0.2):
            progress.update()
            trained = board.value("learner", "env_steps")
            if target and trained >= target:
                self._request_stop(f"trained on {int(trained)} env steps")
                break
            for child in children:
                if child.finished or child.alive() or time.time() < child.next_start:
                    continue
                if child.next_start == 0.0:      # just found dead: finished, or schedule a restart
                    if self._exited(child, trained, target):
                        return
                    continue
                child.restarts += 1
                child.next_start = 0.0
                child.start(restart=True)
                log.info("restarted %s (pid %d, restart %d)", child.name, child.proc.pid, child.restarts)

    def _exited(self, child: Child, trained: float, target: int) -> bool:
        """Handle a child found dead; True when the run is over (the learner finished its budget)."""
        code = child.proc.returncode
        if code == 0 and child.name == "learner":
            self._request_stop(f"trained on {int(trained)} env steps" if trained >= target
                               else f"learner exited after {int(trained)} env steps")
            return True
        if code == 0:
            child.finished = True
            log.info("%s finished", child.name)
            return False
        delay = min(30.0, 2.0 ** child.restarts)
        child.next_start = time.time() + delay
        log.warning("%s exited with code %s; restarting in %.0f s (see %s)", child.name, code, delay, child.log_path)
        return False

    def _stop_children(self, children: list[Child]) -> None:
        """SIGTERM (stage 1: save and stop), a second SIGTERM (stage 2: exit now), SIGKILL (stage 3 or after
        the grace period); every child is reaped, so none is left behind, not even as a zombie."""
        self._request_stop("stopped")
        began = time.monotonic()
        deadline = began + STOP_GRACE_S
        terms_sent = 0
        stopped_after: dict[str, float] = {}
        while True:
            alive = [c for c in children if c.alive()]
            for child in children:
                if child.proc is not None and child not in alive and child.name not in stopped_after:
                    stopped_after[child.name] = time.monotonic() - began
            if not alive:
                break
            stage = self.stop_stage
            if stage >= 3 or time.monotonic() >= deadline:
                for child in alive:
                    if stage < 3:
                        log.warning("%s did not stop in %.0f s; killing it", child.name, STOP_GRACE_S)
                    child.proc.kill()
                break
            if terms_sent < min(stage, 2):
                for child in alive:
                    child.proc.send_signal(signal.SIGTERM)
                terms_sent += 1
            time.sleep(0.05)
        for child in children:
            if child.proc is not None:
                child.proc.wait()
            if child.log_file:
                child.log_file.close()
        if stopped_after:
            log.info("services stopped: %s", ", ".join(f"{name} {after:.1f} s" for name, after in stopped_after.items()))
