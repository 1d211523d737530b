"""bc_memory: peak RSS of ``launch.py bc`` with its default batch (32 lanes × 64 frames at 128×128), per frame.

Writes a two-episode BASALT-format folder (640×360 mp4v + contractor jsonl, as ``bc_loader``) and a small
VPT ``.model`` (impala 16,32,32 ×1, hidsize 256, 2 blocks: the family at VPT's input size), then runs
``launch.py bc`` with the defaults as a subprocess and reads its peak RSS (``ru_maxrss`` of the child; the
decoding workers are separate processes and not in it). One JSON line:

    {"bench": "bc_memory", "peak_rss_gb": 3.1, "frames_per_batch": 2048, "rss_mb_per_frame": 1.5, ...}

``--set KEY=VALUE`` passes settings through (e.g. ``--set bc.micro_batch=32`` for the whole batch at once, the
old behaviour: ~19 GB). ``--quick`` writes shorter episodes (one training batch either way).
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402
from bc_loader import write_basalt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def write_small_vpt(path: Path) -> None:
    from common.config import PolicyConfig
    from common.models.factory import small_policy_kwargs
    from common.models.vpt_files import ModelSpec, write_model_file
    kwargs = small_policy_kwargs(PolicyConfig(img_size=128, impala_chans=[16, 32, 32], hidsize=256, n_blocks=2))
    write_model_file(path, ModelSpec(kwargs, {"temperature": 1.0}, {"buttons": 8641, "camera": 121}))


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="shorter episodes")
    parser.add_argument("--set", action="append", default=[], help="a bc setting passed to launch.py bc")
    args = parser.parse_args(argv)
    length = 80 if args.quick else 400
    with tempfile.TemporaryDirectory() as tmp:
        data, model, out = Path(tmp) / "data", Path(tmp) / "small.model", Path(tmp) / "out"
        data.mkdir()
        write_basalt(data, 2, length)
        write_small_vpt(model)
        cmd = [sys.executable, str(ROOT / "launch.py"), "bc", "--model", str(model), "--data", str(data),
               "--out", str(out), "--device", "cpu", "--no-progress", *[f"--set={s}" for s in args.set]]
        start = time.monotonic()
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        seconds = time.monotonic() - start
        peak_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20    # KiB -> GiB
        lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
        summary = json.loads(lines[-1]) if lines else {}
        cfg_lines = (out / "config.bc.toml").read_text() if (out / "config.bc.toml").exists() else ""
    batch_size, seq_len = _setting(cfg_lines, "batch_size", 32), _setting(cfg_lines, "seq_len", 64)
    frames = batch_size * seq_len
    report("bc_memory", round(peak_gb * 1024 / frames, 3), None, unit="MB peak RSS per frame of batch",
           completed=proc.returncode == 0, returncode=proc.returncode, peak_rss_gb=round(peak_gb, 2),
           frames_per_batch=frames, batch_size=batch_size, seq_len=seq_len,
           micro_batch=summary.get("micro_batch"), activation_gb_per_lane=summary.get("activation_gb_per_lane"),
           batches=summary.get("batches"), seconds=round(seconds, 1), settings=args.set,
           stderr_tail=proc.stderr[-600:] if proc.returncode else "")
    return 0


def _setting(toml_text: str, key: str, default: int) -> int:
    section = toml_text.split("[bc]", 1)[-1]
    for line in section.splitlines():
        if line.split("=")[0].strip() == key:
            return int(line.split("=", 1)[1])
    return default


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
