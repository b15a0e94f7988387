"""A sweep's results: ``results.csv`` (and ``results.parquet``), ``sweep.md`` and ``sweep.png``.

``results.csv`` has one row per variant that has run, in the sweep's order:
``id``, one column per ``[vary]`` key, ``status`` (``ok``/``failed``),
``error`` (one line), ``wall_s`` (the task's wall time [s]: build, compile
or cache load, simulate, write), ``vertex_steps_per_s``, and the
:data:`MEASURES`. It is rewritten (atomically) after every finished task.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any

from .sweep_file import Sweep, Variant

__all__ = ["MEASURES", "ResultsTable", "write_report"]

MEASURES = ("max_penetration_m", "final_kinetic_energy_J", "time_to_rest_s")
"""Outcome columns: deepest vertex below the ground [m], ½ Σ m v² at the last frame [J], time to rest [s]."""

_NUMBERS = ("wall_s", "vertex_steps_per_s", *MEASURES)


def _float(text: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


class ResultsTable:
    """The rows of a sweep's variants, read from and written to ``out/results.csv``."""

    def __init__(self, out: Path, sweep: Sweep):
        self.out, self.sweep = out, sweep
        self.csv_path = out / "results.csv"
        self.rows: dict[str, dict[str, Any]] = {}
        ids = {v.id for v in sweep.variants}
        try:
            with open(self.csv_path, newline="", encoding="utf-8") as f:
                for r in csv.DictReader(f):
                    if r.get("id") in ids and r.get("status") in ("ok", "failed"):
                        row = {"status": r["status"], "error": r.get("error") or ""}
                        row.update({k: _float(r.get(k, "")) for k in _NUMBERS})
                        self.rows[r["id"]] = row
        except (OSError, csv.Error):
            pass  # no earlier results (or unreadable ones): every variant runs

    def usd_path(self, v: Variant) -> Path:
        """``out/<id>.usd``."""
        return self.out / f"{v.id}.usd"

    def complete(self, v: Variant) -> bool:
        """The variant's USD file exists and its row says ok."""
        return self.rows.get(v.id, {}).get("status") == "ok" and self.usd_path(v).is_file()

    def record(self, v: Variant, row: dict[str, Any]) -> None:
        """Sets the variant's row: ``status``, ``error``, and the numbers (NaN where missing)."""
        self.rows[v.id] = {"status": row["status"], "error": row.get("error", "")} | {
            k: float(row.get(k, math.nan)) for k in _NUMBERS
        }

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.rows.values())

    @property
    def columns(self) -> list[str]:
        return ["id", *self.sweep.keys, "status", "error", *_NUMBERS]

    def records(self) -> list[dict[str, Any]]:
        """Every row, in the sweep's order, as ``{column: value}``."""
        out = []
        for v in self.sweep.variants:
            if v.id in self.rows:
                out.append({"id": v.id, **v.values, **self.rows[v.id]})
        return out

    def write(self) -> None:
        """Rewrites ``results.csv`` (and ``results.parquet`` where pyarrow is importable) atomically."""
        tmp = self.csv_path.with_name(f".results.csv.tmp{os.getpid()}")
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(self.columns)
            for r in self.records():
                w.writerow([_cell(r[c]) for c in self.columns])
        os.replace(tmp, self.csv_path)
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            return
        records = self.records()
        columns = {c: [r[c] for r in records] for c in self.columns}
        for k in self.sweep.keys:
            if not all(isinstance(x, (int, float, str, bool)) for x in columns[k]):
                columns[k] = [json.dumps(x) for x in columns[k]]
        try:
            table = pa.table(columns)
        except (pa.ArrowInvalid, pa.ArrowTypeError):  # a varied key of mixed types: as JSON text
            table = pa.table({c: [json.dumps(x) for x in v] if c in self.sweep.keys else v
                              for c, v in columns.items()})  # fmt: skip
        tmp = self.out / f".results.parquet.tmp{os.getpid()}"
        pq.write_table(table, tmp)
        os.replace(tmp, self.out / "results.parquet")


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.4g}"
    return _cell(v)


def write_report(out: Path, sweep: Sweep, table: ResultsTable) -> None:
    """Writes ``out/sweep.md``: counts and a table of every row; ``sweep.png`` where matplotlib imports."""
    records = table.records()
    measure = "time_to_rest_s"
    if not any(math.isfinite(r.get(measure, math.nan)) for r in records):
        measure = "final_kinetic_energy_J"
    plot = _plot(out / "sweep.png", sweep, records, measure)
    cols = ["id", *sweep.keys, "status", "wall_s", "vertex_steps_per_s", *MEASURES]
    lines = [
        f"# Sweep: {sweep.file}",
        "",
        f"Base scene `{sweep.scene_file}`, {sweep.mode} mode, {len(sweep.variants)} variants: "
        f"{table.count('ok')} ok, {table.count('failed')} failed, "
        f"{len(sweep.variants) - len(records)} not run. One USD file per variant: `<id>.usd`.",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for r in records:
        lines.append("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    errors = [r for r in records if r["status"] != "ok"]
    if errors:
        lines += ["", "Failed:", ""] + [f"- `{r['id']}`: {r['error']}" for r in errors]
    if plot:
        lines += ["", f"![{measure} against the varied values](sweep.png)"]
    (out / "sweep.md").write_text("\n".join(lines) + "\n", encoding="utf-8")


def _plot(path: Path, sweep: Sweep, records: list[dict], measure: str) -> bool:
    """One panel per varied key: ``measure`` of the ok rows against that key's value."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    ok = [r for r in records if r["status"] == "ok" and math.isfinite(r.get(measure, math.nan))]
    keys = [k for k in sweep.keys if all(isinstance(r[k], (int, float)) for r in ok)]
    if not ok or not keys:
        return False
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.2), squeeze=False, sharey=True)
    for ax, k in zip(axes[0], keys, strict=True):
        ax.scatter([r[k] for r in ok], [r[measure] for r in ok])
        ax.set_xlabel(k)
        positive = [r[k] for r in ok if r[k] > 0]
        if len(positive) == len(ok) and max(positive) / min(positive) >= 100:
            ax.set_xscale("log")
    axes[0][0].set_ylabel(measure)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True
