"""The results store appears atomically: whoever finds `results.sqlite` finds its tables."""

from __future__ import annotations

import contextlib
import sqlite3
import threading

import pytest

from sitl_harness.batch.store import RESULTS_FILE, ResultStore
from sitl_harness.errors import ResultsError

STORES = 60


def test_a_reader_never_sees_the_file_before_its_schema(tmp_path):
    dirs = [tmp_path / f"c{i}" for i in range(STORES)]
    done = threading.Event()

    def create() -> None:
        for d in dirs:
            ResultStore(d).close()
        done.set()

    writer = threading.Thread(target=create)
    writer.start()
    seen = 0
    try:
        while not done.is_set() or seen < STORES:
            seen = 0
            for d in dirs:
                path = d / RESULTS_FILE
                if not path.exists():
                    continue
                with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
                    assert db.execute("SELECT COUNT(*) FROM runs").fetchone() == (0,)
                seen += 1
    finally:
        writer.join()
    assert not [p for d in dirs for p in d.iterdir() if p.name.endswith(".tmp")]


def test_an_existing_store_is_kept_and_a_missing_one_is_not_made_by_a_reader(tmp_path):
    store = ResultStore(tmp_path)
    store.set_meta("campaign", {"name": "x"})
    store.close()
    again = ResultStore(tmp_path)
    assert again.meta("campaign") == {"name": "x"}
    again.close()
    with pytest.raises(ResultsError, match="no campaign results"):
        ResultStore(tmp_path / "nothing", create=False)
    assert not (tmp_path / "nothing").exists()
