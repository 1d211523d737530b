"""Shared bits of the benchmarks: the JSON result line and making the repo importable."""
from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def report(bench: str, ratio: float, target: float | None, higher_is_better: bool = True, **details) -> dict:
    """Print one result line: {"bench", "ratio", "target", "met", ...details}."""
    line = {"bench": bench, "ratio": round(float(ratio), 4), "target": target}
    if target is not None:
        line["met"] = bool(ratio >= target if higher_is_better else ratio <= target)
    line.update(details)
    print(json.dumps(line), flush=True)
    return line
