"""Shared helpers for the field-log tests (fixtures, as --import-mode=importlib has no
sibling imports)."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import retriever
from retriever._cli import main
from retriever._program import load_module
from retriever._records import Drop, Fault, Message, StepRecord, tag_key

MS = 1_000_000
#: The program the CLI tests record their logs with.
CLI_PROGRAM = Path(__file__).resolve().parent / "cli_program.py"
IR_JSON = '{"name": "Agent", "flows": [{"name": "cam"}], "edges": []}'


class Corpus:
    """A deterministic run's worth of records and a way to write them."""

    def __init__(self, n: int = 60) -> None:
        self.messages: list[tuple[Message, int, bool]] = []
        self.steps: list[StepRecord] = []
        self.faults: list[Fault] = []
        self.drops: list[Drop] = []
        self.stats: list[tuple[dict[str, Any], int]] = []
        for k in range(n):
            t = k * 33 * MS
            img = np.full((12, 16, 3), k % 256, np.uint8)
            img[0, 0] = (1, 2, 3)
            self.messages.append((Message("cam.out", k, tag_key(t, 0), t, img), 10_000 + k, True))
            self.steps.append(
                StepRecord(
                    "cam",
                    k,
                    (t, 0),
                    {},
                    [f"cam.out#{k}"],
                    [f"{k:016x}"],
                    wall_start=10_000 + k,
                    wall_end=10_001 + k,
                )
            )
            if k % 3 == 0:
                j = k // 3
                chunk = np.arange(j * 14, j * 14 + 14, dtype=np.float32).reshape(7, 2)
                v = {"t0": t, "actions": chunk, "ok": np.bool_(j % 2), "n": np.int64(j)}
                self.messages.append((Message("vla.out", j, tag_key(t, 1), t, v), 20_000 + j, True))
                self.messages.append(
                    (Message("vla.progress", j, tag_key(t, 1), t, float(j) / 3), 0, False)
                )
                self.steps.append(
                    StepRecord(
                        "vla",
                        j,
                        (t, 0),
                        {"cam": [f"cam.out#{k}"], "monitor": []},
                        [f"vla.out#{j}", f"vla.progress#{j}"],
                        ["aa", "bb"],
                        late=["cam"] if j % 2 else [],
                        events=["chunk"] if j == 1 else [],
                        detail={"chunk_index": {"cam": j}} if j % 4 == 0 else None,
                    )
                )
            if k % 10 == 5:
                self.steps.append(
                    StepRecord("monitor", k // 10, (t, 0), {"vla": []}, [], [], skipped="waiting")
                )
                self.faults.append(Fault("stale", "cam -> vla", (t, 0), f"age {k} ms", 7))
                self.drops.append(Drop("cam -> belief", (t, 2), 2, "drop_oldest", ("x#1", "x#2")))
                self.stats.append(({"driver": "ur", "count": k, "lat": np.float64(0.5)}, t))
        self.misc = [
            Message("misc.out", 0, tag_key(n * 33 * MS, 0), 1, None),
            Message("misc.out", 1, tag_key(n * 33 * MS, 0), 2, {"a": (1, "x"), 3: [None, b"b"]}),
            Message("misc.out", 2, tag_key(n * 33 * MS, 3), 3, np.zeros((0, 3), np.int16)),
            Message("misc.out", 3, tag_key(n * 33 * MS + 1, 0), 4, np.array(5, np.uint64)),
            Message("misc.out", 4, tag_key(n * 33 * MS + 2, 0), 5, (1.5, [True, False], "é")),
        ]

    def write(self, target: Any, **kwargs: Any) -> dict[str, Any]:
        from retriever.log import LogWriter

        kwargs.setdefault("ir_json", IR_JSON)
        kwargs.setdefault("metadata", {"seed": "0", "backend": "sim"})
        with LogWriter(target, **kwargs) as w:
            for msg, wall, full in self.messages:
                w.message(msg, wall, full=full)
            # Steps out of tag order: the reader sorts them.
            for rec in reversed(self.steps):
                w.step(rec)
            for f in self.faults:
                w.fault(f)
            for d in self.drops:
                w.drop(d)
            for s, t in self.stats:
                w.stats(s, t)
            for i, msg in enumerate(self.misc):
                w.message(msg, 30_000 + i)
        return w.statistics()

    def total(self) -> int:
        return (
            len(self.messages)
            + len(self.misc)
            + len(self.steps)
            + len(self.faults)
            + len(self.drops)
            + len(self.stats)
        )

    def log_bytes(self, **kwargs: Any) -> bytes:
        buf = io.BytesIO()
        self.write(buf, **kwargs)
        return buf.getvalue()


@pytest.fixture
def corpus() -> Corpus:
    return Corpus()


@pytest.fixture(scope="session")
def corpus_factory() -> Callable[..., Corpus]:
    return Corpus


def assert_same_value(a: Any, b: Any) -> None:
    """Equal, including numpy dtype and shape, and tuple vs list."""
    assert type(a) is type(b), (a, b)
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    elif isinstance(a, dict):
        assert list(a) == list(b) or set(a) == set(b)
        for k in a:
            assert_same_value(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same_value(x, y)
    else:
        assert a == b


@pytest.fixture(scope="session")
def same_value() -> Callable[[Any, Any], None]:
    return assert_same_value


@pytest.fixture(scope="session")
def child_env() -> dict[str, str]:
    """Environment for subprocesses that must import this same ``retriever``."""
    root = str(Path(retriever.__file__).resolve().parents[1])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
    return env


@pytest.fixture(scope="session")
def cli() -> Callable[..., tuple[int, str]]:
    """``cli("replay", path, ...)``: run the ``retriever`` command in-process; (exit
    status, stdout)."""

    def run(*argv: str) -> tuple[int, str]:
        out = io.StringIO()
        code = main(list(argv), out=out)
        return code, out.getvalue()

    return run


@pytest.fixture(scope="module")
def prog() -> Any:
    """The CLI tests' program module (``cli_program.py``), loaded by path."""
    return load_module(str(CLI_PROGRAM))


@pytest.fixture
def small_disk(tmp_path: Path) -> Any:
    """A 1 MB tmpfs mounted for the test (root only), unmounted after it."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mnt
    finally:
        busy = subprocess.run(["umount", str(mnt)], capture_output=True, check=False)
        if busy.returncode != 0:  # detach it anyway: a mount left behind breaks later runs
            subprocess.run(["umount", "-l", str(mnt)], check=True)
            raise AssertionError(f"the test left a file open on {mnt}")
