"""Loss curves of a run as a PNG, from its `metrics.jsonl` (what a person looks at first)."""
from __future__ import annotations

import json
from pathlib import Path

from slamformer.core.io import atomic_path


def read_metrics(path: str | Path) -> list[dict]:
    """The JSON lines of a metrics file (a line cut short by a kill is ignored)."""
    records = []
    path = Path(path)
    if not path.is_file():
        return records
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def ema(values: list[float], decay: float) -> list[float]:
    """Exponential moving average with bias correction (the first value is not pulled to 0)."""
    out, acc, weight = [], 0.0, 0.0
    for v in values:
        acc = decay * acc + (1 - decay) * v
        weight = decay * weight + (1 - decay)
        out.append(acc / weight)
    return out


def write_loss_curve(metrics_path: str | Path, png_path: str | Path, title: str = "") -> Path | None:
    """Training total and per-mode losses against the step (log scale), validation totals as
    markers. Returns the PNG path, or None when there is nothing to draw."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    # (a logged window whose every step was skipped as non-finite has no losses)
    train = [r for r in records if r.get("kind") == "train" and "loss/total" in r]
    val = [r for r in records if r.get("kind") == "val" and "val/total" in r]
    if not train:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    steps = [r["step"] for r in train]
    total = [r["loss/total"] for r in train]
    axes[0].plot(steps, total, label="total (train)", color="k", alpha=0.35)
    if len(total) >= 5:  # the trend through the batch-to-batch noise
        axes[0].plot(steps, ema(total, 0.8), label="total (train, moving average)", color="k")
    for mode, colour in (("causal", "tab:blue"), ("mixed", "tab:orange"), ("full", "tab:green")):
        key = f"loss/{mode}/loss"
        if key in train[0]:
            axes[0].plot(steps, [r[key] for r in train], label=f"{mode} (train)", color=colour, alpha=0.7)
    if val:
        axes[0].plot([r["step"] for r in val], [r["val/total"] for r in val], "o--", color="tab:red",
                     label="total (validation)")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("loss")
    axes[0].legend(fontsize=8)
    axes[0].grid(alpha=0.3)
    for term, colour in (("camera", "tab:purple"), ("depth", "tab:brown"), ("pointmap", "tab:cyan")):
        key = f"loss/full/{term}"
        if key in train[0]:
            axes[1].plot(steps, [r[key] for r in train], label=f"full-mode {term} (unweighted)", color=colour)
    axes[1].set_yscale("log")
    axes[1].set_xlabel("step")
    axes[1].legend(fontsize=8)
    axes[1].grid(alpha=0.3)
    fig.suptitle(title or str(Path(metrics_path).parent))
    # Fixed margins, not tight_layout: its text measuring of the log axes' ticks took ~0.4 s, and
    # the curve is rewritten at every checkpoint (most of a short run's time, e.g. the tests')
    fig.subplots_adjust(left=0.07, right=0.985, bottom=0.12, top=0.89, wspace=0.16)
    png_path = Path(png_path)
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
    return png_path
