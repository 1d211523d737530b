"""The thesis' figure 4.2: predicted reward over an episode, demonstration (left) vs agent (right), as PNG.

In the thesis the panels showed a predictor biased to negative rewards; with normalisation and eval-mode
scoring the same plot shows whether the model ranks demonstrations above the agent.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_reward_over_episode(scorer, agent_frames_thwc: np.ndarray, path: str | Path,
                             demo_frames_thwc: np.ndarray | None = None, title: str = "",
                             agent_label: str = "agent") -> Path:
    """Write the figure to ``path`` (PNG) and return it; without a demonstration only the agent panel."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(agent_label, agent_frames_thwc)]
    if demo_frames_thwc is not None and len(demo_frames_thwc):
        panels.insert(0, ("expert demonstration", demo_frames_thwc))
    rewards = [scorer.score_episode(frames) for _, frames in panels]
    lo = min(float(r.min()) for r in rewards)
    hi = max(float(r.max()) for r in rewards)
    pad = 0.05 * (hi - lo + 1e-6)
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 3.6), squeeze=False)
    for ax, (name, _), r in zip(axes[0], panels, rewards):
        ax.plot(np.arange(len(r)), r, lw=1.0)
        ax.axhline(0.0, color="grey", lw=0.6, ls="--")
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_xlabel("step")
        ax.set_ylabel("predicted reward (normalised)")
        ax.set_title(f"{name}: mean {r.mean():+.3f}")
    fig.suptitle(title or f"predicted reward over an episode (reward version {getattr(scorer, 'version', '?')})")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
