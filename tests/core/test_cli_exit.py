"""Every user mistake the ``retriever`` command is documented for: its one-line message
and its exit status (retriever/_cli/__init__.py lists them)."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import retriever
from retriever._cli import (
    EXIT_CODE_RAISED,
    EXIT_FAILED,
    EXIT_FAULTED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_UNUSABLE,
    main,
)

EXE = str(Path(sys.executable).with_name("retriever"))
PKG = str(Path(retriever.__file__).resolve().parent)

GOOD = """
from retriever import Flow, Source, Pipeline, Rate, Queue


class Cam(Source):
    def step(self, inp):
        return float(self.tick)


class Gain(Flow):
    def __init__(self, gain=1.0):
        self.gain = gain

    def step(self, inp):
        return (inp.cam or 0.0) * self.gain


def build():
    with Pipeline("R") as pipe:
        (Cam() @ Rate(hz=10)).then(Gain(gain=2.0) @ Rate(hz=10))
    return pipe
"""

RAISES = """
from retriever import Flow, Source, Pipeline, Rate


class Cam(Source):
    def step(self, inp):
        return 1.0


class Bad(Flow):
    def step(self, inp):
        return helper(self.tick)


def helper(k):
    return 1 / (k - 3)


with Pipeline("P") as pipe:
    (Cam() @ Rate(hz=10)).then(Bad() @ Rate(hz=10))
"""

FAULTS = """
from retriever import Flow, Source, Pipeline, Rate, Queue


class Fast(Source):
    def step(self, inp):
        return float(self.tick)


class Slow(Flow):
    def step(self, inp):
        return len(inp.fast)


with Pipeline("Q") as pipe:
    (Fast() @ Rate(hz=500)).then(Slow() @ Rate(hz=20), sync=Queue(10, overflow="fault"))
"""

LONG_LIVE = """
from retriever import Flow, Source, Pipeline, Rate


class Tick(Source):
    def step(self, inp):
        return float(self.tick)


with Pipeline("Long") as pipe:
    pipe.add(Tick() @ Rate(hz=50))
"""


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    out = io.StringIO()
    code = main(list(argv), out=out)
    return code, out.getvalue(), capsys.readouterr().err


def test_run_clean_is_0(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    prog = write(tmp_path, "good.py", GOOD)
    code, out, err = cli(capsys, "run", f"{prog}:build", "--until", "1")
    assert (code, err) == (EXIT_OK, "")
    assert out.startswith("R: 20 steps in 1 s (backend=sim, seed=0)\n")


def test_a_step_that_raises_prints_the_users_frames_and_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    prog = write(tmp_path, "bad.py", RAISES)
    code, _, err = cli(capsys, "run", str(prog), "--until", "1")
    assert code == EXIT_FAILED == 1
    lines = err.splitlines()
    assert lines[-1] == (
        "retriever: ZeroDivisionError: division by zero, in step of flow 'bad' at tag "
        "(300000000, 0) (tick 3) (--traceback: every frame)"
    )
    assert lines[0] == "Traceback (most recent call last):"
    files = [ln.split('"')[1] for ln in lines if ln.startswith('  File "')]
    assert files == [str(prog), str(prog)]  # step, then helper: no Retriever frame
    assert "return 1 / (k - 3)" in err
    assert len(lines) < 15
    code, _, err = cli(capsys, "run", str(prog), "--until", "1", "--traceback")
    assert code == EXIT_FAILED
    assert f'File "{PKG}{os.sep}_engine.py"' in err  # everything


CONTRACT = """
import numpy as np
from retriever import ActionChunk, Flow, Source, Pipeline, Rate


class Cam(Source):
    def step(self, inp):
        return 1.0


class Pol(Flow):
    def step(self, inp):
        return ActionChunk(t0=self.now, dt=-1.0, actions=np.zeros((2, 2)))


class Wrong(Flow):
    outputs = ("a",)

    def step(self, inp):
        return {"b": 1}


with Pipeline("P") as pipe:
    (Cam() @ Rate(hz=10)).then(FLOW() @ Rate(hz=10))
"""


def test_a_retriever_error_raised_in_a_step_names_the_step(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    prog = write(tmp_path, "wrong.py", CONTRACT.replace("FLOW", "Wrong"))
    code, _, err = cli(capsys, "run", str(prog), "--until", "1")
    assert code == EXIT_FAILED
    assert err == (
        "retriever: FlowError: flow wrong: step returned output key 'b', which is not "
        "declared; declared outputs: a. Add it to `outputs = (...)` on Wrong, in step of "
        "flow 'wrong' at tag (0, 0) (tick 0) (--traceback: every frame)\n"
    )
    # A Retriever error from the user's own call in a step: the user's line, too.
    prog = write(tmp_path, "pol.py", CONTRACT.replace("FLOW", "Pol"))
    code, _, err = cli(capsys, "run", str(prog), "--until", "1")
    assert code == EXIT_FAILED
    assert "    return ActionChunk(t0=self.now, dt=-1.0, actions=np.zeros((2, 2)))" in err
    assert err.splitlines()[-1] == (
        "retriever: ConfigError: ActionChunk: dt must be > 0, got -1.0, in step of flow "
        "'pol' at tag (0, 0) (tick 0) (--traceback: every frame)"
    )
    assert PKG not in err


@pytest.mark.parametrize(
    ("text", "last", "shown"),
    [
        (
            "def f(:\n    pass\n",
            "retriever: SyntaxError: invalid syntax (syn.py, line 1), while loading the "
            "program {prog} (--traceback: every frame)",
            "    def f(:",
        ),
        (
            "import no_such_module_xyz\n",
            "retriever: ModuleNotFoundError: No module named 'no_such_module_xyz', while "
            "loading the program {prog} (--traceback: every frame)",
            "    import no_such_module_xyz",
        ),
    ],
    ids=["syntax-error", "import-error"],
)
def test_a_program_that_does_not_load(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, last: str, shown: str
) -> None:
    prog = tmp_path / "syn.py"
    prog.write_text(text)
    code, _, err = cli(capsys, "run", str(prog), "--until", "1")
    assert code == EXIT_FAILED
    assert err.splitlines()[-1] == last.format(prog=prog)
    assert shown in err.splitlines()
    assert PKG not in err
    code, _, err = cli(capsys, "check", str(prog))  # check: the program is unusable
    assert code == EXIT_UNUSABLE and err.splitlines()[-1] == last.format(prog=prog)


def test_run_bad_program_and_bad_arguments_are_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = cli(capsys, "run", str(tmp_path / "missing.py"), "--until", "1")
    assert (code, err) == (EXIT_FAILED, f"retriever: no such program file: {tmp_path}/missing.py\n")
    prog = write(tmp_path, "good.py", GOOD)
    code, _, err = cli(capsys, "run", f"{prog}:build", "--until", "1", "--backend", "warp")
    assert code == EXIT_FAILED
    assert err == "retriever: unknown backend 'warp'; available: dora, sim, trio\n"
    # an option of another backend is refused by name, not ignored
    code, _, err = cli(capsys, "run", f"{prog}:build", "--until", "1", "--deploy", "d.toml")
    assert (code, err) == (
        EXIT_FAILED,
        "retriever: run: the 'sim' backend takes no deploy= (given 'd.toml')\n",
    )
    with pytest.raises(SystemExit) as exc:
        main(["run", f"{prog}:build", "--until", "-1"])
    assert exc.value.code == EXIT_FAILED
    assert "argument --until: expected seconds >= 0, got '-1'" in capsys.readouterr().err


def test_run_with_a_latched_fault_is_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    prog = write(tmp_path, "q.py", FAULTS)
    code, out, err = cli(capsys, "run", str(prog), "--until", "1")
    assert code == EXIT_FAULTED == 3
    assert "faults: 19 (first: " in out
    assert err == (
        "retriever: the run ended with 19 safety faults latched (first: queue_overflow from "
        "fast -> slow at t = 0.05 s: queue fast overflowed: 15 messages over maxlen=10)\n"
    )


def _start(argv: list[str], tmp_path: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [EXE, *argv], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_live_run_interrupted_is_130_and_says_when(tmp_path: Path, sig: signal.Signals) -> None:
    prog = write(tmp_path, "long.py", LONG_LIVE)
    log = tmp_path / "long.mcap"
    p = _start(
        ["run", str(prog), "--until", "60", "--backend", "trio", "--log", str(log)], tmp_path
    )
    try:
        deadline = time.monotonic() + 30
        while not (log.exists() and log.stat().st_size > 0) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        p.send_signal(sig)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == EXIT_INTERRUPTED == 130, err
    head = out.splitlines()[0]
    assert head.startswith("Long: interrupted at ") and f" by {sig.name}, " in head, out
    t = float(head.split("interrupted at ")[1].split(" s")[0])
    assert 0 < t < 30
    assert "steps in 60 s" not in out


def test_sim_run_interrupted_is_130(tmp_path: Path) -> None:
    prog = write(tmp_path, "long.py", LONG_LIVE)
    log = tmp_path / "long.mcap"
    p = _start(["run", str(prog), "--until", "1e7", "--log", str(log)], tmp_path)
    try:
        deadline = time.monotonic() + 30
        while not (log.exists() and log.stat().st_size > 0) and time.monotonic() < deadline:
            time.sleep(0.05)  # the run has started once its log has a header
        time.sleep(0.3)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == EXIT_INTERRUPTED
    assert err == "retriever: interrupted\n"


def test_no_command_prints_the_help_and_is_2(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = cli(capsys)
    assert code == EXIT_UNUSABLE == 2 and err == ""
    assert out.startswith("usage: retriever ")
    assert "run        run a program" in out and "exit status:" in out


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"retriever {retriever.__version__}\n"


def test_run_help_lists_backends_and_explains_seed_and_program() -> None:
    out = subprocess.run([EXE, "run", "--help"], capture_output=True, text=True, check=True)
    text = " ".join(out.stdout.split())
    assert "backends: sim (virtual time, deterministic), trio (live, wall-clock time)" in text
    assert "--seed seeds every flow's self.rng" in text
    assert "(agent.py:build)" in text and "an importable module (my_pkg.agent)" in text
    assert "exit status: 0 the run ended cleanly; 1 an error" in text
    assert "3 a safety fault latched" in text and "130 interrupted (SIGINT or SIGTERM" in text


@pytest.fixture
def log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    prog = write(tmp_path, "rp.py", GOOD)
    path = tmp_path / "rp.mcap"
    assert cli(capsys, "run", f"{prog}:build", "--until", "1", "--log", str(path))[0] == 0
    return path


def test_replay_of_a_changed_constructor_is_5_naming_the_flow(
    log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    prog = log.with_name("rp.py")
    assert cli(capsys, "replay", str(log))[0] == EXIT_OK
    prog.write_text(prog.read_text().replace("gain=1.0):", "k=1.0):").replace("= gain", "= k"))
    # A fresh process: this one has imported the program already.
    done = subprocess.run([EXE, "replay", str(log)], capture_output=True, text=True)
    err = done.stderr
    assert done.returncode == EXIT_CODE_RAISED == 5
    assert err.splitlines()[-1] == (
        "retriever: TypeError: Gain.__init__() got an unexpected keyword argument 'gain', "
        f"while rebuilding flow 'gain' ({prog}:Gain) from the arguments the log recorded "
        "(has its class changed since?) (--traceback: every frame)"
    )
    assert PKG not in err


def test_replay_of_a_swap_whose_constructor_differs_is_5_naming_the_flow(
    log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    swap = write(
        log.parent,
        "swap.py",
        """
from retriever import Flow


class NewGain(Flow):
    def __init__(self, k):
        self.k = k

    def step(self, inp):
        return 0.0
""",
    )
    code, _, err = cli(capsys, "replay", str(log), "--swap", f"gain={swap}:NewGain")
    assert code == EXIT_CODE_RAISED
    assert err == (
        "retriever: TypeError: NewGain.__init__() got an unexpected keyword argument 'gain', "
        "while building the --swap class for flow 'gain' with the arguments the log recorded "
        "for it (--traceback: every frame)\n"
    )


def test_replay_flows_suggests_a_close_match(log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = cli(capsys, "replay", str(log), "--flows", "gian")
    assert code == EXIT_UNUSABLE
    assert (
        err
        == "retriever: the log has no flow 'gian' (did you mean 'gain'?); its flows: cam, gain\n"
    )


@pytest.mark.parametrize("name", ["out.jpgx", "out"])
def test_timeline_bad_image_format_is_one_line(
    log: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    code, _, err = cli(capsys, "log", "timeline", str(log), "-o", str(log.with_name(name)))
    assert code == EXIT_UNUSABLE and err.count("\n") == 1
    assert err.startswith(f"retriever: -o {log.with_name(name)}: ")
    assert "is not an image format matplotlib writes; use one of .avif, .eps" in err


@pytest.mark.parametrize(
    "argv",
    [
        ["log", "export", "{log}", "--stream", "steps"],
        ["log", "export", "{log}", "--stream", "cam.out", "--format", "csv"],
        ["log", "info", "{log}"],
        ["check", "{prog}"],
    ],
    ids=["export", "export-csv", "info", "check"],
)
def test_a_broken_pipe_is_silent(log: Path, argv: list[str]) -> None:
    """``retriever ... | head -1``: the reader of stdout has gone before the output."""
    args = [a.format(log=log, prog=log.with_name("rp.py:build")) for a in argv]
    p = subprocess.Popen([EXE, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()  # every write to stdout now fails with EPIPE
    try:
        err = p.stderr.read().decode()
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()
    assert err == ""
    assert p.returncode in (0, 141)
