"""The benchmarks' own logic: nonblocking's timing and placement (hand-made metric lines, real processes) and
the benchmarks' settings checks."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import nonblocking  # noqa: E402
from _systems import Placement, cpu_halves  # noqa: E402


def line(t: float, steps: int, reward_version: int = 0) -> dict:
    return {"time": t, "env_steps": steps, "reward_version": reward_version}


def test_steps_between_interpolates_inside_iterations():
    lines = [line(0.0, 0), line(10.0, 100), line(20.0, 300)]
    assert nonblocking.steps_between(lines, 5.0, 15.0) == pytest.approx(150.0)   # 50 -> 200
    assert nonblocking.steps_between(lines, 0.0, 20.0) == pytest.approx(300.0)


def test_labelled_modes_are_timed_from_their_first_scored_iteration():
    lines = [line(1.0, 128), line(2.0, 256), line(3.0, 384, reward_version=2), line(4.0, 512, reward_version=2)]
    assert nonblocking.timed_from(lines, labelled=True) == 3.0
    assert nonblocking.timed_from(lines, labelled=False) == 1.0
    assert nonblocking.timed_from(lines[:2], labelled=True) is None


def test_a_waiting_mode_measures_slower_over_the_common_window():
    steady = [line(float(t), 100 * t) for t in range(11)]
    waits = [line(0.0, 0), line(5.0, 100), line(10.0, 200)]       # trains one step in five seconds' worth
    rates = nonblocking.rates({"none": steady, "seed_mode": waits}, 2.0, 8.0)
    assert rates["none"] == pytest.approx(100.0)
    assert rates["seed_mode"] == pytest.approx(20.0)


def test_placement_tells_each_runs_sides_apart(tmp_path):
    run, sibling = tmp_path / "run", tmp_path / "run-2"
    sleeper = "import time; time.sleep(60)"
    procs = [subprocess.Popen([sys.executable, "-c", sleeper, "launch.py", role, "--config", str(d / "config.toml")])
             for role, d in (("learner", run), ("reward", run), ("actor", sibling))]
    try:
        placement = Placement({"a": run}, pin=False)
        deadline = time.monotonic() + 10
        sides = [None] * len(procs)
        while time.monotonic() < deadline and None in sides[:2]:
            sides = [placement._side(Path(f"/proc/{p.pid}")) for p in procs]
            time.sleep(0.05)
        assert sides == [("a", "training"), ("a", "labelling"), None]   # run-2 is not a part of run
    finally:
        for p in procs:
            p.kill()
            p.wait()


def _cpus(text: str) -> set[int]:
    return {int(c) for c in text.split(",")}


def _wait_for_affinity(pid: int, cpus: set[int], seconds: float = 10.0) -> set[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and os.sched_getaffinity(pid) != cpus:
        time.sleep(0.05)
    return os.sched_getaffinity(pid)


def test_placement_moves_a_child_whose_command_changes_at_exec(tmp_path):
    """A child seen between fork and exec shows its parent's command (``all``: labelling side); once it has
    exec'd into a learner it must be moved to the training CPUs."""
    run, go = tmp_path / "run", tmp_path / "go"
    exec_learner = (f"import os, sys, time\nwhile not os.path.exists({str(go)!r}): time.sleep(0.05)\n"
                    f"os.execv(sys.executable, [sys.executable, '-c', 'import time; time.sleep(60)', 'launch.py', "
                    f"'learner', '--config', {str(run / 'config.toml')!r}])")
    proc = subprocess.Popen([sys.executable, "-c", exec_learner, "launch.py", "all", "--run-dir", str(run)])
    training, labelling = (_cpus(c) for c in cpu_halves())
    try:
        with Placement({"a": run}, pin=True):
            assert _wait_for_affinity(proc.pid, labelling) == labelling
            go.touch()
            assert _wait_for_affinity(proc.pid, training) == training
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize("argv, setting", [(["--labels-per-aux", "0"], "--labels-per-aux"),
                                           (["--seconds", "-5"], "--seconds")])
def test_bad_benchmark_settings_fail_at_start_naming_the_setting(argv, setting, capsys):
    with pytest.raises(SystemExit) as exit_info:
        nonblocking.main(argv)
    assert exit_info.value.code == 2 and f"{setting} must be" in capsys.readouterr().err   # not just the usage line


@pytest.mark.parametrize("argv, setting", [(["--repeats", "0"], "--repeats"), (["--threads", "0"], "--threads")])
def test_bad_replay_speed_settings_fail_at_start_naming_the_setting(argv, setting, capsys):
    import replay_speed
    with pytest.raises(SystemExit) as exit_info:
        replay_speed.main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and f"{setting} must be >= 1" in err


def test_vs_sb3_shared_rates_are_taken_over_the_window_both_arms_train():
    import vs_sb3
    progress = {"hppg": [(10.0, 1000), (30.0, 5000)],               # first iteration done at t=10
                "sb3": [(5.0, 1000), (25.0, 3000)]}                 # stops at t=25
    rates, window = vs_sb3.window_rates(progress)
    assert window == pytest.approx(15.0)                              # t = 10 .. 25
    assert rates["hppg"] == pytest.approx((4000 - 1000) / 15.0)       # 200 steps/s inside that window
    assert rates["sb3"] == pytest.approx((3000 - 1500) / 15.0)
    with pytest.raises(ValueError):
        vs_sb3.window_rates({"a": [(0.0, 0), (1.0, 10)], "b": [(2.0, 0), (3.0, 10)]})   # never at once
    with pytest.raises(ValueError, match="no progress"):     # SB3 done with its rollouts before HPPG's first point
        vs_sb3.window_rates({"hppg": [(10.0, 1024), (20.0, 2048)], "sb3": [(2.0, 1024), (4.0, 2048), (25.0, 2048)]})


def test_sb3_arm_plays_on_the_frames_hppgs_policy_reads():
    """SB3's CnnPolicy reads every channel it gets: it must get the RGB frame HPPG's policy reads, not the
    reward net's event-memory channels that the default Crafter env appends."""
    import _sb3_arm
    from common.config import PolicyConfig
    from common.envs import make_env
    from common.models.factory import make_policy
    sb3_env, default_env = _sb3_arm.policy_frames_env(seed=3), make_env("crafter", seed=3)
    policy = make_policy(PolicyConfig(), default_env.action_space)
    assert default_env.observation_space.shape[-1] > 3                  # the default does carry the memory
    assert sb3_env.observation_space.shape == tuple(policy.img_shape) == (64, 64, 3)
    sb3_obs, _ = sb3_env.reset(seed=3)
    default_obs, _ = default_env.reset(seed=3)
    for action in [1, 2, 3, 4, 5, 5, 1, 3]:
        assert np.array_equal(sb3_obs, default_obs[..., :3])
        sb3_obs, *_ = sb3_env.step(action)
        default_obs, *_ = default_env.step(action)


def test_vs_sb3_alone_rates_time_each_arm_over_its_own_training():
    import vs_sb3
    rates, window = vs_sb3.alone_rates({"hppg": [(100.0, 1024), (110.0, 3072)], "sb3": [(0.0, 0), (40.0, 4096)]})
    assert rates == {"hppg": pytest.approx(204.8), "sb3": pytest.approx(102.4)} and window == 10.0
    with pytest.raises(ValueError):
        vs_sb3.alone_rates({"hppg": [(1.0, 5)], "sb3": [(0.0, 0), (1.0, 1)]})


def test_time_breakdown_reports_each_part_per_1k_steps_and_share_of_wall():
    import time_breakdown
    summary = {"env_steps": 2000, "wall_seconds": 100.0, "nodes": {
        "learner/learner": {"seconds/policy_phase": 40.0, "waited_for_chunks_s": 10.0, "seconds/process_cpu": 60.0},
        "actor/actor-0": {"seconds/env_step": 30.0, "waited_for_weights_s": 20.0, "seconds/process_cpu": 35.0},
        "actor/actor-1": {"seconds/env_step": 10.0, "seconds/process_cpu": 5.0, "seconds/env_workers_cpu": 10.0}}}
    got = time_breakdown.breakdown(summary)
    assert got["learner"]["policy_phase"] == {"s_per_1k_steps": 20.0, "share": 0.4}
    assert got["learner"]["waited_for_chunks"] == {"s_per_1k_steps": 5.0, "share": 0.1}
    assert got["actors"]["env_step"] == {"s_per_1k_steps": 20.0, "share": 0.2}        # 40 s over 2 actors × 100 s
    assert got["actors"]["waited_for_weights"]["s_per_1k_steps"] == 10.0
    assert got["process_cpu_s_per_1k_steps"] == {"actor/actor-0": 17.5, "actor/actor-1": 7.5, "learner/learner": 30.0}


def test_time_breakdown_refuses_negative_steps_at_start(capsys, monkeypatch):
    import time_breakdown
    monkeypatch.setattr(sys, "argv", ["time_breakdown.py", "--steps", "-5"])
    with pytest.raises(SystemExit) as exit_info:
        time_breakdown.main()
    assert exit_info.value.code == 2 and "--steps must be >= 0" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--steps", "10"], ["--episodes", "0", "--quick"]])
def test_bad_vs_sb3_settings_fail_at_start_naming_the_setting(argv, capsys, monkeypatch):
    import vs_sb3
    monkeypatch.setattr(sys, "argv", ["vs_sb3.py", *argv])
    with pytest.raises(SystemExit) as exit_info:
        vs_sb3.main()
    assert exit_info.value.code == 2 and "--steps must be >= 10240 and --episodes >= 1" in capsys.readouterr().err


@pytest.mark.parametrize("argv, setting", [(["--actors", "0"], "--actors"), (["--levels", "5000,-1"], "--levels"),
                                           (["--levels", "many"], "--levels"), (["--seconds", "-1"], "--seconds")])
def test_bad_fleet_settings_fail_at_start_naming_the_setting(argv, setting, capsys):
    import fleet
    with pytest.raises(SystemExit) as exit_info:
        fleet.main(argv)
    assert exit_info.value.code == 2 and f"{setting} must be" in capsys.readouterr().err


def test_label_efficiency_plans_the_claims_arms_first_and_spreads_each_budget_over_the_run():
    import label_efficiency as le
    arms = le.plan([250, 500, 1000], ["mistake", "equal"])
    assert [a.name for a in le.parse([]).plan] == [a.name for a in arms if a.name not in le.BASELINES]   # opt-in
    assert "sign-reward" in [a.name for a in le.parse(["--baselines"]).plan] and le.parse([]).steps == 204_800
    assert [a.name for a in le.parse(["--arms", "survival-reward"]).plan] == ["true-reward", "survival-reward"]
    assert [a.name for a in arms] == ["true-reward", "oracle-1000-disagreement", "oracle-1000-random",
                                      "sign-reward", "survival-reward", "oracle-500-disagreement",
                                      "oracle-250-disagreement",
                                      "mistake-1000-disagreement", "equal-1000-disagreement",
                                      "oracle-500-random", "oracle-250-random"]
    assert "learner.reward=env-sign" in arms[3].overrides(100_000) and "none" in arms[3].overrides(100_000)
    assert "learner.reward=survival" in arms[4].overrides(100_000)
    argv = arms[6].overrides(100_000)
    assert "label.max_labels=250" in argv and "preference.selection=disagreement" in argv
    # 250 labels over 100k steps: 1.5 × 100k / 250 = 600 steps a segment per env on average; a quarter of the
    # labels (62, in 41 segments, 3 an env) 4 × as fast, the other 188 (7.8 segments an env) over what is left
    assert ["actor.first_segments=41", "actor.first_segment_every=150", "actor.segment_every=740"] == argv[-5::2]
    assert "learner.reward_warmup_labels=62" in argv   # the policy waits for those 62, not for 250 of its 250
    assert "learner.reward_warmup_labels=250" in arms[1].overrides(100_000)   # 1000 labels: the default's 250
    assert "learner.reward=env" in arms[0].overrides(100_000) and "none" in arms[0].overrides(100_000)


def test_label_efficiency_normalises_each_arm_between_random_and_true_reward():
    import label_efficiency as le
    results = [{"arm": "true-reward", "mean_return": 5.0, "crafter_score": 4.0, "labels_stored": 0},
               {"arm": "oracle-100-disagreement", "mean_return": 4.0, "crafter_score": 3.0, "labels_stored": 100,
                "success_rates": {"wake_up": 60.0, "place_plant": 45.0}},   # the other run never woke up
               {"arm": "oracle-100-disagreement", "mean_return": 3.0, "crafter_score": 2.0, "labels_stored": 98,
                "success_rates": {"place_plant": 55.0}},
               {"arm": "oracle-100-random", "mean_return": 3.6, "crafter_score": 2.5, "labels_stored": 100}]
    got = le.summarise(results, {"mean_return": 1.0, "crafter_score": 0.5}, [100])
    assert got["table"]["oracle-100-disagreement"] == {"mean_return": 3.5, "crafter_score": 2.5, "labels_stored": 99,
                                                       "reward_train_steps": None, "r_hat_return_corr": None,
                                                       "success_rates": {"wake_up": 30.0, "place_plant": 50.0},
                                                       "normalised": 0.625,    # (3.5 − 1) / (5 − 1), seeds averaged
                                                       "normalised_by_seed": {None: 0.5}, "normalised_se": None,
                                                       "train_return_end": None, "normalised_train_end": None}
    assert got["ratio"] == 0.625 and got["disagreement_ge_random"] == {100: False}
    assert got["table"]["true-reward"]["normalised"] == 1.0


def test_label_efficiency_ratio_per_seed_against_that_seeds_true_reward_with_its_standard_error():
    import math
    import label_efficiency as le
    random_score = {"mean_return": 1.0, "std_return": 1.0, "episodes": 25}
    results = [{"arm": "true-reward", "seed": 0, "mean_return": 3.0, "std_return": 2.0},
               {"arm": "true-reward", "seed": 1, "mean_return": 5.0, "std_return": 2.0},
               {"arm": "oracle-100-disagreement", "seed": 0, "mean_return": 2.0, "std_return": 1.5},
               {"arm": "oracle-100-disagreement", "seed": 1, "mean_return": 4.0, "std_return": 1.5}]
    ratios, se = le.by_seed(results, "oracle-100-disagreement", random_score)
    assert ratios == {0: 0.5, 1: 0.75}            # (2 − 1) / (3 − 1) and (4 − 1) / (5 − 1): each seed its own PPG
    assert se == round(math.sqrt(((0.5 - 0.625) ** 2 + (0.75 - 0.625) ** 2) / 1) / math.sqrt(2), 3)   # over seeds
    # one seed: from its 25 episodes, se of each mean std / 5; r = 0.5, b − c = 2
    ratios, se = le.by_seed(results[:1] + results[2:3], "oracle-100-disagreement", random_score)
    assert ratios == {0: 0.5}
    assert se == round(math.sqrt(0.3 ** 2 + (0.5 * 0.4) ** 2 + (0.5 * 0.2) ** 2) / 2, 3)
    assert le.by_seed(results[:1], "true-reward", random_score) == ({0: 1.0}, 0.0)   # its own reference
    table = le.summarise(results, random_score, [100])["table"]
    assert table["oracle-100-disagreement"]["normalised_by_seed"] == {0: 0.5, 1: 0.75}
    assert table["true-reward"]["normalised_by_seed"] == {0: 1.0, 1: 1.0} and table["true-reward"]["normalised_se"] == 0.0


def test_label_efficiency_judges_an_arm_at_the_seeds_it_ran_at():
    """An arm run at fewer seeds than true-reward PPG is normalised against PPG at its seeds, and disagreement is
    set against random selection at the seeds both ran at, not at means over different seeds."""
    import label_efficiency as le
    results = [{"arm": "true-reward", "seed": 0, "mean_return": 3.0},
               {"arm": "true-reward", "seed": 1, "mean_return": 5.0},
               {"arm": "oracle-100-disagreement", "seed": 0, "mean_return": 2.0},
               {"arm": "oracle-100-disagreement", "seed": 1, "mean_return": 4.0},
               {"arm": "oracle-100-random", "seed": 1, "mean_return": 3.5},
               {"arm": "oracle-50-disagreement", "seed": 0, "mean_return": 2.0}]
    got = le.summarise(results, {"mean_return": 1.0}, [50, 100])
    assert got["table"]["oracle-50-disagreement"]["normalised"] == 0.5      # (2 − 1) / (3 − 1), not / (4 − 1)
    assert got["table"]["oracle-100-disagreement"]["normalised"] == round(2 / 3, 3)   # (3 − 1) / (4 − 1)
    assert got["disagreement_ge_random"] == {100: True}   # 4.0 ≥ 3.5 at seed 1 (over all its seeds 3.0 < 3.5)


def test_label_efficiency_reads_the_achievements_its_newest_evaluation_unlocked(tmp_path):
    import json
    import label_efficiency as le
    for stamp, rate in (("20260101-000000", 10.0), ("20260102-000000", 95.0)):   # the newer evaluation counts
        (tmp_path / "eval" / stamp).mkdir(parents=True)
        (tmp_path / "eval" / stamp / "eval.json").write_text(json.dumps(
            {"success_rates": {"wake_up": rate, "collect_diamond": 0.0}, "per_episode": []}))
    got = le.run_diagnostics(tmp_path)
    assert got["success_rates"] == {"wake_up": 95.0} and got["reward_train_steps"] == 0


def test_label_efficiency_curve_weights_each_iteration_by_its_episodes(tmp_path):
    import json
    import label_efficiency as le
    (tmp_path / "metrics").mkdir()
    rows = [{"env_steps": 1000, "episodes": 1, "episode_return_mean": 1.0},
            {"env_steps": 2000, "episodes": 3, "episode_return_mean": 3.0},
            {"env_steps": 3000},                                                    # no episode ended
            {"env_steps": 4000, "episodes": 2, "episode_return_mean": 5.0}]
    (tmp_path / "metrics" / "learner.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert le.training_curve(tmp_path, bins=2) == [(2000, 2.5), (4000, 5.0)]


def test_label_efficiency_normalises_the_training_return_at_the_runs_end_against_true_rewards(tmp_path):
    """Besides the evaluation of one checkpoint, the training episodes of the last tenth of each run: true-reward
    PPG's 4.0 there, the arm's 2.5, random actions 1.0: (2.5 − 1) / (4 − 1)."""
    import json
    import label_efficiency as le
    (tmp_path / "metrics").mkdir()
    rows = [{"env_steps": 100 * k, "episodes": 1, "episode_return_mean": 9.0 if k < 10 else 2.0 + k - 10}
            for k in range(1, 12)]   # the last tenth (after 990 of 1100 steps): the episodes at 1000 and 1100
    (tmp_path / "metrics" / "learner.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert le.final_training_return(tmp_path) == 2.5 and le.run_diagnostics(tmp_path)["train_return_end"] == 2.5
    results = [{"arm": "true-reward", "seed": 0, "mean_return": 3.0, "train_return_end": 4.0},
               {"arm": "oracle-100-disagreement", "seed": 0, "mean_return": 2.0, "train_return_end": 2.5}]
    row = le.summarise(results, {"mean_return": 1.0}, [100])["table"]["oracle-100-disagreement"]
    assert row["train_return_end"] == 2.5 and row["normalised_train_end"] == 0.5 and row["normalised"] == 0.5


def test_label_efficiency_reports_the_reward_models_mean_step_reward_by_kind_of_event():
    import label_efficiency as le
    episodes = [{"predicted_reward_t": [0.1, 2.0, -3.0, 0.3], "true_reward_t": [0.0, 1.0, -0.1, 0.0]},
                {"predicted_reward_t": [-1.0, 0.5], "true_reward_t": [-0.2, 0.1]}]
    assert le.r_hat_by_event(episodes) == {"achievement": 2.0, "health_gain": 0.5, "health_loss": -2.0,
                                           "nothing": 0.2}
    assert le.r_hat_by_event(episodes[:1])["health_gain"] is None and le.r_hat_by_event([]) == {}
    episodes[0]["achievement_steps"], episodes[1]["achievement_steps"] = {"wake_up": [1, 3]}, {"wake_up": [0]}
    assert le.r_hat_by_event(episodes) == {"achievement": 2.0, "health_gain": 0.5, "health_loss": -2.0,
                                           "nothing": 0.2, "wake_up": 0.5, "wake_up again": 0.3}   # (2 - 1) / 2


def test_label_efficiency_plots_every_arm_done_in_the_keep_dir_not_only_this_invocations(tmp_path):
    """A second invocation (another --tag, or --arms) adds its arms to the table file and plot of the first."""
    import json
    import os
    import label_efficiency as le
    for age, name in ((200, "true-reward-s0"), (100, "oracle-1000-disagreement+lr-s0")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "arm.json").write_text(json.dumps({"arm": name[:-3], "seed": 0, "curve": [[1, 2.0]]}))
        os.utime(tmp_path / name / "arm.json", (1e9 - age, 1e9 - age))
    done = le.arms_done(tmp_path)
    assert [r["arm"] for r in done] == ["true-reward", "oracle-1000-disagreement+lr"]   # in the order they ended
    assert done[0]["reward_val_acc"] is None and done[0]["curve"] == [[1, 2.0]]       # no reward model there


def test_label_efficiency_plot_averages_each_arms_curve_over_its_seeds_where_every_seed_has_data(tmp_path):
    import label_efficiency as le
    results = [{"arm": "true-reward", "seed": 3, "teacher": "env", "curve": [[5000, 1.0], [15000, 3.0]]},
               {"arm": "oracle-1000-disagreement", "seed": 3, "teacher": "oracle", "curve": [[5120, 0.5]]},
               {"arm": "true-reward", "seed": 4, "teacher": "env", "curve": [[5000, 2.0], [10000, 5.0], [15000, 1.0],
                                                                             [20000, 9.0]]},
               {"arm": "random-free", "seed": 4, "teacher": "oracle", "curve": []}]
    curves = le.mean_curves(results)
    # seed 4's steps; seed 3 read between its points (2.0 at 10k); 20k: only seed 4 has data
    assert curves == {"true-reward": ([5000, 10000, 15000], [1.5, 3.5, 2.0], [3, 4]),
                      "oracle-1000-disagreement": ([5120], [0.5], [3])}
    le.plot(tmp_path / "p.png", results, 1.4)
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_label_efficiency_summarise_reports_only_the_seeds_asked_for(tmp_path, capsys):
    import json
    import label_efficiency as le
    (tmp_path / "random.json").write_text(json.dumps({"mean_return": 1.0}))
    for name, seed, ret in (("true-reward", 3, 3.0), ("true-reward", 4, 5.0), ("oracle-1000-disagreement", 3, 2.0),
                            ("oracle-1000-disagreement", 4, 5.0)):
        (tmp_path / f"{name}-s{seed}").mkdir()
        (tmp_path / f"{name}-s{seed}" / "arm.json").write_text(json.dumps(
            {"arm": name, "seed": seed, "teacher": "oracle", "mean_return": ret, "env_steps": 51200,
             "curve": [[1000, ret]]}))
    le.main(["--summarise", "--keep", str(tmp_path), "--seeds", "3"])
    line = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert line["ratio"] == 0.5 and line["seeds"] == [3]       # (2 − 1) / (3 − 1): seed 4's arms left out
    assert line["env_steps"] == 51200                           # the arms' steps, not --steps' default
    le.main(["--summarise", "--keep", str(tmp_path)])
    line = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert line["ratio"] == 0.833 and line["seeds"] == [3, 4]   # (3.5 − 1) / (4 − 1)
    assert (tmp_path / "return_vs_steps.png").is_file()


@pytest.mark.parametrize("argv, setting", [(["--labels", "0"], "--labels"), (["--labels", "many"], "--labels"),
                                           (["--noisy", "grumpy"], "--noisy"), (["--arms", "oracle-7-random"], "--arms"),
                                           (["--steps", "10"], "--steps"), (["--summarise"], "--summarise"),
                                           (["--summarise", "--keep", "x", "--seeds", "3,four"], "--seeds")])
def test_bad_label_efficiency_settings_fail_at_start_naming_the_setting(argv, setting, capsys):
    import label_efficiency
    with pytest.raises(SystemExit) as exit_info:
        label_efficiency.main(argv)
    assert exit_info.value.code == 2 and f"{setting} must" in capsys.readouterr().err


def test_label_efficiency_tag_names_a_variant_of_the_labelled_arms_and_shares_true_reward():
    import label_efficiency as le
    args = le.parse(["--arms", "oracle-1000-disagreement", "--tag", "small", "--set", "reward.ensemble_size=2"])
    assert [a.name for a in args.plan] == ["true-reward", "oracle-1000-disagreement+small"]
    results = [{"arm": "true-reward", "mean_return": 3.0}, {"arm": "oracle-1000-disagreement+small", "mean_return": 2.5}]
    assert le.summarise(results, {"mean_return": 1.0}, [1000], "small")["ratio"] == 0.75


def test_label_efficiency_frozen_arm_trains_ppg_on_its_source_arms_final_reward_model(tmp_path, monkeypatch):
    import label_efficiency as le
    args = le.parse(["--arms", "oracle-1000-disagreement", "--tag", "n10", "--frozen"])
    assert [a.name for a in args.plan] == ["true-reward", "oracle-1000-disagreement+n10",
                                           "oracle-1000-disagreement+n10+frozen"]
    frozen = args.plan[2]
    assert frozen.frozen_from == "oracle-1000-disagreement+n10" and not frozen.teacher
    argv = frozen.overrides(100_000)
    assert "learner.reward=model" in argv and argv[:2] == ["--labeller", "none"]   # no labels, no new training
    source = tmp_path / "oracle-1000-disagreement+n10-s3" / "reward"
    source.mkdir(parents=True)
    (source / "checkpoint.pt").write_bytes(b"ensemble")
    (source / "published_version").write_text("7")
    stale = tmp_path / "oracle-1000-disagreement+n10+frozen-s3" / "checkpoints"
    stale.mkdir(parents=True)                       # an interrupted try: its policy must not be resumed
    calls = []

    def fake_launch(*argv):
        run_dir = Path(argv[argv.index("--run-dir") + 1])
        calls.append((argv, sorted(p.name for p in run_dir.rglob("*"))))
        (run_dir / "summary.json").write_text(json.dumps({"labels_stored": 0, "env_steps": 100}))
    monkeypatch.setattr(le, "launch", fake_launch)
    monkeypatch.setattr(le, "evaluate", lambda *a: {"mean_return": 2.0, "std_return": 1.0})
    result = le.run_arm(frozen, tmp_path, 100, 3, "2", ["--set=reward.arch_kwargs={}"])
    (argv, files), = calls
    assert "--resume" in argv and "--fresh" not in argv and "--set=reward.arch_kwargs={}" in argv
    assert files == ["checkpoint.pt", "published_version", "reward"]   # only the source's reward model
    assert (tmp_path / "oracle-1000-disagreement+n10+frozen-s3" / "reward" / "checkpoint.pt").read_bytes() == \
        b"ensemble"
    assert result["arm"] == "oracle-1000-disagreement+n10+frozen" and result["teacher"] == "model"


def test_label_efficiency_evaluates_a_kept_arm_again_only_where_it_played_fewer_episodes_than_asked(tmp_path,
                                                                                                   monkeypatch):
    import label_efficiency as le
    arm = le.Arm("oracle-1000-disagreement", "oracle", 1000, "disagreement")
    run_dir = tmp_path / "oracle-1000-disagreement-s3"
    (run_dir / "eval" / "old").mkdir(parents=True)
    (run_dir / "eval" / "old" / "eval.json").write_text(json.dumps({"episodes": 20}))
    (run_dir / "arm.json").write_text(json.dumps({"arm": arm.name, "seed": 3, "mean_return": 2.0, "curve": []}))
    evaluations = []

    def fake_evaluate(*argv):
        evaluations.append(argv)
        return {"mean_return": 2.5, "std_return": 1.0, "crafter_score": 2.2}
    monkeypatch.setattr(le, "evaluate", fake_evaluate)
    monkeypatch.setattr(le, "launch", lambda *argv: pytest.fail(f"a kept arm was trained again: {argv}"))
    assert le.run_arm(arm, tmp_path, 100, 3, "20", [])["mean_return"] == 2.0   # its eval.json played 20: read
    assert not evaluations
    result = le.run_arm(arm, tmp_path, 100, 3, "100", ["--set=env.wake_memory=false"])
    assert evaluations == [("--run-dir", str(run_dir), "--episodes", "100", "--no-video", "--set=env.wake_memory=false")]
    assert (result["mean_return"], result["episodes"], result["crafter_score"]) == (2.5, 100, 2.2)
    assert json.loads((run_dir / "arm.json").read_text())["episodes"] == 100 and result["seed"] == 3
    assert le.run_arm(arm, tmp_path, 100, 3, "100", [])["episodes"] == 100 and len(evaluations) == 1
    (tmp_path / "random.json").write_text(json.dumps({"mean_return": 1.0, "episodes": 20}))
    le.main(["--summarise", "--keep", str(tmp_path), "--episodes", "100"])   # random actions: again at 100
    assert evaluations[-1][:3] == ("--random", "--episodes", "100")
    assert json.loads((tmp_path / "random.json").read_text())["mean_return"] == 2.5

def test_reward_offline_names_each_steps_events_and_weighs_achievements_against_health():
    import reward_offline as ro
    before = {"achievements": {"collect_wood": 1}, "health": 9}
    info = {"achievements": {"collect_wood": 2, "collect_sapling": 1}, "inventory": {"health": 8}}
    assert ro.step_events(before, info) == ["collect_wood (again)", "collect_sapling (first)", "health lost"]
    assert ro.step_events({"achievements": {}, "health": 8}, {"achievements": {}, "inventory": {"health": 9}}) == \
        ["health gained"]
    assert ro.step_events({"achievements": {}, "health": 9}, {"achievements": {}, "inventory": {"health": 9}}) == \
        ["nothing"]

    class Scorer:   # r̂ per step: what each frame's single pixel says
        def score_episode(self, frames):
            return frames[:, 0, 0, 0].astype(np.float32)
    frames = np.array([3, 0, 2, 1], np.uint8).reshape(4, 1, 1, 1).repeat(3, -1)
    events = [["collect_wood (first)"], ["nothing"], ["nothing"], ["health lost"]]
    table, nothing_std = ro.by_event(Scorer(), [(frames, events)])
    assert table == {"collect_wood (first)": (3.0, 1), "health lost": (1.0, 1), "nothing": (1.0, 2)}
    assert nothing_std == 1.0                       # r̂ 0 and 2 where nothing happened
    # first achievements 2 above nothing, nothing level with a health point lost: the ratio has no denominator
    assert np.isnan(ro.weighting_ratio(table))
    table["nothing"] = (0.0, 2)     # first achievements 3 above nothing, nothing 1 *below* a health point lost
    assert ro.weighting_ratio(table) == -3.0
    assert np.isnan(ro.weighting_ratio({"nothing": (0.0, 5)}))


def test_reward_offline_refuses_a_run_without_a_preference_database(tmp_path, capsys):
    import reward_offline as ro
    with pytest.raises(SystemExit, match="no preference database"):
        ro.main(["--run-dir", str(tmp_path), "--quick"])


@pytest.mark.parametrize("argv", [["--steps", "0"], ["--episodes", "0"]])
def test_bad_reward_offline_settings_fail_at_start_naming_the_setting(argv, tmp_path, capsys):
    import reward_offline as ro
    with pytest.raises(SystemExit) as exit_info:
        ro.main(["--run-dir", str(tmp_path), *argv])
    assert exit_info.value.code == 2 and "--steps and --episodes must be >= 1" in capsys.readouterr().err


def test_a_ratio_that_could_not_be_measured_prints_as_null_and_not_met(capsys):
    from _common import report
    report("x", float("nan"), 0.8)
    line = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert line["ratio"] is None and line["met"] is False
    report("x", 0.81234, 0.8)
    assert json.loads(capsys.readouterr().out) == {"bench": "x", "ratio": 0.8123, "target": 0.8, "met": True}
