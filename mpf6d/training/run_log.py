"""Run logging: every scalar goes to TensorBoard and to ``metrics.csv``; messages to ``train.log``.

Only rank 0 writes (other ranks get a logger whose methods do nothing). ``metrics.csv`` is long-format
(``step,epoch,name,value,wall_time``) so new scalars never change its columns; on resume the rows
after the checkpoint's step are dropped so the file stays one consistent history.
"""
from __future__ import annotations

import csv
import logging
import time
from pathlib import Path

log = logging.getLogger("mpf6d.train")


class RunLogger:
    """Scalars → TensorBoard (``RUN_DIR/tb``) + ``RUN_DIR/metrics.csv``; text → ``RUN_DIR/train.log`` + log."""

    def __init__(self, run_dir: Path | None, resume_step: int | None = None, tensorboard: bool = True) -> None:
        self.enabled = run_dir is not None
        self._writer = None
        self._csv = None
        self._file_handler = None
        if not self.enabled:
            return
        run_dir.mkdir(parents=True, exist_ok=True)
        path = run_dir / "metrics.csv"
        if resume_step is not None and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
            with open(path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=["step", "epoch", "name", "value", "wall_time"])
                w.writeheader()
                w.writerows(rows)
        new = not path.is_file()
        self._csv_file = open(path, "a", newline="")
        self._csv = csv.writer(self._csv_file)
        if new:
            self._csv.writerow(["step", "epoch", "name", "value", "wall_time"])
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # events after the checkpoint's step (a killed part of the run's) are dropped, as metrics.csv drops them;
            # the checkpoint's own step stays (its validation was logged before last.pt was written)
            self._writer = SummaryWriter(str(run_dir / "tb"),
                                         purge_step=None if resume_step is None else resume_step + 1)
        self._file_handler = logging.FileHandler(run_dir / "train.log")
        self._file_handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
        log.addHandler(self._file_handler)
        log.setLevel(logging.INFO)

    def scalars(self, values: dict[str, float], step: int, epoch: int) -> None:
        if not self.enabled:
            return
        now = time.time()
        for name, value in values.items():
            v = float(value)
            self._csv.writerow([step, epoch, name, f"{v:.9g}", f"{now:.3f}"])
            if self._writer is not None:
                self._writer.add_scalar(name, v, step)
        self._csv_file.flush()

    def info(self, message: str) -> None:
        if self.enabled:
            log.info(message)

    def close(self) -> None:
        if not self.enabled:
            return
        if self._writer is not None:
            self._writer.close()
        self._csv_file.close()
        if self._file_handler is not None:
            log.removeHandler(self._file_handler)
            self._file_handler.close()
        self.enabled = False


def read_metrics(run_dir: str | Path) -> list[dict]:
    """Rows of ``metrics.csv`` as dicts with ``step`` (int), ``epoch`` (int), ``name``, ``value`` (float)."""
    with open(Path(run_dir) / "metrics.csv", newline="") as f:
        return [{"step": int(r["step"]), "epoch": int(r["epoch"]), "name": r["name"], "value": float(r["value"])}
                for r in csv.DictReader(f)]
