"""The trainer in parts trains exactly as the trainer of commit c1409b3 did.

Two fixed-seed runs (``tests/train_equivalence.py``: one process with resume, refiner start, the weights'
average, augmentation, translation noise, a cosine schedule with warm-up, a pose parameter group,
segmentation updates and step validations with ICP; and a 2-rank gloo DDP run with resume) must leave the
same ``metrics.csv`` rows (time columns aside), the same weights and optimiser state (a SHA-256 over every
tensor, and per-module sums so that a difference says where it is), the same schedule state and `best`
scores as ``tests/data/train_equivalence.json``, written with the trainer before the split.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

HERE = Path(__file__).parent
REFERENCE = HERE / "data" / "train_equivalence.json"
sys.path.insert(0, str(HERE))
from train_equivalence import KERNEL_ENV  # noqa: E402


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[dict, dict]:
    if not torch.backends.cpu.get_cpu_capability().startswith(("AVX2", "AVX512")):
        pytest.skip("the reference was written with x86 AVX2 kernels; this CPU has none")
    out = tmp_path_factory.mktemp("equivalence") / "now.json"
    env = {**os.environ, **KERNEL_ENV}
    proc = subprocess.run([sys.executable, str(HERE / "train_equivalence.py"), str(out)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    now, ref = json.loads(out.read_text()), json.loads(REFERENCE.read_text())
    if now["probe"] != ref["probe"]:
        pytest.skip("this machine's float kernels (AVX2 forced) differ from the reference machine's: the "
                    "fingerprints cannot be compared bit for bit here (regenerate the reference from commit "
                    "c1409b3 as tests/train_equivalence.py says)")
    return now, ref


@pytest.mark.parametrize("scenario", ["single", "ddp"])
def test_metrics_rows_are_the_pre_split_trainers(runs, scenario):
    now, ref = (r[scenario]["metrics"] for r in runs)
    assert len(now) == len(ref), f"{len(now)} metrics rows, the reference has {len(ref)}"
    for a, b in zip(now, ref):
        assert a == b, f"first differing row: {a} (now) vs {b} (reference)"


@pytest.mark.parametrize("scenario", ["single", "ddp"])
def test_weights_optimiser_and_schedule_are_the_pre_split_trainers(runs, scenario):
    now, ref = (r[scenario] for r in runs)
    assert now["modules"].keys() == ref["modules"].keys()
    moved = [k for k in ref["modules"] if now["modules"][k] != pytest.approx(ref["modules"][k], rel=1e-12)]
    assert not moved, f"tensors that differ (sum, sum of squares, sum |x|): {moved[:10]}"
    assert now["sha256"] == ref["sha256"]
    assert now["state"] == ref["state"]  # epoch, batch, step, lr, w, decayed, refining, refiner steps
    assert (now["best_score"], now["best_any"]) == (ref["best_score"], ref["best_any"])


def test_the_scenarios_cover_what_a_resume_must_carry():
    """The reference is not trivially reproducible: its runs resumed, started the refiner, decayed the rate
    and validated with ICP (else the comparison would not test those parts)."""
    ref = json.loads(REFERENCE.read_text())
    single, ddp = ref["single"], ref["ddp"]
    assert single["state"]["step"] == 7 and single["state"]["refining"] and single["state"]["decayed"]
    assert single["state"]["refiner_steps"] > 0 and ddp["state"]["step"] == 4 and ddp["state"]["refining"]
    names = {r[2] for r in single["metrics"]}
    assert {"val/acc_pred_icp", "val/acc_pred_unrefined", "train/lr_pose", "train/refine_loss"} <= names
    assert any(k.startswith("train_model/") for k in single["modules"])  # the weights' average was on
    assert any(k.startswith("optimizer/") for k in ddp["modules"])
