"""The demo's report of its fresh run: the learning-curve table and the summary's last validation; the shipped
model's depth refinement in its line."""
from pathlib import Path

from mpf6d.demo import _last_validation, _learning_curve, _mm, _refinement


def _metrics(run: Path, rows: list[tuple[int, str, float]]) -> None:
    run.mkdir(parents=True, exist_ok=True)
    lines = ["step,epoch,name,value,wall_time"] + [f"{s},0,{n},{v},0.0" for s, n, v in rows]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")


def test_learning_curve_table_and_summary_carry_the_icp_figure_and_the_last_validation(tmp_path):
    run = tmp_path / "train"
    base = [("val/miou", 0.30), ("val/found", 0.40), ("val/acc_gt", 0.20), ("val/acc_pred", 0.05),
            ("val/elapsed_s", 60.0)]
    _metrics(run, [(100, n, v) for n, v in base] + [(100, "val/acc_pred_icp", 0.25), (100, "val/gap_lost", 0.10)]
             + [(200, n, v * 1.5) for n, v in base] + [(200, "val/acc_pred_icp", 0.5), (200, "val/gap_lost", 0.05)])
    md = _learning_curve(run, tmp_path, "small")
    assert "predicted masks + ICP |" in md and (tmp_path / "learning_curve.png").stat().st_size > 1000
    assert "| 200 | 1.5 | 0.450 | 60.0% | 30.0% | 7.5% | 50.0% |" in md
    assert _last_validation(run) == "; its last validation: mIoU 0.450, 5.0% not found"
    # a run without the depth refinement: no ICP column; no validation at all: nothing to say
    plain = tmp_path / "plain"
    _metrics(plain, [(100, n, v) for n, v in base])
    md = _learning_curve(plain, tmp_path, "small")
    assert "ICP" not in md and "| 100 | 1.0 | 0.300 | 40.0% | 20.0% | 5.0% |" in md
    assert "ADD(-S) < 0.1d, GT masks" in md  # no config.yaml: LineMOD's 0.1 d
    (plain / "config.yaml").write_text("train:\n  accuracy_threshold: 0.05\n")  # the run's own threshold
    assert "ADD(-S) < 0.05d, GT masks" in _learning_curve(plain, tmp_path, "small")
    assert _last_validation(plain) == "; its last validation: mIoU 0.300"
    _metrics(tmp_path / "none", [(10, "train/loss", 1.0)])
    assert _last_validation(tmp_path / "none") == "" and _learning_curve(tmp_path / "none", tmp_path, "x") == ""


def test_throughput_section_gives_the_means_of_the_logged_windows_and_the_step_s_phases(tmp_path):
    from mpf6d.demo import _throughput

    run = tmp_path / "train"
    _metrics(run, [(10, "perf/instances_per_s", 20.0), (10, "perf/samples_per_s", 7.0), (10, "perf/phase_forward_s", 0.4),
                   (10, "perf/phase_backward_s", 0.5), (10, "perf/phase_ema_s", 0.0),
                   (20, "perf/instances_per_s", 30.0), (20, "perf/samples_per_s", 9.0), (20, "perf/phase_forward_s", 0.2),
                   (20, "perf/phase_backward_s", 0.7), (20, "perf/phase_ema_s", 0.0)])
    md = _throughput(run)
    assert "25.0 instances/s, 8.00 frames/s" in md and "forward 300 ms, backward 600 ms." in md
    assert "ema" not in md  # phases that took no time are left out
    _metrics(tmp_path / "none", [(10, "train/loss", 1.0)])
    assert _throughput(tmp_path / "none") == ""


def test_the_shipped_line_names_the_depth_refinement_as_evaluated():
    lead = "; with its depth refinement (40 ICP iterations"
    assert _refinement({"icp_iters": 40, "icp_starts": "turns", "icp_start_margin": 0.1}) == (
        lead + " from the 'turns' starts, margin 0.1)")
    assert _refinement({"icp_iters": 40, "icp_starts": "turns"}) == (  # an earlier metrics.json: no margin
        lead + " from the 'turns' starts)")
    assert _refinement({"icp_iters": 40, "icp_starts": "none", "icp_start_margin": 0.1}) == lead + ")"
    assert _refinement({"icp_iters": 40, "icp_starts": "none", "icp_metric": "plane"}) == (
        "; with its depth refinement (40 point to plane ICP iterations)")
    assert _refinement({"icp_iters": 40, "icp_starts": "none", "icp_metric": "point"}) == lead + ")"
    assert _refinement({"icp_iters": 0}) == "" and _refinement({}) == ""


def test_the_summarys_mean_distance_survives_a_model_that_finds_nothing():
    """metrics.json's mean ADD(-S) is null when nothing was found: the summary says so (it raised TypeError)."""
    assert _mm(None) == "n/a (nothing found)" and _mm(0.0123) == "12.3 mm"
