"""`radio scan` shows why frames failed, per source, and takes a key file with two keys."""

from __future__ import annotations

import argparse
import secrets

from companion import protocol
from companion.bringup import scan
from companion.core.types import NeighbourMessage
from radio_drivers.base import Frame


def test_scan_table_counts_failures_per_reason_and_accepts_both_changeover_keys():
    new, old, wrong = (secrets.token_bytes(32) for _ in range(3))
    keys = [new, old]
    msg = NeighbourMessage(5, 100, 0.1, 0.0, 0.0, 1.0, 0)
    frames = [
        protocol.encode(msg, new),
        protocol.encode(msg, old),  # a drone still signing with the previous key
        protocol.encode(msg, wrong),
        protocol.encode(msg, wrong),
        protocol.encode(msg),  # untagged
        protocol.encode(msg, new)[:20],
    ]
    table = scan.NeighbourTable()
    for i, payload in enumerate(frames):
        table.add(Frame(payload, "aa:bb", i * 0.1, -60.0), *scan.classify_why(payload, keys))
    row = table.rows["aa:bb"]
    assert row.sender_id == 5 and row.frames == 6
    assert row.reasons == {"bad_tag": 2, "untagged": 1, "bad_length": 1}
    assert (row.auth_failures, row.decode_failures) == (3, 1)
    text = table.render(1.0)
    assert "why" in text.splitlines()[0] and "bad_tag 2, untagged 1, bad_length 1" in text
    assert scan.classify(frames[2], new) == (None, "auth")  # the old two-value form stays


def test_scan_refuses_an_unsafe_key_file(tmp_path, capsys):
    path = tmp_path / "swarm.key"
    path.write_text(secrets.token_hex(32))
    path.chmod(0o644)
    parser = argparse.ArgumentParser()
    scan.configure(parser)
    assert scan.run(parser.parse_args(["mem:x/1", "--key-file", str(path)])) == 2
    assert "chmod 600" in capsys.readouterr().err
