"""MIT-mode CAN motors answering on a python-can bus, driving a MuJoCo model.

:class:`CanMotorEmulator` holds the motors (:class:`EmulatedMitMotor`), binds each to
a hinge joint of a MuJoCo world (the same ``ServoPhysics`` the Dynamixel emulator
uses: several buses and families may share one world), and serves one transport in a
daemon thread: ``"virtual"`` (python-can's in-process bus), ``"socketcand"`` (a TCP
server on loopback) or ``"slcan"`` (a pseudo-terminal). ``connect`` is the string a
client needs (``virtual CH``, ``socketcand HOST:PORT CH``, ``slcan /dev/pts/N``), the
form :func:`retriever.drivers.can.bus_config` reads.

Time: the world's time mode decides (``"per_packet"``: each frame is applied, then
physics advances by ``packet_dt``, then the motor answers — deterministic; ``"wall"``: physics
keeps level with the wall clock; ``"manual"``: only ``advance()``).

Fault injection (any thread): :meth:`silence` (motors stop answering),
:meth:`set_garbage` (malformed and foreign frames around every reply),
:meth:`inject_error_frame` (a SocketCAN error frame: bus error, warning, passive),
:meth:`bus_off` (a bus-off error frame, then the bus carries nothing until
:meth:`clear_faults`), :meth:`set_latency`, :meth:`reset_motor` (falls out of motor
mode), :meth:`set_temperature` (over-temperature above the model's limit).

Not emulated: arbitration and wire timing (frames are as fast as the transport),
bit errors, more than one frame per motor in flight, CAN FD.
"""

from __future__ import annotations

import itertools
import random
from collections import deque
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

from retriever.drivers.can import encode_error_frame, motor_model

from retriever import OS_CLOCK, Clock

from .._service import ServiceThread
from ._motor import EmulatedMitMotor
from ._transports import Frame, SlcanTransport, SocketcandTransport, Transport, VirtualTransport

__all__ = ["CanMotorEmulator", "TransportName"]

TransportName = Literal["virtual", "socketcand", "slcan"]
_IDLE_S = 0.005
_channels = itertools.count()


class CanMotorEmulator(ServiceThread):
    """Motors ``{can_id: model name}`` on one bus, each driving one joint.

    Give ``model`` (an MJCF path; a private world is made with ``time_mode`` and
    ``packet_dt``) or ``physics`` (a shared ``ServoPhysics``). ``joints``: {can_id:
    MJCF joint} (default: the first unbound hinge joints in ID order). ``reply_ids``:
    {can_id: reply arbitration ID} (default: the model's). ``transport``: see the
    module docstring; ``channel`` (virtual, socketcand; default a fresh name for
    virtual, ``can0`` for socketcand), ``host``/``port`` (socketcand, loopback).
    ``can_timeout``: the motors' CAN-timeout protection (s, None: off). ``seed``:
    for garbage frames. The constructor binds the joints and does no I/O; ``start()``
    opens the transport and starts the thread.
    """

    kind = "CAN"

    def __init__(
        self,
        motors: Mapping[int, str],
        *,
        model: str | Path | None = None,
        physics: Any = None,
        joints: Mapping[int, str] | None = None,
        reply_ids: Mapping[int, int] | None = None,
        transport: TransportName = "virtual",
        channel: str | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        time_mode: str = "per_packet",
        packet_dt: float = 0.001,
        can_timeout: float | None = None,
        seed: int = 0,
        clock: Clock | None = None,
    ) -> None:
        from retriever.sim.dynamixel import ServoPhysics

        super().__init__()
        #: the time source of reply latency and the motors' CAN timeout (docs/design.md §3)
        self._clock: Clock = OS_CLOCK if clock is None else clock

        if (model is None) == (physics is None):
            raise ValueError("give exactly one of model= (an MJCF path) or physics=")
        if transport not in ("virtual", "socketcand", "slcan"):
            raise ValueError(
                f"transport must be 'virtual', 'socketcand' or 'slcan', not {transport!r}"
            )
        if not host.startswith("127."):
            raise ValueError(f"the emulator binds to loopback addresses only, not {host!r}")
        if not motors:
            raise ValueError("give at least one motor")
        if physics is None:
            physics = ServoPhysics(
                model, time_mode=time_mode, packet_dt=packet_dt, clock=self._clock
            )
        self.physics = physics
        ids = sorted(motors)
        if joints is None:
            free = physics.unbound_joints()
            if len(free) < len(ids):
                raise ValueError(f"{len(ids)} motors but only {len(free)} unbound joints: {free}")
            joints = dict(zip(ids, free, strict=False))
        missing = [i for i in ids if i not in joints]
        if missing:
            raise ValueError(f"joints= has no joint for CAN IDs {missing}")
        for i in ids:
            physics.check_bindable(joints[i])
        self.motors: dict[int, EmulatedMitMotor] = {}
        for i in ids:
            m = EmulatedMitMotor(
                motor_model(motors[i]),
                i,
                reply_id=(reply_ids or {}).get(i),
                can_timeout=can_timeout,
            )
            physics.bind(m, joints[i])
            self.motors[i] = m
        self.joints = {i: joints[i] for i in ids}
        self.transport_name: TransportName = transport
        self.channel = channel or (
            f"retriever-can-{next(_channels)}" if transport == "virtual" else "can0"
        )
        self.host, self.port = host, port
        self._lock = physics.lock
        self._rng = random.Random(seed)
        self._silent: set[int] = set()
        self._garbage = 0
        self._latency = 0.0
        self._bus_off = False
        self._outbox: deque[tuple[float, Frame]] = deque()
        self._stats = dict.fromkeys(
            (
                "frames_in",
                "commands",
                "replies",
                "silenced",
                "garbage_sent",
                "error_frames_sent",
                "error_frames_unsendable",
                "ignored_bus_off",
                "unknown_id",
            ),
            0,
        )
        self._transport: Transport | None = None

    # -- lifecycle ------------------------------------------------------------------

    @property
    def connect(self) -> str:
        """How a client connects: ``virtual CH``, ``socketcand HOST:PORT CH``, ``slcan PATH``."""
        if self._transport is None:
            raise RuntimeError("the emulator is not started; call start() or use `with`")
        return self._transport.connect

    def bus_kwargs(self) -> dict[str, Any]:
        """python-can keyword arguments for a client bus (``can.Bus(**kw)``)."""
        from retriever.drivers.can import bus_config

        return bus_config(self.connect)

    def _open(self) -> str:
        t: Transport
        if self.transport_name == "virtual":
            t = VirtualTransport(self.channel)
        elif self.transport_name == "socketcand":
            t = SocketcandTransport(self.host, self.port, self.channel)
        else:
            t = SlcanTransport()
        self._transport = t
        return f"can-emulator {t.connect}"

    def _close(self) -> None:
        if self._transport is not None:
            self._transport.close()

    # -- service thread -------------------------------------------------------------

    def _loop(self) -> None:
        t = self._transport
        assert t is not None
        while not self._stopping:
            wait = _IDLE_S
            if self._outbox:
                wait = min(wait, max(0.0, self._outbox[0][0] - self._clock.now_ns() / 1e9))
            frames = t.recv(wait)
            with self._lock:
                for f in frames:
                    self._handle(f)
                self.physics.catch_up()
            self._flush()

    def _handle(self, frame: Frame) -> None:
        st = self._stats
        st["frames_in"] += 1
        if self._bus_off:
            st["ignored_bus_off"] += 1
            return
        m = self.motors.get(frame.arbitration_id)
        if m is None:
            st["unknown_id"] += 1
            return
        answers = m.handle(frame.data)
        if len(frame.data) == 8:
            # The command takes effect, the world moves by packet_dt (per_packet time
            # mode), then the motor answers with its state.
            st["commands"] += 1
            self.physics.on_packet()
        if not answers:
            return
        data = m.reply()
        if m.id in self._silent:
            st["silenced"] += 1
            return
        for _ in range(self._garbage):
            self._queue(self._garbage_frame(m))
        self._queue(Frame(m.reply_id, data))
        st["replies"] += 1

    def _garbage_frame(self, m: EmulatedMitMotor) -> Frame:
        self._stats["garbage_sent"] += 1
        rng = self._rng
        kind = rng.randrange(3)
        if kind == 0:  # a reply ID with a length no reply has
            return Frame(
                m.reply_id, bytes(rng.randrange(256) for _ in range(rng.choice((0, 1, 3, 5, 7))))
            )
        if kind == 1:  # a reply ID naming a motor that is not on the bus
            ids = {x.id for x in self.motors.values()}
            ghost = next(i for i in range(0xFF, 0, -1) if i not in ids and (i & 0xF) not in ids)
            return Frame(m.reply_id, bytes((ghost, *(rng.randrange(256) for _ in range(7)))))
        used = {x.id for x in self.motors.values()} | {x.reply_id for x in self.motors.values()}
        fid = next(i for i in itertools.count(0x700) if i not in used)
        return Frame(fid, bytes(rng.randrange(256) for _ in range(8)))

    def _queue(self, frame: Frame) -> None:
        if self._latency <= 0 and not self._outbox:
            self._emit(frame)
            return
        due = self._clock.now_ns() / 1e9 + self._latency
        if self._outbox:
            due = max(due, self._outbox[-1][0])
        self._outbox.append((due, frame))

    def _flush(self) -> None:
        now = self._clock.now_ns() / 1e9
        with self._lock:
            while self._outbox and self._outbox[0][0] <= now:
                self._emit(self._outbox.popleft()[1])

    def _emit(self, frame: Frame) -> None:
        t = self._transport
        if t is None or (self._bus_off and not frame.is_error):
            return
        sent = t.send(frame)
        if frame.is_error:
            self._stats["error_frames_sent" if sent else "error_frames_unsendable"] += 1

    # -- fault injection ------------------------------------------------------------

    def silence(self, ids: Iterable[int] | None = None) -> None:
        """The motors (default: all) keep obeying but their replies are lost."""
        with self._lock:
            self._silent |= set(self.motors if ids is None else ids)

    def set_garbage(self, per_reply: int) -> None:
        """Put ``per_reply`` malformed or foreign frames before every reply (seeded)."""
        if per_reply < 0:
            raise ValueError(f"per_reply must be >= 0, not {per_reply}")
        with self._lock:
            self._garbage = per_reply

    def inject_error_frame(self, kind: str = "bus_error") -> None:
        """Send one SocketCAN error frame: ``"bus_error"``, ``"warning"``, ``"passive"``
        (see :func:`~retriever.drivers.can.encode_error_frame`). SLCAN cannot carry one
        (counted in ``error_frames_unsendable``)."""
        arb, data = encode_error_frame(kind)
        with self._lock:
            self._emit(Frame(arb, data, True))

    def bus_off(self) -> None:
        """The controller goes bus-off: an error frame says so (where the transport
        can carry it), then no frame passes either way until :meth:`clear_faults`
        (the restart). SLCAN transmit commands are answered with BELL meanwhile."""
        arb, data = encode_error_frame("bus_off")
        with self._lock:
            self._emit(Frame(arb, data, True))
            self._bus_off = True
            self._outbox.clear()
            if self._transport is not None:
                self._transport.set_bus_off(True)

    def set_latency(self, seconds: float) -> None:
        """Delay every reply by ``seconds`` (order kept)."""
        if not seconds >= 0.0:
            raise ValueError(f"latency must be >= 0 s, not {seconds}")
        with self._lock:
            self._latency = seconds

    def reset_motor(self, can_id: int) -> None:
        """The motor resets (a brown-out): out of motor mode, no command, no torque."""
        with self._lock:
            self._motor(can_id).reboot()

    def set_temperature(self, can_id: int, celsius: float) -> None:
        """The motor's temperature; above its model's limit it reports over-temperature
        and makes no torque."""
        with self._lock:
            self._motor(can_id).temperature = float(celsius)

    def clear_faults(self) -> None:
        """Undo silence, garbage, latency and bus-off (the bus restarts); temperatures
        and motor states stay."""
        with self._lock:
            self._silent.clear()
            self._garbage = 0
            self._latency = 0.0
            self._bus_off = False
            if self._transport is not None:
                self._transport.set_bus_off(False)

    # -- inspection -----------------------------------------------------------------

    def _motor(self, can_id: int) -> EmulatedMitMotor:
        try:
            return self.motors[can_id]
        except KeyError:
            raise KeyError(f"no motor with CAN ID {can_id} (IDs: {sorted(self.motors)})") from None

    def motor(self, can_id: int) -> EmulatedMitMotor:
        """The emulated motor (read its ``enabled``, ``command``, ``tau`` behind the bus)."""
        return self._motor(can_id)

    def joint_angle(self, can_id: int) -> float:
        return float(self.physics.joint_angle(self.joints[can_id]))

    def advance(self, seconds: float) -> None:
        self.physics.advance(seconds)

    def statistics(self) -> dict[str, float]:
        """Counters: frames_in, commands, replies, silenced, garbage_sent,
        error_frames_sent, error_frames_unsendable, ignored_bus_off, unknown_id, plus
        physics_time."""
        with self._lock:
            out: dict[str, float] = dict(self._stats)
            out["physics_time"] = self.physics.time
            return out


def emulators_for(
    robot: Any,
    physics: Any,
    transport: TransportName = "virtual",
    host: str = "127.0.0.1",
    port: int = 0,
) -> list[tuple[Any, CanMotorEmulator]]:
    """One unstarted emulator per ``can_mit`` group of a robot definition (joints
    bound to the definition's MJCF joints), on a shared world: ``[(group, emulator)]``.
    ``port`` (socketcand) is the first group's; later groups take free ports."""
    out: list[tuple[Any, CanMotorEmulator]] = []
    for g in robot.groups:
        if g.driver != "can_mit":
            continue
        motors = {int(j.options["id"]): str(j.options["model"]) for j in g.joints}
        reply_ids = {
            int(j.options["id"]): int(j.options["reply_id"])
            for j in g.joints
            if j.options.get("reply_id") is not None
        }
        joints = {int(j.options["id"]): j.mjcf_joint for j in g.joints}
        emu = CanMotorEmulator(
            motors,
            physics=physics,
            joints=joints,
            reply_ids=reply_ids,
            transport=transport,
            host=host,
            port=port if not out else 0,
        )
        out.append((g, emu))
    return out
