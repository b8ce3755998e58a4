import contextlib
import json
import signal
import sqlite3
import sys
import time
from pathlib import Path

import pytest

from sitl_harness.batch.campaign import Progress, run_campaign
from sitl_harness.batch.campaign_file import load_campaign, run_seed
from sitl_harness.batch.report import summarise, z_test
from sitl_harness.errors import CampaignConfigError
from sitl_harness.fullstack.processes import supervised_popen
from swarmlink.cli import main

ROOT = Path(__file__).resolve().parents[3]
TINY = ROOT / "configs" / "campaigns" / "tiny.toml"
PAPER = ROOT / "configs" / "campaigns" / "paper.toml"


def test_paper_campaign_expands_to_the_papers_cells():
    c = load_campaign(PAPER)
    cells = {(t.variant, t.config, t.team_size): t for t in c.tasks}
    assert sum(1 for k in cells if k[0] == "avoidance") == 24
    assert sum(1 for k in cells if k[0] == "no_avoidance") == 24
    assert sorted({k[1] for k in cells if k[0] == "rssi_3db"}) == [1, 2, 5, 6, 9, 10]
    assert all(len(t.runs) == 100 for t in c.tasks)
    c11 = cells[("avoidance", 11, 3)].cell
    assert (c11.arena_side_m, c11.diameter_m, c11.sim.duration_s) == (4.0, 0.5, 500.0)
    assert cells[("no_lobes", 2, 2)].cell.channel.lobes is False
    assert cells[("rssi_3db", 9, 2)].cell.channel.rssi_noise_db == 3.0
    # variants share the seeds of a cell: compared on the same noise
    assert cells[("avoidance", 5, 2)].seeds == cells[("no_avoidance", 5, 2)].seeds
    assert len(set(cells[("avoidance", 5, 2)].seeds)) == 100
    assert run_seed(2018, 5, 2, 0) != run_seed(2018, 5, 3, 0)
    assert c.compare_to("avoidance") == "no_avoidance" and c.compare_to("no_avoidance") is None
    assert c.compare_to("no_lobes") == "avoidance"
    assert {t.variant for t in c.tasks} == {"avoidance", "no_avoidance", "rssi_3db", "no_lobes"}
    extra = load_campaign(PAPER, ["combined", "uwb"])  # optional variants, when named
    assert {t.cell.brain["task"]["policy"] for t in extra.tasks if t.variant == "combined"} == {
        "combined"
    }
    assert {t.cell.channel.measure for t in extra.tasks if t.variant == "uwb"} == {"uwb"}


@pytest.mark.parametrize(
    "edit, message",
    [
        (("[campaign]", "[campaign]\nrunz = 3"), "campaign.runz"),
        (("diameter_m = 0.1", "diameter_m = -0.1"), "configs.1.diameter_m"),
        (("[defaults]", "[defaults]\ncolour = 1"), "defaults.colour"),
        (("sim = { duration_s = 20.0 }", "sim = { duration = 20.0 }"), "unknown key 'duration'"),
        (("lobes = false", "lobes = false, gamma = -2.0"), "gamma"),
        (("lobes = false", "lobes = false, measure = 'sonar'"), "measure"),
        (("configs = [2]", "configs = [9]"), "no configuration with id 9"),
        (('baseline = "no_avoidance"', 'baseline = "nothing"'), "campaign.baseline"),
        (("runs = 4", "runs = 0"), "campaign.runs"),
        (
            ("[variants.no_avoidance]", "[variants.no_avoidance]\nbrain = { no_such_key = 1 }"),
            "no_such_key",
        ),
    ],
)
def test_bad_campaign_file_names_the_key(tmp_path, edit, message):
    text = TINY.read_text()
    assert edit[0] in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(CampaignConfigError, match=message.replace("[", r"\[")):
        load_campaign(bad)


def test_bad_campaign_file_exits_2_with_the_message(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.read_text().replace("[campaign]", "[campaign]\nrunz = 3"))
    assert main(["campaign", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "runz" in capsys.readouterr().err
    bad.write_text("this is = = not toml")
    assert main(["campaign", "run", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert main(["campaign", "report", str(tmp_path / "nothing")]) == 2


def test_z_test_and_summary_rows():
    z, p = z_test([10.0, 12.0, 11.0, 13.0], [1.0, 2.0, 1.5, 2.5])
    assert z > 5 and p < 1e-6
    assert z_test([1.0], [2.0]) == (None, None)
    row = dict(
        arena_side_m=2.0,
        diameter_m=0.3,
        density=0.1,
        coverage=0.5,
        range_rmse_m=None,
        bearing_rmse_rad=None,
        convergence_time_s=None,
        params="{}",
    )
    rows = [
        dict(
            row,
            variant="a",
            config=1,
            team_size=2,
            run=i,
            flight_time_s=ft,
            collided=1,
            near_border=i % 2,
        )
        for i, ft in enumerate([10.0, 20.0, 30.0, 40.0])
    ] + [
        dict(
            row,
            variant="b",
            config=1,
            team_size=2,
            run=i,
            flight_time_s=ft,
            collided=1,
            near_border=0,
        )
        for i, ft in enumerate([1.0, 2.0, 3.0, 4.0])
    ]
    s = {r["variant"]: r for r in summarise(rows, {"a": "b", "b": None})}
    assert s["a"]["mean_flight_time_s"] == 25.0 and s["a"]["border_collision_share"] == 0.5
    assert s["a"]["ci95_s"] == pytest.approx(1.96 * 12.909944 / 2, rel=1e-6)
    assert s["a"]["z"] > 0 and s["b"]["z"] is None and s["b"]["p"] is None


def _rows(out):
    with sqlite3.connect(out / "results.sqlite") as db:
        return db.execute(
            "SELECT variant, config, team_size, run, seed, flight_time_s, metrics, finished_utc"
            " FROM runs ORDER BY variant, config, team_size, run"
        ).fetchall()


def _finished_runs(out) -> int:
    """Runs the store holds so far (0 before it exists; read-only: never creates it)."""
    path = out / "results.sqlite"
    if not path.exists():
        return 0
    with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
        return db.execute("SELECT COUNT(*) FROM runs").fetchone()[0]


def test_tiny_campaign_runs_reports_and_skips_what_is_done(tmp_path, capsys):
    out = tmp_path / "tiny"
    res = run_campaign(load_campaign(TINY), out, jobs=1, quiet=True)
    assert res["simulated"] == 20 and res["skipped"] == 0
    rows = _rows(out)
    assert len(rows) == 20 and len({r[:4] for r in rows}) == 20
    again = run_campaign(load_campaign(TINY), out, jobs=1, quiet=True)
    assert again == dict(again, simulated=0, skipped=20)
    assert _rows(out) == rows  # nothing repeated, nothing rewritten
    assert main(["campaign", "report", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "config 1: arena 1.5 m, diameter 0.3 m, 2 MAVs" in printed and "no_avoidance" in printed
    summary = json.loads((out / "summary.json").read_text())
    keys = {
        "config",
        "team_size",
        "variant",
        "runs",
        "mean_flight_time_s",
        "ci95_s",
        "coverage",
        "range_rmse_m",
        "bearing_rmse_rad",
        "border_collision_share",
        "z",
        "p",
    }
    assert len(summary) == 5 and all(keys <= set(s) for s in summary)
    by = {(s["variant"], s["config"]): s for s in summary}
    assert (
        by[("avoidance", 2)]["mean_flight_time_s"] > by[("no_avoidance", 2)]["mean_flight_time_s"]
    )
    assert (
        by[("no_avoidance", 1)]["z"] is None
        and by[("avoidance", 1)]["compare_to"] == "no_avoidance"
    )
    assert by[("no_lobes", 2)]["compare_to"] == "avoidance"
    for name in ("flight_time_bars", "density", "noise_case_studies", "trajectories"):
        assert (out / f"{name}.png").stat().st_size > 10_000
    # a changed campaign file is refused instead of mixing results
    changed = tmp_path / "changed.toml"
    changed.write_text(TINY.read_text().replace("duration_s = 20.0", "duration_s = 21.0"))
    assert main(["campaign", str(changed), "--out", str(out)]) == 2
    assert "other parameters" in capsys.readouterr().err


def _children(pid):
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except FileNotFoundError:
        return []


def _alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_resume_after_kill_finishes_only_what_is_missing(tmp_path):
    campaign = tmp_path / "slow.toml"
    campaign.write_text(
        TINY.read_text()
        .replace("runs = 4", "runs = 5")
        .replace("duration_s = 20.0", "duration_s = 40.0")
    )
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "swarmlink",
        "campaign",
        str(campaign),
        "--out",
        str(out),
        "--jobs",
        "2",
    ]
    log = (tmp_path / "campaign.log").open("wb")
    proc = supervised_popen(cmd, cwd=ROOT, stdout=log, stderr=log)
    workers = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            workers = workers or _children(proc.pid)
            if _finished_runs(out) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, (tmp_path / "campaign.log").read_text()
        workers = workers or _children(proc.pid)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert workers and not any(_alive(w) for w in workers), "workers outlived the campaign"
    before = _rows(out)
    assert 3 <= len(before) < 25
    res = run_campaign(load_campaign(campaign), out, jobs=1, quiet=True)
    assert res["skipped"] == len(before) and res["simulated"] == 25 - len(before)
    after = _rows(out)
    assert len(after) == 25 and set(before) <= set(after)  # kept rows untouched
    # and the interrupted campaign equals an uninterrupted one, run for run
    fresh = tmp_path / "fresh"
    run_campaign(load_campaign(campaign), fresh, jobs=1, quiet=True)
    assert [r[:7] for r in _rows(fresh)] == [r[:7] for r in after]


def test_progress_eta_is_the_work_left_at_the_cost_so_far():
    import io

    tasks = load_campaign(TINY, ["avoidance"]).tasks  # 2 cells x 4 runs x 20 s
    stream = io.StringIO()
    prog = Progress(tasks, "tiny", stream=stream)
    a = tasks[0].key
    prog.tick(a, 10.0)  # cell a: 4 runs at 10 s; cell b not started
    prog.advance(a, 10.0)  # one of them collided at 10 s
    flown, left = 4 * 10.0, 3 * 10.0 + 4 * 20.0
    now = prog.t0 + 5.0
    assert prog.eta_s(now) == pytest.approx(5.0 / flown * left)
    assert "0/8 runs" in stream.getvalue()  # the first report; then at most every 10 s


def test_progress_is_a_redrawn_bar_on_a_terminal_and_plain_lines_elsewhere():
    import io

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tasks = load_campaign(TINY, ["avoidance"]).tasks  # 2 cells x 4 runs
    for stream in (Tty(), io.StringIO()):
        prog = Progress(tasks, "tiny", stream=stream)
        for t in tasks:
            for _ in t.runs:
                prog.advance(t.key, 20.0)
        out = stream.getvalue()
        assert "8/8" in out and "ETA <=" in out
        if isinstance(stream, Tty):  # rich's bar: redrawn over itself, the cursor shown at the end
            assert "\r\x1b[2K" in out and out.endswith("\x1b[?25h")
        else:
            assert "\x1b" not in out and out.splitlines()[-1].startswith("tiny [#####")
