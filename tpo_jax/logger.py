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
  """Appends one row per call to `metrics.jsonl` and `metrics.csv`, and to TensorBoard.

  The CSV holds every column any row has: a column first seen later (the eval/* ones) widens the
  header, and earlier rows read as empty there.
  """

  def __init__(self, run_dir: str, tensorboard: bool = True, keep_until: int | None = None):
    """`keep_until`: drop earlier rows past this env step (a resumed run logs them again)."""
    os.makedirs(run_dir, exist_ok=True)
    self.run_dir = run_dir
    if keep_until is not None:
      _truncate(
        os.path.join(run_dir, "metrics.jsonl"), os.path.join(run_dir, "metrics.csv"), keep_until
      )
    self._jsonl = open(os.path.join(run_dir, "metrics.jsonl"), "a")
    self._csv_path = os.path.join(run_dir, "metrics.csv")
    self._csv_fields: list[str] | None = None
    self._tb = None
    if tensorboard:
      from tensorboardX import SummaryWriter

      self._tb = SummaryWriter(os.path.join(run_dir, "tb"))

  def write(self, step: int, metrics: dict[str, Any]) -> None:
    row = {"env_steps": int(step), **{k: _scalar(v) for k, v in metrics.items()}}
    self._jsonl.write(
      json.dumps(
        {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}
      )
      + "\n"
    )
    self._jsonl.flush()
    if self._csv_fields is None:
      self._csv_fields = _csv_header(self._csv_path)
      self._csv = open(self._csv_path, "a", newline="")
    added = [k for k in row if k not in self._csv_fields]
    if added:  # a column first seen now (eval/*, a phase's metrics): rewrite with all columns
      self._csv.close()
      self._csv_fields += added
      _rewrite_csv(self._csv_path, self._csv_fields)
      self._csv = open(self._csv_path, "a", newline="")
    csv.DictWriter(self._csv, self._csv_fields).writerow(row)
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


def _csv_header(path: str) -> list[str]:
  if not os.path.exists(path) or os.path.getsize(path) == 0:
    return []
  with open(path, newline="") as f:
    return list(next(csv.reader(f), []))


def _rewrite_csv(path: str, fields: list[str]) -> None:
  """Rewrites a CSV under a wider header (earlier rows get empty cells for the new columns)."""
  rows = []
  if os.path.exists(path) and os.path.getsize(path) > 0:
    with open(path, newline="") as f:
      rows = list(csv.DictReader(f))
  tmp = path + ".tmp"
  with open(tmp, "w", newline="") as f:
    writer = csv.DictWriter(f, fields)
    writer.writeheader()
    writer.writerows(rows)
  os.replace(tmp, path)


def _truncate(jsonl_path: str, csv_path: str, keep_until: int) -> None:
  if os.path.exists(jsonl_path):
    rows = [r for r in read_jsonl(jsonl_path) if r.get("env_steps", 0) <= keep_until]
    with open(jsonl_path, "w") as f:
      f.writelines(json.dumps(r) + "\n" for r in rows)
  if os.path.exists(csv_path):
    with open(csv_path, newline="") as f:
      reader = csv.DictReader(f)
      fields, rows = (
        reader.fieldnames,
        [r for r in reader if float(r.get("env_steps") or 0) <= keep_until],
      )
    with open(csv_path, "w", newline="") as f:
      if fields:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerows(rows)


def read_jsonl(path: str) -> list[dict]:
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]
