"""Run progress from real stats on a real router: the tqdm bar on a terminal, log lines otherwise."""
from __future__ import annotations

import io
import logging
import time

from common.progress import RunProgress
from common.summary import StatsBoard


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


def test_log_lines_when_not_a_terminal(bus, caplog):
    board = _board_with_services(bus)
    screen = io.StringIO()
    progress = RunProgress(board, 4096, every_s=3600.0, stream=screen)
    with caplog.at_level(logging.INFO, logger="hppg.all"):
        progress.update()
        progress.update()          # within every_s: no second line
    progress.close()
    board.close()
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("progress:")]
    assert lines == ["progress: 1024/4096 env steps trained, policy_v 3, reward_v 2, labels 7, return 1.5"]
    assert screen.getvalue() == ""   # no bar written into a log file
