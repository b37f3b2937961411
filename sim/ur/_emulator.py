"""A UR controller on a loopback address: RTDE (30004), dashboard (29999) and the
script port (30003) over a MuJoCo arm.

The ports are fixed (the client library has them built in), so each emulator takes its
own address in 127.0.0.0/8 and several run side by side (127.0.0.2, 127.0.0.3, ...).
Nothing binds outside loopback: a non-loopback host is refused.

What it serves:

- **RTDE** (protocol 1 and 2): version negotiation, controller version, one output
  recipe per connection at the requested frequency (data packages from the control
  loop, every ``round(rate / frequency)`` ticks), any number of input recipes
  (``IN_USE`` for a variable another connection owns, ``NOT_FOUND`` for one the
  controller does not have), start/pause, input data packages written into the
  controller's registers and inputs.
- **Dashboard**: the banner and the commands a client uses (power on/off, brake
  release, unlock protective stop, close safety popup, robotmode, safetymode,
  safetystatus, programState, running, stop, PolyscopeVersion, get robot model, is in
  remote control, popup, close popup, addToLog, restart safety, quit). Lines starting
  with ``sim `` are this emulator's fault-injection commands (not a UR command):
  ``sim protective_stop``, ``sim emergency_stop``, ``sim release_emergency_stop``,
  ``sim drop_connections``, ``sim refuse_connections SECONDS``,
  ``sim stall_data [seconds]``, ``sim drop_data N``,
  ``sim stop_script``, ``sim clear_faults``, ``sim stats``.
- **Script port**: a program (``def name(): ... end``) received there replaces the
  running one. The RTDE control script of ur_rtde is recognised by its command loop
  and run as the controller would run it: once per control tick it reads the command
  register (``input_int_register_0`` + the script's integer register offset), runs the
  command and answers through ``output_int_register_0`` (1: ready for a command, 2:
  done with the command), the handshake the library polls. Commands implemented:
  movej (1), speedj (9), servoj (11), speed stop (15), servo stop (16), stopl (33,
  as stopj), stopj (34), set watchdog (35), stop script (255). Any other command code
  stops the program with a logged error, as a script runtime error would: the emulator
  never pretends to do what it does not. Other programs are not interpreted: they are
  logged and stop at once.

Fault injection (methods, or the ``sim`` dashboard commands): protective stop (the
arm decelerates, safety mode PROTECTIVE_STOP, the program stops), emergency stop
(the arm stops, power off, brakes on, ROBOT_EMERGENCY_STOP until released and powered
on again), a dropped connection (every RTDE, dashboard and script connection closed),
late data (streaming stalls for a while, or until cleared), missing data (the next N
packages of every stream are not sent), a control script that stops.

Time: the control loop runs in wall-clock time at the controller's rate (500 Hz for
e-Series, 125 Hz for CB3), sleeping to absolute deadlines; a late tick is counted in
``stats()["late_ticks"]`` and the loop catches up; more than 0.1 s behind (the
process was stalled) it skips ahead instead (controller time then lags the wall clock
by the skipped time).
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import math
import re
import socket
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from retriever.drivers.ur import SAFETY_MODES  # the dashboard's names, as the driver reads them

from retriever import OS_CLOCK

from . import _rtde as rtde
from ._arm import ArmPhysics, Motion

__all__ = ["ROBOT_MODES", "SAFETY_MODES", "URControllerEmulator"]

log = logging.getLogger("retriever.sim.ur")

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003

#: Robot mode numbers (RTDE ``robot_mode``) and their dashboard names.
ROBOT_MODES = {
    -1: "NO_CONTROLLER",
    0: "DISCONNECTED",
    1: "CONFIRM_SAFETY",
    2: "BOOTING",
    3: "POWER_OFF",
    4: "POWER_ON",
    5: "IDLE",
    6: "BACKDRIVE",
    7: "RUNNING",
}
POWER_OFF, IDLE, RUNNING = 3, 5, 7
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 7
# safety_status_bits
_BIT_NORMAL, _BIT_PROTECTIVE, _BIT_ROBOT_ESTOP, _BIT_ESTOP = 1, 4, 64, 128
# robot_status_bits: power on, program running
_BIT_POWER, _BIT_RUNNING = 1, 2
# runtime_state
_STOPPED, _PLAYING = 1, 2

#: Commands of the RTDE control script this emulator implements.
MOVEJ, SPEEDJ, SERVOJ, SPEED_STOP, SERVO_STOP, STOPL, STOPJ, WATCHDOG, STOP_SCRIPT = (
    1,
    9,
    11,
    15,
    16,
    33,
    34,
    35,
    255,
)
#: Commands the script runs each tick and answers "ready" (not "done").
_REALTIME = {SPEEDJ, SERVOJ}


@dataclass(frozen=True)
class _Series:
    version: tuple[int, int, int, int]
    rate: int
    polyscope: str


SERIES = {
    "e": _Series((5, 15, 0, 0), 500, "URSoftware 5.15.0.0 (emulated)"),
    "cb3": _Series((3, 15, 0, 0), 125, "URSoftware 3.15.0.0 (emulated)"),
}


def _loopback(host: str) -> str:
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(
            f"URControllerEmulator: host must be an IPv4 address, got {host!r}"
        ) from None
    if not addr.is_loopback or addr.version != 4:
        raise ValueError(
            f"URControllerEmulator: host {host} is not a loopback address; the emulator "
            "binds only in 127.0.0.0/8 (e.g. 127.0.0.2)"
        )
    return host


class _RtdeClient:
    """One RTDE connection: its recipes and whether it streams."""

    def __init__(self, sock: socket.socket, peer: Any) -> None:
        self.sock = sock
        self.peer = peer
        self.protocol = 1
        self.out_names: list[str] = []
        self.out_types: list[str] = []
        self.out_fmt: struct.Struct | None = None
        self.wants_tcp = False
        self.every = 1
        self.inputs: dict[int, tuple[list[str], list[str], struct.Struct]] = {}
        self.started = False
        self.alive = True
        self.sent = 0
        self.send_lock = threading.Lock()


class URControllerEmulator:
    """An emulated UR controller on ``host`` (a loopback address).

    ``model``: MJCF file (default ``ur5e.xml``); ``joints``: its six joint names in
    controller order (default: the first six); ``series``: ``"e"`` (e-Series, 500 Hz,
    controller 5.15) or ``"cb3"`` (125 Hz, 3.15); ``robot_model``: what the dashboard
    reports (``get robot model``); ``q0``: initial joint angles; ``powered``: start
    with the arm powered and brakes released (robot mode RUNNING), else POWER_OFF;
    ``unlock_delay``: seconds after a protective stop before the dashboard accepts
    "unlock protective stop" (5 s on the controller); ``boot_time``: seconds power-on
    and brake release take. Use as a context manager or ``start()`` / ``stop()``.
    """

    def __init__(
        self,
        host: str = "127.0.0.2",
        *,
        model: str | Path | None = None,
        joints: tuple[str, ...] | None = None,
        series: str = "e",
        robot_model: str = "UR5",
        q0: Any = None,
        powered: bool = True,
        unlock_delay: float = 5.0,
        boot_time: float = 0.2,
    ) -> None:
        from retriever.sim import MODELS_DIR

        self.host = _loopback(host)
        if series not in SERIES:
            raise ValueError(f"URControllerEmulator: series must be 'e' or 'cb3', got {series!r}")
        self.series = SERIES[series]
        self.rate = self.series.rate
        self.robot_model = robot_model
        self.unlock_delay = float(unlock_delay)
        self.boot_time = float(boot_time)
        self.arm = ArmPhysics(
            model or MODELS_DIR / "ur5e.xml",
            joints=joints,
            q0=None if q0 is None else np.asarray(q0, float),
            control_dt=1.0 / self.rate,
        )
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._servers: list[socket.socket] = []
        self._clients: list[_RtdeClient] = []
        self._others: list[socket.socket] = []  # dashboard and script connections
        self._owners: dict[str, _RtdeClient] = {}
        # Controller state.
        self.robot_mode = RUNNING if powered else POWER_OFF
        self.safety_mode = NORMAL
        self._estop_pressed = False
        self._protective_at = 0.0
        self._pending: tuple[float, str] | None = None  # (when, "power_on" | "brake_release")
        self.int_in = [0] * 48
        self.double_in = [0.0] * 48
        self.int_out = [0] * 48
        self.double_out = [0.0] * 48
        self.speed_slider = 1.0
        # The program (the RTDE control script) and its command loop.
        self.program: str | None = None
        self.program_text = ""
        self._off_int = 0
        self._off_float = 0
        self._executing = False
        self._busy: int | None = None
        self._watchdog_hz = 0.0
        self._last_input = 0.0
        self.messages: list[str] = []
        # Faults and statistics.
        self._stall_until = 0.0
        self._refuse_until = 0.0
        self._drop_next = 0
        self._stats: dict[str, Any] = {
            "ticks": 0,
            "late_ticks": 0,
            "rtde_connections": 0,
            "connection_attempts": 0,
            "rtde_connect_times": [],
            "dashboard_connections": 0,
            "scripts_received": 0,
            "packages_sent": 0,
            "packages_dropped": 0,
            "commands": {},
            "protective_stops": 0,
            "emergency_stops": 0,
        }
        self.time = 0.0

    # -- lifecycle ---------------------------------------------------------------------

    def start(self) -> URControllerEmulator:
        """Bind the three ports on ``host`` and start serving (raises ``OSError`` if an
        address is taken: give each emulator its own loopback address)."""
        if self._threads:
            return self
        self._stop.clear()
        try:
            for port, serve in (
                (RTDE_PORT, self._serve_rtde),
                (DASHBOARD_PORT, self._serve_dashboard),
                (SCRIPT_PORT, self._serve_script),
            ):
                srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                self._servers.append(srv)
                srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                srv.bind((self.host, port))
                srv.listen(8)
                srv.settimeout(0.1)
                self._spawn(self._accept_loop, srv, serve, name=f"ur-emu-{port}")
        except OSError:
            self.stop()
            raise
        self._spawn(self._control_loop, name="ur-emu-control")
        return self

    def stop(self) -> None:
        """Stop serving; closes every connection. Idempotent."""
        self._stop.set()
        for s in self._servers:
            s.close()
        self._servers = []
        self.drop_connections()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads = []

    def __enter__(self) -> URControllerEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _spawn(self, fn: Callable[..., None], *args: Any, name: str) -> None:
        t = threading.Thread(target=fn, args=args, name=name, daemon=True)
        self._threads.append(t)
        t.start()

    # -- fault injection -----------------------------------------------------------------

    def protective_stop(self) -> None:
        """A protective stop: the arm decelerates, the program stops, safety mode
        PROTECTIVE_STOP until unlocked on the dashboard."""
        with self._lock:
            if self.safety_mode == NORMAL:
                self.safety_mode = PROTECTIVE_STOP
                self._protective_at = self.time
                self._stats["protective_stops"] += 1
                self.arm.stop(10.0)
                self._end_program("protective stop")

    def emergency_stop(self) -> None:
        """The emergency stop button: the arm stops, power goes off, brakes engage; safety
        mode ROBOT_EMERGENCY_STOP until :meth:`release_emergency_stop`."""
        with self._lock:
            self._estop_pressed = True
            self.safety_mode = ROBOT_EMERGENCY_STOP
            self.robot_mode = POWER_OFF
            self._pending = None
            self._stats["emergency_stops"] += 1
            self.arm.hold_here()
            self._end_program("emergency stop")

    def release_emergency_stop(self) -> None:
        """Twist the button out: safety mode NORMAL, the arm stays powered off until the
        dashboard powers it on and releases the brakes."""
        with self._lock:
            self._estop_pressed = False
            if self.safety_mode == ROBOT_EMERGENCY_STOP:
                self.safety_mode = NORMAL

    def drop_connections(self) -> None:
        """Close every RTDE, dashboard and script connection (a pulled cable)."""
        with self._lock:
            clients, self._clients = self._clients, []
            others, self._others = self._others, []
            self._owners.clear()
        for c in clients:
            c.alive = False
            _close(c.sock)
        for s in others:
            _close(s)

    def refuse_connections(self, seconds: float) -> None:
        """A controller that is down: drop every connection and reset new RTDE and
        dashboard connections for ``seconds`` (attempts are counted in
        ``stats()["connection_attempts"]``)."""
        with self._lock:
            self._refuse_until = self.time + float(seconds)
        self.drop_connections()

    def stall_data(self, seconds: float | None = None) -> None:
        """Late data: no data package is sent for ``seconds`` (None: until
        :meth:`clear_faults`)."""
        with self._lock:
            self._stall_until = math.inf if seconds is None else self.time + float(seconds)

    def drop_data(self, count: int) -> None:
        """Missing data: the next ``count`` packages of every stream are not sent."""
        with self._lock:
            self._drop_next = int(count)

    def stop_script(self) -> None:
        """The control script stops (as after a runtime error or a program stop)."""
        with self._lock:
            self._end_program("stopped by fault injection")

    def clear_faults(self) -> None:
        """End stalls and drops (safety modes are cleared the controller's way: the
        dashboard, or :meth:`release_emergency_stop`)."""
        with self._lock:
            self._stall_until = 0.0
            self._drop_next = 0

    def stats(self) -> dict[str, Any]:
        with self._lock:
            st = dict(self._stats)
            st["commands"] = dict(st["commands"])
            st["rtde_connect_times"] = list(st["rtde_connect_times"])
            st["program"] = self.program
            st["robot_mode"] = self.robot_mode
            st["safety_mode"] = self.safety_mode
            st["time"] = self.time
            st["q"] = self.arm.q.tolist()
            st["q_ref"] = self.arm.q_ref.tolist()
            st["motion"] = self.arm.motion.kind
            st["rtde_clients"] = len(self._clients)
        return st

    @property
    def q(self) -> np.ndarray:
        with self._lock:
            return self.arm.q

    @property
    def program_running(self) -> bool:
        return self.program is not None

    # -- the program -----------------------------------------------------------------------

    def _end_program(self, why: str) -> None:
        if self.program is not None:
            self.messages.append(f"program {self.program} stopped: {why}")
            log.info("%s: program %s stopped: %s", self.host, self.program, why)
        self.program = None
        self._busy = None
        self._executing = False
        self._watchdog_hz = 0.0
        self.int_out[self._off_int] = 0
        if self.arm.motion.kind in ("servo", "speed", "move"):
            self.arm.stop(4.0)

    def _run_program(self, text: str) -> None:
        m = re.search(r"^def\s+(\w+)\s*\(\s*\)\s*:", text, re.M)
        name = m.group(1) if m else "<unnamed>"
        with self._lock:
            self._stats["scripts_received"] += 1
            self._end_program(f"replaced by {name}")
            if self.robot_mode != RUNNING or self.safety_mode != NORMAL:
                self.messages.append(f"program {name} not started: robot not ready")
                return
            self.program_text = text
            if "process_cmd" not in text or "rtde_cmd" not in text:
                # Not the RTDE control script: not interpreted; it ends at once.
                self.messages.append(f"program {name} is not interpreted by the emulator")
                return
            self._off_int = _offset(text, "reg_offset_int")
            self._off_float = _offset(text, "reg_offset_float")
            self.program = name
            self._executing = False
            self._busy = None
            self.int_out[self._off_int] = 1  # signal_ready()
            self._last_input = self.time

    def _script_tick(self) -> None:
        """One pass of the control script's main loop (one per control tick)."""
        if self.program is None:
            return
        oi, of = self._off_int, self._off_float
        if self._watchdog_hz > 0 and self.time - self._last_input > 1.0 / self._watchdog_hz:
            self._end_program("RTDE input watchdog expired")
            return
        if self._busy is not None:
            if self.arm.motion.done:
                self._busy = None
                self._executing = True
                self.int_out[oi] = 2  # signal_done_with_cmd()
            return
        cmd = self.int_in[oi]
        if cmd in _REALTIME:
            self._count(cmd)
            self._realtime(cmd, of)
            self.int_out[oi] = 1
        elif cmd == 0:
            self._executing = False
            self.int_out[oi] = 1
        elif not self._executing:
            self._count(cmd)
            if not self._process(cmd, of, oi):
                return
            if self._busy is None:
                self._executing = True
                self.int_out[oi] = 2

    def _count(self, cmd: int) -> None:
        c = self._stats["commands"]
        c[cmd] = c.get(cmd, 0) + 1

    def _floats(self, of: int, i: int, n: int) -> np.ndarray:
        return np.array(self.double_in[of + i : of + i + n], dtype=float)

    def _realtime(self, cmd: int, of: int) -> None:
        arm = self.arm
        if cmd == SERVOJ:
            target = self._floats(of, 0, 6)
            m = arm.motion
            if m.kind != "servo":
                m = Motion(kind="servo", done=False)
                arm.command(m)
            m.target = target
            m.lookahead_time = float(np.clip(self.double_in[of + 9], 0.03, 0.2))
            m.gain = float(np.clip(self.double_in[of + 10], 100.0, 2000.0))
        elif cmd == SPEEDJ:
            m = arm.motion
            if m.kind != "speed":
                m = Motion(kind="speed", done=False)
                arm.command(m)
            m.target = self._floats(of, 0, 6)
            m.acceleration = max(float(self.double_in[of + 6]), 0.01)

    def _process(self, cmd: int, of: int, oi: int) -> bool:
        """Run a regular command; False when the program ended."""
        arm = self.arm
        if cmd == MOVEJ:
            m = Motion(
                kind="move",
                target=self._floats(of, 0, 6),
                velocity=max(float(self.double_in[of + 6]), 1e-3),
                acceleration=max(float(self.double_in[of + 7]), 1e-3),
                done=False,
            )
            arm.command(m)
            if self.int_in[oi + 1] != 1:  # synchronous: done when the arm is there
                self._busy = cmd
        elif cmd in (SPEED_STOP, SERVO_STOP, STOPL, STOPJ):
            dec = float(self.double_in[of + 0]) or 10.0
            arm.stop(dec)
            if cmd in (STOPL, STOPJ) and self.int_in[oi + 1] != 1:
                self._busy = cmd
        elif cmd == WATCHDOG:
            self._watchdog_hz = max(float(self.double_in[of + 0]), 0.0)
            self._last_input = self.time
        elif cmd == STOP_SCRIPT:
            self._end_program("stop script command")
            return False
        else:
            self._end_program(f"command {cmd} is not implemented by the emulator")
            return False
        return True

    # -- the control loop ------------------------------------------------------------------

    def _control_loop(self) -> None:
        period = 1.0 / self.rate
        clock = OS_CLOCK  # a controller keeps real time (its own process)
        t0 = clock.now_ns() / 1e9
        k = 0
        while not self._stop.is_set():
            k += 1
            deadline = t0 + k * period
            with self._lock:
                self._tick()
                sends = self._packages()
            for c, data in sends:
                self._send(c, data)
            left = deadline - clock.now_ns() / 1e9
            if left > 0:
                clock.sleep_until_ns(round(deadline * 1e9))
            elif left < -period:
                # Late: catch up (controller time keeps to the wall clock, so a sample's
                # timestamp says when it was due); more than 0.1 s behind (a stalled
                # process), skip ahead instead of sending a long burst.
                self._stats["late_ticks"] += 1
                if left < -0.1:
                    t0, k = clock.now_ns() / 1e9, 0

    def _tick(self) -> None:
        self._stats["ticks"] += 1
        if self._pending is not None and self.time >= self._pending[0]:
            what = self._pending[1]
            self._pending = None
            if what == "power_on" and self.robot_mode in (POWER_OFF, 4):
                self.robot_mode = IDLE
            elif what == "brake_release" and self.robot_mode == IDLE:
                self.robot_mode = RUNNING
                self.arm.hold_here()
        self._script_tick()
        self.arm.tick(powered=self.robot_mode == RUNNING)
        self.time += 1.0 / self.rate

    def _values(self, tcp: bool = True) -> dict[str, Any]:
        arm = self.arm
        pose, speed = arm.tcp_pose() if tcp else (None, None)
        current = arm.current()
        safety_bits = {
            NORMAL: _BIT_NORMAL,
            PROTECTIVE_STOP: _BIT_PROTECTIVE,
            ROBOT_EMERGENCY_STOP: _BIT_ROBOT_ESTOP | _BIT_ESTOP,
        }.get(self.safety_mode, 0)
        robot_bits = (_BIT_POWER if self.robot_mode in (4, IDLE, RUNNING) else 0) | (
            _BIT_RUNNING if self.program is not None else 0
        )
        q = arm.q
        return {
            "timestamp": self.time,
            "actual_q": q,
            "actual_qd": arm.qd,
            "target_q": arm.q_ref,
            "target_qd": arm.qd_ref,
            "target_qdd": arm.qdd_ref,
            "actual_current": current,
            "target_current": current,
            "target_moment": arm.torque,
            "joint_control_output": current,
            "actual_TCP_pose": pose,
            "target_TCP_pose": pose,
            "actual_TCP_speed": speed,
            "target_TCP_speed": speed,
            "robot_mode": self.robot_mode,
            "joint_mode": [255 if self.robot_mode == RUNNING else 253] * 6,
            "safety_mode": self.safety_mode,
            "safety_status": self.safety_mode,
            "safety_status_bits": safety_bits,
            "robot_status_bits": robot_bits,
            "runtime_state": _PLAYING if self.program is not None else _STOPPED,
            "speed_scaling": 1.0 if self.robot_mode == RUNNING else 0.0,
            "target_speed_fraction": self.speed_slider,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0 if self.robot_mode in (IDLE, RUNNING) else 0.0,
            "actual_robot_current": float(np.abs(current).sum() / 10),
            "actual_joint_voltage": [48.0] * 6,
            "joint_temperatures": [30.0] * 6,
            "actual_execution_time": 0.1,
            "actual_momentum": 0.0,
        }

    def _packages(self) -> list[tuple[_RtdeClient, bytes]]:
        sends: list[tuple[_RtdeClient, bytes]] = []
        k = self._stats["ticks"]
        streaming = [c for c in self._clients if c.alive and c.started and c.out_fmt]
        due = [c for c in streaming if k % c.every == 0]
        if not due:
            return sends
        if self.time < self._stall_until:
            return sends
        if self._drop_next > 0:
            self._drop_next -= 1
            self._stats["packages_dropped"] += len(due)
            return sends
        vals = self._values(tcp=any(c.wants_tcp for c in due))
        for c in due:
            row = [self._value(n, vals) for n in c.out_names]
            assert c.out_fmt is not None
            body = rtde.encode_values(c.out_fmt, c.out_types, row)
            head = bytes([1]) if c.protocol >= 2 else b""
            sends.append((c, rtde.package(rtde.DATA_PACKAGE, head + body)))
        self._stats["packages_sent"] += len(sends)
        return sends

    def _value(self, name: str, vals: dict[str, Any]) -> Any:
        if name in vals:
            return vals[name]
        for prefix, table in (
            ("output_int_register_", self.int_out),
            ("output_double_register_", self.double_out),
            ("input_int_register_", self.int_in),
            ("input_double_register_", self.double_in),
        ):
            if name.startswith(prefix):
                return table[int(name[len(prefix) :])]
        t = rtde.OUTPUTS[name]
        if t == "BOOL":
            return False
        if t.startswith("VECTOR"):
            return [0] * (3 if t == "VECTOR3D" else 6)
        return 0

    def _send(self, c: _RtdeClient, data: bytes) -> None:
        try:
            with c.send_lock:
                c.sock.sendall(data)
            c.sent += 1
        except OSError:
            self._forget(c)

    def _forget(self, c: _RtdeClient) -> None:
        c.alive = False
        with self._lock:
            if c in self._clients:
                self._clients.remove(c)
            for name in [n for n, o in self._owners.items() if o is c]:
                del self._owners[name]
        _close(c.sock)

    # -- the servers -----------------------------------------------------------------------

    def _accept_loop(self, srv: socket.socket, serve: Callable[[socket.socket, Any], None]) -> None:
        while not self._stop.is_set():
            try:
                sock, peer = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if srv.getsockname()[1] != SCRIPT_PORT:
                with self._lock:
                    self._stats["connection_attempts"] += 1
                    refusing = self.time < self._refuse_until
                if refusing:  # a controller that is down: the connection is reset
                    _close(sock)
                    continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(None)
            self._spawn(serve, sock, peer, name=f"ur-emu-conn-{peer[1]}")

    def _serve_rtde(self, sock: socket.socket, peer: Any) -> None:
        c = _RtdeClient(sock, peer)
        with self._lock:
            self._clients.append(c)
            self._stats["rtde_connections"] += 1
            self._stats["rtde_connect_times"].append(OS_CLOCK.now_ns() / 1e9)
        try:
            while c.alive and not self._stop.is_set():
                head = _recv_exact(sock, 3)
                if head is None:
                    break
                size, kind = struct.unpack(">HB", head)
                body = _recv_exact(sock, size - 3) if size > 3 else b""
                if body is None:
                    break
                reply = self._rtde_request(c, kind, body)
                if reply is not None:
                    with c.send_lock:
                        sock.sendall(reply)
        except OSError:
            pass
        finally:
            self._forget(c)

    def _rtde_request(self, c: _RtdeClient, kind: int, body: bytes) -> bytes | None:
        if kind == rtde.REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", body[:2])
            ok = version in (1, 2)
            if ok:
                c.protocol = version
            return rtde.package(kind, bytes([ok]))
        if kind == rtde.GET_URCONTROL_VERSION:
            return rtde.package(kind, struct.pack(">IIII", *self.series.version))
        if kind == rtde.SETUP_OUTPUTS:
            if c.protocol >= 2:
                (freq,) = struct.unpack(">d", body[:8])
                names = body[8:].decode().split(",")
            else:
                freq, names = float(self.rate), body.decode().split(",")
            names = [n.strip() for n in names if n.strip()]
            types = [rtde.OUTPUTS.get(n, "NOT_FOUND") for n in names]
            ok = "NOT_FOUND" not in types and 0 < freq <= self.rate
            with self._lock:
                if ok:
                    c.out_names, c.out_types = names, types
                    c.wants_tcp = any("TCP" in n for n in names)
                    c.out_fmt = rtde.recipe_format(types)
                    c.every = max(1, round(self.rate / freq))
            rid = 1 if ok else 0
            return rtde.package(kind, bytes([rid]) + ",".join(types).encode())
        if kind == rtde.SETUP_INPUTS:
            names = [n.strip() for n in body.decode().split(",") if n.strip()]
            with self._lock:
                types = []
                for n in names:
                    owner = self._owners.get(n)
                    if n not in rtde.INPUTS:
                        types.append("NOT_FOUND")
                    elif owner is not None and owner is not c:
                        types.append("IN_USE")
                    else:
                        types.append(rtde.INPUTS[n])
                ok = not any(t in ("NOT_FOUND", "IN_USE") for t in types)
                rid = 0
                if ok:
                    rid = len(c.inputs) + 1
                    if rid > 255:
                        rid, ok = 0, False
                if ok:
                    c.inputs[rid] = (names, types, rtde.recipe_format(types))
                    for n in names:
                        self._owners[n] = c
            return rtde.package(kind, bytes([rid]) + ",".join(types).encode())
        if kind == rtde.START:
            with self._lock:
                c.started = c.out_fmt is not None or bool(c.inputs)
            return rtde.package(kind, bytes([c.started]))
        if kind == rtde.PAUSE:
            with self._lock:
                c.started = False
            return rtde.package(kind, b"\x01")
        if kind == rtde.DATA_PACKAGE:
            rid = body[0]
            recipe = c.inputs.get(rid)
            if recipe is None:
                return None
            names, types, fmt = recipe
            if len(body) - 1 != fmt.size:
                return None
            values = rtde.decode_values(fmt, types, body[1:])
            with self._lock:
                for n, v in zip(names, values, strict=True):
                    self._set_input(n, v)
                self._last_input = self.time
            return None
        if kind == rtde.TEXT_MESSAGE:
            return None
        log.info("%s: RTDE: unknown request type %r", self.host, chr(kind))
        return None

    def _set_input(self, name: str, value: Any) -> None:
        if name.startswith("input_int_register_"):
            self.int_in[int(name[19:])] = int(value)
        elif name.startswith("input_double_register_"):
            self.double_in[int(name[22:])] = float(value)
        elif name == "speed_slider_fraction":
            self.speed_slider = float(value)

    def _serve_dashboard(self, sock: socket.socket, peer: Any) -> None:
        with self._lock:
            self._others.append(sock)
            self._stats["dashboard_connections"] += 1
        buf = b""
        try:
            sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
            while not self._stop.is_set():
                chunk = sock.recv(4096)
                if not chunk:
                    break
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    text = line.decode(errors="replace").strip()
                    if not text:
                        continue
                    reply = self._dashboard(text)
                    sock.sendall(reply.encode() + b"\n")
                    if text == "quit":
                        return
        except OSError:
            pass
        finally:
            _close(sock)

    def _dashboard(self, cmd: str) -> str:
        low = cmd.lower()
        with self._lock:
            if low.startswith("sim "):
                return self._sim_command(cmd[4:].strip())
            if low == "power on":
                if self.robot_mode == POWER_OFF and not self._estop_pressed:
                    self._pending = (self.time + self.boot_time, "power_on")
                return "Powering on"
            if low == "power off":
                self.robot_mode = POWER_OFF
                self._end_program("power off")
                return "Powering off"
            if low == "brake release":
                if self.robot_mode == IDLE:
                    self._pending = (self.time + self.boot_time, "brake_release")
                elif self.robot_mode == POWER_OFF and not self._estop_pressed:
                    self._pending = (self.time + self.boot_time, "power_on")
                return "Brake releasing"
            if low == "unlock protective stop":
                if self.safety_mode != PROTECTIVE_STOP:
                    return "Protective stop releasing"
                if self.time - self._protective_at < self.unlock_delay:
                    return (
                        f"Cannot unlock protective stop until {self.unlock_delay:g}s after "
                        "occurrence. Always inspect cause of protective stop before unlocking"
                    )
                self.safety_mode = NORMAL
                self.arm.hold_here()
                return "Protective stop releasing"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "robotmode":
                return f"Robotmode: {ROBOT_MODES[self.robot_mode]}"
            if low == "safetymode":
                return f"Safetymode: {SAFETY_MODES[self.safety_mode]}"
            if low == "safetystatus":
                return f"Safetystatus: {SAFETY_MODES[self.safety_mode]}"
            if low == "programstate":
                if self.program is not None:
                    return f"PLAYING {self.program}"
                return "STOPPED <unnamed>"
            if low == "running":
                return f"Program running: {'true' if self.program else 'false'}"
            if low == "stop":  # stopping a stopped program is a no-op
                self._end_program("dashboard stop")
                return "Stopped"
            if low == "polyscopeversion":
                return self.series.polyscope
            if low == "get robot model":
                return self.robot_model
            if low == "get serial number":
                return "20000000000"
            if low == "is in remote control":
                return "true"
            if low.startswith("popup"):
                return "showing popup"
            if low == "close popup":
                return "closing popup"
            if low.startswith("addtolog"):
                return "Added log message"
            if low == "restart safety":
                return "Restarting safety"
            if low == "quit":
                return "Disconnected"
        return f"could not understand: '{cmd}'"

    def _sim_command(self, cmd: str) -> str:
        parts = cmd.split()
        name, args = (parts[0], parts[1:]) if parts else ("", [])
        if name == "protective_stop":
            self.protective_stop()
        elif name == "emergency_stop":
            self.emergency_stop()
        elif name == "release_emergency_stop":
            self.release_emergency_stop()
        elif name == "drop_connections":
            threading.Thread(target=self.drop_connections, daemon=True).start()
        elif name == "refuse_connections":
            secs = float(args[0]) if args else 1.0
            threading.Thread(target=self.refuse_connections, args=(secs,), daemon=True).start()
        elif name == "stall_data":
            self.stall_data(float(args[0]) if args else None)
        elif name == "drop_data":
            self.drop_data(int(args[0]) if args else 1)
        elif name == "stop_script":
            self.stop_script()
        elif name == "clear_faults":
            self.clear_faults()
        elif name == "stats":
            import json

            return "sim: " + json.dumps(self.stats())
        else:
            return f"sim: unknown command {name!r}"
        return f"sim: {name} done"

    def _serve_script(self, sock: socket.socket, peer: Any) -> None:
        with self._lock:
            self._others.append(sock)
        buf = ""
        try:
            while not self._stop.is_set():
                chunk = sock.recv(65536)
                if not chunk:
                    break
                buf += chunk.decode(errors="replace")
                while True:
                    prog, rest = _split_program(buf)
                    if prog is None:
                        break
                    buf = rest
                    self._run_program(prog)
        except OSError:
            pass
        finally:
            if buf.strip():
                prog = buf if buf.lstrip().startswith("def ") else None
                if prog is not None:
                    self._run_program(prog)
            _close(sock)


def _split_program(buf: str) -> tuple[str | None, str]:
    """The first complete top-level program (``def ...:`` up to a column-0 ``end``)."""
    m = re.search(r"^def\s+\w+\s*\(\s*\)\s*:", buf, re.M)
    if m is None:
        return None, buf
    e = re.search(r"^end[ \t]*(\r?\n|$)", buf[m.end() :], re.M)
    if e is None or (e.group(1) == "" and not buf.endswith("end")):
        return None, buf
    stop = m.end() + e.end()
    return buf[m.start() : stop], buf[stop:]


def _offset(text: str, name: str) -> int:
    # The library injects the value after a comment line: "x = # comment\n24".
    m = re.search(rf"{name}\s*=\s*(?:#[^\n]*\n)?\s*(\d+)", text)
    return int(m.group(1)) if m else 0


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    out = b""
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        if not chunk:
            return None
        out += chunk
    return out


def _close(sock: socket.socket) -> None:
    with contextlib.suppress(OSError):  # already closed by the peer
        sock.shutdown(socket.SHUT_RDWR)
    sock.close()
