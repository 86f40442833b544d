"""Synthetic-LineMOD ablation benchmark: MPF6D (`small`), the paper's three ablations and DenseFusion, trained
with the same budget on the same synthetic frames of the six shared LineMOD meshes, scored with the LineMOD
protocol on held-out test frames rendered from another master seed.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/linemod_synth.py --out runs/linemod_synth --device cuda

Steps, every one an ``mpf6d`` subcommand run as a subprocess (printed as it goes, logged to OUT/logs/):

1. ``mpf6d synth`` twice (LineMOD camera, table layout, 2-5 clutter shapes, a floating occluder in 30 % of
   the frames, Kinect-like depth noise), meshes read in place from ../shared/data/linemod_models/:
   * OUT/data/train_seed<A>: master seed A (``--data-seed``); its train split (``--train-frames``) trains,
     its test split (``--val-frames``, seed A's test stream) is the validation set (warm-up switch,
     schedule margins, ``best.pt``);
   * OUT/data/test_seed<B>: master seed B (``--test-seed``), no train frames; its test split
     (``--test-frames``) is the benchmark's test set. Every frame of it comes from the seed stream (B, test, i)
     and every distractor shape, texture bank and noise field from seed B, none of which training touches.
2. ``mpf6d train`` for every config × training seed (``train.seed`` = 0 .. N-1) with the same budget:
   ``train.max_steps=--steps`` and ``train.epochs=ceil(steps / steps_per_epoch)`` (overriding each config's
   own epochs), into OUT/runs/<config>/seed<s>/. A run whose ``bench_train.json`` records the requested
   steps is skipped; an interrupted one (``last.pt``, no marker) is continued with ``--resume``; a larger
   ``--steps`` extends a finished run with ``--resume``.
3. ``mpf6d eval --protocol linemod`` of each run's ``last.pt`` (``--eval-checkpoint best``: the lowest
   validation ADD(-S)) on the held-out test split, into OUT/eval/<config>/seed<s>/ (skipped when its
   ``bench_eval.json`` names the same checkpoint bytes), with the checkpoint's own inference settings (depth
   refinement included): the table. Then again with ``--icp-iters 0`` into OUT/eval/<config>/seed<s>/network_only/:
   the network's own poses, the setting of the paper's tables (its refiner is part of the network; ICP is
   what other methods add), a second table under the first.
4. ``mpf6d bench`` of each evaluated checkpoint (inference time per 640×480 frame, all cores, one object
   and ``BENCH_OBJECTS[-1]`` objects per frame), into OUT/eval/<config>/seed<s>/bench_infer.json (skipped when
   it names the same checkpoint bytes and was timed on idle cores). Each timing runs alone: no training or
   evaluation of the benchmark runs beside it, and it waits (up to 4 min) for the load average to fall first.
   ``--retime`` measures what each config costs after all trainings, back to back on idle cores, into
   OUT/costs/<config>.json: ``TRAIN_TIMING_STEPS`` training steps on the same frames (no checkpoint needed,
   so configs trained by an earlier invocation are covered too), and ``mpf6d bench`` of the evaluated
   checkpoint where OUT has it (elsewhere that config's last inference figures, from OUT/costs or
   ``--results-from``, are kept with their date). A run's wall time counts whatever shared the cores with it; these
   figures do not.
5. ``--results-from FILE...``: evaluated runs of earlier invocations (their ``results.json``, e.g. the ones
   committed in docs/results/) join the table when their budget and data are this invocation's (seeds, synth
   scene, frames and instances of every split, steps, overrides; refused otherwise). A run evaluated in
   OUT wins over an imported one; an imported one is not trained again. For a table whose runs do not fit
   one invocation (one call of this script) and whose run folders do not outlive it.
   ``--seeds-of CONFIG=N`` gives some configs more (or fewer) training seeds than ``--seeds``.
6. The table (ADD(-S) < 0.1 d, %, rows: objects + average, columns: configs; cells mean (std) over seeds
   and a best-of-N column for `small`; then mean ADD(-S), wall times and inference time per frame; then
   the same objects beside the paper's ablation table, :data:`PAPER_ABLATION`, with both orders by average,
   and with DenseFusion in the run, `small` and DenseFusion beside the paper's LineMOD table, :data:`PAPER_LINEMOD`),
   each config paired by instance against `small` of the same seed (mended / lost, exact sign test:
   :func:`paired_vs_small`), the validation curves on the way (table, and OUT/validation.png), budget, seeds,
   data sizes and command:
   printed, written to OUT/table.md, all numbers in OUT/results.json. After each run (evaluated and timed,
   or failed) the same goes to OUT/table.interim.md and OUT/results.interim.json (``"complete": false``,
   the runs still to come ``pending``; removed by the final write), so that an invocation ended midway leaves
   the table of what it finished, and an earlier invocation's complete files stand.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from mpf6d.errors import Mpf6dError
from mpf6d.evaluation.paired import (PAIRED_ALPHA, Outcomes, correct_by_instance, decode_outcomes,
                                      encode_outcomes, paired_test, paired_verdict)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODELS = REPO / ".." / "shared" / "data" / "linemod_models"

# The paper's ablation-table columns, in its order, and the baseline.
CONFIGS = ("small", "ablation1_no_pyramid_resnet", "ablation2_two_level_fusion", "ablation3_no_pyramid_fusion",
           "densefusion")
COLUMN_NAMES = {
    "small": "MPF6D (`small`)",
    "ablation1_no_pyramid_resnet": "Ablation 1 (no Pyramid ResNet34)",
    "ablation2_two_level_fusion": "Ablation 2 (2-level Pyramid Fusion)",
    "ablation3_no_pyramid_fusion": "Ablation 3 (no Pyramid Fusion)",
    "densefusion": "DenseFusion (`densefusion`)",
}
ACC_KEY = "accuracy_add_s_0.1d"
#: the paper's Table "Ablation studies (using the ADD) on the LineMOD dataset" (real LineMOD, 50 epochs; ADD-S
#: for eggbox and glue), % per LineMOD obj_id: (MPF6D, ablation 1, ablation 2, ablation 3); its Average row is
#: the mean of these 13 rows (92.4, 78.1, 82.4, 79.0). DenseFusion is not in that table.
PAPER_ABLATION = {
    1: (90.3, 75.2, 79.5, 75.5), 2: (90.5, 73.1, 79.8, 75.3), 4: (96.7, 78.7, 85.4, 82.0),
    5: (90.3, 79.9, 78.8, 77.6), 6: (96.2, 77.4, 82.0, 84.1), 8: (90.9, 77.9, 81.0, 80.1),
    9: (90.3, 81.1, 77.6, 77.0), 10: (96.9, 78.4, 87.0, 82.4), 11: (96.8, 82.1, 89.9, 83.4),
    12: (90.9, 80.9, 83.0, 78.8), 13: (90.8, 76.8, 81.4, 78.2), 14: (90.8, 76.0, 83.4, 75.2),
    15: (90.2, 77.9, 82.2, 77.9),
}
PAPER_COLUMNS = CONFIGS[:4]  # the configs PAPER_ABLATION's columns stand for
#: the paper's Table "Quantitative evaluation of 6D pose using the ADD metric on the LineMOD dataset" (its
#: comparison with other methods; real LineMOD, each with its own refinement; ADD-S for eggbox and glue), %
#: per obj_id: (MPF6D "Avg" over its three runs, DenseFusion); Average row 99.6 / 94.3. The only place the
#: paper gives DenseFusion: it is not in the ablation table, whose MPF6D column (92.4) is lower than this one.
PAPER_LINEMOD = {
    1: (98.9, 92.3), 2: (99.7, 93.2), 4: (100.0, 94.4), 5: (98.9, 93.1), 6: (99.7, 96.5), 8: (99.8, 87.0),
    9: (99.1, 92.3), 10: (100.0, 99.8), 11: (100.0, 100.0), 12: (99.8, 92.1), 13: (99.7, 97.0),
    14: (99.6, 95.3), 15: (99.3, 92.8),
}
PAPER_LINEMOD_COLUMNS = ("small", "densefusion")  # the configs PAPER_LINEMOD's columns stand for
TRAIN_MARKER = "bench_train.json"
EVAL_MARKER = "bench_eval.json"
INFER_MARKER = "bench_infer.json"
#: the network's own poses (``mpf6d eval --icp-iters 0``): no depth refinement, as the paper's tables score
#: MPF6D (its refiner is a network; ICP is what other methods add). Into OUT/eval/<config>/seed<s>/<this>/.
NETWORK_ONLY = "network_only"
BENCH_OBJECTS = (1, 4)  # objects per timed frame: LineMOD's one target, and about the test frames' mean (3-6)
BENCH_FRAMES = 20  # timed frames per figure (after 3 warm-up frames)
TRAIN_TIMING_STEPS = 40  # training steps timed per config with --retime (the trainer's mean step time after 2)
IDLE_LOAD = 0.5  # 1-min load average below which the cores count as idle before a timing
IDLE_WAIT_S = 240.0  # at most this long waited for it (a heavy job just ended: the average decays in ~1.5 min)
CHECKPOINT_LIMIT_MB = 20  # the largest checkpoint the repository takes (issue 8)


@dataclass(frozen=True)
class Budget:
    """What every run gets. The defaults are the full benchmark; anything smaller is reported as reduced."""

    train_frames: int = 5000
    val_frames: int = 100
    test_frames: int = 500
    steps: int = 10000
    seeds: int = 3


FULL = Budget()
SYNTH_SCENE = ["--camera", "linemod", "--layout", "table", "--objects-per-frame", "3-6", "--distractors", "2-5",
               "--occluders", "0.3", "--depth-noise", "kinect"]


@dataclass
class RunRecord:
    """One config × seed: where it lives and what came out."""

    config: str
    seed: int
    run_dir: Path
    eval_dir: Path
    status: str = "pending"  # trained / evaluated / failed: ...
    train_wall_s: float | None = None
    train_s: float | None = None  # training seconds without validations, all parts (the trainer's elapsed_s)
    eval_wall_s: float | None = None
    eval_network_wall_s: float | None = None  # the second, network-only evaluation
    checkpoint: Path | None = None
    checkpoint_sha256: str | None = None  # of the evaluated checkpoint: its eval and timing markers name it
    metrics: dict | None = None  # the checkpoint's own inference settings (depth refinement included)
    metrics_network: dict | None = None  # the network's own poses, no depth refinement (NETWORK_ONLY)
    inference: dict | None = None  # objects per frame (str) -> `mpf6d bench --json` figures
    source: str | None = None  # the results.json it was imported from (--results-from); None: trained in OUT
    #: an imported run's per-instance outcomes (:func:`decode_run_outcomes`): "with_icp" / "network_only" ->
    #: {instance: correct}, so that it pairs with `small` like a run in OUT
    outcomes: dict | None = None
    validation: list[dict] = field(default_factory=list)  # the run's validations (training.curves.validation_points)
    notes: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------- subprocesses
def _mpf6d(*args: str) -> list[str]:
    return [sys.executable, "-m", "mpf6d", *args]


def _shown(cmd: list[str]) -> str:
    return " ".join(shlex.quote(c) for c in (["mpf6d"] + cmd[3:] if cmd[:3] == _mpf6d() else cmd))


class StepFailed(RuntimeError):
    pass


def _run(cmd: list[str], what: str, log: Path, quiet: bool) -> float:
    """Run one subcommand; its output goes to ``log`` (and the terminal unless ``quiet``). Returns wall s."""
    print(f"\n== {what}\n$ {_shown(cmd)}", flush=True)
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # spinning OpenMP threads starve everything on shared cores
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"\n$ {_shown(cmd)}\n")
        f.flush()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1, env=env)
        assert proc.stdout is not None
        for line in proc.stdout:
            if not quiet:
                sys.stdout.write(line)
            f.write(line)
        rc = proc.wait()
    if rc != 0:
        raise StepFailed(f"'{what}' failed (exit {rc}); its output is in {log}")
    return time.perf_counter() - t0


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=False, default=str) + "\n")
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------------------ data
def render_data(a: argparse.Namespace, out: Path) -> tuple[Path, Path]:
    """Render (or complete) the training/validation set and the held-out test set; returns their folders."""
    train_data = out / "data" / f"train_seed{a.data_seed}"
    test_data = out / "data" / f"test_seed{a.test_seed}"
    common = ["--models", str(a.models), *SYNTH_SCENE, "--no-progress"]
    if a.workers is not None:
        common += ["--workers", str(a.workers)]
    _run(_mpf6d("synth", "--out", str(train_data), "--train-frames", str(a.train_frames),
                "--test-frames", str(a.val_frames), "--seed", str(a.data_seed), *common),
         f"render the training set (seed {a.data_seed}: train split) and validation set (its test split)",
         out / "logs" / "synth.log", quiet=False)
    _run(_mpf6d("synth", "--out", str(test_data), "--train-frames", "0", "--test-frames", str(a.test_frames),
                "--seed", str(a.test_seed), *common),
         f"render the held-out test set (master seed {a.test_seed}, never used for training)",
         out / "logs" / "synth.log", quiet=False)
    return train_data, test_data


def split_sizes(path: Path, split: str) -> tuple[int, int]:
    """(frames, annotated instances) of a split, from the annotations only."""
    from mpf6d.data import open_dataset

    ds = open_dataset(path, split=split)
    return len(ds), sum(len(ds.annotations(i).instances) for i in range(len(ds)))


# -------------------------------------------------------------------------------------------------- training
def budget_overrides(config: str, extra: list[str], steps: int, train_frames: int) -> tuple[list[str], int]:
    """The ``--set`` overrides that give every config the same optimiser steps, and the epochs that takes."""
    from mpf6d.config import load_config

    batch = load_config(config, list(extra)).train.batch_size
    steps_per_epoch = max(1, math.ceil(train_frames / batch))  # ShardedBatchSampler, one process
    epochs = max(1, math.ceil(steps / steps_per_epoch))
    return [f"train.max_steps={steps}", f"train.epochs={epochs}"], epochs


def _progress(path: Path) -> tuple[int, float | None]:
    """(optimiser step, training seconds) of a run's ``last.pt``. The seconds are the trainer's own
    ``elapsed_s``: validations excluded, summed over every part of the run (each resume), so exact where the subprocess wall time
    misses an interrupted part."""
    from mpf6d.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path)
    state = ckpt.train_state or {}
    return ckpt.step, (float(state["elapsed_s"]) if "elapsed_s" in state else None)


def train_one(r: RunRecord, a: argparse.Namespace, train_data: Path, out: Path) -> None:
    budget, epochs = budget_overrides(r.config, a.extra_set, a.steps, a.train_frames)
    overrides = list(a.extra_set) + budget + ["train.progress=false"]
    if a.device:
        overrides.append(f"train.device={a.device}")
    if a.workers is not None:
        overrides.append(f"train.workers={a.workers}")
    marker = r.run_dir / TRAIN_MARKER
    done = _read_json(marker)
    last = r.run_dir / "last.pt"
    at_step, at_s = _progress(last) if last.is_file() else (0, None)
    if done is None and at_step >= a.steps:
        # finished, but stopped before the marker was written: resuming would train one step more
        done = {"config": r.config, "seed": r.seed, "steps": at_step, "wall_s": None,
                "note": "marker written after the fact from last.pt"}
        _write_json(marker, done)
    if done is not None:
        same = {"train_frames": a.train_frames, "extra_set": list(a.extra_set)}
        differs = [f"{k} {done[k]} (now {v})" for k, v in same.items() if k in done and done[k] != v]
        if differs:
            raise StepFailed(f"{r.run_dir} was trained with {', '.join(differs)}; use another --out")
        if done["steps"] == a.steps and at_step > a.steps:
            # an extension to a larger --steps was interrupted: last.pt is no longer the marker's checkpoint
            raise StepFailed(f"{r.run_dir}/last.pt is at step {at_step}, past the {a.steps} steps it was trained "
                             f"for: an extension is in progress; rerun with its larger --steps")
        if done["steps"] == a.steps:
            print(f"\n== {r.config} seed {r.seed}: trained ({a.steps} steps), skipped")
            r.train_wall_s = done.get("wall_s")
            r.train_s = done.get("train_s") or at_s
            r.notes += [n for n in done.get("notes", []) if n not in r.notes]  # e.g. an interrupted part
            r.status = "trained"
            return
        if done["steps"] > a.steps:
            raise StepFailed(f"{r.run_dir} was trained for {done['steps']} steps, more than --steps {a.steps}; "
                             f"use another --out for a smaller budget")
    resume = last.is_file()
    # an interrupted first run, or an extension interrupted past its marker's steps: a part's wall time is lost
    interrupted = resume and (done is None or at_step > done["steps"])
    if not resume and r.run_dir.exists():
        # the trainer stopped before its first checkpoint: nothing to continue, start over
        print(f"\n== {r.config} seed {r.seed}: {r.run_dir} has no last.pt, starting it again")
        shutil.rmtree(r.run_dir)
    cmd = _mpf6d("train", "--config", r.config, "--data", str(train_data), "--val-split", "test",
                 "--out", str(r.run_dir), "--seed", str(r.seed), "--set", *overrides)
    if resume:
        cmd.append("--resume")
    what = (f"{'continue' if resume else 'train'} '{r.config}' seed {r.seed}: {a.steps} steps "
            f"({epochs} epochs of {a.train_frames} frames)")
    wall = _run(cmd, what, out / "logs" / f"train_{r.config}_seed{r.seed}.log", quiet=a.quiet)
    r.train_wall_s = wall + ((done or {}).get("wall_s") or 0.0)  # an extended run adds its earlier part
    r.train_s = _progress(last)[1]
    if interrupted:
        r.notes.append("resumed after an interruption: its train wall time misses the interrupted part "
                       "(the training time without validations is exact)")
    _write_json(marker, {"config": r.config, "seed": r.seed, "steps": a.steps, "epochs": epochs,
                         "train_frames": a.train_frames, "extra_set": list(a.extra_set),
                         "overrides": overrides, "command": _shown(cmd), "wall_s": r.train_wall_s, "train_s": r.train_s,
                         "notes": list(r.notes),
                         "finished": datetime.now(timezone.utc).isoformat(timespec="seconds")})
    r.status = "trained"


def _evaluate(ckpt: Path, digest: str, eval_dir: Path, scoring: list[str], overlays: int, what: str,
              a: argparse.Namespace, test_data: Path, log: Path) -> tuple[dict, float | None]:
    """``mpf6d eval`` of ``ckpt`` on the held-out split into ``eval_dir`` with the extra ``scoring`` arguments
    (skipped when its marker names the same checkpoint bytes, frames and scoring arguments; ``overlays``
    change no score): (metrics.json, wall seconds)."""
    marker = _read_json(eval_dir / EVAL_MARKER)
    metrics_path = eval_dir / "metrics.json"
    if (marker is not None and marker.get("sha256") == digest and marker.get("test_frames") == a.test_frames
            and marker.get("scoring", []) == scoring and metrics_path.is_file()):
        print(f"\n== {what}: evaluated, skipped")
        wall = marker.get("wall_s")
    else:
        cmd = _mpf6d("eval", "--checkpoint", str(ckpt), "--data", str(test_data), "--split", "test",
                     "--protocol", "linemod", "--out", str(eval_dir), "--overlays", str(overlays), *scoring)
        if a.device:
            cmd += ["--device", a.device]
        wall = _run(cmd, what, log, quiet=a.quiet)
        _write_json(eval_dir / EVAL_MARKER, {"checkpoint": str(ckpt), "sha256": digest, "test_frames": a.test_frames,
                                             "scoring": scoring, "command": _shown(cmd), "wall_s": wall})
    return json.loads(metrics_path.read_text()), wall


def evaluate_one(r: RunRecord, a: argparse.Namespace, test_data: Path, out: Path) -> None:
    """The evaluated checkpoint on the held-out split, twice: with its own inference settings (the table) and
    the network's own poses (``--icp-iters 0``, NETWORK_ONLY: the paper's setting, a minute more)."""
    ckpt = r.run_dir / ("best.pt" if a.eval_checkpoint == "best" else "last.pt")
    if not ckpt.is_file():
        if a.eval_checkpoint == "best":
            r.notes.append("no best.pt (no validation finished): evaluated last.pt")
        ckpt = r.run_dir / "last.pt"
    digest = _sha256(ckpt)
    who = f"'{r.config}' seed {r.seed} ({ckpt.name}) on the held-out test split"
    logs = out / "logs"
    r.metrics, r.eval_wall_s = _evaluate(ckpt, digest, r.eval_dir, [], 2, f"evaluate {who}", a, test_data,
                                         logs / f"eval_{r.config}_seed{r.seed}.log")
    r.metrics_network, r.eval_network_wall_s = _evaluate(
        ckpt, digest, r.eval_dir / NETWORK_ONLY, ["--icp-iters", "0"], 0, f"evaluate {who}, network only", a,
        test_data, logs / f"eval_{r.config}_seed{r.seed}_{NETWORK_ONLY}.log")
    r.checkpoint, r.checkpoint_sha256 = ckpt, digest
    r.status = "evaluated"


def wait_for_idle(max_load: float = IDLE_LOAD, max_wait_s: float = IDLE_WAIT_S) -> float:
    """Wait until the 1-min load average is at most ``max_load`` (or ``max_wait_s`` passed); returns it.

    Right after a training the average still reads ~the thread count for a minute or two although the
    cores are free; a timing started then would be reported at a load it did not run under. A load that
    does not fall is another job's: the timing goes on and its figure carries the load it saw.
    """
    t0 = time.monotonic()
    load = os.getloadavg()[0]
    while load > max_load and time.monotonic() - t0 < max_wait_s:
        time.sleep(5.0)
        load = os.getloadavg()[0]
    waited = time.monotonic() - t0
    if waited > 1.0:
        print(f"   waited {waited:.0f} s for idle cores: load average {load:.2f}"
              + ("" if load <= max_load else f" (still above {max_load}: another job is running)"), flush=True)
    return load


def bench_checkpoint(checkpoint: Path, who: str, a: argparse.Namespace, log: Path) -> tuple[dict, list[str]]:
    """``mpf6d bench --checkpoint`` with BENCH_OBJECTS objects per frame, all cores, each timing after
    :func:`wait_for_idle`: (objects per frame (str) -> its ``--json`` figures, the commands as shown)."""
    threads = os.cpu_count() or 1
    figures, shown = {}, []
    for k in BENCH_OBJECTS:
        cmd = _mpf6d("bench", "--checkpoint", str(checkpoint), "--frames", str(BENCH_FRAMES), "--objects", str(k),
                     "--threads", str(threads), "--json")
        if a.device:
            cmd += ["--device", a.device]
        wait_for_idle()
        _run(cmd, f"time {who} ({checkpoint.name}): {k} object(s) per frame", log, quiet=True)
        # the JSON line is the last one `mpf6d bench --json` printed into the log
        figures[str(k)] = json.loads(log.read_text().rstrip().splitlines()[-1])
        shown.append(_shown(cmd))
        f = figures[str(k)]
        print(f"   {f['total_ms_median']:.0f} ms per frame (median, p90 {f['total_ms_p90']:.0f}), load average "
              f"{f['load_average'][0]:.2f}" + (" — above the thread count: not an idle-core figure"
                                               if f["load_average"][0] > f["threads"] else ""), flush=True)
    return figures, shown


def time_one(r: RunRecord, a: argparse.Namespace, out: Path) -> None:
    """Inference time per frame of the evaluated checkpoint (``mpf6d bench``), BENCH_OBJECTS objects per frame.

    A timing stored for the same checkpoint bytes on idle cores is reused (``--retime`` times every config
    again, after all trainings: :func:`measure_costs`)."""
    assert r.checkpoint is not None and r.checkpoint_sha256 is not None, "time_one follows evaluate_one"
    digest = r.checkpoint_sha256
    marker = _read_json(r.eval_dir / INFER_MARKER)
    if (marker is not None and marker.get("sha256") == digest and marker.get("frames") == BENCH_FRAMES
            and sorted(marker.get("figures", {})) == sorted(str(k) for k in BENCH_OBJECTS)
            and all(f["load_average"][0] <= f["threads"] for f in marker["figures"].values())):
        print(f"\n== {r.config} seed {r.seed}: inference timed ({r.checkpoint.name}), skipped")
        r.inference = marker["figures"]
        return
    figures, shown = bench_checkpoint(r.checkpoint, f"'{r.config}' seed {r.seed}", a,
                                      out / "logs" / f"bench_{r.config}_seed{r.seed}.log")
    _write_json(r.eval_dir / INFER_MARKER, {"checkpoint": str(r.checkpoint), "sha256": digest,
                                            "frames": BENCH_FRAMES, "commands": shown, "figures": figures})
    r.inference = figures


_STEP_LINE = re.compile(r"a step ([0-9.]+) s")


def keepable_inference(costs: dict | None) -> bool:
    """Whether ``costs`` (OUT/costs or ``--results-from``) holds inference figures of a trained checkpoint
    (``mpf6d bench --checkpoint``), which a ``--retime`` without that checkpoint keeps; figures of random
    weights (``--config``, an early ``--retime``) are not a trained model's and are not kept."""
    if costs is None or not costs.get("inference"):
        return False
    commands = costs.get("inference_commands") or []
    return bool(commands) and all("--checkpoint" in c for c in commands)


def measure_costs(config: str, a: argparse.Namespace, train_data: Path, out: Path,
                  checkpoint: Path | None, earlier: dict | None = None) -> dict:
    """``--retime``: what one config costs on idle cores, into OUT/costs/<config>.json; returns it.

    * ``inference``: objects per frame (str) -> ``mpf6d bench --checkpoint CKPT --json`` figures of the run's
      evaluated checkpoint. Without one (a run of an earlier invocation), ``earlier``'s figures (that config's
      costs as last stored: OUT/costs or ``--results-from``) are kept, with their ``inference_measured``
      date, rather than dropped; None if it has none. Not ``--config``: random
      weights do not do a trained network's work (the trainer's checkpoint turns an untrained refiner off,
      and ICP from a random pose cost 56 against 102 ms for 4 objects in one measurement).
    * ``train_step``: TRAIN_TIMING_STEPS steps of the config on the same frames and overrides (training
      seed 0), into a scratch folder that is removed; the trainer's mean step time (steps after the first
      two, validations and checkpoints excluded). The warm-up's first steps (GT masks, the refiner not
      yet trained, frames decoded as the first epoch does); a step costs about the same later on (the
      segmentation runs every step in both mask modes), so steps × this is a fair cost comparison.
    """
    kept: dict = {}
    if checkpoint is not None:
        inference, shown = bench_checkpoint(checkpoint, f"'{config}'", a, out / "logs" / f"costs_{config}.log")
        measured_inference = None  # now, with the rest
    elif keepable_inference(earlier):
        inference, shown = earlier["inference"], earlier.get("inference_commands", [])
        measured_inference = earlier.get("inference_measured") or earlier.get("measured")
        kept = {"inference_source": (earlier.get("inference_source") or earlier.get("source")
                                     or "OUT/costs (an earlier --retime)")}
        print(f"   no checkpoint of '{config}' in OUT: its inference figures of {measured_inference} kept",
              flush=True)
    else:
        inference, shown, measured_inference = None, [], None

    overrides = [*a.extra_set, f"train.max_steps={TRAIN_TIMING_STEPS}", "train.epochs=1", "train.val_max_frames=1",
                 "train.progress=false", f"train.log_every={TRAIN_TIMING_STEPS}",
                 f"train.ckpt_every={10 * TRAIN_TIMING_STEPS}"]
    if a.device:
        overrides.append(f"train.device={a.device}")
    if a.workers is not None:
        overrides.append(f"train.workers={a.workers}")
    scratch = out / "scratch" / f"train_step_{config}"
    shutil.rmtree(scratch, ignore_errors=True)
    cmd = _mpf6d("train", "--config", config, "--data", str(train_data), "--val-split", "test",
                 "--out", str(scratch), "--seed", "0", "--set", *overrides)
    train_log = out / "logs" / f"train_step_{config}.log"
    train_log.unlink(missing_ok=True)
    load = wait_for_idle()
    try:
        _run(cmd, f"time {TRAIN_TIMING_STEPS} training steps of '{config}'", train_log, quiet=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    found = _STEP_LINE.findall(train_log.read_text())
    if not found:
        raise StepFailed(f"no step time in {train_log} (`mpf6d train` prints 'a step X s' at the end)")
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    costs = {"inference": inference, "inference_commands": shown,
             "inference_measured": (measured_inference if kept else now) if inference is not None else None,
             **kept,
             "train_step": {"steps": TRAIN_TIMING_STEPS, "step_time_s": float(found[-1]), "load_average": load,
                            "command": _shown(cmd)},
             "measured": now}
    (out / "costs").mkdir(parents=True, exist_ok=True)
    _write_json(out / "costs" / f"{config}.json", costs)
    print(f"   {costs['train_step']['step_time_s']:.3f} s a training step, load average {load:.2f} at the start",
          flush=True)
    return costs


# --------------------------------------------------------------------------------------- earlier invocations
#: results.json keys that must equal this invocation's for its runs to share a table with them
_SAME_KEYS = (("budget", "steps"), ("budget", "eval_checkpoint"), ("budget", "extra_overrides"), ("data", "synth"),
              ("data", "train_seed"), ("data", "test_seed"))


def seeds_of(a: argparse.Namespace, config: str) -> int:
    """Training seeds 0..N-1 of ``config``: ``--seeds``, or its ``--seeds-of CONFIG=N``."""
    return (getattr(a, "seeds_of", None) or {}).get(config, a.seeds)


def budget_and_data(a: argparse.Namespace, sizes: dict) -> dict:
    """This invocation's budget and data as results.json gives them (the keys :data:`_SAME_KEYS` compares,
    and each split's frames and instances)."""
    return {"budget": {"steps": a.steps, "eval_checkpoint": a.eval_checkpoint, "extra_overrides": list(a.extra_set)},
            "data": {"synth": SYNTH_SCENE, "train_seed": a.data_seed, "test_seed": a.test_seed,
                     **{k: {"frames": sizes[k][0], "instances": sizes[k][1]} for k in ("train", "val", "test")}}}


def load_earlier(paths: list[Path], a: argparse.Namespace, sizes: dict) -> tuple[dict, dict]:
    """``--results-from``: ({(config, seed): run dict}, {config: costs}) of earlier invocations' results.json.

    Refused (StepFailed, saying what differs) unless each file's budget and data are this invocation's: the same
    master seeds and scene (so, by seed, the same frames), the same frames and instances in every split, the same
    steps, evaluated checkpoint and overrides. A later file's run replaces an earlier one's."""
    now = budget_and_data(a, sizes)
    runs: dict[tuple[str, int], dict] = {}
    costs: dict[str, dict] = {}
    for path in paths:
        doc = _read_json(path)
        if doc is None or "runs" not in doc:
            raise StepFailed(f"--results-from {path}: not a results.json of this benchmark")
        differs = [f"{sec}.{key} {doc.get(sec, {}).get(key)!r} (now {now[sec][key]!r})" for sec, key in _SAME_KEYS
                   if doc.get(sec, {}).get(key) != now[sec][key]]
        for split in ("train", "val", "test"):
            theirs = {k: doc.get("data", {}).get(split, {}).get(k) for k in ("frames", "instances")}
            if theirs != now["data"][split]:
                differs.append(f"{split} split {theirs} (now {now['data'][split]})")
        if differs:
            raise StepFailed(f"--results-from {path} was run with another budget or data: " + "; ".join(differs))
        for run in doc["runs"]:
            if run.get("status") == "evaluated" and run.get("metrics"):
                # a run imported into that file keeps the file it was first written to as its source
                runs[(run["config"], int(run["seed"]))] = run | {
                    "source": run.get("source") or str(path),
                    "decoded_outcomes": decode_run_outcomes(run.get("outcomes"), doc.get("outcome_instances") or {})}
        for config, c in (doc.get("costs") or {}).items():
            costs[config] = c | {"source": c.get("source") or str(path)}
    return runs, costs


def import_run(r: RunRecord, run: dict) -> None:
    """Fill a record from an earlier invocation's results.json run (its checkpoint is not looked at)."""
    r.status, r.source = "evaluated", run["source"]
    r.train_wall_s, r.train_s, r.eval_wall_s = run.get("train_wall_s"), run.get("train_s"), run.get("eval_wall_s")
    r.eval_network_wall_s = run.get("eval_network_wall_s")
    r.checkpoint = Path(run["checkpoint"]) if run.get("checkpoint") else None
    r.metrics, r.metrics_network, r.inference = run["metrics"], run.get("metrics_network"), run.get("inference")
    r.validation, r.notes = list(run.get("validation") or []), list(run.get("notes") or [])
    r.outcomes = run.get("decoded_outcomes")
    print(f"\n== {r.config} seed {r.seed}: evaluated by an earlier invocation ({r.source}), imported")


# ----------------------------------------------------------------------------------------------------- table
#: (key of a validation point, row label) of the validation table, in its order
VAL_ROWS = (("miou", "validation mIoU"), ("acc_pred_icp", "validation, predicted masks + ICP (%)"),
            ("acc_gt_icp", "validation, GT masks + ICP (%)"),
            ("acc_pred", "validation, predicted masks, network only (%)"))
VAL_COLUMNS = 6  # validations shown per row, evenly spaced, the last one always


def read_validation(r: RunRecord) -> None:
    """The run's validation figures from its ``metrics.csv`` (none when the run never validated)."""
    from mpf6d.training.curves import validation_points

    r.validation = validation_points(r.run_dir) if (r.run_dir / "metrics.csv").is_file() else []


def validation_table(records: list[RunRecord], configs: list[str]) -> str:
    """Markdown: per run (every seed of every config, in ``configs`` order) the :data:`VAL_ROWS` at up to
    :data:`VAL_COLUMNS` steps that all of them validated at."""
    by_seed = sorted(records, key=lambda rec: rec.seed)
    runs = [r for c in configs for r in by_seed if r.config == c and r.validation]
    if not runs:
        return ""
    shared = sorted(set.intersection(*({p["step"] for p in r.validation} for r in runs)))
    if not shared:
        return ""
    idx = sorted({round(i * (len(shared) - 1) / max(1, VAL_COLUMNS - 1)) for i in range(VAL_COLUMNS)})
    steps = [shared[i] for i in idx]
    lines = ["| step | " + " | ".join(f"{s:,}" for s in steps) + " |", "|---|" + "---|" * len(steps)]
    for key, label in VAL_ROWS:
        for r in runs:
            at = {p["step"]: p.get(key) for p in r.validation}
            cells = ["n/a" if at.get(s) is None else (f"{at[s]:.3f}" if key == "miou" else f"{at[s] * 100:.1f}")
                     for s in steps]
            lines.append(f"| {label}, `{r.config}` seed {r.seed} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_validation(records: list[RunRecord], path: Path) -> Path | None:
    """PNG: validation ADD(-S) < 0.1 d from predicted masks + ICP against steps, one line per run."""
    runs = [r for r in records if any("acc_pred_icp" in p for p in r.validation)]
    if not runs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    for r in runs:
        pts = [p for p in r.validation if "acc_pred_icp" in p]
        ax.plot([p["step"] for p in pts], [100 * p["acc_pred_icp"] for p in pts], marker="o", ms=2,
                label=f"{r.config} s{r.seed}")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("ADD(-S) < 0.1 d (%), pred. masks + ICP")
    ax.set_title("validation on the way (training seed's held-out frames)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def display_name(obj_id: int, name: str) -> str:
    """LineMOD's object name for a mesh that synth named after its file (``obj_000001`` -> ``ape``)."""
    from mpf6d.data.linemod import LINEMOD_NAMES

    return LINEMOD_NAMES.get(obj_id, name) if name == f"obj_{obj_id:06d}" else name


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else None)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{x * 100:.1f}"


def _cell(values: list[float]) -> str:
    m, s = _mean_std(values)
    if m is None:
        return "n/a"
    return f"{m * 100:.1f} ({s * 100:.1f})" if s is not None else f"{m * 100:.1f}"


def aggregate(records: list[RunRecord], configs: list[str], which: str = "metrics") -> dict:
    """Per config: per object and average (class mean) accuracies of every evaluated seed, mean and std.
    ``which``: the record's ``metrics`` (the table) or ``metrics_network`` (the network's own poses)."""
    objects: dict[str, dict] = {}
    for r in records:
        for oid, o in (getattr(r, which) or {}).get("objects", {}).items():
            objects.setdefault(oid, {"name": display_name(int(oid), o.get("name", oid)),
                                     "symmetric": bool(o.get("symmetric")), "n": o.get("n")})
    agg: dict[str, dict] = {}
    for c in configs:
        runs = [(r, getattr(r, which)) for r in records if r.config == c and getattr(r, which) is not None]
        per_obj = {oid: [m["objects"][oid][ACC_KEY] for _, m in runs if oid in m["objects"]] for oid in objects}
        avg = [m["class_mean"][ACC_KEY] for _, m in runs]
        add = [m["class_mean"].get("add_s") for _, m in runs]
        best_run = max(runs, key=lambda rm: rm[1]["class_mean"][ACC_KEY]) if runs else None
        best, best_m = best_run if best_run else (None, None)
        agg[c] = {
            "seeds": [r.seed for r, _ in runs],
            "objects": {oid: {"values": v, "mean": _mean_std(v)[0], "std": _mean_std(v)[1]}
                        for oid, v in per_obj.items()},
            "average": {"values": avg, "mean": _mean_std(avg)[0], "std": _mean_std(avg)[1]},
            "class_mean_add_s_m": {"values": add, "mean": _mean_std([x for x in add if x is not None])[0],
                                   "std": _mean_std([x for x in add if x is not None])[1]},
            "best_seed": best.seed if best else None,
            "best": ({oid: best_m["objects"].get(oid, {}).get(ACC_KEY) for oid in objects}
                     | {"average": best_m["class_mean"][ACC_KEY]}) if best_m else None,
        }
    return {"objects": objects, "configs": agg}


def run_outcomes(r: RunRecord) -> tuple[Outcomes | None, Outcomes | None]:
    """A run's per-instance outcomes (with the depth refinement, the network alone): from its ``errors.csv``
    in OUT (:func:`~mpf6d.evaluation.paired.correct_by_instance`), or for an imported run those its
    results.json carried (None where neither has them)."""
    if r.metrics is None:
        return None, None
    if r.source is not None:
        got = r.outcomes or {}
        return got.get("with_icp"), got.get("network_only")
    return (correct_by_instance(r.eval_dir),
            correct_by_instance(r.eval_dir / NETWORK_ONLY) if r.metrics_network is not None else None)


def encode_run_outcomes(r: RunRecord, lists: dict[str, list[str]]) -> dict | None:
    """results.json's form of :func:`run_outcomes`: per scoring (``with_icp``, ``network_only``)
    :func:`~mpf6d.evaluation.paired.encode_outcomes`, ``{"instances": digest, "correct": "0110…"}``; ``lists``
    (digest -> the sorted instances as "scene/im/obj/rank") collects the instance lists, written once for all
    runs. None for a run without outcomes."""
    out = {name: encode_outcomes(got, lists)
           for name, got in zip(("with_icp", "network_only"), run_outcomes(r)) if got is not None}
    return out or None


def decode_run_outcomes(encoded: dict | None, lists: dict[str, list[str]]) -> dict | None:
    """:func:`encode_run_outcomes` back to ``{"with_icp" / "network_only": {instance: correct}}``; a scoring
    that does not decode (:func:`~mpf6d.evaluation.paired.decode_outcomes`) is left out, unpaired. None
    without any."""
    decoded = {name: decode_outcomes(e, lists) for name, e in (encoded or {}).items()}
    out = {name: got for name, got in decoded.items() if got is not None}
    return out or None


def paired_vs_small(records: list[RunRecord], configs: list[str]) -> dict[str, list[dict]]:
    """Per config other than `small`: for each seed that both it and `small` have evaluated, the
    :func:`~mpf6d.evaluation.paired.paired_test` against `small`'s run of that seed, with the depth refinement (``with_icp``) and the
    network's own poses (``network_only``, where both have them): from the runs' ``errors.csv`` in OUT, or an
    imported run's outcomes carried in its results.json (:func:`run_outcomes`; an import without them is
    not paired). ``{}`` without `small`."""
    small = {r.seed: run_outcomes(r) for r in records if r.config == "small"}
    paired: dict[str, list[dict]] = {}
    for c in configs:
        if c == "small":
            continue
        for r in records:
            if r.config != c or r.seed not in small:
                continue
            (b_icp, b_net), (o_icp, o_net) = small[r.seed], run_outcomes(r)
            if b_icp is None or o_icp is None:
                continue
            try:
                entry = {"seed": r.seed, "with_icp": paired_test(b_icp, o_icp),
                         "network_only": (paired_test(b_net, o_net) if b_net is not None and o_net is not None
                                          else None)}
            except ValueError as e:  # said in the table, not a stop: the accuracies stand without it
                entry = {"seed": r.seed, "with_icp": None, "network_only": None, "error": str(e)}
            paired.setdefault(c, []).append(entry)
    return paired


def paired_note(paired: dict[str, list[dict]]) -> str | None:
    """The table's note on :func:`paired_vs_small` (None when nothing is paired)."""
    if not paired:
        return None

    def one(t: dict | None) -> str:
        if t is None:
            return "n/a"
        return f"{t['mended']} / {t['lost']} (p {t['p']:.2g}: {paired_verdict(t)} `small`)"

    parts = [f"`{c}` seed {e['seed']}: " + (f"not paired, {e['error']}" if "error" in e else
                                             f"with the depth refinement {one(e['with_icp'])}, the network alone "
                                             f"{one(e['network_only'])}")
             for c, entries in paired.items() for e in entries]
    sizes = sorted({e["with_icp"]["instances"] for entries in paired.values() for e in entries if e["with_icp"]})
    n = " / ".join(str(k) for k in sizes) or "n/a"
    return (f"Paired by instance against `small` of the same seed (the same {n} test instances, pooled over "
            f"objects; mended / lost: instances the config gets right and `small` misses, and the reverse; exact "
            f"two-sided sign test, a difference at p < {PAIRED_ALPHA} counts; it tests the frames, not the training "
            f"seed, and with several comparisons a p near the level is weak evidence): " + "; ".join(parts) + ".")


def _kept_metrics(m: dict | None) -> dict | None:
    """What results.json keeps of an evaluation's metrics.json."""
    return None if m is None else {k: m[k] for k in ("objects", "all", "class_mean") if k in m}


def _machine(device: str | None) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        tv = version("torch")
    except PackageNotFoundError:
        tv = "?"
    desc = f"{platform.machine()} {os.cpu_count()}-core CPU"
    if device and device.startswith("cuda"):
        import torch

        if torch.cuda.is_available():
            desc += f", {torch.cuda.get_device_name(torch.device(device))}"
    return f"{desc}, torch {tv}, Python {platform.python_version()}"


def accuracy_table(agg: dict, configs: list[str]) -> str:
    """Rows: objects (symmetric ones in italics) + **Average**; a column per config (mean (std) over its
    seeds), and `small`'s best-of-N beside its own."""
    objs = agg["objects"]
    n_small = len(agg["configs"].get("small", {}).get("seeds", []))
    best_col = n_small > 0  # no best-of column without a run of `small` to pick
    cols = []
    for c in configs:
        cols.append(COLUMN_NAMES.get(c, f"`{c}`"))
        if c == "small" and best_col:
            cols.append(f"`small`, best of {n_small}")
    lines = ["| Objects | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]

    def row(label: str, key: str | None) -> str:
        cells = []
        for c in configs:
            g = agg["configs"][c]
            vals = g["average"]["values"] if key is None else g["objects"].get(key, {}).get("values", [])
            cells.append(_cell(vals))
            if c == "small" and best_col:
                b = g["best"]
                cells.append(_pct(None if b is None else b["average" if key is None else key]))
        return f"| {label} | " + " | ".join(cells) + " |"

    for oid in sorted(objs, key=int):
        name = display_name(int(oid), objs[oid]["name"])
        lines.append(row(f"*{name}*" if objs[oid]["symmetric"] else name, oid))
    lines.append(row("**Average**", None))
    return "\n".join(lines)


def paper_table(agg: dict, agg_net: dict, configs: list[str], figures: dict[int, tuple[float, ...]] = PAPER_ABLATION,
                columns: tuple[str, ...] = PAPER_COLUMNS) -> str | None:
    """The table's objects and average beside one of the paper's tables (``figures``: obj_id -> its % per
    column, ``columns``: the configs those columns stand for; by default its ablation table,
    :data:`PAPER_ABLATION`): each cell ours with the depth refinement / ours, the network alone (the paper's
    setting) / the paper's; then the orders of the configs by average. None without a config of that table."""
    cols = [c for c in columns if c in configs]
    if not cols:
        return None
    objs = [oid for oid in sorted(agg["objects"], key=int) if int(oid) in figures]

    def paper(c: str, oid: str) -> float:
        return figures[int(oid)][columns.index(c)]

    def ours(g: dict, c: str, oid: str | None) -> float | None:
        cfg = g["configs"][c]
        m = cfg["average"]["mean"] if oid is None else cfg["objects"].get(oid, {}).get("mean")
        return None if m is None else 100 * m

    def cell(c: str, oid: str | None, theirs: float) -> str:
        mine = [ours(g, c, oid) for g in (agg, agg_net)]
        return " / ".join("n/a" if v is None else f"{v:.1f}" for v in mine) + f" / {theirs:.1f}"

    lines = ["| Objects | " + " | ".join(COLUMN_NAMES[c] for c in cols) + " |", "|---|" + "---|" * len(cols)]
    for oid in objs:
        name = display_name(int(oid), agg["objects"][oid]["name"])
        label = f"*{name}*" if agg["objects"][oid]["symmetric"] else name
        lines.append(f"| {label} | " + " | ".join(cell(c, oid, paper(c, oid)) for c in cols) + " |")
    here = {c: statistics.mean(paper(c, o) for o in objs) for c in cols} if objs else {}
    if here:
        lines.append("| **Average** (these objects) | " + " | ".join(cell(c, None, here[c]) for c in cols) + " |")
    lines.append("| Average of the paper's 13 objects | " + " | ".join(
        f"— / — / {statistics.mean(paper(c, str(o)) for o in figures):.1f}" for c in cols) + " |")

    def order(avg: dict) -> str:
        ranked = sorted((c for c in cols if avg.get(c) is not None), key=lambda c: -avg[c])
        return " > ".join(f"{COLUMN_NAMES[c].split(' (')[0]} {avg[c]:.1f}" for c in ranked) or "n/a"

    return ("\n".join(lines) + "\n\nOrder by average: ours with the depth refinement "
            + order({c: ours(agg, c, None) for c in cols}) + "; ours, the network alone "
            + order({c: ours(agg_net, c, None) for c in cols}) + "; the paper's (these objects) " + order(here) + ".")


def render_table(a: argparse.Namespace, agg: dict, records: list[RunRecord], sizes: dict, command: str,
                 costs: dict | None = None) -> str:
    """The markdown table and its notes; ``costs``: config -> :func:`measure_costs`'s figures (``--retime``)."""
    costs = costs or {}
    configs = [c for c in a.configs]
    has_small = "small" in configs
    table = accuracy_table(agg, configs)
    agg_net = aggregate(records, configs, "metrics_network")
    net_table = (accuracy_table(agg_net, configs)
                 if any(agg_net["configs"][c]["average"]["values"] for c in configs) else None)
    # configs with fewer network-only scores than scores (runs imported from a file without them)
    net_short = [f"`{c}` {len(agg_net['configs'][c]['seeds'])}/{len(agg['configs'][c]['seeds'])}" for c in configs
                 if len(agg_net["configs"][c]["seeds"]) < len(agg["configs"][c]["seeds"])]

    # honesty: seeds, budget, failures, and whether `small` is ahead
    notes = []
    seeds_done = {c: len(agg["configs"][c]["seeds"]) for c in configs}
    wanted = {c: seeds_of(a, c) for c in configs}
    if min(wanted.values()) < 3:
        few = ", ".join(f"`{c}` {n}" for c, n in wanted.items() if n < 3)
        notes.append(f"**Fewer seeds than the paper's three: {few}.**" +
                     (" With one seed there is no std" + (" and `small`'s best-of column equals its mean column"
                                                          if wanted.get("small") == 1 else "") + "."
                      if min(wanted.values()) == 1 else ""))
    short = {c: n for c, n in seeds_done.items() if n < wanted[c]}
    if short:
        notes.append("**Missing runs** (failed or not evaluated; cells average the evaluated seeds only): " +
                     ", ".join(f"`{c}` {n}/{wanted[c]}" for c, n in short.items()) + ".")
    reduced = [f"{k.replace('_', ' ')} {getattr(a, k)} (full: {getattr(FULL, k)})"
               for k in ("train_frames", "val_frames", "test_frames", "steps") if getattr(a, k) < getattr(FULL, k)]
    if reduced:
        notes.append("**Reduced budget** — " + ", ".join(reduced) + ": not the full benchmark.")
    paired = paired_vs_small(records, configs)
    if has_small and agg["configs"]["small"]["average"]["mean"] is not None:
        ms = agg["configs"]["small"]["average"]["mean"]
        ahead, tied, behind = [], [], []
        by_test = []
        for c in configs:
            if c == "small" or agg["configs"][c]["average"]["mean"] is None:
                continue
            mc = agg["configs"][c]["average"]["mean"]
            tests = [e["with_icp"] for e in paired.get(c, []) if e.get("with_icp")]
            if len(tests) == 1 and len(agg["configs"][c]["seeds"]) == 1 == len(agg["configs"]["small"]["seeds"]):
                # one seed each: the paired test on the same instances decides, not the averages' difference
                said = {"ahead of": "behind", "behind": "ahead of", "tied with": "tied with"}[paired_verdict(tests[0])]
                (ahead if said == "ahead of" else tied if said == "tied with" else behind).append(
                    f"`{c}` ({mc * 100:.1f}; paired p {tests[0]['p']:.2g})")
                by_test.append(c)
            else:
                (ahead if ms > mc else tied if ms == mc else behind).append(f"`{c}` ({mc * 100:.1f})")
        parts = [("ahead of " + ", ".join(ahead)) if ahead else "ahead of none"]
        if tied:
            parts.append("**tied with " + ", ".join(tied) + "**")
        if behind:
            parts.append("**behind " + ", ".join(behind) + "**")
        verdict = f"`small` average {ms * 100:.1f} %: " + "; ".join(parts) + "."
        rest = len(ahead + tied + behind) - len(by_test)
        if by_test:
            verdict += (f" (One seed each: decided by the paired test below, at p < {PAIRED_ALPHA}"
                        + (f"; {rest} other{'s' if rest > 1 else ''} by the averages" if rest else "") + ".)")
        if rest and agg["configs"]["small"]["average"]["std"] is None:
            verdict += " (No std with one seed: differences of a few points between averages may be noise.)"
        notes.append(verdict)
    if (pn := paired_note(paired)) is not None:
        notes.append(pn)

    add_rows = ["| | " + " | ".join(COLUMN_NAMES.get(c, c) for c in configs) + " |", "|---|" + "---|" * len(configs)]

    def mm(c: str) -> str:
        g = agg["configs"][c]["class_mean_add_s_m"]
        if g["mean"] is None:
            return "n/a"
        return f"{g['mean'] * 1000:.1f}" + (f" ({g['std'] * 1000:.1f})" if g["std"] is not None else "")

    add_rows.append("| mean ADD(-S), mean over objects (mm) | " + " | ".join(mm(c) for c in configs) + " |")

    def walls(c: str, attr: str) -> str:
        v = [getattr(r, attr) for r in records if r.config == c and getattr(r, attr) is not None]
        return f"{statistics.fmean(v) / 60:.1f}" if v else "n/a"

    add_rows.append("| train wall time per run (min) | " + " | ".join(walls(c, "train_wall_s") for c in configs) + " |")
    add_rows.append("| training time per run, validations excluded (min) | "
                    + " | ".join(walls(c, "train_s") for c in configs) + " |")
    add_rows.append("| eval wall time per run (min) | " + " | ".join(walls(c, "eval_wall_s") for c in configs) + " |")
    if any(r.eval_network_wall_s is not None for r in records):
        add_rows.append("| eval wall time per run, network only (min) | "
                        + " | ".join(walls(c, "eval_network_wall_s") for c in configs) + " |")

    def infer(c: str, k: int) -> str:
        v = [r.inference[str(k)]["total_ms_median"] for r in records
             if r.config == c and r.inference is not None and str(k) in r.inference]
        return f"{statistics.fmean(v):.0f}" if v else "n/a"

    for k in BENCH_OBJECTS:
        add_rows.append(f"| inference per frame, {k} object{'s' if k > 1 else ''} (ms, median) | "
                        + " | ".join(infer(c, k) for c in configs) + " |")

    def cost(c: str, what: str) -> str:
        g = costs.get(c)
        if g is None:
            return "n/a"
        if what == "step":
            return f"{g['train_step']['step_time_s']:.3f}"
        if what == "steps":
            return f"{g['train_step']['step_time_s'] * a.steps / 60:.1f}"
        return f"{g['inference'][what]['total_ms_median']:.0f}" if what in (g.get("inference") or {}) else "n/a"

    if costs:
        add_rows.append(f"| training step, idle cores (s, mean of {TRAIN_TIMING_STEPS} steps; `--retime`) | "
                        + " | ".join(cost(c, "step") for c in configs) + " |")
        add_rows.append(f"| {a.steps:,} steps at that rate (min) | " + " | ".join(cost(c, "steps") for c in configs)
                        + " |")
        for k in BENCH_OBJECTS:
            add_rows.append(f"| inference per frame, {k} object{'s' if k > 1 else ''}, idle cores (ms, median; "
                            f"`--retime`) | " + " | ".join(cost(c, str(k)) for c in configs) + " |")
    timed = [f for r in records for f in (r.inference or {}).values()]

    seeds_txt = ", ".join(str(s) for s in range(a.seeds))
    if any(seeds_of(a, c) != a.seeds for c in configs):
        seeds_txt += " (" + ", ".join(f"`{c}`: 0–{seeds_of(a, c) - 1}" if seeds_of(a, c) > 1 else f"`{c}`: 0"
                                      for c in configs if seeds_of(a, c) != a.seeds) + ")"
    best_seed = agg["configs"].get("small", {}).get("best_seed")
    body = [
        "ADD(-S) < 0.1 d accuracy (%) on the held-out synthetic-LineMOD test split, LineMOD protocol "
        "(`mpf6d eval --protocol linemod`: ADD, ADD-S for the symmetric *eggbox* and *glue*; a lost instance "
        "is a failure). Cells: mean (sample std, n−1) over training seeds; the average row is the mean over "
        "objects per run, then over seeds." + (f" Best of N: the `small` run with the best average "
                                               f"(seed {best_seed})." if has_small else ""),
        "",
        table,
        "",
        *[f"- {n}" for n in notes],
        "",
        "\n".join(add_rows),
        "",
        *(["The network's own poses (`mpf6d eval ... --icp-iters 0`: no depth refinement, as the paper scores "
           "MPF6D; the same checkpoints, frames and protocol; a run imported without it says n/a)."
           + (f" Best of N: seed {agg_net['configs']['small']['best_seed']}."
              if has_small and agg_net["configs"]["small"]["best_seed"] is not None else "")
           + (" Fewer runs scored so than above (cells average those): " + ", ".join(net_short) + "."
              if net_short else ""),
           "", net_table, ""] if net_table else []),
        *(["Beside the paper's ablation table (real LineMOD, 50 epochs, its Table \"Ablation studies ... on the "
           "LineMOD dataset\": ADD(-S) < 0.1 d with the refiner, no ICP), on this table's objects. Cells: ours "
           "with the depth refinement (the first table) / ours, the network alone (the second; the paper's "
           "setting) / the paper's; ours are means over seeds:", "", pt, ""]
          if (pt := paper_table(agg, agg_net, configs)) else []),
        *(["The baseline beside the paper's LineMOD table (its comparison with other methods: real LineMOD, "
           "each method with its own refinement, ADD(-S) < 0.1 d; the only place the paper gives DenseFusion, "
           "and its MPF6D there is the mean of three runs, higher than in the ablation table). Cells as above; "
           "ours are means over seeds:", "", bt, ""]
          if "densefusion" in configs and (bt := paper_table(agg, agg_net, configs, PAPER_LINEMOD,
                                                            PAPER_LINEMOD_COLUMNS)) else []),
        *(["Validation on the way (the training seed's held-out frames, `metrics.csv` of each run; "
            "`validation.png` draws every validation):", "", vt, ""] if (vt := validation_table(records, configs))
          else []),
        f"- Budget: {a.steps} optimiser steps per run (`--set train.max_steps={a.steps} train.epochs=…`, "
        f"the configs' own batch size), the same for every config; evaluated checkpoint: `{a.eval_checkpoint}.pt`.",
        f"- Training seeds (`train.seed`): {seeds_txt}. Data: training master seed {a.data_seed}: "
        f"{sizes['train'][0]} frames / {sizes['train'][1]} instances (train split), validation {sizes['val'][0]} "
        f"frames / {sizes['val'][1]} instances (its test split); held-out test master seed {a.test_seed}: "
        f"{sizes['test'][0]} frames / {sizes['test'][1]} instances (test split; no frame, clutter shape, texture "
        f"or noise field of it is used in training).",
        f"- Scene: `mpf6d synth {' '.join(SYNTH_SCENE)}` on the six meshes of `../shared/data/linemod_models/`.",
        f"- Extra overrides: {' '.join(a.extra_set) if a.extra_set else 'none'}; device: {a.device or 'auto'}.",
        f"- Machine: {_machine(a.device)}.",
        (f"- Inference: `mpf6d bench --checkpoint CKPT --frames {BENCH_FRAMES} --objects K --threads "
         f"{timed[0]['threads']} --json` on each evaluated checkpoint: a 640×480 frame on {timed[0]['device']}, "
         f"the checkpoint's own inference settings (refiner iterations, depth refinement: what the table's "
         f"accuracies were scored with), one timing at a time; load average at the start "
         f"{min(f['load_average'][0] for f in timed):.2f}–{max(f['load_average'][0] for f in timed):.2f}."
         if timed else "- Inference: not timed."),
    ]
    if costs:
        c_loads = [f["load_average"][0] for g in costs.values() for f in (g.get("inference") or {}).values()]
        c_loads += [g["train_step"]["load_average"] for g in costs.values()]
        body.append(f"- Costs (`--retime`, rows marked so): per config, back to back after the trainings, on idle "
                    f"cores (load average at the start {min(c_loads):.2f}–{max(c_loads):.2f}): "
                    f"{TRAIN_TIMING_STEPS} training steps of `mpf6d train --config CONFIG` on the same frames, and "
                    f"`mpf6d bench --checkpoint CKPT --frames {BENCH_FRAMES} --objects K --json` of each config "
                    f"whose evaluated checkpoint is in OUT (n/a: trained by an earlier invocation"
                    + (", except where that config's last figures were kept: "
                       + "; ".join(f"`{c}` of {g.get('inference_measured') or 'an unknown date'} "
                                   f"({g['inference_source']})" for c, g in costs.items() if g.get("inference_source"))
                       if any(g.get("inference_source") for g in costs.values()) else "") + ").")
    body.append(f"- Command: `{command}`")
    imported = sorted({r.source for r in records if r.source} | {g["source"] for g in costs.values() if "source" in g}
                      | {g["inference_source"] for g in costs.values()
                         if str(g.get("inference_source", "")).endswith(".json")})
    if imported:
        body.append("- From earlier invocations (`--results-from`, same budget and data): "
                    + "; ".join(f"`{src}`: " + ", ".join(f"`{r.config}` seed {r.seed}" for r in records
                                                         if r.source == src)
                                + (" (costs of " + ", ".join(f"`{c}`" for c, g in costs.items()
                                                             if src in (g.get("source"), g.get("inference_source")))
                                   + ")" if any(src in (g.get("source"), g.get("inference_source"))
                                                for g in costs.values()) else "")
                                for src in imported))
    failed = [r for r in records if r.status.startswith("failed")]
    if failed:
        body.append("- Failed: " + "; ".join(f"`{r.config}` seed {r.seed}: {r.status}" for r in failed))
    notes_runs = [f"`{r.config}` seed {r.seed}: {n}" for r in records for n in r.notes]
    if notes_runs:
        body.append("- Notes: " + "; ".join(notes_runs))
    return "\n".join(body) + "\n"


def copy_best_small(agg: dict, records: list[RunRecord], dest: Path, command: str, test_data: Path) -> None:
    seed = agg["configs"]["small"]["best_seed"]
    r = next(r for r in records if r.config == "small" and r.seed == seed)
    assert r.checkpoint is not None and r.metrics is not None
    from mpf6d.checkpoint import save_weights_only

    save_weights_only(r.checkpoint, dest)  # inference needs none of last.pt's optimiser / RNG state
    size_mb = dest.stat().st_size / 2**20
    cfg_dest = dest.with_suffix(".yaml")
    m = r.metrics
    per_obj = ", ".join(f"{display_name(int(k), o['name'])} {o[ACC_KEY] * 100:.1f}"
                        for k, o in sorted(m["objects"].items(), key=lambda kv: int(kv[0])))
    header = [
        f"# Resolved config of {dest.name}: the best `small` run (seed {seed}, by average accuracy) of",
        f"#   {command}",
        f"# ({r.checkpoint}). Held-out test split, LineMOD protocol: ADD(-S) < 0.1 d "
        f"{m['class_mean'][ACC_KEY] * 100:.1f} % (mean over objects; {per_obj}).",
        "# Check it (the test set is the benchmark's second `mpf6d synth` run, recreated by the command above):",
        f"#   mpf6d eval --checkpoint {dest} --data {test_data} --split test --protocol linemod --out DIR",
    ]
    cfg_dest.write_text("\n".join(header) + "\n" + (r.run_dir / "config.yaml").read_text())
    print(f"copied the weights of {r.checkpoint} -> {dest} ({size_mb:.1f} MB), config -> {cfg_dest}")
    if size_mb > CHECKPOINT_LIMIT_MB:
        print(f"warning: {dest} is {size_mb:.1f} MB, over the {CHECKPOINT_LIMIT_MB} MB the repository takes")


# ------------------------------------------------------------------------------------------------------ main
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/linemod_synth"), help="benchmark folder (data, runs, eval, "
                   "table.md, results.json); default runs/linemod_synth")
    p.add_argument("--models", type=Path, default=DEFAULT_MODELS, help="LineMOD meshes (read in place, never copied)")
    p.add_argument("--train-frames", type=int, default=FULL.train_frames,
                   help=f"training frames (full: {FULL.train_frames})")
    p.add_argument("--val-frames", type=int, default=FULL.val_frames,
                   help=f"validation frames (the training seed's test split; full: {FULL.val_frames})")
    p.add_argument("--test-frames", type=int, default=FULL.test_frames,
                   help=f"held-out test frames (full: {FULL.test_frames})")
    p.add_argument("--steps", type=int, default=FULL.steps, help=f"optimiser steps per run (full: {FULL.steps})")
    p.add_argument("--seeds", type=int, default=FULL.seeds,
                   help=f"training seeds 0..N-1 per config (full: {FULL.seeds})")
    p.add_argument("--seeds-of", nargs="+", default=[], metavar="CONFIG=N",
                   help="another seed count for some configs (e.g. small=3 with --seeds 1: three seeds of `small`, "
                        "one of the others); the table says which have fewer than three")
    p.add_argument("--configs", nargs="+", default=list(CONFIGS), help="configs (default: small, the three "
                   "ablations, densefusion)")
    p.add_argument("--data-seed", type=int, default=1, help="master seed of the training/validation frames (default 1)")
    p.add_argument("--test-seed", type=int, default=2, help="master seed of the held-out test frames (default 2)")
    p.add_argument("--device", default=None, help="torch device for training and evaluation (cuda for a GPU run; "
                   "default: the configs' auto)")
    p.add_argument("--workers", type=int, default=None, help="render processes and train.workers (default: "
                   "synth one per core, the configs' train.workers)")
    p.add_argument("--eval-checkpoint", choices=("last", "best"), default="last",
                   help="last.pt after exactly --steps (default: the same budget for all) or best.pt (lowest "
                        "validation ADD(-S))")
    p.add_argument("--set", dest="extra_set", nargs="+", default=[], metavar="KEY=VALUE",
                   help="extra config overrides for every run (e.g. train.batch_size=16); shown in the table")
    p.add_argument("--keep-going", action="store_true", help="on a failed run, go on with the others (table "
                   "marks it; exit status 1)")
    p.add_argument("--copy-best-small", type=Path, default=None, metavar="PATH",
                   help="copy the best `small` checkpoint to PATH (e.g. checkpoints/linemod_synth_small.pt) and "
                        "its config to PATH with .yaml")
    p.add_argument("--retime", action="store_true", help="after the trainings, time each config's training "
                   "step and (where OUT has its evaluated checkpoint) its inference, back to back on "
                   "idle cores, into OUT/costs/: the table's cost rows under one condition")
    p.add_argument("--results-from", nargs="+", type=Path, default=[], metavar="RESULTS_JSON",
                   help="earlier invocations' results.json (e.g. docs/results/...): their evaluated runs and costs "
                        "join the table when budget and data match (refused otherwise), and are not trained again")
    p.add_argument("--retrain", nargs="+", default=[], metavar="CONFIG",
                   help="train these configs in OUT although --results-from has them (e.g. to score in a way the "
                        "file lacks a run whose checkpoint is gone); the new run replaces the import")
    p.add_argument("--no-train", action="store_true", help="start or continue no training: the table of what is "
                   "trained (in OUT, or --results-from), the rest reported missing; with --retime, costs of all")
    p.add_argument("--quiet", action="store_true", help="train/eval output to the logs only")
    a = p.parse_args(argv)
    if a.data_seed == a.test_seed:
        p.error("--data-seed and --test-seed must differ: the test frames' seed must never train")
    if min(a.train_frames, a.val_frames, a.test_frames, a.steps, a.seeds) < 1:
        p.error("--train-frames, --val-frames, --test-frames, --steps and --seeds must be >= 1")
    seeds = {}
    for item in a.seeds_of:
        config, _, n = item.partition("=")
        if config not in a.configs or not n.isdigit() or int(n) < 1:
            p.error(f"--seeds-of {item!r}: CONFIG=N with CONFIG one of --configs and N >= 1")
        seeds[config] = int(n)
    a.seeds_of = seeds
    if unknown := [c for c in a.retrain if c not in a.configs]:
        p.error(f"--retrain {' '.join(unknown)}: not in --configs")
    if a.copy_best_small is not None and "small" not in a.configs:
        p.error("--copy-best-small needs 'small' in --configs")
    if not (a.models / "models_info.json").is_file():
        p.error(f"no LineMOD meshes at {a.models} (models_info.json missing)")
    return a


def kept_costs(configs: list[str], out: Path, earlier_costs: dict) -> dict:
    """Each config's costs without timing again: the last ``--retime`` in OUT, else an earlier invocation's
    (``--results-from``); a config with neither is left out."""
    kept = {}
    for c in configs:
        if (stored := _read_json(out / "costs" / f"{c}.json")) is not None:
            kept[c] = stored
        elif c in earlier_costs:
            kept[c] = earlier_costs[c]
    return kept


#: where an interim write goes (never over an invocation's complete table.md / results.json)
INTERIM_FILES = {"table.md": "table.interim.md", "results.json": "results.interim.json"}


def write_interim(*args, **kw) -> None:
    """:func:`write_results` with ``final=False``; a failure is a warning (the invocation goes on)."""
    try:
        write_results(*args, **kw, final=False)
    except Exception as e:  # an interim table must never stop the runs
        print(f"linemod_synth: interim table not written: {e!r}", file=sys.stderr)


def write_results(a: argparse.Namespace, out: Path, records: list[RunRecord], sizes: dict, command: str,
                  costs: dict, data: tuple[Path, Path], final: bool = True) -> dict:
    """Write OUT/table.md, OUT/results.json and OUT/validation.png from what ``records`` hold now; return the
    aggregate. ``final`` False: an interim write after one run of an invocation whose other runs are still to
    come (their status ``pending``: the table's missing runs), into :data:`INTERIM_FILES` instead, so that
    an invocation ended midway leaves its finished runs' table behind and an earlier invocation's complete one
    stands; results.json's ``complete`` says which."""
    train_data, test_data = data
    agg = aggregate(records, a.configs)
    if final:
        plot_validation(records, out / "validation.png")
    table = render_table(a, agg, records, sizes, command, costs)
    if final:
        print("\n" + table)
    pending = sum(r.status == "pending" for r in records)
    title = "# Synthetic-LineMOD ablation benchmark" + ("" if final else
                                                        f" (interim: {pending} of {len(records)} runs to come)")
    name = (lambda n: n) if final else INTERIM_FILES.get
    (out / name("table.md")).write_text(title + "\n\n" + table)
    outcome_keys: dict[str, list] = {}
    _write_json(out / name("results.json"), {
        "complete": final, "command": command, "machine": _machine(a.device),
        "budget": {"steps": a.steps, "seeds": list(range(a.seeds)),
                   "seeds_of": {c: list(range(seeds_of(a, c))) for c in a.configs},
                   "eval_checkpoint": a.eval_checkpoint,
                   "extra_overrides": a.extra_set, "device": a.device, "full": FULL.__dict__},
        "data": {"models": str(a.models), "synth": SYNTH_SCENE, "train_seed": a.data_seed, "test_seed": a.test_seed,
                 "train": {"path": str(train_data), "split": "train", "frames": sizes["train"][0],
                           "instances": sizes["train"][1]},
                 "val": {"path": str(train_data), "split": "test", "frames": sizes["val"][0],
                         "instances": sizes["val"][1]},
                 "test": {"path": str(test_data), "split": "test", "frames": sizes["test"][0],
                          "instances": sizes["test"][1]}},
        "aggregate": agg,
        "aggregate_network": aggregate(records, a.configs, "metrics_network"),
        "runs": [{"config": r.config, "seed": r.seed, "status": r.status, "run_dir": str(r.run_dir),
                  "checkpoint": str(r.checkpoint) if r.checkpoint else None, "train_wall_s": r.train_wall_s,
                  "train_s": r.train_s, "eval_wall_s": r.eval_wall_s,
                  "eval_network_wall_s": r.eval_network_wall_s, "notes": r.notes, "inference": r.inference,
                  "source": r.source, "validation": r.validation,
                  "metrics": _kept_metrics(r.metrics), "metrics_network": _kept_metrics(r.metrics_network),
                  "outcomes": encode_run_outcomes(r, outcome_keys)}
                 for r in records],
        "outcome_instances": outcome_keys,  # filled by the runs' encode_run_outcomes above
        "costs": costs,
        "paired_vs_small": paired_vs_small(records, a.configs),
    })
    return agg


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    out = a.out
    out.mkdir(parents=True, exist_ok=True)
    command = "OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/linemod_synth.py " + " ".join(
        shlex.quote(x) for x in (sys.argv[1:] if argv is None else argv))
    try:
        train_data, test_data = render_data(a, out)
    except StepFailed as e:
        print(f"linemod_synth: {e}", file=sys.stderr)
        return 2
    sizes = {"train": split_sizes(train_data, "train"), "val": split_sizes(train_data, "test"),
             "test": split_sizes(test_data, "test")}
    try:
        earlier, earlier_costs = load_earlier(a.results_from, a, sizes)
    except StepFailed as e:
        print(f"linemod_synth: {e}", file=sys.stderr)
        return 2
    records = [RunRecord(c, s, out / "runs" / c / f"seed{s}", out / "eval" / c / f"seed{s}")
               for c in a.configs for s in range(seeds_of(a, c))]
    def imported(r: RunRecord) -> bool:
        # a run begun or evaluated in OUT is this invocation's; otherwise an earlier invocation's stands for it
        return ((r.config, r.seed) in earlier and r.config not in a.retrain
                and not ((r.eval_dir / EVAL_MARKER).is_file() or (r.run_dir / "last.pt").is_file()))

    for r in records:  # the imported runs first, so that an interim table holds them from the start
        if imported(r):
            import_run(r, earlier[(r.config, r.seed)])
    for r in records:
        if r.source is not None:
            continue
        if a.no_train and (_read_json(r.run_dir / TRAIN_MARKER) or {}).get("steps") != a.steps:
            r.status = "not run (--no-train)"
            print(f"\n== {r.config} seed {r.seed}: not trained for {a.steps} steps in {out}, left out (--no-train)")
            continue
        try:
            train_one(r, a, train_data, out)
            evaluate_one(r, a, test_data, out)
            time_one(r, a, out)
            read_validation(r)
        except (StepFailed, Mpf6dError) as e:  # Mpf6dError: a config that does not load
            r.status = f"failed: {e}"
            print(f"linemod_synth: {e}", file=sys.stderr)
        write_interim(a, out, records, sizes, command, kept_costs(a.configs, out, earlier_costs),
                      (train_data, test_data))
        if r.status.startswith("failed") and not a.keep_going:
            return 2
    costs: dict[str, dict] = {}
    for c in a.configs:
        if a.retime:  # after all training and evaluation, back to back on idle cores
            try:
                here = next((r.checkpoint for r in records if r.config == c and r.status == "evaluated"
                             and r.source is None and r.checkpoint is not None and r.checkpoint.is_file()), None)
                # the figures to keep where OUT lacks the checkpoint: OUT's last --retime first
                before = next((g for g in (_read_json(out / "costs" / f"{c}.json"), earlier_costs.get(c))
                               if keepable_inference(g)), None)
                costs[c] = measure_costs(c, a, train_data, out, here, before)
            except (StepFailed, Mpf6dError) as e:
                print(f"linemod_synth: {e}", file=sys.stderr)
                if not a.keep_going:
                    return 2
        else:
            costs |= kept_costs([c], out, earlier_costs)
    agg = write_results(a, out, records, sizes, command, costs, (train_data, test_data))
    for name in INTERIM_FILES.values():
        (out / name).unlink(missing_ok=True)
    print(f"wrote {out / 'table.md'} and {out / 'results.json'}")
    if a.copy_best_small is not None:
        if agg["configs"]["small"]["best_seed"] is None:
            print("linemod_synth: no evaluated `small` run to copy", file=sys.stderr)
            return 1
        best = next(r for r in records if r.config == "small" and r.seed == agg["configs"]["small"]["best_seed"])
        if best.source:
            print(f"linemod_synth: the best `small` run (seed {best.seed}) is from {best.source}: its checkpoint "
                  f"is not in {out}, nothing copied", file=sys.stderr)
            return 1
        copy_best_small(agg, records, a.copy_best_small, command, test_data)
    return 1 if any(r.status.startswith("failed") for r in records) else 0


if __name__ == "__main__":
    sys.exit(main())
