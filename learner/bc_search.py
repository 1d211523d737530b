"""``launch.py bc --search N``: random search over BC hyperparameters with the validation split (thesis §3.2).

The thesis tuned BC twice by random search: 2000 batches per trial over a broad learning-rate range, then
15 trials of 5000 batches in a narrowed space, picking the lowest validation loss (table 3.1). Here each trial
starts from the same initial policy, trains at most ``--trial-batches`` batches (``bc.max_batches``) with
``BCTrainer`` and is scored by its final validation NLL on the held-out episodes — NLL, not NLL + λ·KL, since
λ itself is searched and a loss with λ in it would favour small λ.

The space (``SPACE``): learning rate and weight decay log-uniform, λ, batch size and frozen layers (``bc.freeze``:
only the π head and last layer train) from lists. ``--search-space 'lr=1e-6:1e-4,batch_size=8|16'`` replaces
ranges or choices. Trial k's values depend only on ``--search-seed`` and k, so a resumed search draws the same
trials: ``<out>/search/results.jsonl`` has one line per finished trial and is read back with ``--resume``; an
interrupted trial continues from its own checkpoint (``<out>/search/trial-KKK/checkpoint``). After each trial
``results.tsv`` (the table, best first) and ``best.json`` (the best trial's bc settings) are rewritten; at the end
``best.toml`` is the whole config with the best trial's ``[bc]`` (and the run's own ``bc.max_batches``), for
``launch.py bc --config <out>/search/best.toml``.
"""
from __future__ import annotations

import copy
import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from common.config import BCConfig, ConfigError, dump_toml


@dataclass(frozen=True)
class Param:
    name: str                       # a BCConfig field
    low: float = 0.0                # log-uniform range (when choices is empty)
    high: float = 0.0
    choices: tuple = ()

    def draw(self, rng: np.random.Generator):
        if self.choices:
            return self.choices[int(rng.integers(len(self.choices)))]
        return float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))


# thesis §3.2: lr 1e-3 and 1e-4 were too large for the 71M foundation model; table 3.1 is lr 1e-6, wd 0.01,
# batch 32, λ 0.5; its best run froze all but the π head and last layer
SPACE = (Param("lr", 1e-7, 1e-3), Param("weight_decay", 1e-4, 1e-1), Param("kl_weight", choices=(0.0, 0.1, 0.5, 1.0)),
         Param("batch_size", choices=(8, 16, 32)), Param("freeze", choices=(False, True)))


def parse_space(text: str, base: tuple[Param, ...] = SPACE) -> tuple[Param, ...]:
    """``name=low:high`` (log-uniform) or ``name=a|b|c`` (choices) for names of the space; ConfigError if bad."""
    space = {p.name: p for p in base}
    types = {"lr": float, "weight_decay": float, "kl_weight": float, "batch_size": int, "freeze": _bool}
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in space:
            raise ConfigError(f"--search-space {item!r}: expected NAME=LOW:HIGH or NAME=A|B with NAME one of "
                              f"{', '.join(space)}")
        try:
            if ":" in value:
                low, high = (float(v) for v in value.split(":"))
                if not 0 < low <= high or name in ("batch_size", "freeze"):
                    raise ValueError("a range needs 0 < LOW ≤ HIGH and a real-valued setting")
                space[name] = Param(name, low, high)
            else:
                space[name] = Param(name, choices=tuple(types[name](v) for v in value.split("|")))
        except ValueError as exc:
            raise ConfigError(f"--search-space {item!r}: {exc}") from None
    return tuple(space.values())


def _bool(text: str) -> bool:
    if text.lower() not in ("true", "false", "1", "0"):
        raise ValueError(f"{text!r} is not true/false")
    return text.lower() in ("true", "1")


def trial_values(space: tuple[Param, ...], seed: int, trial: int) -> dict:
    """Trial ``trial``'s values: a generator of its own, so trial k is the same however many ran before."""
    rng = np.random.default_rng([seed, trial])
    return {p.name: p.draw(rng) for p in space}


def trial_config(base: BCConfig, values: dict, batches: int) -> BCConfig:
    cfg = replace(base, **values, max_batches=batches)
    cfg.validate()
    return cfg


def read_results(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ConfigError(f"{path}:{number}: unreadable search result ({exc}); fix or remove it") from None
    return rows


def write_table(folder: Path, rows: list[dict], space: tuple[Param, ...]) -> dict | None:
    """``results.tsv`` (best first) and ``best.json``; returns the best row (lowest final validation NLL)."""
    ranked = sorted(rows, key=lambda r: (r["val_nll"] is None or not math.isfinite(r["val_nll"]), r["val_nll"] or 0))
    names = [p.name for p in space]
    lines = ["\t".join(["trial", *names, "val_nll", "val_nll_first", "batches", "seconds"])]
    for r in ranked:
        lines.append("\t".join([str(r["trial"]), *(f"{r['values'][n]:.3g}" if isinstance(r["values"][n], float)
                                                   else str(r["values"][n]) for n in names),
                                _fmt(r["val_nll"]), _fmt(r["val_nll_first"]), str(r["batches"]),
                                f"{r['seconds']:.1f}"]))
    (folder / "results.tsv").write_text("\n".join(lines) + "\n")
    best = ranked[0] if ranked else None
    if best is not None:
        (folder / "best.json").write_text(json.dumps({"trial": best["trial"], "val_nll": best["val_nll"],
                                                      "bc": best["bc"]}, indent=1))
    return best


def _fmt(value) -> str:
    return f"{value:.5f}" if isinstance(value, (int, float)) else "n/a"


def run_search(policy, reference, cfg, out: Path, train, val, spec, trials: int, trial_batches: int, seed: int,
               space: tuple[Param, ...], resume: bool, device: str, progress_bar: bool) -> dict:
    """Run (or continue) the search; returns the summary printed by ``launch.py bc --search``."""
    import torch
    from learner.bc_train import BCTrainer

    folder = out / "search"
    folder.mkdir(parents=True, exist_ok=True)
    results_path = folder / "results.jsonl"
    if results_path.is_file() and not resume:
        raise ConfigError(f"{results_path} exists: pass --resume to continue that search, or another --out")
    rows = read_results(results_path)
    done = {r["trial"] for r in rows}
    start_state = copy.deepcopy(policy.state_dict())
    for trial in range(trials):
        if trial in done:
            continue
        values = trial_values(space, seed, trial)
        trial_cfg = trial_config(cfg.bc, values, trial_batches)
        policy.load_state_dict(start_state)
        trainer = BCTrainer(copy.deepcopy(policy), reference, trial_cfg, folder / f"trial-{trial:03d}",
                            device=device, progress_bar=progress_bar)
        if resume:
            trainer.load_checkpoint()
        try:
            summary = trainer.fit(train, val, spec)
        finally:
            trainer.close()
        row = {"trial": trial, "values": values, "val_nll": summary["val_nll_final"],
               "val_nll_first": summary["val_nll_first"], "batches": summary["batches"],
               "seconds": summary["seconds"], "bc": asdict(trial_cfg)}
        with open(results_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        rows.append(row)
        write_table(folder, rows, space)
        del trainer
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
    best = write_table(folder, rows, space)
    if best is not None:   # a config file to train with: the best trial's settings, the run's own length
        best_cfg = copy.deepcopy(cfg)
        best_cfg.bc = replace(BCConfig(**best["bc"]), max_batches=cfg.bc.max_batches)
        (folder / "best.toml").write_text(dump_toml(best_cfg))
    return {"bc_search": str(folder), "trials": len(rows), "trial_batches": trial_batches,
            "best_trial": best["trial"] if best else None, "best_val_nll": best["val_nll"] if best else None,
            "best": best["values"] if best else None}
