"""`retriever log info|timeline|export` on real sim logs of ``cli_program.py``."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

import retriever.log as rlog
from retriever._records import StepRecord
from retriever._timeline import timeline_figure

PROG = Path(__file__).resolve().parent / "cli_program.py"


@pytest.fixture(scope="module")
def log(prog: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("tools") / "test.mcap"
    prog.record(path)
    return path


@pytest.fixture(scope="module")
def late_log(prog: ModuleType, log: Path) -> Path:
    """The same log with four ctrl steps marked late (as a live run records them)."""

    def late(rec: StepRecord) -> StepRecord:
        if rec.flow == "ctrl" and rec.tick in (20, 21, 22, 60):
            rec.late = ["state"]
        return rec

    out = log.with_name("late.mcap")
    prog.copy_log(log, out, step=late)
    return out


# -- info ------------------------------------------------------------------------------


def test_info_reports_header_facts_counts_and_rates(cli, log):
    code, text = cli("log", "info", str(log))
    assert code == 0
    lines = text.splitlines()
    assert lines[0].startswith(f"log         {log} (0.0")
    assert lines[1:4] == [
        "format      version 2, complete",
        "program     'Test': 4 flows, 3 edges",
        "run         backend sim, seed 3, semantics snapshot",
    ]
    assert lines[4].startswith("written by  retriever ")
    assert lines[5:] == [
        "span        0 s .. 5 s (5 s)",
        "records     875 steps, 858 messages on 4 streams, 1 fault, 0 drops",
        "",
        "flow   clock   steps  skipped  late  faults  drops   achieved  of clock",
        "cam    20 Hz     100        0     0       0      0   20.00 Hz    100.0%",
        "ctrl   50 Hz     250       16     0       0      0   50.00 Hz    100.0%",
        "plan   5 Hz       25        1     0       0      0    5.00 Hz    100.0%",
        "state  100 Hz    500        0     0       0      0  100.00 Hz    100.0%",
        "",
        "stream     messages  logged",
        "cam.out         100    full",
        "ctrl.out        234    full",
        "plan.out         24    full",
        "state.out       500    full",
        "",
        "faults (1):",
        "  t = 3 s  estop at external: external e-stop event",
        "  (1 raised outside any flow, e.g. by an e-stop or a driver)",
    ]


def test_info_counts_late_steps_and_flags_a_log_cut_short(cli, late_log, tmp_path):
    code, text = cli("log", "info", str(late_log))
    assert code == 0
    assert "ctrl   50 Hz     250       16     4       0      0   50.00 Hz    100.0%" in text
    data = late_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 100])  # the summary section and footer are gone
    code, text = cli("log", "info", str(cut))
    assert code == 0
    assert "format      version 2, truncated (cut short; read up to its last complete chunk)" in (
        text
    )


# -- timeline --------------------------------------------------------------------------


def _offsets(ax: Any, gid: str) -> np.ndarray:
    found = [c for c in ax.collections if c.get_gid() == gid]
    return np.concatenate([c.get_offsets() for c in found]) if found else np.zeros((0, 2))


def test_timeline_draws_one_labelled_lane_per_flow_and_marks_step_kinds(late_log):
    import matplotlib.pyplot as plt

    tl = timeline_figure(rlog.open(late_log))
    try:
        ax = tl.axes
        assert tl.lanes == ["cam", "plan", "state", "ctrl"]  # producers above consumers
        labels = [t.get_text() for t in ax.get_yticklabels()]
        assert labels == ["cam\n20 Hz", "plan\n5 Hz", "state\n100 Hz", "ctrl\n50 Hz"]
        assert list(ax.get_yticks()) == [3, 2, 1, 0]  # first lane on top
        # Every lane label is drawn inside the figure, left of the plot.
        tl.figure.canvas.draw()
        fig_box = tl.figure.bbox
        for t in ax.get_yticklabels():
            box = t.get_window_extent()
            assert t.get_visible() and box.width > 10
            assert box.x0 >= fig_box.x0 and box.x1 <= ax.bbox.x0
        assert tl.steps == 875
        skipped = _offsets(ax, "skipped")
        assert len(skipped) == 17  # plan waiting for cam, ctrl waiting + 15 while latched
        late = _offsets(ax, "late")
        assert sorted(late[:, 0].round(3).tolist()) == [0.4, 0.42, 0.44, 1.2]
        assert set(late[:, 1]) == {0.0}  # the ctrl lane (bottom)
        assert len(_offsets(ax, "steps:ctrl")) == 250 - 16 - 4
        assert len(_offsets(ax, "steps:cam")) == 100
        # The e-stop has no lane: a dashed line at 3 s across all of them.
        assert [line.get_xdata()[0] for line in ax.lines] == [3.0]
        assert tl.lines_drawn == tl.lines_total > 0
    finally:
        plt.close(tl.figure)


def test_timeline_png_for_a_real_log(cli, log, tmp_path):
    from PIL import Image

    png = tmp_path / "timeline.png"
    code, text = cli("log", "timeline", str(log), "-o", str(png))
    assert code == 0
    assert text == f"wrote {png} (1600x433 px): 4 lanes, 875 steps, 0–5 s\n"
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size == (1600, 433)
        px = np.asarray(im.convert("RGB"))
    # Something is drawn: many distinct colours, and the left margin (lane labels)
    # is not blank.
    assert len(np.unique(px.reshape(-1, 3), axis=0)) > 50
    assert (px[:, :60] < 200).any()


def test_timeline_window_lanes_and_thinning(cli, log, tmp_path):
    png = tmp_path / "t.png"
    code, text = cli(
        "log", "timeline", str(log), "-o", str(png), "--from", "1", "--to", "2", "--flows",
        "ctrl,state",
    )  # fmt: skip
    assert code == 0
    assert text == f"wrote {png} (1600x309 px): 2 lanes, 150 steps, 1–2 s\n"
    code, text = cli("log", "timeline", str(log), "-o", str(png), "--max-lines", "40")
    assert code == 0
    thinned = text.splitlines()[1]
    assert thinned.startswith("input lines thinned: ") and thinned.endswith(
        "drawn (narrow the window with --from/--to, or raise --max-lines)"
    )
    drawn = int(thinned.split()[3])
    assert 0 < drawn <= 40


def test_timeline_bad_arguments(cli, log, tmp_path, capsys):
    png = str(tmp_path / "t.png")
    assert cli("log", "timeline", str(log), "-o", png, "--flows", "nope")[0] == 2
    assert "the log has no flow 'nope'" in capsys.readouterr().err
    assert cli("log", "timeline", str(log), "-o", png, "--from", "3", "--to", "2")[0] == 2
    assert "--to 2 must be later than --from 3" in capsys.readouterr().err


# -- export ----------------------------------------------------------------------------


def test_export_jsonl_round_trips_values(cli, log, tmp_path):
    r = rlog.open(log)
    for stream in ("state.out", "plan.out", "cam.out"):
        out = tmp_path / f"{stream}.jsonl"
        code, text = cli("log", "export", str(log), "--stream", stream, "-o", str(out))
        assert code == 0
        rows = [json.loads(line) for line in out.read_text().splitlines()]
        msgs = list(r.messages(stream))
        assert text == f"wrote {len(msgs)} {stream} records to {out}\n"
        assert [row["id"] for row in rows] == [m.id for m in msgs]
        for row, m in zip(rows, msgs, strict=True):
            assert row["seq"] == m.seq and row["tag"] == list(m.tag)
            assert row["t"] == m.t_ns / 1e9
            if isinstance(m.value, dict):
                assert row["value"] == m.value
            else:
                assert np.array_equal(np.array(row["value"], dtype=m.value.dtype), m.value)


def test_export_csv_flattens_small_arrays_and_dicts(cli, log):
    r = rlog.open(log)
    code, text = cli("log", "export", str(log), "--stream", "state.out", "--format", "csv")
    assert code == 0
    rows = list(csv.DictReader(io.StringIO(text)))
    assert list(rows[0]) == [
        "id", "seq", "tag_ns", "tag_m", "t", "logged", "value[0]", "value[1]", "value[2]",
    ]  # fmt: skip
    msgs = list(r.messages("state.out"))
    assert len(rows) == len(msgs) == 500
    for row, m in zip(rows, msgs, strict=True):
        assert row["id"] == m.id and int(row["tag_ns"]) == m.tag[0]
        got = [float(row[f"value[{i}]"]) for i in range(3)]
        assert got == m.value.tolist()  # floats are written exactly (repr)

    code, text = cli("log", "export", str(log), "--stream", "plan.out", "--format", "csv")
    rows = list(csv.DictReader(io.StringIO(text)))
    assert list(rows[0])[-2:] == ["value.goal", "value.k"]
    assert [(float(x["value.goal"]), int(x["value.k"])) for x in rows] == [
        (m.value["goal"], m.value["k"]) for m in r.messages("plan.out")
    ]

    code, text = cli("log", "export", str(log), "--stream", "cam.out", "--format", "csv")
    first = next(csv.DictReader(io.StringIO(text)))  # a 4x4 frame: one column per pixel
    frame = r.message("cam.out#0").value
    assert [int(first[f"value[{i},{j}]"]) for i in range(4) for j in range(4)] == (
        frame.ravel().tolist()
    )


def test_export_step_records(cli, log):
    r = rlog.open(log)
    code, text = cli("log", "export", str(log), "--stream", "steps")
    assert code == 0
    rows = [json.loads(line) for line in text.splitlines()]
    assert [StepRecord.from_dict(d) for d in rows] == list(r.steps())
    code, text = cli("log", "export", str(log), "--stream", "steps", "--format", "csv")
    rows = list(csv.DictReader(io.StringIO(text)))
    assert len(rows) == 875
    skipped = [(x["flow"], int(x["tick"]), x["skipped"]) for x in rows if x["skipped"]]
    assert skipped[:3] == [("ctrl", 0, "waiting:state"), ("plan", 0, "waiting:cam"),
                           ("ctrl", 150, "safety_latched")]  # fmt: skip
    assert json.loads(rows[-1]["consumed"]) == list(r.steps())[-1].consumed
    code, text = cli("log", "export", str(log), "--stream", "faults", "--format", "csv")
    header, row = text.splitlines()
    assert header == "tag_ns,tag_m,t,kind,source,cause,wall_ns"
    *fields, wall = row.split(",")
    assert fields == ["3000000000", "0", "3.0", "estop", "external", "external e-stop event"]
    assert int(wall) > 1_600_000_000 * 10**9  # the wall time the fault was latched


def test_export_unknown_stream(cli, log, capsys):
    assert cli("log", "export", str(log), "--stream", "stat.out")[0] == 2
    err = capsys.readouterr().err
    assert err == (
        f"retriever: no stream 'stat.out' in {log} (did you mean 'state.out'?); it has: "
        "cam.out, ctrl.out, plan.out, state.out; or one of the record kinds: steps, faults, "
        "drops\n"
    )


def test_thinning_keeps_small_producers_whole(log):
    import matplotlib.pyplot as plt

    tl = timeline_figure(rlog.open(log), max_lines=100)
    try:
        lines = {
            c.get_gid(): len(c.get_segments())
            for c in tl.axes.collections
            if str(c.get_gid()).startswith("lines:")
        }
        # First uses: cam -> plan (24) and plan -> ctrl (23) whole, state -> ctrl (234)
        # thinned to the rest of an even share; what is left goes to held lines.
        new = {k: v for k, v in lines.items() if k.startswith("lines:new:")}
        assert new == {"lines:new:cam": 24, "lines:new:plan": 23, "lines:new:state": 47}
        assert sum(lines.values()) == tl.lines_drawn == 100
        assert tl.lines_total > 400 and tl.thinned
    finally:
        plt.close(tl.figure)
