"""Flows replay cannot rebuild, or must not run (hardware), are fed from the log.

A flow whose constructor arguments are not JSON (a driver, a model object) becomes a
stand-in when replay rebuilds the program from the log: its outputs come from the
log, the CLI says so, and asking to re-execute it by name is a clear error. A flow
class with ``replays = False`` (the driver flows) is left out of replay's default
selection even when the user passes the pipeline."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

import pytest

import retriever
from retriever import ConfigError
from retriever._program import load_program

PROGRAM = textwrap.dedent(
    """
    from typing import Any

    from retriever import Flow, Latest, Pipeline, Rate, Source


    class Device:  # not JSON: the log cannot record it
        def __init__(self, gain: float) -> None:
            self.gain = gain


    class Sensor(Source):
        def __init__(self, device: Device) -> None:
            self.device = device

        def step(self, inp: Any) -> float:
            return self.device.gain * self.now


    class Filter(Flow):
        def __init__(self, device: Device) -> None:
            self.device = device

        def step(self, inp: Any) -> float:
            return 0.5 * (inp.sensor or 0.0)


    class Planner(Flow):
        def step(self, inp: Any) -> float:
            return (inp.filt or 0.0) + self.tick


    class Motor(Flow):
        actuator = True
        replays = False  # talks to hardware: replay takes its outputs from the log

        def step(self, inp: Any) -> float:
            return -(inp.plan or 0.0)


    def build() -> Pipeline:
        dev = Device(2.0)
        with Pipeline("from_log") as pipe:
            sensor = Sensor(dev, name="sensor") @ Rate(50)
            filt = Filter(dev, name="filt") @ Rate(25)
            plan = Planner(name="plan") @ Rate(10)
            motor = Motor(name="motor") @ Rate(50)
            sensor.then(filt, sync=Latest(), port="sensor")
            filt.then(plan, sync=Latest(), port="filt")
            plan.then(motor, sync=Latest(), port="plan")
        return pipe
    """
)


@pytest.fixture
def recorded(tmp_path: Path) -> tuple[Path, Any]:
    prog = tmp_path / "from_log_prog.py"
    prog.write_text(PROGRAM)
    pipe = load_program(f"{prog}:build")
    log = tmp_path / "run.mcap"
    return log, pipe.run(until=2.0, log=str(log))


def test_the_cli_replays_what_it_can_rebuild_and_says_what_comes_from_the_log(cli, recorded):
    log, res = recorded
    code, text = cli("replay", str(log))
    assert code == 0, text
    # plan is rebuilt and re-executed on filt's logged outputs; motor (replays=False)
    # can be rebuilt but is hardware-facing, so it too comes from the log
    assert "re-executed flows: plan\n" in text
    assert "from the log: filt (its constructor arguments were not JSON-serializable)" in text
    assert "from the log: sensor (its constructor arguments were not JSON-serializable)" in text
    assert f"\n{res.counts['plan']['steps']} steps, 0 divergences\n" in text


def test_asking_to_re_execute_a_stand_in_is_a_one_line_error(cli, recorded, capsys):
    log, _ = recorded
    code, _ = cli("replay", str(log), "--flows", "filt")
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [
        "retriever: replay: flow 'filt' cannot be re-executed: its constructor arguments "
        "were not JSON-serializable"
    ]


def test_replays_false_is_left_out_by_default_but_runs_when_named(recorded):
    log, res = recorded
    rep = retriever.replay(str(log))
    assert rep.flows == ("plan",)
    assert rep.ok
    named = retriever.replay(str(log), flows=["plan", "motor"])
    assert named.flows == ("motor", "plan") and named.ok
    assert named.steps == res.counts["plan"]["steps"] + res.counts["motor"]["steps"]


def test_a_stand_in_cannot_be_swapped_for_a_class(recorded):
    log, _ = recorded
    with pytest.raises(ConfigError, match=r"filt: its constructor arguments .* swap in a Flow"):
        retriever.replay(str(log), swap={"filt": "retriever:Flow"})
