"""The main job end to end on the embedded default objects (``make demo``).

Synthetic data → train the ``small`` config → evaluate it on held-out test frames (LineMOD protocol) →
report with tables, curves and overlays; then the shipped checkpoint on the same test frames. Every step
is one of the ``mpf6d`` subcommands a user would run, with the same arguments (printed as it goes), so
the demo is also a worked example: run ``python -m mpf6d.demo --help`` for its knobs.

Held-out frames: the test split is rendered from the synth's test seed stream, which the train split
never uses, and the shipped checkpoint was trained on data rendered with another master seed
(``SHIPPED_TRAIN_SEED``), so none of the evaluated frames was seen in training.
"""
from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "checkpoints" / "demo_small.pt"
SHIPPED_TRAIN_SEED = 100  # master seed of the data the shipped checkpoint was trained on (docs/benchmarks.md)


@dataclass
class DemoSettings:
    """The demo's budget: sized so that ``make demo`` fits 20 minutes on 2 CPU cores, setup included."""

    out: Path
    seed: int = 1
    train_frames: int = 1200
    test_frames: int = 40
    objects_per_frame: str = "2-4"
    train_steps: int = 1150  # `small`'s channels-last steps in the time 1,000 took before (docs/benchmarks.md)
    epochs: int = 100  # the step budget ends the run (about 8 epochs of batch 8)
    # the learning curve's points: every other epoch and the end (5 validations of ~20 s instead of 9);
    # validation draws from its own generators, so the training is the same step for step
    val_every: int = 2
    config: str = "small"


def _mpf6d(*args: str) -> list[str]:
    return [sys.executable, "-m", "mpf6d", *args]


def _run(cmd: list[str], what: str, log: Path) -> float:
    """Run one step, echoing the command; its output goes to the terminal and to ``log``."""
    shown = " ".join(shlex.quote(c) for c in (["mpf6d"] + cmd[3:] if cmd[:3] == _mpf6d() else cmd))
    print(f"\n== {what}\n$ {shown}", flush=True)
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"$ {shown}\n")
        f.flush()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        assert proc.stdout is not None
        for line in proc.stdout:
            sys.stdout.write(line)
            f.write(line)
        rc = proc.wait()
    if rc != 0:
        print(f"mpf6d demo: step '{what}' failed (exit {rc}); its output is in {log}", file=sys.stderr)
        raise SystemExit(rc)
    return time.perf_counter() - t0


def _mm(metres: float | None) -> str:
    """A mean distance of metrics.json (metres; null when nothing was found) in mm."""
    return "n/a (nothing found)" if metres is None else f"{metres * 1000:.1f} mm"


def _overall(metrics_path: Path) -> dict:
    m = json.loads(metrics_path.read_text())
    return m.get("all", {})


def _learning_curve(run_dir: Path, out: Path, config: str) -> str:
    """The training run's learning curve as ``out/learning_curve.png`` and a markdown section."""
    from mpf6d.training.curves import plot_learning_curve, run_accuracy_threshold, validation_points

    pts = validation_points(run_dir)
    if not pts:
        return ""
    threshold = run_accuracy_threshold(run_dir)  # the run's, read once for the plot and the table
    d = f"{threshold:g}d"
    plot_learning_curve(pts, out / "learning_curve.png", f"'{config}' trained by the demo (held-out validation frames)",
                        threshold=threshold)
    icp = any("acc_pred_icp" in p for p in pts)
    rows = "\n".join(
        f"| {int(p['step'])} | {p.get('elapsed_s', float('nan')) / 60:.1f} | {p.get('miou', 0):.3f} | "
        f"{p.get('found', 0) * 100:.1f}% | {p.get('acc_gt', 0) * 100:.1f}% | {p.get('acc_pred', 0) * 100:.1f}% |"
        + (f" {p.get('acc_pred_icp', 0) * 100:.1f}% |" if icp else "")
        for p in pts)
    return ("\n## Learning curve (validation frames held out of the training split)\n\n"
            "![learning curve](learning_curve.png)\n\n"
            f"| step | training min | mIoU | found (mask IoU ≥ 0.5) | ADD(-S) < {d}, GT masks | "
            f"ADD(-S) < {d}, predicted masks |" + (" predicted masks + ICP |" if icp else "")
            + "\n|---|---|---|---|---|---|" + ("---|" if icp else "") + "\n" + rows + "\n")


def _last_validation(run_dir: Path) -> str:
    """The run's last validation (held-out training frames), as the end of the demo's summary line."""
    from mpf6d.training.curves import validation_points

    pts = validation_points(run_dir)
    if not pts:
        return ""
    p = pts[-1]
    lost = f", {p['gap_lost'] * 100:.1f}% not found" if "gap_lost" in p else ""
    return f"; its last validation: mIoU {p.get('miou', 0):.3f}{lost}"


def _refinement(estimator: dict) -> str:
    """The depth refinement an evaluation ran with, from its metrics.json ``estimator`` entry, for the summary
    line ("" when it ran none)."""
    icp, starts, margin = (estimator.get("icp_iters", 0), estimator.get("icp_starts", "none"),
                           estimator.get("icp_start_margin"))
    if not icp:
        return ""
    start_md = f" from the '{starts}' starts" if starts != "none" else ""
    if start_md and margin is not None:  # metrics.json of earlier versions do not record it
        start_md += f", margin {margin:g}"
    plane = " point to plane" if estimator.get("icp_metric") == "plane" else ""
    return f"; with its depth refinement ({icp}{plane} ICP iterations{start_md})"


def _throughput(run_dir: Path) -> str:
    """The training's throughput and where a step's time went (the trainer's ``perf/*`` scalars, means
    over the run's logged windows), as a markdown section."""
    from mpf6d.training.run_log import read_metrics
    from mpf6d.training.trainer import STEP_PHASES

    rows: dict[str, list[float]] = {}
    for r in read_metrics(run_dir):
        if r["name"].startswith("perf/"):
            rows.setdefault(r["name"][5:], []).append(float(r["value"]))
    if "instances_per_s" not in rows:
        return ""
    mean = {k: sum(v) / len(v) for k, v in rows.items()}
    phases = [(k, mean[f"phase_{k}_s"]) for k in STEP_PHASES if mean.get(f"phase_{k}_s", 0) > 0]
    return ("\n## Training throughput (this machine)\n\n"
            f"{mean['instances_per_s']:.1f} instances/s, {mean.get('samples_per_s', float('nan')):.2f} frames/s "
            f"(means over the run's logged windows). A step's time: "
            + ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in phases) + ".\n")


def run_demo(s: DemoSettings) -> int:
    out = s.out
    out.mkdir(parents=True, exist_ok=True)
    log = out / "demo.log"
    data, run_dir = out / "data", out / "train"
    timings: dict[str, float] = {}
    timings["synth"] = _run(
        _mpf6d("synth", "--models", "default", "--out", str(data), "--train-frames", str(s.train_frames),
               "--test-frames", str(s.test_frames), "--seed", str(s.seed), "--objects-per-frame", s.objects_per_frame),
        "1/4 render synthetic RGB-D frames of the embedded default objects (BOP format)", log)
    train_args = ["train", "--config", s.config, "--data", str(data), "--out", str(run_dir),
                  # validate on frames held out of the train split: the test split stays unseen
                  "--val-split", "heldout", "--seed", str(s.seed),
                  "--set", f"train.max_steps={s.train_steps}", f"train.epochs={s.epochs}",
                  f"train.val_every={s.val_every}",
                  # the demo's ~1,200 frames fit in memory (~3.5 GB decoded): later epochs skip the PNG
                  # decoding, whose worker competed with the step for the 2 cores (0.89 -> 0.73 s a step,
                  # docs/benchmarks.md "Training throughput"); the same samples, so the same training
                  "train.cache_frames=true"]
    if (run_dir / "last.pt").is_file():
        train_args.append("--resume")
    timings["train"] = _run(_mpf6d(*train_args), f"2/4 train the '{s.config}' config jointly", log)
    # the end of the budget, not best.pt: a run this short is still learning its masks, and `best` is
    # chosen on the GT-mask distance of the warm-up, which the predicted-mask figures do not follow
    ckpt = run_dir / "last.pt"
    timings["eval"] = _run(
        _mpf6d("eval", "--checkpoint", str(ckpt), "--data", str(data), "--split", "test", "--protocol", "linemod",
               "--out", str(out)),
        "3/4 evaluate the freshly trained model on the held-out test frames (LineMOD protocol)", log)
    shipped_ok = SHIPPED.is_file()
    if shipped_ok:
        timings["eval_shipped"] = _run(
            _mpf6d("eval", "--checkpoint", str(SHIPPED), "--data", str(data), "--split", "test", "--protocol",
                   "linemod", "--out", str(out / "shipped")),
            "4/4 evaluate the shipped checkpoint on the same test frames", log)
    else:
        print(f"\n== 4/4 skipped: no shipped checkpoint at {SHIPPED}")

    report = out / "report.md"
    curve_md = _learning_curve(run_dir, out, s.config)
    with open(report, "a") as f:
        f.write(curve_md)
        f.write(_throughput(run_dir))
        f.write("\n## Demo timings (this machine)\n\n| step | seconds |\n|---|---|\n")
        for k, v in timings.items():
            f.write(f"| {k} | {v:.1f} |\n")
        f.write(f"\nSettings: {s}\n")
        if shipped_ok:
            f.write("\nThe shipped checkpoint's report: [shipped/report.md](shipped/report.md)\n")

    fresh = _overall(out / "metrics.json")
    print(f"\nmpf6d demo: report in {report}")
    print(f"  fresh '{s.config}' ({s.train_steps} steps, {timings['train'] / 60:.1f} min): "
          f"ADD(-S) < 0.1d {fresh.get('accuracy_add_s_0.1d', 0) * 100:.1f}% of all instances "
          f"(mean ADD(-S) {_mm(fresh.get('add_s'))}) on {fresh.get('n', 0)} test instances, "
          f"{fresh.get('not_found', 0)} not found" + _last_validation(run_dir))
    if shipped_ok:
        sh = _overall(out / "shipped" / "metrics.json")
        est = json.loads((out / "shipped" / "metrics.json").read_text()).get("estimator", {})
        print(f"  shipped {SHIPPED.name}: ADD(-S) < 0.1d {sh.get('accuracy_add_s_0.1d', 0) * 100:.1f}% of all "
              f"instances (mean ADD(-S) {_mm(sh.get('add_s'))}), {sh.get('not_found', 0)} of "
              f"{sh.get('n', 0)} not found{_refinement(est)}")
    else:
        print("  shipped checkpoint: not present")
    print(f"  total {sum(timings.values()) / 60:.1f} min (synth {timings['synth']:.0f} s, "
          f"train {timings['train']:.0f} s, eval {timings['eval']:.0f} s)")
    return 0


def main(argv: list[str] | None = None) -> int:
    d = DemoSettings(out=Path("runs/demo"))
    p = argparse.ArgumentParser(prog="python -m mpf6d.demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=d.out, help="output folder (default runs/demo)")
    p.add_argument("--seed", type=int, default=d.seed, help="master seed of the demo data and training")
    p.add_argument("--train-frames", type=int, default=d.train_frames)
    p.add_argument("--test-frames", type=int, default=d.test_frames)
    p.add_argument("--train-steps", type=int, default=d.train_steps, help="training budget in optimiser steps")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--val-every", type=int, default=d.val_every, help="validate every N epochs (and at the end)")
    a = p.parse_args(argv)
    if a.seed == SHIPPED_TRAIN_SEED:
        p.error(f"seed {SHIPPED_TRAIN_SEED} rendered the shipped checkpoint's training data; choose another")
    return run_demo(DemoSettings(out=a.out, seed=a.seed, train_frames=a.train_frames, test_frames=a.test_frames,
                                 train_steps=a.train_steps, epochs=a.epochs, val_every=a.val_every))


if __name__ == "__main__":
    sys.exit(main())
