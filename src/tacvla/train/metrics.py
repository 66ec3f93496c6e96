"""Training metrics: one JSON object per logged step in `metrics.jsonl`, and the loss curve
drawn from it at the end."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any


class MetricsLog:
    """Append-only JSONL of `{"step", "loss", ...}` records.

    On resume, records past the checkpoint's step are dropped first: they were logged by the
    interrupted run and are about to be recomputed."""

    def __init__(self, path: Path, resume_step: int):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        kept = [r for r in read_metrics(path) if r["step"] <= resume_step] if resume_step else []
        path.write_text("".join(json.dumps(r) + "\n" for r in kept))

    def write(self, record: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """Every record in a metrics JSONL file (empty when the file does not exist); a last
    line torn by a kill is skipped."""
    if not path.is_file():
        return []
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    records = [json.loads(line) for line in lines[:-1]]
    with contextlib.suppress(json.JSONDecodeError):
        records += [json.loads(line) for line in lines[-1:]]
    return records


def plot_loss_curve(metrics_path: Path, png_path: Path, title: str) -> Path:
    """Training loss against step (log scale) from `metrics_path`, saved as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([r["step"] for r in records], [r["loss"] for r in records], lw=1.2)
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    if records and min(r["loss"] for r in records) > 0:
        ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
    return png_path
