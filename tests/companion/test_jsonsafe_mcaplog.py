"""The one JSON sanitiser and the one MCAP writer the logs, records and outputs share."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from companion.flightlog import read_flightlog
from companion.jsonsafe import dumps_compact, json_safe
from companion.mcaplog import JsonMcapWriter


def test_json_safe_gives_strict_json_of_every_kind_the_records_hold():
    value = {
        1: (math.nan, math.inf, -math.inf, 1.5),
        "np": {"f32": np.float32(0.5), "arr": np.array([[1.0, np.nan]]), "b": np.bool_(True)},
        "raw": b"\x01\xff",
        "path": Path("/tmp/x.mcap"),
    }
    got = json_safe(value)
    assert got == {
        "1": [None, None, None, 1.5],
        "np": {"f32": 0.5, "arr": [[1.0, None]], "b": True},
        "raw": "01ff",
        "path": "/tmp/x.mcap",
    }
    json.dumps(got, allow_nan=False)  # strict: raises on a NaN left anywhere


def test_dumps_compact_is_json_dumps_when_finite_and_nulls_a_nan():
    record = {"t_s": 1.25, "v": np.array([1.0, 2.0]), "name": "x", "raw": b"\x00"}
    assert json.loads(dumps_compact(record)) == {"t_s": 1.25, "v": [1.0, 2.0], "name": "x",
                                                 "raw": "00"}  # fmt: skip
    assert dumps_compact({"a": 1, "b": [2.5]}) == json.dumps(
        {"a": 1, "b": [2.5]}, separators=(",", ":")
    )
    assert json.loads(dumps_compact({"a": [math.nan, 1.0]})) == {"a": [None, 1.0]}
    with pytest.raises(TypeError, match="object"):
        dumps_compact({"a": object()})


SCHEMA = {"title": "test.Pose", "type": "object"}


def test_the_writer_registers_a_schema_once_and_numbers_messages(tmp_path):
    path = tmp_path / "sub" / "log.mcap"
    log = JsonMcapWriter(path, library="test", metadata={"run": 7})
    a = log.channel("/a", SCHEMA)
    b = log.channel("/b", SCHEMA)
    assert log.channel("/a", SCHEMA) == a != b
    for i in range(3):
        log.write(a if i % 2 == 0 else b, 1_000 + i, dumps_compact({"t_s": i, "i": i}).encode())
    log.close()
    log.close()  # idempotent
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert len(summary.schemas) == 1 and len(summary.channels) == 2
        seqs = [m.sequence for _, _, m in reader.iter_messages()]
        assert seqs == [1, 2, 3]
        assert [m.metadata for m in reader.iter_metadata()] == [{"run": "7"}]
    assert [(r.topic, r.data["i"]) for r in read_flightlog(path)] == [
        ("/a", 0),
        ("/b", 1),
        ("/a", 2),
    ]


def test_a_flushed_chunk_is_readable_from_a_file_never_closed(tmp_path):
    path = tmp_path / "killed.mcap"
    log = JsonMcapWriter(path, library="test")
    ch = log.channel("/x")
    log.write(ch, 1, b'{"t_s":0}')
    log.flush()
    log.write(ch, 2, b'{"t_s":1}')  # after the last flush: lost with the process
    assert [r.data for r in read_flightlog(path)] == [{"t_s": 0}]
    log.close(fsync=False)
    assert len(list(read_flightlog(path))) == 2


def test_abort_closes_without_a_summary_and_keeps_what_was_flushed(tmp_path):
    path = tmp_path / "failed.mcap"
    log = JsonMcapWriter(path, library="test")
    ch = log.channel("/x", SCHEMA)
    log.write(ch, 1, b'{"t_s":0}')
    log.flush()
    log.abort()
    log.abort()  # idempotent
    assert log.closed and [r.data for r in read_flightlog(path)] == [{"t_s": 0}]
    assert not path.read_bytes().endswith(b"\x89MCAP0\r\n")  # no footer: never finished
