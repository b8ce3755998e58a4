"""The docs' results pages are generated from stored outputs, and `--check` catches a stale one."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rp():
    path = ROOT / "scripts" / "results_pages.py"
    spec = importlib.util.spec_from_file_location("results_pages", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_pages_match_their_stored_outputs(rp):
    assert rp.write_pages(check=True) == []


def test_every_summary_row_is_one_table_row(rp, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(rp.DATA, data)
    summary = json.loads((data / "campaigns/tiny/summary.json").read_text())
    text = rp.pages(data)["campaigns.md"]
    for row in summary:
        ft = f"{row['mean_flight_time_s']:.1f} +- "
        start = f"| {row['variant']} | {row['runs']} | {row['collided_share']:.0%} |"
        hits = [line for line in text.splitlines() if line.startswith(start) and ft in line]
        assert hits, row
    tables = text.count("| variant | runs |")
    assert tables == len({(r["config"], r["team_size"]) for r in summary})


def test_check_finds_a_page_edited_by_hand_and_writing_mends_it(rp, tmp_path):
    out = tmp_path / "results"
    out.mkdir()
    assert {p.name for p in rp.write_pages(out, rp.DATA)} == {"campaigns.md", "benchmarks.md"}
    assert rp.write_pages(out, rp.DATA, check=True) == []
    page = out / "campaigns.md"
    page.write_text(page.read_text().replace("| avoidance |", "| avoidance (typed) |", 1))
    assert rp.write_pages(out, rp.DATA, check=True) == [page]
    rp.write_pages(out, rp.DATA)
    assert rp.write_pages(out, rp.DATA, check=True) == []


def test_a_stored_benchmark_becomes_a_table_of_its_fields(rp, tmp_path):
    result = tmp_path / "bench.json"
    result.write_text(json.dumps({"steps_per_s": 1234.5678, "latency": {"p50_ms": 2.5}}))
    data = tmp_path / "data"
    rp.store_benchmark("brain_step", result, "python benchmarks/brain_step.py", data)
    text = rp.pages(data)["benchmarks.md"]
    assert "## brain_step" in text and "`python benchmarks/brain_step.py`" in text
    assert "| `steps_per_s` | 1235 |" in text
    assert "| `latency.p50_ms` | 2.5 |" in text


def test_storing_a_campaign_needs_its_report(rp, tmp_path):
    with pytest.raises(SystemExit, match="campaign report"):
        rp.store_campaign(tmp_path, "swarmlink campaign ...", data=tmp_path / "data")
