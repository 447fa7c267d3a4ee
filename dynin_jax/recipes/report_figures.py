"""Figures of the recipe's results page: loss curves, success per suite, success versus training updates, and
frame strips of rollout videos (every k-th frame of an episode side by side)."""

from __future__ import annotations

import numpy as np

from dynin_jax.eval.video import read_video

OBJECTIVES = ("po", "wm", "gp", "tu")


def pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_curves(rows: list[dict], path: str) -> str | None:
    """PNG of the loss per objective (and the mixture loss) over optimizer steps."""
    keys = [k for k in ("loss", *(f"{o}/loss" for o in OBJECTIVES)) if any(k in r for r in rows)]
    if not keys:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for k in keys:
        pts = [(r["step"], r[k]) for r in rows if k in r]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], label=k.replace("/loss", "") if k != "loss" else
                "mixture (eq. stage1_loss)", lw=1.5 if k == "loss" else 1.0)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("masked-diffusion loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_success(table: list[dict], suites: list[str], path: str) -> str | None:
    if not table:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(6, 1.4 * len(suites) + 2), 4), dpi=110)
    w = 0.8 / len(table)
    x = np.arange(len(suites) + 1)
    for i, row in enumerate(table):
        vals = [100 * (row["per_suite"].get(s) or 0.0) for s in suites] + [100 * (row["macro"] or 0.0)]
        ax.bar(x + i * w - 0.4 + w / 2, vals, w, label=row["name"])
    ax.set_xticks(x, suites + ["macro"])
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_success_curve(points: list[tuple[int, float, int]], path: str, label: str) -> str | None:
    """points: (training update, success in [0, 1], episodes) of one composition/decode at several checkpoints."""
    if len(points) < 2:
        return None
    plt = pyplot()
    pts = sorted(points)
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
    ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], "o-", label=label)
    for step, s, n in pts:
        ax.annotate(f"{100 * s:.0f}% ({n} ep.)", (step, 100 * s), textcoords="offset points", xytext=(0, 6),
                    ha="center", fontsize=7)
    ax.set_xlabel("optimizer updates")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def frame_strip(video: str, path: str, *, every: int = 20, max_frames: int = 10) -> str:
    """PNG with every `every`-th frame of a rollout video (and its last), left to right."""
    frames = read_video(video)
    idx = list(range(0, len(frames), every))[: max_frames - 1] + [len(frames) - 1]
    strip = np.concatenate([frames[i] for i in idx], axis=1)
    from PIL import Image
    Image.fromarray(strip).save(path)
    return path
