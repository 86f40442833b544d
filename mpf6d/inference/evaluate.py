"""Run an :class:`~mpf6d.inference.estimator.Estimator` over a dataset split and score it (``mpf6d eval``).

Writes into ``OUT``: the BOP results CSV (``mpf6d_<dataset>-<split>.csv``, per-image times), then —
through :mod:`mpf6d.evaluation` (``score`` and ``write_report``, not re-implemented here) —
``metrics.json``, ``report.md`` with the per-object table in the paper's layout, the accuracy–threshold
curves (PNG), ``errors.csv`` (one row per ground-truth instance: its errors, found, correct), and
``overlays/`` with the estimated poses drawn on a few frames.
"""
from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpf6d.errors import ConfigError, DataError, Mpf6dError
from mpf6d.inference.predict import bop_csv_name


@dataclass
class EvalRun:
    """What :func:`evaluate` produced."""

    metrics: dict
    csv_path: Path
    report_files: dict[str, Path]
    overlays: list[Path] = field(default_factory=list)
    frames: int = 0
    seconds: float = 0.0


def pick_frames(n: int, max_frames: int | None) -> list[int]:
    """Frame indices: all, or ``max_frames`` spread evenly over the split (deterministic)."""
    if max_frames is None or max_frames >= n:
        return list(range(n))
    if max_frames < 1:
        raise Mpf6dError(f"--max-frames must be ≥ 1, got {max_frames}")
    return sorted(set(np.linspace(0, n - 1, max_frames).round().astype(int).tolist()))


def evaluate(est: Any, dataset: Any, protocol: str, out: str | Path, *, max_frames: int | None = None,
             overlays: int = 4, progress: bool = True, model_points: int | None = None,
             faithful_densefusion: bool = False, adds_reverse: bool = False, checkpoint: str = "") -> EvalRun:
    """Estimate poses on (up to ``max_frames`` evenly spread frames of) a split and score them.

    Args:
        est: the estimator; dataset: an opened split (:func:`mpf6d.data.open_dataset`).
        protocol: "linemod", "ycbv" or "bop" (:mod:`mpf6d.evaluation.protocols`).
        out: output folder (created).
        overlays: frames (the first ones scored) whose overlay PNG goes into ``out/overlays``.
        model_points, faithful_densefusion, adds_reverse: passed to :func:`mpf6d.evaluation.score`.
    """
    from mpf6d.data.dataset import models_folder
    from mpf6d.evaluation import score, write_report
    from mpf6d.evaluation.bop_csv import PoseEstimate, write_bop_results
    from mpf6d.inference.visualize import write_png

    if model_points is not None and model_points < 1:  # before the frames run, not after them
        raise ConfigError(f"--model-points must be a positive number of points, got {model_points}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    indices = pick_frames(len(dataset), max_frames)
    if not indices:
        raise DataError(f"split '{dataset.split}' has no frames", dataset.path)
    annotations = [dataset.annotations(i) for i in indices]
    if not any(f.instances for f in annotations):
        raise DataError(f"split '{dataset.split}' has no ground-truth object instances in the "
                        f"{len(indices)} frames evaluated", dataset.path)
    known = set(est.obj_ids)
    est.set_models(dataset.models, only_missing=True)
    # what the protocol scores on, resolved before the frames are run (a problem shows now, not after them)
    scoring = getattr(dataset, "scoring_models", None)
    models = dict(scoring(protocol) if scoring is not None else dataset.models)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(indices), unit="frame", desc="eval", dynamic_ncols=True, disable=None)  # off when not a TTY
    estimates: list[PoseEstimate] = []
    times: list[float] = []
    written: list[Path] = []
    width_px = 0.0  # MSPD thresholds scale with the image width (BOP)
    try:
        for k, i in enumerate(indices):
            frame = dataset[i]
            width_px = float(frame.width)
            t0 = time.perf_counter()
            poses, prepared = est.predict_prepared(frame.rgb, frame.depth, frame.K)
            dt = time.perf_counter() - t0
            times.append(dt)
            estimates += [PoseEstimate(frame.scene_id, frame.im_id, p.obj_id, p.confidence, p.R, p.t, dt)
                          for p in poses]
            if k < overlays:
                written.append(write_png(out / "overlays" / f"{frame.scene_id:06d}_{frame.im_id:06d}.png",
                                         est.draw(prepared, poses)))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    csv_path = out / bop_csv_name(dataset)
    write_bop_results(csv_path, estimates)
    unknown = sorted({inst.obj_id for f in annotations for inst in f.instances} - known)
    result = score(annotations, models, estimates, protocol, model_points=model_points,
                   faithful_densefusion=faithful_densefusion, adds_reverse=adds_reverse,
                   image_width=width_px if protocol == "bop" else None, source=csv_path)
    metrics = result.metrics
    total = float(sum(times))
    metrics["dataset"] = {"path": str(dataset.path), "format": dataset.format, "split": dataset.split,
                          "frames": len(indices), "frames_in_split": len(dataset), "models": models_folder(models)}
    metrics["results"] = str(csv_path)
    # the settings scored, as `mpf6d bench --json` names the ones it timed (Estimator.settings)
    metrics["estimator"] = {"checkpoint": checkpoint, "backend": est.backend, "device": est.network_device,
                            **est.settings.to_dict(), "config": est.config.get("name")}
    metrics["timing"] = {"seconds_per_frame_mean": total / len(times), "seconds_per_frame_median":
                         statistics.median(times), "frames_per_s": len(times) / total if total > 0 else None}
    if unknown:
        metrics["objects_unknown_to_network"] = unknown
    starts_md = (f" from the {est.icp_starts!r} starts (margin {est.icp_start_margin:g})"
                 if est.icp_iters and est.icp_starts != "none" else "")
    timing_md = (f"{len(times)} frames, {metrics['timing']['seconds_per_frame_mean'] * 1000:.1f} ms per frame "
                 f"(median {metrics['timing']['seconds_per_frame_median'] * 1000:.1f} ms), "
                 f"{len(times) / total:.2f} frames/s; backend {est.backend} on {est.network_device}, "
                 f"{est.refine_iters} refiner iterations, {est.icp_iters} ICP iterations"
                 f"{' (point to plane)' if est.icp_iters and est.icp_metric == 'plane' else ''}"
                 f"{starts_md}"
                 f"{', segmentation with test-time flip' if est.seg_test_flip else ''}"
                 f"{f', the best of {est.mask_components} mask components a class' if est.mask_components > 1 else ''}"
                 f". Per-image times are "
                 f"in the CSV's `time` column.")
    extra = [("Estimator", f"Checkpoint `{checkpoint}`; results `{csv_path.name}`."), ("Timing", timing_md)]
    if unknown:
        extra.append(("Objects the network does not know",
                      f"obj_ids {unknown} are in the ground truth but not among the network's objects "
                      f"{sorted(known)}: they count as not found."))
    if written:
        extra.append(("Overlays", "\n\n".join(f"![{p.stem}](overlays/{p.name})" for p in written)
                      + "\n\nGreen dots: model points under the estimated pose; box and axes of the estimate."))
    title = f"MPF6D evaluation on {Path(dataset.path).name} ({dataset.format}), split {dataset.split}"
    files = write_report(metrics, out, result.errors, title=title, extra_sections=extra, instances=result.instances)
    return EvalRun(metrics, csv_path, files, written, len(indices), total)
