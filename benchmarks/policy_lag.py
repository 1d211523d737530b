"""policy_lag: median and p99 policy lag (in versions) of the chunks the learner trained on in
``launch.py all`` on Crafter (synthetic labeller), from the per-iteration ``lags`` in the learner's
metrics; the chunks dropped for being older than ``learner.max_policy_lag`` are reported beside it.

    python benchmarks/policy_lag.py [--quick]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _systems import SMALL, run_all  # noqa: E402

TARGET_MEDIAN = 1.0


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="one 4-minute run instead of 10 minutes")
    parser.add_argument("--seconds", type=float, default=None, help="wall-clock budget of the run")
    parser.add_argument("--keep", default="", help="keep the run directory under this folder")
    args = parser.parse_args(argv)
    seconds = args.seconds or (240.0 if args.quick else 600.0)
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="hppg-policy-lag-"))
    base.mkdir(parents=True, exist_ok=True)
    run = run_all(base / "lag", seconds, SMALL, "synthetic")
    lags = [lag for line in run["lines"] for lag in line.get("lags", [])]
    last = run["lines"][-1] if run["lines"] else {}
    median = float(np.median(lags)) if lags else None
    print(json.dumps({
        "bench": "policy_lag", "median": median, "p99": float(np.percentile(lags, 99)) if lags else None,
        "target": f"median <= {TARGET_MEDIAN:g}", "met": median is not None and median <= TARGET_MEDIAN,
        "chunks_trained": len(lags), "chunks_dropped_stale": last.get("chunks_stale_dropped"),
        "lag_histogram": last.get("lag_histogram"), "dropped_lag_histogram": last.get("dropped_lag_histogram"),
        "iterations": len(run["lines"]), "seconds": seconds, "quick": args.quick, "run_dir": str(base / "lag")}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
