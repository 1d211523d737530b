"""``launch.py bc --search``: a two-trial random search on tiny Crafter-format demonstrations, scored on the
validation split; results table, best config, resume, and bad search settings."""
from __future__ import annotations

import json

import pytest

from common.config import BCConfig, ConfigError
from learner.bc_search import SPACE, parse_space, trial_config, trial_values
from tests.test_bc_train import colour_demos, run_bc

SMALL = "--search-space=batch_size=2|4,lr=1e-4:1e-2"


def test_trial_values_are_fixed_by_seed_and_index_and_stay_in_the_space():
    space = parse_space("batch_size=2|4,lr=1e-4:1e-2")
    first = [trial_values(space, 3, k) for k in range(5)]
    assert first == [trial_values(space, 3, k) for k in range(5)]         # a resumed search draws the same
    assert first != [trial_values(space, 4, k) for k in range(5)]
    for v in first:
        assert v["batch_size"] in (2, 4) and 1e-4 <= v["lr"] <= 1e-2 and 1e-4 <= v["weight_decay"] <= 1e-1
        assert v["kl_weight"] in (0.0, 0.1, 0.5, 1.0) and v["freeze"] in (False, True)
        cfg = trial_config(BCConfig(), v, batches=7)
        assert cfg.max_batches == 7 and cfg.batch_size == v["batch_size"] and cfg.freeze == v["freeze"]
    assert [p.name for p in SPACE] == ["lr", "weight_decay", "kl_weight", "batch_size", "freeze"]
    with pytest.raises(ConfigError, match="momentum"):
        parse_space("momentum=0.9")
    with pytest.raises(ConfigError, match="LOW"):
        parse_space("lr=1e-2:1e-4")
    with pytest.raises(ConfigError, match="freeze"):
        parse_space("freeze=maybe")


def test_two_trial_search_writes_table_and_best_config_and_resumes(tmp_path, capsys):
    colour_demos(tmp_path / "d", 5, 12)
    out = tmp_path / "out"
    assert run_bc(tmp_path, tmp_path / "d", out, "--search", "2", "--trial-batches", "2", SMALL) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    folder = out / "search"
    rows = [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()]
    assert summary["trials"] == 2 and [r["trial"] for r in rows] == [0, 1]
    assert rows[0]["values"] != rows[1]["values"]
    for r in rows:
        assert r["batches"] == 2 and r["bc"]["max_batches"] == 2                 # each trial bounded in batches
        assert r["bc"]["batch_size"] == r["values"]["batch_size"] and r["bc"]["lr"] == r["values"]["lr"]
        assert r["val_nll"] > 0 and (folder / f"trial-{r['trial']:03d}" / "metrics" / "bc.jsonl").is_file()
    best = min(rows, key=lambda r: r["val_nll"])
    best_json = json.loads((folder / "best.json").read_text())
    assert best_json["trial"] == summary["best_trial"] == best["trial"] and best_json["bc"] == best["bc"]
    import tomllib
    best_toml = tomllib.loads((folder / "best.toml").read_text())["bc"]
    assert best_toml["lr"] == best["values"]["lr"] and best_toml["batch_size"] == best["values"]["batch_size"]
    table = (folder / "results.tsv").read_text().splitlines()
    assert table[0].split("\t")[:6] == ["trial", "lr", "weight_decay", "kl_weight", "batch_size", "freeze"]
    assert len(table) == 3 and table[1].split("\t")[0] == str(best["trial"])    # best first
    # again without --resume: refused, nothing lost
    assert run_bc(tmp_path, tmp_path / "d", out, "--search", "3", "--trial-batches", "2", SMALL) == 2
    assert "--resume" in capsys.readouterr().err
    # resumed: only trial 2 runs, the finished ones are kept as they were
    assert run_bc(tmp_path, tmp_path / "d", out, "--search", "3", "--trial-batches", "2", SMALL, "--resume") == 0
    capsys.readouterr()
    again = [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()]
    assert [r["trial"] for r in again] == [0, 1, 2] and again[:2] == rows
    assert again[2]["values"] == trial_values(parse_space("batch_size=2|4,lr=1e-4:1e-2"), 0, 2)


def test_bad_search_flags_fail_at_start(tmp_path, capsys):
    colour_demos(tmp_path / "d", 2, 8)
    assert run_bc(tmp_path, tmp_path / "d", tmp_path / "o", "--search", "0") == 2
    assert "--search" in capsys.readouterr().err
    assert run_bc(tmp_path, tmp_path / "d", tmp_path / "o", "--search", "2", "--search-space=lr=fast") == 2
    assert "--search-space" in capsys.readouterr().err
