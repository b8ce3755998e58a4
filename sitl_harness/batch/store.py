"""The results of a campaign: `DIR/results.sqlite`, one row per finished run written as it
finishes, so a killed campaign resumes with only its missing runs (and `sitl_harness.batch.report`
needs nothing else).

The file appears atomically: its schema is written to a temporary file first, which is then
hard-linked into place (never over an existing store), so a reader (`campaign report` on a
running campaign, a test polling for rows) that finds `results.sqlite` always finds its tables.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sqlite3
import time
from pathlib import Path
from typing import Any

import numpy as np

from sitl_harness.batch.campaign_file import CellTask
from sitl_harness.errors import ResultsError

RESULTS_FILE = "results.sqlite"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    variant TEXT NOT NULL, config INTEGER NOT NULL, team_size INTEGER NOT NULL,
    run INTEGER NOT NULL, seed INTEGER NOT NULL,
    arena_side_m REAL, diameter_m REAL, density REAL,
    flight_time_s REAL, collided INTEGER, near_border INTEGER, coverage REAL,
    range_rmse_m REAL, bearing_rmse_rad REAL, convergence_time_s REAL,
    params TEXT NOT NULL, metrics TEXT NOT NULL, finished_utc TEXT NOT NULL,
    PRIMARY KEY (variant, config, team_size, run)
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON-able: {type(v)}")


def _num(v: Any) -> float | None:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def _create(path: Path) -> None:
    """Write an empty store (schema, WAL mode) beside `path`, then link it into place.

    `os.link` fails if `path` exists meanwhile (another process made it first): theirs is kept.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    db = sqlite3.connect(tmp)
    try:
        db.execute("PRAGMA journal_mode=WAL")  # persistent in the file header
        db.executescript(_SCHEMA)
        db.commit()
    finally:
        db.close()  # the last connection closing checkpoints and removes the -wal/-shm files
    try:
        with contextlib.suppress(FileExistsError):
            os.link(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


class ResultStore:
    """`DIR/results.sqlite`: one row per finished run, written by one process (the parent)."""

    def __init__(self, out_dir: str | Path, create: bool = True) -> None:
        self.dir = Path(out_dir)
        path = self.dir / RESULTS_FILE
        if not create and not path.exists():
            raise ResultsError(f"{path}: no campaign results here (run `swarmlink campaign` first)")
        self.dir.mkdir(parents=True, exist_ok=True)
        try:
            if not path.exists():
                _create(path)
            self.db = sqlite3.connect(path)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            self.db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise ResultsError(f"{path}: not a usable results database: {exc}") from exc

    def close(self) -> None:
        self.db.close()

    def set_meta(self, key: str, value: Any) -> None:
        self.db.execute(
            "INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(value, sort_keys=True))
        )
        self.db.commit()

    def meta(self, key: str) -> Any:
        row = self.db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else json.loads(row[0])

    def done_runs(self, key: tuple[str, int, int]) -> set[int]:
        rows = self.db.execute(
            "SELECT run FROM runs WHERE variant = ? AND config = ? AND team_size = ?", key
        )
        return {r[0] for r in rows}

    def check_params(self, task: CellTask, params_json: str) -> None:
        rows = self.db.execute(
            "SELECT DISTINCT params FROM runs WHERE variant = ? AND config = ? AND team_size = ?",
            task.key,
        ).fetchall()
        if any(r[0] != params_json for r in rows):
            raise ResultsError(
                f"{self.dir / RESULTS_FILE} holds runs of variant {task.variant!r}, config "
                f"{task.config}, {task.team_size} MAVs made with other parameters; the campaign "
                "file changed: use a new --out directory"
            )

    def add(self, task: CellTask, run: int, params_json: str, m: dict[str, Any]) -> None:
        collisions = m.get("collisions") or []
        near = int(bool(collisions) and bool(collisions[0]["near_border"]))
        self.db.execute(
            "INSERT OR REPLACE INTO runs VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (
                task.variant,
                task.config,
                task.team_size,
                run,
                task.seeds[task.runs.index(run)],
                task.cell.arena_side_m,
                task.cell.diameter_m,
                m["density"],
                m["flight_time_s"],
                int(m["collided"]),
                near,
                m["coverage"],
                _num(m.get("range_rmse_m")),
                _num(m.get("bearing_rmse_rad")),
                _num(m.get("convergence_time_s")),
                params_json,
                json.dumps(m, default=_json_default, allow_nan=True),
                time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            ),
        )
        self.db.commit()

    def rows(self) -> list[dict[str, Any]]:
        cur = self.db.execute("SELECT * FROM runs ORDER BY variant, config, team_size, run")
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r, strict=True)) for r in cur.fetchall()]
