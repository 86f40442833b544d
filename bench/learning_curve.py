"""Learning curve of one training recipe: validation figures at fixed step intervals of one run.

One run of ``mpf6d train`` (in this process) of a config on a dataset, for a wall-clock budget
(``train.max_minutes``) or a step budget, validating on frames held out of the training split every
``--val-every`` steps. Each validation records (all from the training validation, :class:`~mpf6d.training.validation.Validator`):

* segmentation mIoU (object classes) and the found rate (predicted mask IoU ≥ 0.5 with the visible GT
  mask, before post-processing);
* ADD(-S) < 0.1 d with ground-truth masks and with predicted masks (a lost instance is a failure);
* training throughput (instances/s and frames/s over the run, from the trainer's counters).

One lever = one run with the same data and budget; run them one at a time on idle cores:

    .venv/bin/python bench/learning_curve.py --data runs/lc_data --out runs/lc --name base --minutes 8
    .venv/bin/python bench/learning_curve.py --data runs/lc_data --out runs/lc --name bg0.1 --minutes 8 \\
        --set train.seg_background_weight=0.1
    .venv/bin/python bench/learning_curve.py --table runs/lc            # the markdown table of every run

Writes ``OUT/NAME/`` (the run folder: metrics.csv, train.log, tb/), ``OUT/NAME/curve.json`` and
``OUT/NAME/curve.png``; ``--table`` prints one row per run of ``OUT``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import time
from pathlib import Path

import torch

from mpf6d.config import load_config
from mpf6d.training.curves import plot_learning_curve
from mpf6d.training.trainer import train

CURVE_KEYS = ("val/miou", "val/found", "val/acc_gt", "val/acc_pred", "val/add_gt", "val/add_pred",
              "val/terr_gt", "val/radd_gt", "val/seg_loss", "val/elapsed_s")


def run_curve(config: str, data: Path, out: Path, name: str, minutes: float | None, steps: int | None,
              val_every: int, batch_size: int | None, overrides: list[str], seed: int) -> dict:
    """Train one recipe and return its curve (also written to ``out/name/curve.json``)."""
    run = out / name
    if run.exists():
        shutil.rmtree(run)
    sets = [f"train.val_every_steps={val_every}", "train.epochs=100000", "train.progress=false",
            f"train.seed={seed}", "train.ckpt_every=100000"]
    if minutes is not None:
        sets.append(f"train.max_minutes={minutes}")
    if steps is not None:
        sets.append(f"train.max_steps={steps}")
    if batch_size is not None:
        sets.append(f"train.batch_size={batch_size}")
    cfg = load_config(config, sets + overrides)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = train(cfg, data, run, split="train", val_split="heldout")
    wall = time.perf_counter() - t0
    points = [{"step": int(h["step"]), **{k.split("/", 1)[1]: float(h.get(k, float("nan"))) for k in CURVE_KEYS}}
              for h in res.history]
    curve = {"name": name, "config": config, "overrides": overrides, "data": str(data), "seed": seed,
             "batch_size": cfg.train.batch_size, "minutes": minutes, "steps": res.step, "wall_s": wall,
             "load_at_start": load, "machine": f"{platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads",
             "perf": res.perf, "points": points}
    (run / "curve.json").write_text(json.dumps(curve, indent=1))
    plot_learning_curve(points, run / "curve.png", f"{config} — {name}", threshold=cfg.train.accuracy_threshold)
    return curve


def table(out: Path) -> str:
    """Markdown table, one row per run folder of ``out`` with a curve.json (in order of creation)."""
    rows = ["| lever (run) | overrides | steps | min | inst/s | frames/s | mIoU | found | ADD<0.1d GT | ADD<0.1d pred | "
            "best pred (min) | mean ADD(-S) GT masks (translation / rotation alone), mm | load |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    nan = float("nan")
    for f in sorted(out.glob("*/curve.json"), key=lambda p: p.stat().st_mtime):
        c = json.loads(f.read_text())
        last = c["points"][-1] if c["points"] else {}
        best = max(c["points"], key=lambda p: p["acc_pred"]) if c["points"] else {}
        perf = c.get("perf", {})
        rows.append(
            f"| {c['name']} | {' '.join(c['overrides']) or '—'} | {c['steps']} | {c['wall_s'] / 60:.1f} | "
            f"{perf.get('instances_per_s', float('nan')):.1f} | {perf.get('samples_per_s', float('nan')):.2f} | "
            f"{last.get('miou', float('nan')):.3f} | {last.get('found', 0) * 100:.1f}% | "
            f"{last.get('acc_gt', 0) * 100:.1f}% | {last.get('acc_pred', 0) * 100:.1f}% | "
            f"{best.get('acc_pred', 0) * 100:.1f}% ({best.get('elapsed_s', 0) / 60:.1f}) | "
            f"{last.get('add_gt', nan) * 1e3:.1f} ({last.get('terr_gt', nan) * 1e3:.1f} / "
            f"{last.get('radd_gt', nan) * 1e3:.1f}) | {c.get('load_at_start', nan):.1f} |")
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, help="BOP dataset with a train split (validation: held-out frames)")
    p.add_argument("--out", type=Path, required=True, help="folder of the runs (one sub-folder per --name)")
    p.add_argument("--name", help="the run's name (the lever it tests)")
    p.add_argument("--config", default="small")
    p.add_argument("--minutes", type=float, help="wall-clock budget (train.max_minutes)")
    p.add_argument("--steps", type=int, help="step budget (train.max_steps)")
    p.add_argument("--val-every", type=int, default=50, help="validate every this many steps")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="overrides", nargs="*", default=[], help="the lever: config overrides")
    p.add_argument("--table", action="store_true", help="print the table of the runs in --out and stop")
    a = p.parse_args()
    if a.table:
        print(table(a.out))
        return
    if a.data is None or a.name is None or (a.minutes is None and a.steps is None):
        p.error("--data, --name and --minutes or --steps are needed to run a curve")
    c = run_curve(a.config, a.data, a.out, a.name, a.minutes, a.steps, a.val_every, a.batch_size, a.overrides,
                  a.seed)
    for pt in c["points"]:
        print(f"step {pt['step']:5d} {pt['elapsed_s'] / 60:5.1f} min: mIoU {pt['miou']:.3f} found "
              f"{pt['found'] * 100:5.1f}% ADD<0.1d GT {pt['acc_gt'] * 100:5.1f}% pred {pt['acc_pred'] * 100:5.1f}%")
    print(f"{c['name']}: {c['steps']} steps in {c['wall_s'] / 60:.1f} min, "
          f"{c['perf'].get('instances_per_s', float('nan')):.1f} instances/s, "
          f"{c['perf'].get('samples_per_s', float('nan')):.2f} frames/s; {a.out / c['name'] / 'curve.png'}")


if __name__ == "__main__":
    main()
