"""Shared bits of the benchmarks: the JSON result line and making the repo importable."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def report(bench: str, ratio: float, target: float | None, higher_is_better: bool = True, **details) -> dict:
    """Print one result line: {"bench", "ratio", "target", "met", ...details}; a ratio that could not be measured
    (nan: e.g. the arm it compares was not run) is null and not met, so the line stays strict JSON."""
    measured = math.isfinite(float(ratio))
    line = {"bench": bench, "ratio": round(float(ratio), 4) if measured else None, "target": target}
    if target is not None:
        line["met"] = measured and bool(ratio >= target if higher_is_better else ratio <= target)
    line.update(details)
    print(json.dumps(line), flush=True)
    return line


def launch(*args: str, timeout: float | None = None) -> str:
    """Run ``python launch.py ARGS`` from the repo root; its stdout (raises on a non-zero exit)."""
    import subprocess
    done = subprocess.run([sys.executable, str(ROOT / "launch.py"), *args], check=True, stdout=subprocess.PIPE,
                          stderr=subprocess.DEVNULL, text=True, cwd=ROOT, timeout=timeout)
    return done.stdout


def evaluate(*args: str) -> dict:
    """``launch.py eval ARGS``'s JSON line (mean_return, std_return, returns, ...)."""
    return json.loads(launch("eval", *args).strip().splitlines()[-1])
