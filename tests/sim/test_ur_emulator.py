"""The UR controller emulator at the wire, with a plain-socket RTDE client written
here from the protocol (no ur_rtde: that runs in the driver tests' child processes):
version negotiation, recipes (NOT_FOUND, IN_USE), streaming at the controller's rate,
the dashboard, the control script's register handshake, fault injection, several
emulators at once on their own loopback addresses, and the command line."""

from __future__ import annotations

import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("mujoco")

from retriever.sim.ur import URControllerEmulator, emulator_process, free_hosts, sim_command


def _host() -> str:
    for h in free_hosts(start=2 + 37):
        try:
            with socket.socket() as s:
                s.bind((h, 30004))
        except OSError:
            continue
        return h
    raise RuntimeError("no free loopback address")


@pytest.fixture
def emu() -> Iterator[URControllerEmulator]:
    with URControllerEmulator(_host(), unlock_delay=0.0) as e:
        yield e


class Rtde:
    """A minimal RTDE v2 client (enough to test the emulator)."""

    def __init__(self, host: str) -> None:
        self.s = socket.create_connection((host, 30004), timeout=2.0)

    def close(self) -> None:
        self.s.close()

    def send(self, kind: str, payload: bytes = b"") -> None:
        self.s.sendall(struct.pack(">HB", len(payload) + 3, ord(kind)) + payload)

    def recv(self) -> tuple[str, bytes]:
        head = self._exact(3)
        size, kind = struct.unpack(">HB", head)
        return chr(kind), self._exact(size - 3)

    def _exact(self, n: int) -> bytes:
        out = b""
        while len(out) < n:
            chunk = self.s.recv(n - len(out))
            assert chunk, "connection closed"
            out += chunk
        return out

    def request(self, kind: str, payload: bytes = b"") -> bytes:
        self.send(kind, payload)
        while True:
            k, body = self.recv()
            if k == kind:
                return body

    def outputs(self, names: list[str], hz: float) -> tuple[int, list[str]]:
        body = self.request("O", struct.pack(">d", hz) + ",".join(names).encode())
        return body[0], body[1:].decode().split(",")

    def inputs(self, names: list[str]) -> tuple[int, list[str]]:
        body = self.request("I", ",".join(names).encode())
        return body[0], body[1:].decode().split(",")


def test_negotiation_and_recipes(emu: URControllerEmulator) -> None:
    c = Rtde(emu.host)
    try:
        assert c.request("V", struct.pack(">H", 2)) == b"\x01"
        assert c.request("V", struct.pack(">H", 9)) == b"\x00"  # unknown version refused
        assert c.request("V", struct.pack(">H", 2)) == b"\x01"
        assert struct.unpack(">IIII", c.request("v"))[:2] == (5, 15)
        rid, types = c.outputs(["timestamp", "actual_q", "no_such_thing"], 500)
        assert rid == 0 and types == ["DOUBLE", "VECTOR6D", "NOT_FOUND"]
        rid, types = c.outputs(["timestamp", "actual_q", "robot_status_bits"], 500)
        assert rid == 1 and types == ["DOUBLE", "VECTOR6D", "UINT32"]
        rid, types = c.inputs(["input_int_register_0", "input_double_register_3"])
        assert rid == 1 and types == ["INT32", "DOUBLE"]
        other = Rtde(emu.host)
        try:
            other.request("V", struct.pack(">H", 2))
            rid2, types2 = other.inputs(["input_int_register_0", "input_int_register_5"])
            assert rid2 == 0 and types2 == ["IN_USE", "INT32"]
            assert other.inputs(["bogus_input"]) == (0, ["NOT_FOUND"])
        finally:
            other.close()
        assert c.request("S") == b"\x01"
        stamps = []
        t0 = time.monotonic()
        while len(stamps) < 250:
            kind, body = c.recv()
            if kind == "U":
                assert body[0] == 1
                ts, *_q, bits = struct.unpack(">d6dI", body[1:])
                stamps.append(ts)
        took = time.monotonic() - t0
        assert np.allclose(np.diff(stamps), 0.002)  # every tick of a 500 Hz controller
        assert 0.3 < took < 1.5, took
        assert bits == 0b01  # powered, no program
        assert c.request("P") == b"\x01"
    finally:
        c.close()


def dashboard(host: str, *lines: str) -> list[str]:
    with socket.create_connection((host, 29999), timeout=2.0) as s:
        f = s.makefile("rwb")
        assert f.readline().startswith(b"Connected: Universal Robots Dashboard Server")
        out = []
        for line in lines:
            f.write(line.encode() + b"\n")
            f.flush()
            out.append(f.readline().decode().strip())
        return out


def test_dashboard_modes_and_the_reset_paths(emu: URControllerEmulator) -> None:
    assert dashboard(emu.host, "robotmode", "safetymode", "get robot model", "nonsense") == [
        "Robotmode: RUNNING",
        "Safetymode: NORMAL",
        "UR5",
        "could not understand: 'nonsense'",
    ]
    emu.protective_stop()
    assert dashboard(emu.host, "safetystatus") == ["Safetystatus: PROTECTIVE_STOP"]
    assert dashboard(emu.host, "unlock protective stop", "safetymode") == [
        "Protective stop releasing",
        "Safetymode: NORMAL",
    ]
    emu.emergency_stop()
    assert dashboard(emu.host, "power on", "robotmode") == [
        "Powering on",
        "Robotmode: POWER_OFF",  # the button is still pressed
    ]
    emu.release_emergency_stop()
    dashboard(emu.host, "power on")
    time.sleep(emu.boot_time + 0.1)
    dashboard(emu.host, "brake release")
    time.sleep(emu.boot_time + 0.1)
    assert dashboard(emu.host, "robotmode") == ["Robotmode: RUNNING"]


def test_protective_stop_unlock_waits_like_the_controller() -> None:
    with URControllerEmulator(_host(), unlock_delay=0.5) as e:
        e.protective_stop()
        assert dashboard(e.host, "unlock protective stop")[0].startswith(
            "Cannot unlock protective stop until 0.5s after occurrence"
        )
        time.sleep(1.0)  # controller time may lag the wall clock on a busy machine
        assert dashboard(e.host, "unlock protective stop") == ["Protective stop releasing"]


FAKE_SCRIPT = """def rtde_control():
    global reg_offset_float = # float register offset
0
    global reg_offset_int = # int register offset
0
    def rtde_cmd():
        return read_input_integer_register(0)
    end
    def process_cmd(cmd):
        return cmd != 255
    end
end
"""


def _script(host: str, text: str) -> None:
    with socket.create_connection((host, 30003), timeout=2.0) as s:
        s.sendall(text.encode())


def _wait(cond: object, timeout: float = 10.0) -> None:
    """Until ``cond()`` holds. These are claims about what the emulator does, not how
    fast: the bound only ends a test that would hang (a fresh-clone CI run once missed
    the old 2 s bound in this file while the test passed on its own)."""
    t0 = time.monotonic()
    while not cond():  # type: ignore[operator]
        assert time.monotonic() - t0 < timeout, "condition not reached"
        time.sleep(0.005)


def test_control_script_handshake_servoj_movej_and_stops(emu: URControllerEmulator) -> None:
    c = Rtde(emu.host)
    try:
        c.request("V", struct.pack(">H", 2))
        names = ["input_int_register_0", "input_int_register_1"] + [
            f"input_double_register_{i}" for i in range(11)
        ]
        rid, _ = c.inputs(names)
        c.request("S")

        def command(cmd: int, doubles: list[float], flag: int = 0) -> None:
            vals = doubles + [0.0] * (11 - len(doubles))
            c.send("U", bytes([rid]) + struct.pack(">ii11d", cmd, flag, *vals))

        _script(emu.host, FAKE_SCRIPT)
        _wait(lambda: emu.program_running)
        assert emu.int_out[0] == 1  # ready
        q0 = emu.q
        # movej (1): synchronous, "done" (2) once the arm is there.
        target = q0 + np.array([0.2, 0, 0, 0, 0, -0.1])
        command(1, [*target, 1.0, 2.0])
        _wait(lambda: emu.int_out[0] == 2)
        assert np.abs(emu.q - target).max() < 0.01
        command(0, [])
        _wait(lambda: emu.int_out[0] == 1)
        # servoj (11): a realtime command, answered "ready" every tick.
        goal = target + np.array([0, 0, 0.1, 0, 0, 0])
        command(11, [*goal, 0, 0, 0.002, 0.03, 1000])
        _wait(lambda: np.abs(emu.q - goal).max() < 0.005)
        assert emu.int_out[0] == 1 and emu.stats()["motion"] == "servo"
        # stopj (34): decelerates, then done.
        command(34, [3.0])
        _wait(lambda: emu.int_out[0] == 2)
        assert emu.stats()["motion"] == "hold"
        command(0, [])
        _wait(lambda: emu.int_out[0] == 1)  # the script saw "no command": ready again
        # A command the emulator does not implement ends the program (never faked).
        command(7, [])
        _wait(lambda: not emu.program_running)
        assert any("command 7 is not implemented" in m for m in emu.messages)
        # A script that stops (fault injection) ends it too.
        command(0, [])
        # The new program reads the command register on its first tick: were command 7
        # still there (the RTDE input not applied yet), it would end at once, as on a
        # real controller; a fresh-clone CI run once lost that race.
        _wait(lambda: emu.int_in[0] == 0)
        _script(emu.host, FAKE_SCRIPT)
        _wait(lambda: emu.program_running)
        emu.stop_script()
        assert not emu.program_running and emu.int_out[0] == 0
        stats = emu.stats()["commands"]
        assert stats[1] == 1 and stats[34] == 1 and stats[11] >= 1
    finally:
        c.close()


def test_faults_stall_drop_and_dropped_connections(emu: URControllerEmulator) -> None:
    c = Rtde(emu.host)
    try:
        c.request("V", struct.pack(">H", 2))
        c.outputs(["timestamp"], 500)
        c.request("S")

        def next_ts() -> float:
            while True:
                kind, body = c.recv()
                if kind == "U":
                    return float(struct.unpack(">d", body[1:9])[0])

        a = next_ts()
        emu.drop_data(5)  # missing packages: 5 ticks without one
        gaps = np.diff([a, *(next_ts() for _ in range(60))])
        assert np.isclose(gaps, 0.012).sum() == 1 and np.isclose(gaps, 0.002).sum() == 59
        a = next_ts()
        emu.stall_data(0.2)  # late packages: nothing for 0.2 s
        gaps = np.diff([a, *(next_ts() for _ in range(150))])
        assert 0.19 <= gaps.max() <= 0.21 and np.isclose(gaps, 0.002).sum() == 149
        emu.drop_connections()
        with pytest.raises((AssertionError, OSError)):
            for _ in range(2000):
                c.recv()
    finally:
        c.close()


def test_several_emulators_at_once_and_only_loopback() -> None:
    h1 = _host()
    with URControllerEmulator(h1) as e1:
        h2 = _host()
        assert h2 != h1
        with URControllerEmulator(h2, series="cb3", robot_model="UR10") as e2:
            assert dashboard(e1.host, "get robot model") == ["UR5"]
            assert dashboard(e2.host, "get robot model") == ["UR10"]
            assert e2.rate == 125
            with pytest.raises(OSError):
                URControllerEmulator(h1).start()  # the ports are fixed: one per address
    with pytest.raises(ValueError, match="not a loopback address"):
        URControllerEmulator("10.0.0.5")


def test_command_line_prints_ready_first_and_takes_sim_commands() -> None:
    with emulator_process("ur5e") as host:
        assert sim_command(host, "protective_stop") == "sim: protective_stop done"
        assert dashboard(host, "safetymode") == ["Safetymode: PROTECTIVE_STOP"]
        assert sim_command(host, "nonsense").startswith("sim: unknown command")
    out = subprocess.run(
        [sys.executable, "-m", "retriever.sim.ur", "--host", "10.1.2.3"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode != 0 and "not a loopback address" in out.stderr
