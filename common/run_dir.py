"""What a run directory holds, so that ``launch.py all`` never silently mixes two runs in one.

A run directory is *used* once a service wrote state there that a later run would pick up: the learner's
checkpoints and published version, the reward model's checkpoint, the preference database. A second
``launch.py all`` there must say which it wants: ``--resume`` (continue that run) or ``--fresh`` (start
over; the old run's files are moved to ``previous/<UTC time>/``, nothing is deleted).
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

# written by a run and picked up by the next one in the same directory
STATE_ENTRIES = ("learner_published_version", "checkpoints", "reward", "preference")
# everything HPPG writes there (only these are moved: a run dir may sit among the user's own files)
RUN_ENTRIES = STATE_ENTRIES + ("metrics", "tensorboard", "logs", "summary.json", ".learner_published_version.tmp")
PREVIOUS = "previous"


class RunDirInUse(RuntimeError):
    """The run directory holds a run and neither --resume nor --fresh was given."""


def state_found(run_dir: str | Path) -> list[str]:
    """The state entries present in ``run_dir`` (empty folders do not count)."""
    run_dir = Path(run_dir)
    found = []
    for name in STATE_ENTRIES:
        path = run_dir / name
        if path.is_file() or (path.is_dir() and any(path.iterdir())):
            found.append(name)
    return found


def check_run_dir(run_dir: str | Path, resume: bool, fresh: bool) -> Path | None:
    """Refuse a used ``run_dir`` without ``resume`` or ``fresh``; with ``fresh`` move its run away.

    Returns where the previous run went (``fresh`` and a used dir), else None.
    """
    if resume and fresh:
        raise RunDirInUse("--resume and --fresh contradict each other: give one")
    found = state_found(run_dir)
    if not found or resume:
        return None
    if not fresh:
        raise RunDirInUse(f"{run_dir} already holds a run ({', '.join(found)}). Give --resume to continue it, "
                          f"or --fresh to start a new run there (the old files move to {Path(run_dir) / PREVIOUS}/), "
                          f"or choose another --run-dir")
    return move_previous_run(run_dir)


def move_previous_run(run_dir: str | Path) -> Path:
    """Move what HPPG wrote in ``run_dir`` (see RUN_ENTRIES, plus ``config*.toml``) to ``previous/<UTC time>/``."""
    run_dir = Path(run_dir)
    target = run_dir / PREVIOUS / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    suffix = 1
    while target.exists():
        target = target.with_name(f"{target.name.split('.')[0]}.{suffix}")
        suffix += 1
    target.mkdir(parents=True)
    entries = [run_dir / name for name in RUN_ENTRIES] + sorted(run_dir.glob("config*.toml"))
    for path in entries:
        if path.exists():
            shutil.move(str(path), str(target / path.name))
    return target
