"""Learning curves of a run: the validation figures of ``metrics.csv`` against training time, as a PNG.

Used by the demo's report and by ``bench/learning_curve.py``. The figures are those of
:class:`mpf6d.training.validation.Validator`: segmentation mIoU, the found rate (predicted mask IoU
≥ 0.5 with the visible GT mask) and ADD(-S) < 0.1 d with ground-truth and with predicted masks (and after
the depth refinement, where the run's config runs it).
"""
from __future__ import annotations

from pathlib import Path

from mpf6d.training.run_log import read_metrics

#: (key in a validation point, legend) of the curves drawn; ``{d}``: the run's ``train.accuracy_threshold``
CURVES = (("miou", "val mIoU"), ("found", "found (mask IoU ≥ 0.5)"), ("acc_gt", "ADD(-S) < {d}d, GT masks"),
          ("acc_pred", "ADD(-S) < {d}d, predicted masks"), ("acc_pred_icp", "ADD(-S) < {d}d, predicted masks + ICP"))


def run_accuracy_threshold(run_dir: str | Path) -> float:
    """The run's ``train.accuracy_threshold`` (× diameter) from its ``config.yaml``; 0.1 without one."""
    import yaml

    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        return 0.1
    doc = yaml.safe_load(path.read_text()) or {}
    return float((doc.get("train") or {}).get("accuracy_threshold", 0.1))


def validation_points(run_dir: str | Path) -> list[dict]:
    """One dict per validation of the run, in step order: ``step`` and every ``val/<key>`` as ``<key>``."""
    by_step: dict[int, dict] = {}
    for row in read_metrics(run_dir):
        if row["name"].startswith("val/"):
            by_step.setdefault(row["step"], {"step": row["step"]})[row["name"][4:]] = row["value"]
    return [by_step[k] for k in sorted(by_step)]


def plot_learning_curve(points: list[dict], path: str | Path, title: str = "", threshold: float = 0.1) -> Path:
    """PNG of the :data:`CURVES` against training minutes (``elapsed_s``; steps when it is missing);
    ``threshold``: the run's ``train.accuracy_threshold`` (× diameter), for the legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    timed = all("elapsed_s" in p for p in points)
    x = [p["elapsed_s"] / 60 if timed else p["step"] for p in points]
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    for key, label in CURVES:
        if any(key in p for p in points):
            ax.plot(x, [p.get(key, float("nan")) for p in points], marker="o", ms=3,
                    label=label.format(d=f"{threshold:g}"))
    ax.set_xlabel("training minutes (validations left out)" if timed else "optimiser steps")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
