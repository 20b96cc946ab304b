"""Run outputs: metrics as JSONL, CSV and TensorBoard events under one run directory."""

from __future__ import annotations

import csv
import json
import math
import os
from typing import Any


def _scalar(value: Any) -> float:
  try:
    return float(value)
  except (TypeError, ValueError):
    return float("nan")


class MetricsWriter:
  """Appends one row per call to `metrics.jsonl` and `metrics.csv`, and to TensorBoard."""

  def __init__(self, run_dir: str, tensorboard: bool = True, keep_until: int | None = None):
    """`keep_until`: drop earlier rows past this env step (a resumed run logs them again)."""
    os.makedirs(run_dir, exist_ok=True)
    self.run_dir = run_dir
    if keep_until is not None:
      _truncate(os.path.join(run_dir, "metrics.jsonl"), os.path.join(run_dir, "metrics.csv"),
                keep_until)
    self._jsonl = open(os.path.join(run_dir, "metrics.jsonl"), "a")
    self._csv_path = os.path.join(run_dir, "metrics.csv")
    self._csv_fields: list[str] | None = None
    self._tb = None
    if tensorboard:
      from tensorboardX import SummaryWriter

      self._tb = SummaryWriter(os.path.join(run_dir, "tb"))

  def write(self, step: int, metrics: dict[str, Any]) -> None:
    row = {"env_steps": int(step), **{k: _scalar(v) for k, v in metrics.items()}}
    self._jsonl.write(json.dumps({k: (None if isinstance(v, float) and math.isnan(v) else v)
                                  for k, v in row.items()}) + "\n")
    self._jsonl.flush()
    if self._csv_fields is None:
      self._csv_fields = list(row)
      new = not os.path.exists(self._csv_path) or os.path.getsize(self._csv_path) == 0
      self._csv = open(self._csv_path, "a", newline="")
      self._csv_writer = csv.DictWriter(self._csv, self._csv_fields, extrasaction="ignore")
      if new:
        self._csv_writer.writeheader()
    self._csv_writer.writerow(row)
    self._csv.flush()
    if self._tb is not None:
      for k, v in row.items():
        if k != "env_steps" and not math.isnan(v):
          self._tb.add_scalar(k, v, int(step))
      self._tb.flush()

  def close(self) -> None:
    self._jsonl.close()
    if self._csv_fields is not None:
      self._csv.close()
    if self._tb is not None:
      self._tb.close()


def _truncate(jsonl_path: str, csv_path: str, keep_until: int) -> None:
  if os.path.exists(jsonl_path):
    rows = [r for r in read_jsonl(jsonl_path) if r.get("env_steps", 0) <= keep_until]
    with open(jsonl_path, "w") as f:
      f.writelines(json.dumps(r) + "\n" for r in rows)
  if os.path.exists(csv_path):
    with open(csv_path, newline="") as f:
      reader = csv.DictReader(f)
      fields, rows = reader.fieldnames, [r for r in reader
                                         if float(r.get("env_steps") or 0) <= keep_until]
    with open(csv_path, "w", newline="") as f:
      if fields:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerows(rows)


def read_jsonl(path: str) -> list[dict]:
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]
