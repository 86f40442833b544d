"""``bench/linemod_synth.py``'s table: known per-run accuracies and timings give known cells, the verdict
says which configs ``small`` is behind, and the inference rows show each config's ``mpf6d bench`` figures."""
from __future__ import annotations

import argparse
import json
import importlib.util
import sys
from pathlib import Path

import pytest

from mpf6d.evaluation.paired import correct_by_instance

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("linemod_synth", REPO / "bench" / "linemod_synth.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses resolve their annotations through sys.modules
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


def _record(bench, config: str, seed: int, ape: float, can: float, ms1: float | None) -> object:
    key = bench.ACC_KEY
    r = bench.RunRecord(config, seed, Path(f"/x/{config}/seed{seed}"), Path(f"/e/{config}/seed{seed}"))
    r.status, r.train_wall_s, r.train_s, r.eval_wall_s = "evaluated", 600.0 + 60 * seed, 540.0, 60.0
    r.metrics = {"objects": {"1": {"name": "obj_000001", key: ape, "symmetric": False, "n": 10},
                             "5": {"name": "obj_000005", key: can, "symmetric": False, "n": 10}},
                 "class_mean": {key: (ape + can) / 2, "add_s": 0.02}}
    if ms1 is not None:
        r.inference = {str(k): {"total_ms_median": ms1 * k, "total_ms_p90": ms1 * k, "threads": 2, "device": "cpu",
                                "load_average": [0.1, 0.1, 0.1]} for k in bench.BENCH_OBJECTS}
    return r


def test_the_table_has_known_cells_the_verdict_and_the_inference_rows(bench):
    records = [_record(bench, "small", 0, 0.50, 0.70, 100.0), _record(bench, "small", 1, 0.60, 0.80, 110.0),
               _record(bench, "ablation1_no_pyramid_resnet", 0, 0.90, 0.90, 80.0),
               _record(bench, "densefusion", 0, 0.10, 0.30, None)]
    configs = ["small", "ablation1_no_pyramid_resnet", "densefusion"]
    a = argparse.Namespace(configs=configs, seeds=2, steps=3000, train_frames=1500, val_frames=60, test_frames=200,
                           eval_checkpoint="last", data_seed=1, test_seed=2, extra_set=[], device=None)
    agg = bench.aggregate(records, configs)
    assert agg["configs"]["small"]["average"]["mean"] == pytest.approx(0.65)  # (0.60 + 0.70) / 2
    assert agg["configs"]["small"]["best_seed"] == 1
    sizes = {"train": (1500, 6715), "val": (60, 269), "test": (200, 902)}
    text = bench.render_table(a, agg, records, sizes, "CMD")
    rows = _rows(text)
    assert rows["ape"] == ["55.0 (7.1)", "60.0", "90.0", "10.0"]  # mean (sample std) over small's two seeds
    assert rows["**Average**"] == ["65.0 (7.1)", "70.0", "90.0", "20.0"]
    assert rows["train wall time per run (min)"] == ["10.5", "10.0", "10.0"]  # small: (10 + 11) / 2
    assert rows["training time per run, validations excluded (min)"] == ["9.0", "9.0", "9.0"]
    # the mean of the seeds' medians; a config never timed says so
    assert rows["inference per frame, 1 object (ms, median)"] == ["105", "80", "n/a"]
    assert rows[f"inference per frame, {bench.BENCH_OBJECTS[-1]} objects (ms, median)"] == \
        [f"{105 * bench.BENCH_OBJECTS[-1]}", f"{80 * bench.BENCH_OBJECTS[-1]}", "n/a"]
    assert "**behind `ablation1_no_pyramid_resnet` (90.0)**" in text and "ahead of `densefusion` (20.0)" in text
    assert "--threads 2 --json" in text and "load average at the start 0.10–0.10" in text


def test_the_validation_table_reads_each_runs_metrics_at_shared_steps(bench, tmp_path):
    """Three runs validated at steps 100..800 (one also at 900): the table shows the shared steps, evenly
    spaced with the last always in, every run's figures at them (each seed of `small`, the second one's
    record given first), and the PNG is written."""
    records = []
    for config, seed, offset in (("small", 1, 0.2), ("small", 0, 0.0), ("densefusion", 0, 0.1)):
        run = tmp_path / f"{config}{seed}"
        run.mkdir()
        rows = ["step,epoch,name,value,wall_time"]
        for i, step in enumerate(range(100, 1000 if config == "small" else 900, 100)):
            rows += [f"{step},{i},val/miou,{0.1 * i + offset},0", f"{step},{i},val/acc_pred_icp,{0.05 * i},0",
                     f"{step},{i},train/distance,1.0,0"]
        (run / "metrics.csv").write_text("\n".join(rows) + "\n")
        r = bench.RunRecord(config, seed, run, tmp_path / "e")
        bench.read_validation(r)
        records.append(r)
    text = bench.validation_table(records, ["small", "densefusion"])
    lines = text.splitlines()
    steps = [c.strip() for c in lines[0].split("|")[2:-1]]
    assert steps[0] == "100" and steps[-1] == "800" and len(steps) == bench.VAL_COLUMNS  # 900: small's only
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]] for line in lines[2:]}
    assert rows["validation mIoU, `densefusion` seed 0"][-1] == "0.800"  # 0.1 * 7 + 0.1
    assert rows["validation mIoU, `small` seed 1"][-1] == "0.900"  # 0.1 * 7 + 0.2
    labels = [line.split("|")[1].strip() for line in lines[2:]]
    assert labels[:3] == ["validation mIoU, `small` seed 0", "validation mIoU, `small` seed 1",
                          "validation mIoU, `densefusion` seed 0"]
    assert rows["validation, predicted masks + ICP (%), `small` seed 0"][-1] == "35.0"
    assert set(rows["validation, GT masks + ICP (%), `small` seed 0"]) == {"n/a"}  # never logged
    assert set(rows["validation, predicted masks, network only (%), `densefusion` seed 0"]) == {"n/a"}
    assert bench.plot_validation(records, tmp_path / "v.png").stat().st_size > 1000


def _costs(bench, step_s: float, ms1: float) -> dict:
    return {"inference": {str(k): {"total_ms_median": ms1 * k, "total_ms_p90": ms1 * k, "threads": 2,
                                   "device": "cpu", "load_average": [0.2, 0.1, 0.1]} for k in bench.BENCH_OBJECTS},
            "train_step": {"steps": bench.TRAIN_TIMING_STEPS, "step_time_s": step_s, "load_average": 0.3}}


def _rows(text: str) -> dict:
    """label -> cells of the first table row with that label (the accuracy table's before the paper's)."""
    rows: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line.startswith("| "):
            rows.setdefault(line.split("|")[1].strip(), [c.strip() for c in line.split("|")[2:-1]])
    return rows


def test_the_paper_table_sets_ours_beside_the_papers_figures_and_orders_both(bench):
    """Each cell: ours with ICP / network only / the paper's (its ablation table, these objects); the
    paper's averages over these objects and over its 13; both orders; DenseFusion is not in that table."""
    small = _record(bench, "small", 0, 0.50, 0.70, None)
    small.metrics_network = _record(bench, "small", 0, 0.20, 0.40, None).metrics
    abl2 = _record(bench, "ablation2_two_level_fusion", 0, 0.80, 0.80, None)  # no network-only score
    configs = ["small", "ablation2_two_level_fusion", "densefusion"]
    records = [small, abl2, _record(bench, "densefusion", 0, 0.1, 0.1, None)]
    text = bench.paper_table(bench.aggregate(records, configs), bench.aggregate(records, configs, "metrics_network"),
                             configs)
    rows = _rows(text)
    assert rows["Objects"] == ["MPF6D (`small`)", "Ablation 2 (2-level Pyramid Fusion)"]
    assert rows["ape"] == ["50.0 / 20.0 / 90.3", "80.0 / n/a / 79.5"]
    assert rows["can"] == ["70.0 / 40.0 / 90.3", "80.0 / n/a / 78.8"]
    assert rows["**Average** (these objects)"] == ["60.0 / 30.0 / 90.3", "80.0 / n/a / 79.2"]  # (79.5 + 78.8) / 2
    assert rows["Average of the paper's 13 objects"] == ["— / — / 92.4", "— / — / 82.4"]
    assert ("ours with the depth refinement Ablation 2 80.0 > MPF6D 60.0; ours, the network alone MPF6D 30.0; "
            "the paper's (these objects) MPF6D 90.3 > Ablation 2 79.2.") in text
    assert bench.paper_table(bench.aggregate(records, ["densefusion"]), bench.aggregate(records, ["densefusion"]),
                             ["densefusion"]) is None


def test_densefusion_stands_beside_the_papers_linemod_table_with_small(bench):
    """The paper gives DenseFusion only in its LineMOD comparison table (MPF6D 99.6, DenseFusion 94.3 over the
    13 objects): with DenseFusion in the run, `small` and it are set beside that table's columns; without it,
    no such table."""
    small = _record(bench, "small", 0, 0.50, 0.70, None)
    small.metrics_network = _record(bench, "small", 0, 0.20, 0.40, None).metrics
    records = [small, _record(bench, "ablation1_no_pyramid_resnet", 0, 0.9, 0.9, None),
               _record(bench, "densefusion", 0, 0.10, 0.30, None)]
    configs = ["small", "ablation1_no_pyramid_resnet", "densefusion"]
    agg, agg_net = bench.aggregate(records, configs), bench.aggregate(records, configs, "metrics_network")
    text = bench.paper_table(agg, agg_net, configs, bench.PAPER_LINEMOD, bench.PAPER_LINEMOD_COLUMNS)
    rows = _rows(text)
    assert rows["Objects"] == ["MPF6D (`small`)", "DenseFusion (`densefusion`)"]
    assert rows["ape"] == ["50.0 / 20.0 / 98.9", "10.0 / n/a / 92.3"]
    assert rows["can"] == ["70.0 / 40.0 / 98.9", "30.0 / n/a / 93.1"]
    assert rows["**Average** (these objects)"] == ["60.0 / 30.0 / 98.9", "20.0 / n/a / 92.7"]  # (92.3 + 93.1) / 2
    assert rows["Average of the paper's 13 objects"] == ["— / — / 99.6", "— / — / 94.3"]
    assert "the paper's (these objects) MPF6D 98.9 > DenseFusion 92.7." in text

    sizes = {"train": (1500, 6715), "val": (60, 269), "test": (200, 902)}
    full = bench.render_table(_namespace(configs), agg, records, sizes, "CMD")
    assert "beside the paper's LineMOD table" in full and "| 10.0 / n/a / 92.3 |" in full
    without = bench.render_table(_namespace(configs[:2]), bench.aggregate(records[:2], configs[:2]), records[:2],
                                 sizes, "CMD")
    assert "beside the paper's LineMOD table" not in without and "Beside the paper's ablation table" in without


def _namespace(configs: list[str], **kw) -> argparse.Namespace:
    base = dict(configs=configs, seeds=1, steps=6000, train_frames=1500, val_frames=60, test_frames=200,
                eval_checkpoint="last", data_seed=1, test_seed=2, extra_set=["train.cache_frames=true"], device=None,
                workers=None)
    return argparse.Namespace(**(base | kw))


def test_retimed_costs_give_the_cost_rows(bench):
    """``--retime``'s per-config costs: the step time, steps × it in minutes, the idle-core inference medians;
    a config without them says n/a, and the rows are absent when nothing was retimed."""
    records = [_record(bench, "small", 0, 0.5, 0.5, 100.0), _record(bench, "densefusion", 0, 0.5, 0.5, 90.0)]
    a = _namespace(["small", "densefusion"])
    agg = bench.aggregate(records, a.configs)
    sizes = {"train": (1, 1), "val": (1, 1), "test": (1, 1)}
    rows = _rows(bench.render_table(a, agg, records, sizes, "CMD", {"small": _costs(bench, 0.75, 95.0)}))
    assert rows[f"training step, idle cores (s, mean of {bench.TRAIN_TIMING_STEPS} steps; `--retime`)"] == \
        ["0.750", "n/a"]
    assert rows["6,000 steps at that rate (min)"] == ["75.0", "n/a"]  # 6000 × 0.75 s
    assert rows["inference per frame, 1 object, idle cores (ms, median; `--retime`)"] == ["95", "n/a"]
    assert rows["inference per frame, 1 object (ms, median)"] == ["100", "90"]  # the runs' own timings stay
    assert not any("`--retime`" in k for k in _rows(bench.render_table(a, agg, records, sizes, "CMD")))


def test_measure_costs_times_the_config_and_its_training_step(bench, tmp_path, monkeypatch):
    """Inference by ``mpf6d bench --checkpoint`` of the evaluated checkpoint (none without one), the step time
    that `mpf6d train` prints with the budget's overrides, a scratch folder that is removed,
    OUT/costs/<config>.json; a train log without the step time is an error."""
    shown = []

    def fake_run(cmd, what, log, quiet):
        shown.append(cmd)
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a") as f:
            if "bench" in cmd:
                k = int(cmd[cmd.index("--objects") + 1])
                f.write('{"total_ms_median": %d, "total_ms_p90": 1, "threads": 2, "device": "cpu", '
                        '"load_average": [0.1, 0.1, 0.1]}\n' % (50 * k))
            else:
                f.write("throughput 10.0 frames/s, 40.0 instances/s, waiting for data 1.0% of step time; "
                        "a step 0.812 s: forward 300 ms\n")
        return 1.0

    monkeypatch.setattr(bench, "_run", fake_run)
    monkeypatch.setattr(bench, "wait_for_idle", lambda *a, **k: 0.3)
    costs = bench.measure_costs("small", _namespace(["small"]), tmp_path / "data", tmp_path, tmp_path / "last.pt")
    assert costs["train_step"]["step_time_s"] == pytest.approx(0.812) and costs["train_step"]["load_average"] == 0.3
    assert {k: f["total_ms_median"] for k, f in costs["inference"].items()} == \
        {str(k): 50 * k for k in bench.BENCH_OBJECTS}
    bench_cmd, train_cmd = shown[0], shown[-1]
    assert bench_cmd[bench_cmd.index("--checkpoint") + 1] == str(tmp_path / "last.pt")
    assert "train.cache_frames=true" in train_cmd and f"train.max_steps={bench.TRAIN_TIMING_STEPS}" in train_cmd
    assert not (tmp_path / "scratch" / "train_step_small").exists()
    assert bench._read_json(tmp_path / "costs" / "small.json")["train_step"]["step_time_s"] == pytest.approx(0.812)
    shown.clear()  # a config trained by an earlier invocation: its training step only
    costs = bench.measure_costs("small", _namespace(["small"]), tmp_path / "data", tmp_path, None)
    assert costs["inference"] is None and len(shown) == 1 and "train" in shown[0]
    shown.clear()  # ... whose inference was timed before (an earlier --retime): those figures are kept, dated
    earlier = {"inference": {"1": {"total_ms_median": 77}}, "inference_commands": ["mpf6d bench --checkpoint x.pt"],
               "measured": "2026-12-18T14:00:00+00:00", "source": "docs/results/x.json"}
    costs = bench.measure_costs("small", _namespace(["small"]), tmp_path / "data", tmp_path, None, earlier)
    assert costs["inference"] == earlier["inference"] and len(shown) == 1 and "train" in shown[0]
    assert costs["inference_measured"] == "2026-12-18T14:00:00+00:00" != costs["measured"]
    assert costs["inference_source"] == "docs/results/x.json"
    assert costs["train_step"]["step_time_s"] == pytest.approx(0.812)
    # kept again from OUT/costs: the first source stays; random-weight figures (--config) are not kept
    again = bench.measure_costs("small", _namespace(["small"]), tmp_path / "data", tmp_path, None, costs)
    assert again["inference_source"] == "docs/results/x.json"
    assert again["inference_measured"] == costs["inference_measured"]
    random_weights = earlier | {"inference_commands": ["mpf6d bench --config small --objects 1"]}
    assert bench.measure_costs("small", _namespace(["small"]), tmp_path / "data", tmp_path, None,
                               random_weights)["inference"] is None

    monkeypatch.setattr(bench, "_run", lambda cmd, what, log, quiet: (log.open("a").write(
        '{"total_ms_median": 1, "total_ms_p90": 1, "load_average": [0, 0, 0]}\n' if "bench" in cmd else "stopped\n"),
        1.0)[1])
    with pytest.raises(bench.StepFailed, match="no step time"):
        bench.measure_costs("small", _namespace(["small"]), tmp_path / "data", tmp_path, None)


def _results_json(bench, path: Path, a: argparse.Namespace, sizes: dict, runs: list, costs: dict) -> Path:
    now = bench.budget_and_data(a, sizes)
    doc = {"budget": now["budget"] | {"seeds": [0]}, "data": now["data"], "costs": costs,
           "runs": [{"config": r.config, "seed": r.seed, "status": r.status, "checkpoint": "/gone/last.pt",
                     "train_wall_s": r.train_wall_s, "train_s": r.train_s, "eval_wall_s": r.eval_wall_s,
                     "notes": [], "inference": r.inference, "validation": [], "metrics": r.metrics,
                      "metrics_network": r.metrics_network} for r in runs]}
    path.write_text(bench.json.dumps(doc))
    return path


def test_a_results_json_without_the_network_only_scores_still_imports(bench, tmp_path):
    """The committed results.json with the keys added since (metrics_network, eval_network_wall_s, seeds_of)
    taken out, as files written before them are: it imports, its runs reading None there."""
    doc = bench._read_json(REPO / "docs" / "results" / "linemod_synth_cpu_6000steps.json")
    doc["budget"].pop("seeds_of", None)
    doc["runs"] = [{k: v for k, v in run.items() if k not in ("metrics_network", "eval_network_wall_s")}
                   for run in doc["runs"]]
    path = tmp_path / "old.json"
    path.write_text(bench.json.dumps(doc))
    sizes = {k: (doc["data"][k]["frames"], doc["data"][k]["instances"]) for k in ("train", "val", "test")}
    runs, _ = bench.load_earlier([path], _namespace(["small"]), sizes)
    r = bench.RunRecord("small", 0, Path("/x"), Path("/e"))
    bench.import_run(r, runs[("small", 0)])
    assert r.metrics["class_mean"][bench.ACC_KEY] > 0.3 and r.metrics_network is None and r.eval_network_wall_s is None


def test_earlier_invocations_join_the_table_only_with_the_same_budget_and_data(bench, tmp_path):
    """--results-from: an earlier invocation's evaluated run and costs come back with their figures and their
    source named in the table; another step budget or another test split is refused, saying what differs."""
    a = _namespace(["small", "densefusion"])
    sizes = {"train": (1500, 6715), "val": (60, 269), "test": (200, 902)}
    earlier = _results_json(bench, tmp_path / "small.json", a, sizes, [_record(bench, "small", 0, 0.40, 0.80, 100.0)],
                            {"small": _costs(bench, 0.7, 90.0)})
    runs, costs = bench.load_earlier([earlier], a, sizes)
    assert set(runs) == {("small", 0)} and costs["small"]["source"] == str(earlier)
    r = bench.RunRecord("small", 0, tmp_path / "r", tmp_path / "e")
    bench.import_run(r, runs[("small", 0)])
    assert r.status == "evaluated" and r.source == str(earlier)
    records = [r, _record(bench, "densefusion", 0, 0.10, 0.30, 90.0)]
    text = bench.render_table(a, bench.aggregate(records, a.configs), records, sizes, "CMD", costs)
    rows = _rows(text)
    assert rows["**Average**"] == ["60.0", "60.0", "20.0"]  # small (0.40 + 0.80) / 2, its best-of-1, densefusion
    assert f"`{earlier}`: `small` seed 0 (costs of `small`)" in text

    with pytest.raises(bench.StepFailed, match="budget.steps 6000 .now 3000."):
        bench.load_earlier([earlier], _namespace(["small"], steps=3000), sizes)
    with pytest.raises(bench.StepFailed, match="test split"):
        bench.load_earlier([earlier], a, sizes | {"test": (200, 901)})
    # a file that itself imported the run (a later invocation's results.json) names the first source
    doc = bench.json.loads(earlier.read_text())
    doc["runs"][0]["source"] = "docs/results/first.json"
    (tmp_path / "later.json").write_text(bench.json.dumps(doc))
    assert bench.load_earlier([tmp_path / "later.json"], a, sizes)[0][("small", 0)]["source"] == \
        "docs/results/first.json"
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(bench.StepFailed, match="not a results.json"):
        bench.load_earlier([tmp_path / "other.json"], a, sizes)
    # the per-instance outcomes a results.json carries come back with the imported run
    assert r.outcomes is None  # that file has none
    scored = _record(bench, "small", 0, 0.40, 0.80, 100.0)
    scored.eval_dir = tmp_path / "scored"
    _errors_csv(scored.eval_dir, [1, 0, 1, 1, 0, 0])
    keys: dict = {}
    doc["runs"][0]["outcomes"] = bench.encode_run_outcomes(scored, keys)
    doc["outcome_instances"] = keys
    (tmp_path / "with_outcomes.json").write_text(bench.json.dumps(doc))
    back = bench.RunRecord("small", 0, tmp_path / "r", tmp_path / "e")
    bench.import_run(back, bench.load_earlier([tmp_path / "with_outcomes.json"], a, sizes)[0][("small", 0)])
    assert back.outcomes == {"with_icp": correct_by_instance(scored.eval_dir)}


def test_wait_for_idle_returns_at_once_on_idle_cores_and_gives_up_on_a_busy_machine(bench, monkeypatch):
    loads = iter([3.0, 2.0, 0.4])
    monkeypatch.setattr(bench.os, "getloadavg", lambda: (next(loads), 0.0, 0.0))
    monkeypatch.setattr(bench.time, "sleep", lambda s: None)
    assert bench.wait_for_idle(0.5, 100.0) == 0.4  # fell below the bound on the third look
    monkeypatch.setattr(bench.os, "getloadavg", lambda: (2.0, 0.0, 0.0))
    assert bench.wait_for_idle(0.5, 0.0) == 2.0  # no time to wait: the load it saw


_SIZES = {"train": (1500, 6715), "val": (60, 269), "test": (200, 902)}


def _table_only_invocation(bench, tmp_path: Path, monkeypatch, earlier: Path, configs: list[str]) -> list[str]:
    """argv of a `--no-train` invocation over ``earlier`` in tmp_path/out: no data rendered, the split sizes
    :data:`_SIZES`, and any `mpf6d` subcommand a failure."""
    models = tmp_path / "models"
    models.mkdir()
    (models / "models_info.json").write_text("{}")
    monkeypatch.setattr(bench, "render_data", lambda a, out: (out / "data" / "train", out / "data" / "test"))
    monkeypatch.setattr(bench, "split_sizes", lambda path, split: _SIZES["train" if path.name == "train" and
                                                                         split == "train" else
                                                                         "val" if path.name == "train" else "test"])
    monkeypatch.setattr(bench, "_run", lambda *args, **kw: pytest.fail("--no-train ran a subcommand"))
    return ["--out", str(tmp_path / "out"), "--models", str(models), "--train-frames", "1500", "--val-frames", "60",
            "--test-frames", "200", "--steps", "6000", "--seeds", "1", "--configs", *configs,
            "--set", "train.cache_frames=true", "--results-from", str(earlier), "--no-train"]


def test_a_table_only_invocation_imports_earlier_runs_and_trains_nothing(bench, tmp_path, monkeypatch):
    """`--no-train --results-from`: the earlier `small` joins the table and results.json with its source; the
    config trained nowhere is reported missing, and no `mpf6d` subcommand runs."""
    sizes = {"train": (1500, 6715), "val": (60, 269), "test": (200, 902)}
    a = _namespace(["small", "densefusion"])
    earlier = _results_json(bench, tmp_path / "small.json", a, sizes, [_record(bench, "small", 0, 0.40, 0.80, 100.0)],
                            {})
    out = tmp_path / "out"
    rc = bench.main(_table_only_invocation(bench, tmp_path, monkeypatch, earlier, ["small", "densefusion"]))
    assert rc == 0
    res = bench._read_json(out / "results.json")
    runs = {r["config"]: r for r in res["runs"]}
    assert runs["small"]["source"] == str(earlier) and runs["small"]["status"] == "evaluated"
    assert runs["densefusion"]["status"] == "not run (--no-train)"
    assert res["aggregate"]["configs"]["small"]["average"]["mean"] == pytest.approx(0.60)
    table = (out / "table.md").read_text()
    assert "**Missing runs**" in table and "`densefusion` 0/1" in table


def test_seeds_of_asks_more_seeds_of_one_config_and_the_table_counts_them(bench, tmp_path, monkeypatch):
    """`--seeds 1 --seeds-of small=3`: `small`'s seeds 1 and 2 are expected (missing here), densefusion's one
    seed is not missing; the seeds line names the exception; a config not in --configs is refused."""
    sizes = {"train": (1500, 6715), "val": (60, 269), "test": (200, 902)}
    a = _namespace(["small", "densefusion"])
    small = _record(bench, "small", 0, 0.40, 0.80, 100.0)
    small.metrics_network = _record(bench, "small", 0, 0.20, 0.30, None).metrics
    earlier = _results_json(bench, tmp_path / "e.json", a, sizes, [small,
                                                                   _record(bench, "densefusion", 0, 0.2, 0.2, 90.0)],
                            {})
    argv = _table_only_invocation(bench, tmp_path, monkeypatch, earlier, ["small", "densefusion"])
    assert bench.main(argv + ["--seeds-of", "small=3"]) == 0
    res = bench._read_json(tmp_path / "out" / "results.json")
    assert sorted((r["config"], r["seed"], r["status"]) for r in res["runs"]) == [
        ("densefusion", 0, "evaluated"), ("small", 0, "evaluated"), ("small", 1, "not run (--no-train)"),
        ("small", 2, "not run (--no-train)")]
    assert res["budget"]["seeds_of"] == {"small": [0, 1, 2], "densefusion": [0]}
    # an imported run keeps its network-only metrics: they make the second table
    assert res["aggregate_network"]["configs"]["small"]["average"]["mean"] == pytest.approx(0.25)
    assert res["aggregate_network"]["configs"]["densefusion"]["average"]["mean"] is None
    table = (tmp_path / "out" / "table.md").read_text()
    missing = next(line for line in table.splitlines() if "**Missing runs**" in line)
    assert "`small` 1/3" in missing and "densefusion" not in missing and "`densefusion` 1" in table
    assert "Fewer runs scored so than above (cells average those): `densefusion` 0/1." in table
    assert "best-of column equals" not in table  # small has three seeds here
    assert "Training seeds (`train.seed`): 0 (`small`: 0–2)" in table
    with pytest.raises(SystemExit):
        bench.parse_args(argv + ["--seeds-of", "ablation1_no_pyramid_resnet=3"])
    # --retrain: the imported run does not stand for it (here, with --no-train, it is then missing)
    assert bench.main(argv + ["--retrain", "small"]) == 0
    res = bench._read_json(tmp_path / "out" / "results.json")
    assert {r["config"]: r["status"] for r in res["runs"]} == {"small": "not run (--no-train)",
                                                                "densefusion": "evaluated"}
    with pytest.raises(SystemExit):
        bench.parse_args(argv + ["--retrain", "ablation1_no_pyramid_resnet"])


def test_each_checkpoint_is_evaluated_twice_and_the_network_only_table_shows_its_own_cells(bench, tmp_path,
                                                                                          monkeypatch):
    """evaluate_one: the checkpoint's own settings into eval_dir, then `--icp-iters 0` into eval_dir/network_only,
    each skipped the next time (same bytes); the network-only table reads metrics_network, n/a where a run has
    none (imported without it), and results.json's runs keep it."""
    run, ev = tmp_path / "run", tmp_path / "eval"
    run.mkdir()
    (run / "last.pt").write_bytes(b"weights")
    shown = []

    def fake_run(cmd, what, log, quiet):
        shown.append(cmd)
        dest = Path(cmd[cmd.index("--out") + 1])
        dest.mkdir(parents=True, exist_ok=True)
        acc = 0.3 if "--icp-iters" in cmd else 0.6
        (dest / "metrics.json").write_text(bench.json.dumps(
            {"objects": {"1": {"name": "obj_000001", bench.ACC_KEY: acc, "symmetric": False, "n": 10}},
             "class_mean": {bench.ACC_KEY: acc, "add_s": 0.02}}))
        return 5.0

    monkeypatch.setattr(bench, "_run", fake_run)
    a = _namespace(["small", "densefusion"], quiet=True)
    r = bench.RunRecord("small", 0, run, ev)
    bench.evaluate_one(r, a, tmp_path / "test", tmp_path)
    assert len(shown) == 2 and "--icp-iters" not in shown[0]
    assert shown[1][shown[1].index("--icp-iters") + 1] == "0"
    assert shown[1][shown[1].index("--out") + 1] == str(ev / bench.NETWORK_ONLY)
    assert r.metrics["class_mean"][bench.ACC_KEY] == 0.6 and r.metrics_network["class_mean"][bench.ACC_KEY] == 0.3
    bench.evaluate_one(r, a, tmp_path / "test", tmp_path)
    assert len(shown) == 2  # both skipped: same checkpoint bytes
    marker = ev / bench.NETWORK_ONLY / bench.EVAL_MARKER  # a marker of other scoring arguments does not stand
    marker.write_text(bench.json.dumps(bench._read_json(marker) | {"scoring": []}))
    bench.evaluate_one(r, a, tmp_path / "test", tmp_path)
    assert len(shown) == 3 and "--icp-iters" in shown[2]
    other = _record(bench, "densefusion", 0, 0.5, 0.5, None)  # e.g. imported from a file without it
    sizes = {"train": (1500, 6715), "val": (60, 269), "test": (200, 902)}
    text = bench.render_table(a, bench.aggregate([r, other], a.configs), [r, other], sizes, "CMD")
    main_table, net_table = text.split("--icp-iters 0")[0], text.split("--icp-iters 0")[1]
    assert _rows(main_table)["**Average**"] == ["60.0", "60.0", "50.0"]
    assert _rows(net_table)["**Average**"] == ["30.0", "30.0", "n/a"]


def test_an_interrupted_runs_note_outlives_the_invocation_that_resumed_it(bench, tmp_path, monkeypatch):
    """A run resumed from last.pt without a marker is noted (its wall time misses the interrupted part); the
    note is kept in bench_train.json, so the next invocation (call of the script), which skips the run, still
    reports it."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "last.pt").write_bytes(b"x")
    steps = {"at": 3000}
    monkeypatch.setattr(bench, "_progress", lambda path: (steps["at"], 1800.0 + steps["at"] / 10))
    shown = []

    def fake_run(cmd, what, log, quiet):
        shown.append(cmd)
        steps["at"] = 6000
        return 900.0

    monkeypatch.setattr(bench, "_run", fake_run)
    a = _namespace(["small"], quiet=True)
    r = bench.RunRecord("small", 0, run, tmp_path / "e")
    bench.train_one(r, a, tmp_path / "data", tmp_path)
    assert "--resume" in shown[0] and r.train_wall_s == 900.0 and r.train_s == pytest.approx(2400.0)
    assert any("interrupted part" in n for n in r.notes)
    again = bench.RunRecord("small", 0, run, tmp_path / "e")  # the next invocation: trained, skipped
    bench.train_one(again, a, tmp_path / "data", tmp_path)
    assert len(shown) == 1 and again.status == "trained" and again.notes == r.notes


def test_each_finished_run_leaves_an_interim_table_before_the_next_one_trains(bench, tmp_path, monkeypatch):
    """After `small` is trained, evaluated and timed, OUT/results.interim.json and table.interim.md hold it
    (complete: false, `densefusion` pending, in the missing runs) while `densefusion` trains, and an earlier
    invocation's complete results.json stands beside them; the final write replaces that and removes the interim
    files. A run that fails (without --keep-going) leaves the interim files saying so."""
    sizes = {"train": (1500, 6715), "val": (60, 269), "test": (200, 902)}
    a = _namespace(["small", "densefusion"])
    earlier = _results_json(bench, tmp_path / "e.json", a, sizes, [], {})
    argv = [x for x in _table_only_invocation(bench, tmp_path, monkeypatch, earlier, ["small", "densefusion"])
            if x != "--no-train"]
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.json").write_text('{"complete": true, "runs": []}')  # an earlier invocation's
    seen = {}

    def fake_train(r, a, train_data, out_dir):
        if r.config == "densefusion":  # the interim write of `small` is on disk now
            seen["results"] = bench._read_json(out / "results.interim.json")
            seen["table"] = (out / "table.interim.md").read_text()
            seen["earlier"] = bench._read_json(out / "results.json")
            if seen.get("fail"):
                raise bench.StepFailed("densefusion broke")
        r.status = "trained"

    def fake_evaluate(r, a, test_data, out_dir):
        done = _record(bench, r.config, r.seed, 0.40 if r.config == "small" else 0.2, 0.80, 100.0)
        r.status, r.metrics, r.inference = "evaluated", done.metrics, done.inference

    monkeypatch.setattr(bench, "train_one", fake_train)
    monkeypatch.setattr(bench, "evaluate_one", fake_evaluate)
    monkeypatch.setattr(bench, "time_one", lambda r, a, out_dir: None)
    monkeypatch.setattr(bench, "read_validation", lambda r: None)
    assert bench.main(argv) == 0
    interim = seen["results"]
    assert interim["complete"] is False and seen["earlier"] == {"complete": True, "runs": []}
    assert {r["config"]: r["status"] for r in interim["runs"]} == {"small": "evaluated", "densefusion": "pending"}
    assert interim["aggregate"]["configs"]["small"]["average"]["mean"] == pytest.approx(0.60)
    assert seen["table"].startswith("# Synthetic-LineMOD ablation benchmark (interim: 1 of 2 runs to come)")
    assert "`densefusion` 0/1" in seen["table"]
    final = bench._read_json(out / "results.json")
    assert final["complete"] is True and {r["status"] for r in final["runs"]} == {"evaluated"}
    assert "interim" not in (out / "table.md").read_text().splitlines()[0]
    assert final["aggregate"]["configs"]["densefusion"]["average"]["mean"] == pytest.approx(0.50)
    assert not (out / "results.interim.json").exists() and not (out / "table.interim.md").exists()
    # a failing run: the invocation stops (2) and its interim files say which run failed
    seen["fail"] = True
    assert bench.main(argv) == 2
    interim = bench._read_json(out / "results.interim.json")
    assert {r["config"]: r["status"] for r in interim["runs"]} == {"small": "evaluated",
                                                                    "densefusion": "failed: densefusion broke"}
    assert bench._read_json(out / "results.json")["complete"] is True


def _errors_csv(eval_dir: Path, correct: list[int]) -> None:
    """An ``mpf6d eval`` errors.csv with one row per instance: frames of 3 instances, the third of each frame
    a second instance of the first's object (the rank tells them apart)."""
    eval_dir.mkdir(parents=True, exist_ok=True)
    rows = ["scene_id,im_id,obj_id,name,visib_fract,found,score,add_mm,adds_mm,add_s_mm,re_deg,te_mm,"
            "threshold_mm,correct"]
    for i, c in enumerate(correct):
        obj = (1, 5, 1)[i % 3]
        rows.append(f"0,{i // 3},{obj},o,0.900,1,0.5,1.0,1.0,1.0,1.0,1.0,10.0,{c}")
    (eval_dir / "errors.csv").write_text("\n".join(rows) + "\n")


def test_the_table_pairs_each_config_with_small_of_the_same_seed(bench, tmp_path):
    base = [1] * 20 + [0] * 10 + [1] * 2 + [0] * 10
    records = [_record(bench, "small", 0, 0.50, 0.70, 100.0), _record(bench, "ablation1_no_pyramid_resnet", 0,
                                                                      0.60, 0.70, 80.0),
               _record(bench, "ablation2_two_level_fusion", 0, 0.50, 0.70, 80.0),
               _record(bench, "densefusion", 0, 0.40, 0.60, 80.0)]
    for r in records:
        r.eval_dir = tmp_path / r.config
    _errors_csv(tmp_path / "small", base)
    _errors_csv(tmp_path / "ablation1_no_pyramid_resnet", [1] * 20 + [1] * 10 + [0] * 2 + [0] * 10)
    _errors_csv(tmp_path / "ablation2_two_level_fusion", [1] * 20 + [1] * 3 + [0] * 2 + [0] * 17)
    _errors_csv(tmp_path / "densefusion", base[:30])  # scored on other frames
    # network-only scores of small and ablation 1 only: ablation 2's is n/a
    for c, v in (("small", base), ("ablation1_no_pyramid_resnet", base)):
        _errors_csv(tmp_path / c / bench.NETWORK_ONLY, v)
    for r in records[:2]:
        r.metrics_network = r.metrics
    configs = [r.config for r in records]
    paired = bench.paired_vs_small(records, configs)
    assert set(paired) == {"ablation1_no_pyramid_resnet", "ablation2_two_level_fusion", "densefusion"}
    e1 = paired["ablation1_no_pyramid_resnet"][0]
    assert (e1["with_icp"]["mended"], e1["with_icp"]["lost"], e1["network_only"]["mended"]) == (10, 2, 0)
    assert paired["ablation2_two_level_fusion"][0]["network_only"] is None
    assert "error" in paired["densefusion"][0]
    a = argparse.Namespace(configs=configs, seeds=1, steps=3000, train_frames=1500, val_frames=60, test_frames=200,
                           eval_checkpoint="last", data_seed=1, test_seed=2, extra_set=[], device=None)
    text = bench.render_table(a, bench.aggregate(records, configs), records,
                              {"train": (1500, 6715), "val": (60, 269), "test": (200, 902)}, "CMD")
    assert ("`ablation1_no_pyramid_resnet` seed 0: with the depth refinement 10 / 2 (p 0.039: ahead of `small`), "
            "the network alone 0 / 0 (p 1: tied with `small`)") in text
    assert "`ablation2_two_level_fusion` seed 0: with the depth refinement 3 / 2 (p 1: tied with `small`), " \
           "the network alone n/a" in text
    assert "`densefusion` seed 0: not paired, not the same test instances" in text
    # with one seed each the paired test decides the verdict (densefusion, not paired, by its average)
    assert ("`small` average 60.0 %: ahead of `densefusion` (50.0); **tied with `ablation2_two_level_fusion` (60.0; "
            "paired p 1)**; **behind `ablation1_no_pyramid_resnet` (65.0; paired p 0.039)**. (One seed each: "
            "decided by the paired test below, at p < 0.05; 1 other by the averages.)") in text
    # an imported run pairs through the outcomes its results.json carried (encoded, decoded), the same test;
    # one imported without them (a file written before they were kept) is not paired
    keys: dict = {}
    encoded = bench.encode_run_outcomes(records[1], keys)
    assert set(encoded) == {"with_icp", "network_only"} and len(encoded["with_icp"]["correct"]) == 42
    records[1].source = "docs/results/x.json"
    records[1].outcomes = bench.decode_run_outcomes(json.loads(json.dumps(encoded)), json.loads(json.dumps(keys)))
    assert bench.paired_vs_small(records, configs)["ablation1_no_pyramid_resnet"] == [e1]
    records[1].outcomes = None
    assert "ablation1_no_pyramid_resnet" not in bench.paired_vs_small(records, configs)
