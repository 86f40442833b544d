"""Human-readable output of a scoring run: the per-object table, ``report.md``, ``metrics.json``, plots and
``errors.csv`` (one row per ground-truth instance: where the failures are).

Used by ``mpf6d score`` and by ``mpf6d eval`` (which adds its own sections, e.g. timings and pose
overlays, through ``extra_sections``). Tables are laid out like the paper's: one row per object, the
symmetric objects (scored with ADD-S) in italics, then the average rows.
"""
from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from mpf6d.evaluation import metrics as M

_CURVE_LABELS = {"adds": "ADD-S", "add_s": "ADD(-S)", "add": "ADD"}


def _pct(x: float | None, digits: int) -> str:
    return "–" if x is None else f"{100.0 * x:.{digits}f}"


def _mm(x: float | None) -> str:
    return "–" if x is None else f"{1000.0 * x:.2f}"


def _px(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


#: ``errors.csv``'s columns: (name, :attr:`ScoreResult.instances` key, scale, format); lengths in millimetres
_INSTANCE_COLUMNS = (
    ("scene_id", "scene_id", None, "d"), ("im_id", "im_id", None, "d"), ("obj_id", "obj_id", None, "d"),
    ("visib_fract", "visib_fract", 1.0, ".3f"), ("found", "found", None, "b"), ("score", "score", 1.0, ".4g"),
    ("add_mm", "add", 1000.0, ".2f"), ("adds_mm", "adds", 1000.0, ".2f"), ("add_s_mm", "add_s", 1000.0, ".2f"),
    ("mssd_mm", "mssd", 1000.0, ".2f"), ("mspd_px", "mspd", 1.0, ".2f"),
    ("re_deg", "re_deg", 1.0, ".2f"), ("te_mm", "te", 1000.0, ".2f"),
    ("threshold_mm", "threshold", 1000.0, ".2f"), ("correct", "correct", None, "b"),
)


def write_instance_errors(path: str | Path, instances: Mapping[str, np.ndarray], names: Mapping[int, str]) -> Path:
    """Write ``errors.csv``: one row per scored ground-truth instance of :attr:`ScoreResult.instances`.

    Columns (those the protocol has): scene_id, im_id, obj_id, name, visib_fract, found (0/1), score, the
    errors in millimetres (``add_mm``, ``adds_mm``, ``add_s_mm``; BOP: ``mssd_mm``, ``mspd_px`` in pixels),
    ``re_deg`` (rotation error, degrees, not symmetry-aware), ``te_mm`` (translation error), and for
    ``linemod`` ``threshold_mm`` (0.1 d) and ``correct`` (0/1). An instance without an estimate leaves
    its error cells empty; an unknown visibility too.
    """
    path = Path(path)
    cols = [c for c in _INSTANCE_COLUMNS if c[1] in instances]
    header = [c[0] for c in cols[:3]] + ["name"] + [c[0] for c in cols[3:]]
    n = len(instances["obj_id"]) if "obj_id" in instances else 0

    def cell(key: str, scale: float | None, fmt: str, i: int) -> str:
        v = instances[key][i]
        if fmt in ("d", "b"):
            return str(int(v))
        v = float(v) * scale
        return f"{v:{fmt}}" if math.isfinite(v) else ""

    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for i in range(n):
            row = [cell(k, sc, fmt, i) for _, k, sc, fmt in cols]
            w.writerow(row[:3] + [names.get(int(instances["obj_id"][i]), "")] + row[3:])
    return path


def failure_table(metrics: Mapping, instances: Mapping[str, np.ndarray]) -> str | None:
    """Markdown: per object, how its ``linemod`` failures split (from :attr:`ScoreResult.instances`), each
    failed instance once: not found; found with the translation error alone at or over the threshold
    (0.1 d: for ADD with the model about its centre no rotation would rescue it); found with the
    translation inside it (the rotation, mostly, took ADD(-S) over); with the found instances' median
    rotation (degrees; not symmetry-aware, so left out for the symmetric objects) and translation (mm)
    errors. Not-found instances count as failed here also where ``faithful_densefusion`` leaves them out of
    the accuracy. None for the other protocols."""
    need = {"obj_id", "found", "correct", "te", "threshold", "re_deg"}
    if metrics.get("protocol") != "linemod" or not need <= set(instances) or not len(instances["obj_id"]):
        return None
    obj = np.asarray(instances["obj_id"])
    found, correct = np.asarray(instances["found"], bool), np.asarray(instances["correct"], bool)
    te, thr, re = (np.asarray(instances[k], float) for k in ("te", "threshold", "re_deg"))
    rows = ["| Object | n | correct | failed | not found | translation ≥ 0.1 d | rotation (translation "
            "inside) | median rotation error (°) | median translation error (mm) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    totals = np.zeros(5, int)
    for k, v in metrics["objects"].items():
        sel = obj == int(k)
        f = sel & found
        fail = f & ~correct
        far = fail & (te >= thr)
        counts = np.array([sel.sum(), (sel & correct).sum(), (sel & ~correct).sum(), (sel & ~found).sum(),
                           far.sum()])
        totals += counts
        sym = bool(v.get("symmetric"))
        med_re = "—" if sym or not f.any() else f"{np.median(re[f]):.1f}"
        med_te = f"{np.median(te[f]) * 1000:.1f}" if f.any() else "—"
        label = f"*{k} {v.get('name', '')}*" if sym else f"{k} {v.get('name', '')}"
        rows.append(f"| {label.strip()} | {counts[0]} | {counts[1]} | {counts[2]} | {counts[3]} | {counts[4]} | "
                    f"{counts[2] - counts[3] - counts[4]} | {med_re} | {med_te} |")
    rows.append(f"| All | {totals[0]} | {totals[1]} | {totals[2]} | {totals[3]} | {totals[4]} | "
                f"{totals[2] - totals[3] - totals[4]} | | |")
    return "\n".join(rows)


def table_rows(metrics: Mapping) -> tuple[list[str], list[list[str]], list[str]]:
    """(header, rows, notes) of the per-object table of a metrics dict (see :func:`format_table`)."""
    protocol = metrics["protocol"]
    objects = metrics["objects"]
    rows: list[list[str]] = []
    notes: list[str] = []
    if protocol == "linemod":
        header = ["Object", "n", "not found", "false detections", "ADD(-S) mean (mm)", "ADD(-S) < 0.1d (%)"]
        fmt = lambda name, d: [name, str(d.get("n", "")), str(d.get("not_found", "")), _count(d),  # noqa: E731
                               _mm(d.get("add_s")), _pct(d.get("accuracy_add_s_0.1d"), 1)]
    elif protocol == "ycbv":
        header = ["Object", "n", "not found", "false detections", "ADD-S AUC (%)", "ADD(-S) AUC (%)",
                  "ADD-S < 2 cm (%)"]
        fmt = lambda name, d: [name, str(d.get("n", "")), str(d.get("not_found", "")), _count(d),  # noqa: E731
                               _pct(d.get("auc_adds"), 2), _pct(d.get("auc_add_s"), 2), _pct(d.get("under_2cm"), 2)]
    else:
        header = ["Object", "n", "not found", "false detections", "AR MSSD (%)", "AR MSPD (%)", "MSSD mean (mm)",
                  "MSPD mean (px)"]
        fmt = lambda name, d: [name, str(d.get("n", "")), str(d.get("not_found", "")), _count(d),  # noqa: E731
                               _pct(d.get("ar_mssd"), 1), _pct(d.get("ar_mspd"), 1), _mm(d.get("mssd")), _px(d.get("mspd"))]
    for obj_id, d in sorted(objects.items(), key=lambda kv: int(kv[0])):
        name = f"{obj_id} {d.get('name', '')}".strip()
        if d.get("symmetric") and protocol != "bop":
            name = f"*{name}*"
        rows.append(fmt(name, d))
    cm = dict(metrics["class_mean"])
    cm.setdefault("n", None)
    mean_row = fmt("Average (class mean)", cm)
    mean_row[1] = mean_row[2] = mean_row[3] = ""
    all_row = fmt("All instances (pooled)", metrics["all"])
    if protocol == "ycbv":
        rows += [all_row, mean_row]  # PoseCNN / DenseFusion report "ALL" = pooled
        notes.append("Published YCB-Video averages: PoseCNN / DenseFusion 'ALL' = pooled; the MPF6D, PVN3D and "
                     "MaskedFusion 'Average' = class mean (docs/evaluation.md).")
    else:
        rows += [mean_row, all_row]
        if protocol == "linemod":
            notes.append("LineMOD papers' Average row = mean over objects (class mean).")
    if protocol != "bop":
        notes.append("Symmetric objects (in italics, or marked (sym)) are scored with ADD-S; the others with ADD.")
    a = metrics["all"]
    notes.append(f"Not found (counted as failures): {a.get('not_found', 0)} of {a.get('n', 0)} instances.")
    if protocol == "linemod" and metrics.get("settings", {}).get("faithful_densefusion"):
        notes[-1] = (f"Dropped from the denominator (faithful DenseFusion): {a.get('dropped', 0)} of "
                     f"{a.get('n', 0)} instances had no estimate.")
    if "false_detections" in a:
        notes.append(f"False detections (estimates of an object absent from their image; not scored): "
                     f"{a['false_detections']}, {a['false_detections'] / max(1, a.get('n', 0)):.1%} of the instances.")
    return header, rows, notes


def _count(d: Mapping) -> str:
    """The false-detection count of a row ("" where the metrics predate it)."""
    return str(d.get("false_detections", ""))


def format_table(metrics: Mapping, markdown: bool = False) -> str:
    """The per-object table (paper layout) of a metrics dict, as aligned text or as Markdown."""
    header, rows, notes = table_rows(metrics)
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" if i == 0 else "---:" for i in range(len(header))) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines) + "\n\n" + "\n".join(f"- {n}" for n in notes) + "\n"
    plain = [[c.replace("*", "") + (" (sym)" if c.startswith("*") else "") if i == 0 else c for i, c in enumerate(r)] for r in rows]
    widths = [max(len(str(x)) for x in col) for col in zip(header, *plain)]
    def line(cells: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    out = [f"protocol: {metrics['protocol']}", line(header), "  ".join("-" * w for w in widths)]
    n_obj = len(metrics["objects"])
    for k, r in enumerate(plain):
        if k == n_obj:
            out.append("  ".join("-" * w for w in widths))
        out.append(line(r))
    return "\n".join(out + notes) + "\n"


def _json_safe(x):
    if isinstance(x, Mapping):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def metrics_to_json(metrics: Mapping, indent: int | None = 2) -> str:
    """Strict JSON of a metrics dict (non-finite numbers become null)."""
    return json.dumps(_json_safe(metrics), indent=indent, allow_nan=False)


def plot_accuracy_curves(
    errors_per_object: Mapping[int, Mapping[str, np.ndarray]],
    key: str,
    path: str | Path,
    names: Mapping[int, str] | None = None,
    max_threshold: float = M.YCBV_MAX_THRESHOLD_M,
    title: str = "",
) -> Path:
    """PNG of the accuracy–threshold curves (the VOCap step curves) of error ``key`` (metres), one per
    object plus all instances pooled; the legend gives each area (AUC, %)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.5), dpi=110)
    pooled = []
    for obj_id in sorted(errors_per_object, key=int):
        e = np.asarray(errors_per_object[obj_id][key], dtype=np.float64)
        pooled.append(e)
        x, y = M.accuracy_threshold_curve(e, max_threshold)
        label = (names or {}).get(obj_id, str(obj_id))
        ax.step(x * 100.0, y * 100.0, where="pre", lw=1.0, label=f"{label} ({100 * M.vocap(e, max_threshold):.1f})")
    if pooled:
        e = np.concatenate(pooled)
        x, y = M.accuracy_threshold_curve(e, max_threshold)
        ax.step(x * 100.0, y * 100.0, where="pre", lw=2.5, color="black", label=f"all ({100 * M.vocap(e, max_threshold):.1f})")
    label = _CURVE_LABELS.get(key, key)
    ax.set_xlabel(f"{label} threshold (cm)")
    ax.set_ylabel("accuracy (%)")
    ax.set_xlim(0, max_threshold * 100.0)
    ax.set_ylim(0, 100.5)
    ax.grid(alpha=0.3)
    ax.set_title(title or f"Accuracy–threshold curve, {label} (AUC in legend)")
    ax.legend(fontsize=7, loc="lower right", ncol=2 if len(errors_per_object) > 10 else 1)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_bop_recalls(metrics: Mapping, path: str | Path, title: str = "") -> Path:
    """PNG of the BOP recall at each MSSD / MSPD threshold (all instances pooled)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = metrics.get("settings", {})
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), dpi=110)
    for ax, key, xs, xl in (
        (axes[0], "recall_mssd", s.get("mssd_thresholds_diameter_fraction", M.BOP_MSSD_DIAMETER_FRACTIONS), "MSSD threshold (× diameter)"),
        (axes[1], "recall_mspd", s.get("mspd_thresholds_px", M.BOP_MSPD_PX), "MSPD threshold (px)"),
    ):
        for obj_id, d in sorted(metrics["objects"].items(), key=lambda kv: int(kv[0])):
            ax.plot(xs, np.asarray(d[key]) * 100, marker=".", lw=1, label=f"{obj_id} {d.get('name', '')}")
        ax.plot(xs, np.asarray(metrics["all"][key]) * 100, marker="o", lw=2.5, color="black", label="all")
        ax.set_xlabel(xl)
        ax.set_ylabel("recall (%)")
        ax.set_ylim(0, 100.5)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="lower right")
    fig.suptitle(title or "BOP recall per threshold")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(
    metrics: Mapping,
    out_dir: str | Path,
    errors_per_object: Mapping[int, Mapping[str, np.ndarray]] | None = None,
    title: str = "Pose evaluation",
    extra_sections: Mapping[str, str] | Sequence[tuple[str, str]] | None = None,
    instances: Mapping[str, np.ndarray] | None = None,
) -> dict[str, Path]:
    """Write ``metrics.json``, ``report.md``, the PNG plots and (given ``instances``) ``errors.csv`` into ``out_dir``.

    Args:
        metrics: a metrics dict (:attr:`~mpf6d.evaluation.protocols.ScoreResult.metrics`).
        out_dir: created when missing.
        errors_per_object: :attr:`ScoreResult.errors` (per obj_id, per error name, ``(n,)`` with inf for
            missing estimates); ADD-S and ADD(-S) accuracy–threshold curves are drawn from it.
        title: the report's heading.
        extra_sections: more Markdown sections, ``{heading: body}`` or ``[(heading, body)]``, appended
            after the table (e.g. timings, images written by the caller into ``out_dir``).
        instances: :attr:`ScoreResult.instances`: written to ``errors.csv`` (:func:`write_instance_errors`).

    Returns:
        The written files by name (``"metrics.json"``, ``"report.md"``, ``"curve_adds.png"`` …).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    (out / "metrics.json").write_text(metrics_to_json(metrics) + "\n")
    written["metrics.json"] = out / "metrics.json"

    names = {int(k): f"{k} {v.get('name', '')}".strip() for k, v in metrics["objects"].items()}
    if instances:
        written["errors.csv"] = write_instance_errors(
            out / "errors.csv", instances, {int(k): str(v.get("name") or "") for k, v in metrics["objects"].items()})
    plots: list[tuple[str, str]] = []
    if metrics["protocol"] in ("linemod", "ycbv") and errors_per_object:
        for key in ("adds", "add_s"):
            fname = f"curve_{key}.png"
            written[fname] = plot_accuracy_curves(errors_per_object, key, out / fname, names)
            plots.append((fname, f"Accuracy–threshold curve of {_CURVE_LABELS[key]} (area = AUC up to 10 cm)"))
    elif metrics["protocol"] == "bop":
        written["recall_bop.png"] = plot_bop_recalls(metrics, out / "recall_bop.png")
        plots.append(("recall_bop.png", "BOP recall per MSSD / MSPD threshold"))

    s = metrics.get("settings", {})
    est = metrics.get("estimates", {})
    md = [f"# {title}", "", f"Protocol: **{metrics['protocol']}** (definitions: `docs/evaluation.md`).", ""]
    md.append(format_table(metrics, markdown=True))
    md += ["## Settings", ""]
    md += [f"- {k}: {v}" for k, v in s.items()]
    if est:
        md += [f"- estimates: {est.get('total', 0)} read, {est.get('scored', 0)} scored, "
               f"{est.get('ignored_no_ground_truth', 0)} without ground truth of their object in their image, "
               f"{est.get('ignored_beyond_top_k', 0)} beyond the top-k per object and image"]
    if instances:
        md.append("- per-instance errors (rotation, translation, the protocol's; found, correct): `errors.csv`")
    md.append("")
    if instances and (fails := failure_table(metrics, instances)) is not None:
        md += ["## Where the failures are", "",
               "Each failed instance once: not found, else its translation error alone at or over the threshold, "
               "else the rotation (the translation inside the threshold). Rotation errors are not "
               "symmetry-aware: none is given for the symmetric objects (in italics).", "", fails, ""]
    if plots:
        md += ["## Plots", ""]
        for fname, caption in plots:
            md += [f"![{caption}]({fname})", "", f"*{caption}*", ""]
    sections = extra_sections.items() if isinstance(extra_sections, Mapping) else (extra_sections or [])
    for heading, body in sections:
        md += [f"## {heading}", "", body.rstrip(), ""]
    (out / "report.md").write_text("\n".join(md))
    written["report.md"] = out / "report.md"
    return written
