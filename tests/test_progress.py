"""Run progress from real stats on a real router: the tqdm bar on a terminal, log lines otherwise."""
from __future__ import annotations

import io
import logging
import time

from common.progress import RunProgress
from common.summary import StatsBoard
from common.transport import wait_for


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _board_with_services(bus) -> StatsBoard:
    board = StatsBoard(bus.router, bus.cfg.run.name)
    bus.node("learner", "learner").extra_stats = lambda: {"env_steps": 1024, "policy_version": 3, "reward_version": 2}
    bus.node("actor", "actor-0").extra_stats = lambda: {"mean_return_last20": 1.0}
    bus.node("actor", "actor-1").extra_stats = lambda: {"mean_return_last20": 2.0}
    bus.node("preference", "preference-0").extra_stats = lambda: {"labels_stored": 7}
    deadline = time.time() + 20
    while time.time() < deadline and (board.value("learner", "env_steps") < 1024 or len(board.nodes("actor")) < 2
                                      or not board.nodes("preference")):
        time.sleep(0.1)
    return board


def test_bar_on_a_terminal_shows_steps_versions_labels_and_return(bus):
    board = _board_with_services(bus)
    screen = Terminal()
    progress = RunProgress(board, 4096, stream=screen)
    progress.update()
    progress.close()
    board.close()
    text = screen.getvalue()
    assert "1024/4096" in text and "25%" in text, text
    assert "policy_v=3" in text and "reward_v=2" in text and "labels=7" in text and "return=1.5" in text, text


class Clock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_log_lines_when_not_a_terminal(bus, caplog):
    board = _board_with_services(bus)
    screen = io.StringIO()
    clock = Clock()
    progress = RunProgress(board, 4096, every_s=3600.0, stream=screen, clock=clock)
    clock.now += 100.0                 # 1024 steps in 100 s: 10.2 steps/s, 3072 left: 5 min
    with caplog.at_level(logging.INFO, logger="hppg.all"):
        progress.update()
        clock.now += 20.0
        progress.update()              # within every_s and no new batch: no second line
    progress.close()
    board.close()
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("progress:")]
    assert lines == ["progress: 1024/4096 env steps trained (10.2 steps/s over 1 min 40 s, ~5 min 00 s left); "
                     "policy_v 3, reward_v 2, labels 7, return 1.5"], lines
    assert screen.getvalue() == ""   # no bar written into a log file


def test_progress_says_what_each_side_waits_for(bus, caplog):
    """Actors that waited 30 of the last 60 s each for weights, a learner that waited 6 s for chunks."""
    board = _board_with_services(bus)
    waited = {"actor": 0.0, "learner": 0.0}
    for node in bus.nodes:
        if node.service == "actor":
            node.extra_stats = lambda: {"mean_return_last20": 1.0, "waited_for_weights_s": waited["actor"]}
        if node.service == "learner":
            steps = {"env_steps": 1024, "policy_version": 3, "reward_version": 2}
            node.extra_stats = lambda: {**steps, "waited_for_chunks_s": waited["learner"]}
    clock = Clock()
    progress = RunProgress(board, 4096, every_s=60.0, stream=io.StringIO(), clock=clock)
    with caplog.at_level(logging.INFO, logger="hppg.all"):
        progress.update()
        waited.update(actor=30.0, learner=6.0)
        assert wait_for(lambda: board.value("actor", "waited_for_weights_s") == 60.0
                        and board.value("learner", "waited_for_chunks_s") == 6.0, 20.0)
        clock.now += 60.0
        progress.update()
    progress.close()
    board.close()
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("progress:")]
    assert len(lines) == 2, lines
    assert lines[1].endswith("; last 1 min 00 s: actors waited for weights 50%, the learner for chunks/labels 10%"), lines


def test_bar_shows_rate_and_time_left(bus):
    board = _board_with_services(bus)
    screen = Terminal()
    progress = RunProgress(board, 4096, stream=screen)
    progress.bar.start_t -= 100.0      # tqdm's own clock: as if the bar had been open 100 s
    progress.update()
    progress.close()
    board.close()
    text = screen.getvalue()
    assert "1024/4096" in text and "step/s" in text and "<" in text and "?" not in text.split("1024/4096")[1], text
