"""A chain of Dynamixel Protocol 2.0 servos on a pseudo-terminal.

The emulator opens a pty pair, keeps the master side and publishes the slave device
path as `port`; the client (the real `dynamixel_sdk.PortHandler`, i.e. pyserial) opens
that path like a USB serial adapter. pyserial is not used on the emulator side: it
cannot open a pty master, and the master fd with `poll` is all the emulator needs.
The emulator also holds the slave open itself so the master never reports EIO/HUP
while no client is attached.

One daemon thread serves the bus: it blocks in `select` (on the master and a wake-up
pipe) with a timeout only when something is due - a delayed reply, an idle
inter-byte resync, a wall-clock physics catch-up - and never spins. The protocol logic
never reads the clock: in the default ``"per_packet"`` time mode the replies are a
pure function of the byte stream, the fault settings and the seed. Time enters only
through the optional `set_latency`/`set_baud_pacing` delays, the idle resync and the
``"wall"`` time mode (see `ServoPhysics`), all read from the emulator's `clock` (a
:class:`~retriever.Clock`, default :data:`~retriever.OS_CLOCK`).

Under a :class:`~retriever.VirtualClock` those delays are virtual time: a reply due
later is sent when the clock gets there. With ``autojump=True`` the service thread
itself sleeps the clock to the next reply's due time (time passes exactly when the
bus is busy: the driver waiting for that reply is the only one waiting), so a paced
bus's transaction latencies are exact and reproducible; with ``autojump=False`` the
thread polls (every millisecond of real time) for someone to advance the clock. The
bytes themselves still cross the pty in real time, and the idle resync and the
``"wall"`` mode's idle catch-up wake on real-time polls and then read the virtual
clock. Not exact on virtual time: (1) a packet is taken in at the virtual time the
service thread reads it, so a fire-and-forget packet (SYNC WRITE: no reply) sent just
before the client jumped the clock is charged to the line after the jump, and with
baud pacing the next reply may wait behind it; (2) the thread moves time to each
queued reply as soon as the one before is written, without waiting for the client to
read it, so when one transaction's replies straddle the client's deadline the
client sees them all as late. Request-reply transactions on an idle line are exact.

Bus behaviour emulated: PING (unicast and broadcast, every servo answers in ID order),
READ, WRITE, REG WRITE, ACTION, REBOOT, FACTORY RESET, CLEAR, SYNC READ, SYNC WRITE,
BULK READ, BULK WRITE; Status Return Level; no replies to broadcast instructions
other than PING; a broadcast FACTORY RESET with option 0xFF (reset all) is ignored, as
X-series firmware 42 and later do; a CRC error status for a corrupted packet
addressed to a present servo; the Instruction Error for an undefined instruction
byte, for CONTROL TABLE BACKUP (not emulated) and for ACTION with nothing registered.
FAST SYNC/BULK READ get no reply.

Not emulated: baud-rate mismatch between client and servos, Return Delay Time and the
shared half-duplex line's timing unless baud pacing is on (`set_baud_pacing`), the
real reboot pause.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import random
import select
import tty
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from retriever.drivers.dynamixel._control_table import HardwareError, control_table
from retriever.drivers.dynamixel._protocol import (
    BROADCAST_ID,
    CrcMismatch,
    Instruction,
    InstructionPacket,
    Packet,
    PacketError,
    PacketParser,
    StatusError,
    encode_status,
    parse_bulk_read,
    parse_bulk_write,
    parse_sync_read,
    parse_sync_write,
)

from retriever import OS_CLOCK, Clock

from .._service import ServiceThread
from ._physics import ServoPhysics, TimeMode
from ._servo import EmulatedServo

if TYPE_CHECKING:
    import mujoco

__all__ = ["DynamixelChainEmulator"]

#: Idle time after which a half-received packet is given up (servo inter-byte timeout).
_RESYNC_AFTER_S = 0.02
#: Poll period in wall time mode when the bus is idle.
_WALL_IDLE_S = 0.005
#: Under a virtual clock that does not jump: real-time poll for the clock to advance.
_VIRTUAL_POLL_S = 0.001


_DEFINED = frozenset(int(i) for i in Instruction)


class _ServoParser(PacketParser):
    """What a servo hears: every instruction frame, also one with an instruction byte
    the protocol does not define (the servo answers that with Instruction Error)."""

    def __init__(self) -> None:
        super().__init__(accept="instruction")

    def _plausible(self, buf: bytearray) -> bool | None:
        if len(buf) >= 8 and buf[7] not in _DEFINED:
            # Judge the rest of the header as for a defined instruction.
            return super()._plausible(buf[:7] + bytes((Instruction.PING,)))
        return super()._plausible(buf)


@dataclass(slots=True)
class _ReplyFault:
    count: int = 0
    probability: float = 0.0
    ids: frozenset[int] | None = None

    def active(self) -> bool:
        return self.count > 0 or self.probability > 0.0


class DynamixelChainEmulator(ServiceThread):
    """Servos with IDs `ids` on one bus, each driving one hinge joint of a MuJoCo model.

    Give either `model` (an MJCF path or `MjModel`; a private `ServoPhysics` is made
    with `time_mode`/`packet_dt` on `clock`) or `physics` (shared with other buses;
    the emulator then uses its clock, and a different `clock` is an error). `servo` is
    one model name for all IDs or a mapping ID -> model name. `joints` maps IDs to
    joint names (a sequence is taken in `ids` order); by default the first unbound
    hinge joints of the model, in model order. Joint angle 0 is `zero_tick` (2048).

    The constructor does no I/O; `start()` opens the pty and starts the thread.
    Fault-injection and inspection methods may be called from any thread.
    """

    kind = "Dynamixel"

    def __init__(
        self,
        *,
        model: str | Path | mujoco.MjModel | None = None,
        physics: ServoPhysics | None = None,
        ids: Sequence[int] = (1, 2, 3, 4, 5, 6),
        servo: str | Mapping[int, str] = "XL430-W250",
        joints: Sequence[str] | Mapping[int, str] | None = None,
        baud_rate: int = 1_000_000,
        zero_tick: int = 2048,
        time_mode: TimeMode = "per_packet",
        packet_dt: float = 0.001,
        seed: int = 0,
        clock: Clock | None = None,
    ) -> None:
        super().__init__()
        if (model is None) == (physics is None):
            raise ValueError("give exactly one of model= (an MJCF path) or physics=")
        if clock is not None and not isinstance(clock, Clock):
            raise TypeError(f"clock must be a retriever.Clock, not {clock!r}")
        if physics is not None and clock is not None and clock is not physics.clock:
            raise ValueError(
                f"clock={clock!r} differs from the shared physics' clock {physics.clock!r}; "
                "give the clock to ServoPhysics(clock=...)"
            )
        ids = tuple(ids)
        if not ids:
            raise ValueError("a chain needs at least one servo ID")
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate servo IDs in {ids}")
        if physics is None:
            assert model is not None
            physics = ServoPhysics(
                model,
                time_mode=time_mode,
                packet_dt=packet_dt,
                clock=OS_CLOCK if clock is None else clock,
            )
        self.physics = physics
        self.clock: Clock = physics.clock
        if isinstance(servo, str):
            models = dict.fromkeys(ids, servo)
        else:
            missing = [i for i in ids if i not in servo]
            if missing:
                raise ValueError(f"servo= has no model for IDs {missing}")
            models = {i: servo[i] for i in ids}
        if joints is None:
            free = physics.unbound_joints()
            if len(free) < len(ids):
                raise ValueError(
                    f"{len(ids)} servos but only {len(free)} unbound hinge joints: {free}"
                )
            joint_of = dict(zip(ids, free, strict=False))
        elif isinstance(joints, Mapping):
            missing = [i for i in ids if i not in joints]
            if missing:
                raise ValueError(f"joints= has no joint for IDs {missing}")
            joint_of = {i: joints[i] for i in ids}
        else:
            if len(joints) != len(ids):
                raise ValueError(f"{len(ids)} IDs but {len(joints)} joints")
            joint_of = dict(zip(ids, joints, strict=True))
        if len(set(joint_of.values())) != len(joint_of):
            raise ValueError(f"two servos on one joint: {joint_of}")
        # Validate everything before binding anything, so a mistake leaves a shared
        # physics untouched.
        tables = {i: control_table(models[i]) for i in ids}
        for table in tables.values():
            table.baud_value(baud_rate)
        for joint in joint_of.values():
            physics.check_bindable(joint)
        self._servos: list[EmulatedServo] = []
        self._joint_of: dict[int, str] = {}
        for dxl_id in ids:
            s = EmulatedServo(tables[dxl_id], dxl_id, baud_rate=baud_rate, zero_tick=zero_tick)
            physics.bind(s, joint_of[dxl_id])
            self._servos.append(s)
            self._joint_of[dxl_id] = joint_of[dxl_id]
        self._initial_ids = ids
        self._lock = physics.lock
        self._rng = random.Random(seed)
        self._drop = _ReplyFault()
        self._corrupt = _ReplyFault()
        self._latency = 0.0
        self._pace_baud: int | None = None
        self._line_free = 0.0  # baud pacing: when the shared line is next idle
        self._disconnected: set[EmulatedServo] = set()
        self._parser = _ServoParser()
        self._outbox: deque[tuple[float, bytes]] = deque()
        self._stats = dict.fromkeys(
            (
                "packets",
                "replies",
                "dropped",
                "corrupted",
                "crc_errors",
                "overflow_bytes",
                "resyncs",
            ),
            0,
        )
        self._master: int | None = None
        self._slave: int | None = None
        self._port: str | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._unplug = False
        self._last_rx = 0.0

    # -- lifecycle ------------------------------------------------------------------

    @property
    def port(self) -> str:
        """The slave device path a client opens (e.g. ``/dev/pts/7``)."""
        if self._port is None:
            raise RuntimeError("the emulator is not started; call start() or use `with`")
        return self._port

    @property
    def ids(self) -> tuple[int, ...]:
        """The IDs the servos were created with (a WRITE to ID changes the live one)."""
        return self._initial_ids

    def live_ids(self) -> tuple[int, ...]:
        """The IDs the servos answer to now, in chain order (duplicates possible)."""
        with self._lock:
            return tuple(s.id for s in self._servos)

    def _open(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._port = os.ttyname(slave)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        return f"dynamixel-emulator {self._port}"

    def _close(self) -> None:
        self._close_fds()

    def _wake(self) -> None:
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")

    def _close_fds(self) -> None:
        for name in ("_master", "_slave", "_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd is not None:
                setattr(self, name, None)
                with contextlib.suppress(OSError):
                    os.close(fd)

    # -- service thread -------------------------------------------------------------

    def _now(self) -> float:
        """The emulator's time, s (its clock)."""
        return self.clock.now_ns() / 1e9

    def _jumps(self) -> bool:
        """A virtual clock that a sleeper moves forward (``VirtualClock(autojump=True)``)."""
        return self.clock.virtual and bool(getattr(self.clock, "autojump", False))

    def _loop(self) -> None:
        assert self._master is not None and self._wake_r is not None
        master, wake = self._master, self._wake_r
        while not self._stopping and not self._unplug:
            if self._outbox and self._jumps():
                # Virtual time: the next event on the bus is this reply; go there.
                due = self._outbox[0][0]
                if due > self._now():
                    self.clock.sleep_until_ns(math.ceil(due * 1e9) + 1)
            # select, not poll: its timeout has microsecond resolution (poll rounds up to
            # whole milliseconds), which baud pacing needs for sub-millisecond replies.
            readable, _, broken = select.select([master, wake], [], [master], self._wait_s())
            got = b""
            if broken:
                return
            self._flush_outbox()  # due replies first: a paced reply must not wait for physics
            if wake in readable:
                with contextlib.suppress(BlockingIOError):
                    os.read(wake, 4096)
            if master in readable:
                try:
                    got = os.read(master, 4096)
                except BlockingIOError:
                    pass
                except OSError as exc:
                    # The emulator holds the slave open, so EIO means the pty
                    # itself is gone: stop serving rather than spin on it.
                    if exc.errno == errno.EIO:
                        return
                    raise
            if self._stopping or self._unplug:
                break
            with self._lock:
                parser = self._parser
                if got:
                    for item in parser.feed(got):
                        self._handle(item)
                    self._last_rx = self._now() if parser.pending else 0.0
                elif parser.pending and self._now() - self._last_rx >= _RESYNC_AFTER_S:
                    # A header promised bytes that never came: drop it and rescan.
                    self._stats["resyncs"] += 1
                    for item in parser.resync():
                        self._handle(item)
                    self._last_rx = self._now() if parser.pending else 0.0
                self.physics.catch_up()
            self._flush_outbox()

    def _wait_s(self) -> float | None:
        timeouts: list[float] = []
        if self._outbox:
            if self.clock.virtual and not self._jumps():
                timeouts.append(_VIRTUAL_POLL_S)
            else:
                timeouts.append(self._outbox[0][0] - self._now())
        if self._parser.pending:
            timeouts.append(_RESYNC_AFTER_S)
        if self.physics.time_mode == "wall":
            timeouts.append(_WALL_IDLE_S)
        if not timeouts:
            return None
        return max(0.0, min(timeouts))

    def _flush_outbox(self) -> None:
        if not self._outbox:
            return
        now = self._now()
        while self._outbox and self._outbox[0][0] <= now:
            _, data = self._outbox.popleft()
            self._write(data)

    def _write(self, data: bytes) -> None:
        master = self._master
        if master is None:
            return
        view = memoryview(data)
        while view:
            try:
                n = os.write(master, view)
            except BlockingIOError:
                # The client is not reading and the tty buffer is full: a UART would
                # lose these bytes too.
                self._stats["overflow_bytes"] += len(view)
                return
            except OSError:
                return
            view = view[n:]

    # -- packet dispatch ------------------------------------------------------------

    def _servos_with(self, dxl_id: int) -> list[EmulatedServo]:
        off = self._disconnected
        return [
            s for s in self._servos if (dxl_id == BROADCAST_ID or s.id == dxl_id) and s not in off
        ]

    def _handle(self, item: Packet | CrcMismatch) -> None:
        self._stats["packets"] += 1
        if self._pace_baud:
            # The request occupies the half-duplex line for its transmission time.
            size = len(item.raw) if isinstance(item, CrcMismatch) else 10 + len(item.params)
            start = max(self._now(), self._line_free)
            self._line_free = start + size * 10.0 / self._pace_baud
        self.physics.on_packet()
        if isinstance(item, CrcMismatch):
            self._stats["crc_errors"] += 1
            if item.id != BROADCAST_ID:
                for s in self._servos_with(item.id):
                    if s.status_return_level >= 2 or item.instruction == Instruction.PING:
                        self._reply(s, StatusError.CRC)
            return
        if not isinstance(item, InstructionPacket):
            return
        inst, pid, params = item.instruction, item.id, item.params
        unicast = pid != BROADCAST_ID
        try:
            if inst == Instruction.PING:
                for s in sorted(self._servos_with(pid), key=lambda s: s.id):
                    t = s.table
                    data = t.model_number.to_bytes(2, "little") + bytes((t.firmware_version,))
                    self._reply(s, StatusError.NONE, data)
            elif inst == Instruction.READ:
                if unicast and len(params) == 4:
                    address = params[0] | (params[1] << 8)
                    length = params[2] | (params[3] << 8)
                    for s in self._servos_with(pid):
                        err, data = s.read(address, length)
                        self._reply_level(s, 1, err, data)
                elif unicast:
                    for s in self._servos_with(pid):
                        self._reply_level(s, 1, StatusError.DATA_LENGTH)
            elif inst == Instruction.WRITE:
                if len(params) < 3:
                    for s in self._servos_with(pid) if unicast else []:
                        self._reply_level(s, 2, StatusError.DATA_LENGTH)
                    return
                address = params[0] | (params[1] << 8)
                for s in self._servos_with(pid):
                    # The policy in force when the packet arrived decides the reply,
                    # so a write to Status Return Level itself is still answered.
                    level, sid = s.status_return_level, s.id
                    err = s.write(address, params[2:])
                    if unicast and level >= 2:
                        self._reply(s, err, reply_id=sid)  # old ID if ID itself changed
            elif inst == Instruction.REG_WRITE:
                if len(params) < 3:
                    for s in self._servos_with(pid) if unicast else []:
                        self._reply_level(s, 2, StatusError.DATA_LENGTH)
                    return
                address = params[0] | (params[1] << 8)
                for s in self._servos_with(pid):
                    err = s.reg_write(address, params[2:])
                    if unicast:
                        self._reply_level(s, 2, err)
            elif inst == Instruction.ACTION:
                for s in self._servos_with(pid):
                    level, sid = s.status_return_level, s.id
                    err = s.action()
                    if unicast and level >= 2:
                        self._reply(s, err, reply_id=sid)  # the write may change ID
            elif inst == Instruction.CLEAR:
                for s in self._servos_with(pid):
                    err = s.clear(params)
                    if unicast:
                        self._reply_level(s, 2, err)
            elif inst == Instruction.REBOOT:
                for s in self._servos_with(pid):
                    if unicast:
                        self._reply_level(s, 2, StatusError.NONE)
                    s.reboot()
            elif inst == Instruction.FACTORY_RESET:
                option = params[0] if params else 0xFF
                if not unicast and option == 0xFF:
                    return  # firmware 42+: "reset all" is never taken from a broadcast
                for s in self._servos_with(pid):
                    if s.torque_enabled:
                        err = int(StatusError.ACCESS)
                    elif option not in (0x01, 0x02, 0xFF):
                        err = int(StatusError.DATA_RANGE)
                    else:
                        err = int(StatusError.NONE)
                    if unicast:
                        self._reply_level(s, 2, err)  # answers before resetting
                    if not err:
                        s.factory_reset(option)
            elif inst == Instruction.SYNC_READ and not unicast:
                req = parse_sync_read(params)
                for dxl_id in req.ids:
                    for s in self._servos_with(dxl_id):
                        err, data = s.read(req.address, req.length)
                        self._reply_level(s, 1, err, data)
            elif inst == Instruction.SYNC_WRITE and not unicast:
                wreq = parse_sync_write(params)
                for dxl_id, chunk in wreq.data:
                    for s in self._servos_with(dxl_id):
                        s.write(wreq.address, chunk)
            elif inst == Instruction.BULK_READ and not unicast:
                breq = parse_bulk_read(params)
                for dxl_id, address, length in breq.items:
                    for s in self._servos_with(dxl_id):
                        err, data = s.read(address, length)
                        self._reply_level(s, 1, err, data)
            elif inst == Instruction.BULK_WRITE and not unicast:
                bwreq = parse_bulk_write(params)
                for dxl_id, address, chunk in bwreq.items:
                    for s in self._servos_with(dxl_id):
                        s.write(address, chunk)
            elif unicast:
                for s in self._servos_with(pid):
                    self._reply_level(s, 2, StatusError.INSTRUCTION)
        except PacketError:
            # A broadcast with a malformed body: nobody answers a broadcast.
            return

    def _reply_level(self, s: EmulatedServo, level: int, err: int, data: bytes = b"") -> None:
        if s.status_return_level >= level:
            self._reply(s, err, data if not err else b"")

    def _reply(
        self, s: EmulatedServo, err: int, data: bytes = b"", *, reply_id: int | None = None
    ) -> None:
        sid = s.id if reply_id is None else reply_id
        if self._take(self._drop, sid):
            self._stats["dropped"] += 1
            return
        packet = encode_status(sid, s.error_byte(int(err)), data)
        if self._take(self._corrupt, sid):
            self._stats["corrupted"] += 1
            packet = packet[:-1] + bytes((packet[-1] ^ 0xFF,))
        self._stats["replies"] += 1
        delay = self._latency
        if self._pace_baud:
            # One line: a reply starts after the request and every earlier reply (a
            # sync read's answers come one after another), plus Return Delay Time.
            start = max(self._now(), self._line_free) + s.return_delay_s
            self._line_free = start + len(packet) * 10.0 / self._pace_baud
            delay += self._line_free - self._now()
        if delay <= 0.0 and not self._outbox:
            self._write(packet)
            return
        now = self._now()
        due = now + delay
        if self._outbox:
            due = max(due, self._outbox[-1][0])
        self._outbox.append((due, packet))

    def _take(self, fault: _ReplyFault, sid: int) -> bool:
        if not fault.active() or (fault.ids is not None and sid not in fault.ids):
            return False
        if fault.count > 0:
            fault.count -= 1
            return True
        return self._rng.random() < fault.probability

    # -- fault injection ------------------------------------------------------------

    @staticmethod
    def _fault(
        count: int | None, probability: float | None, ids: Iterable[int] | None
    ) -> _ReplyFault:
        if (count is None) == (probability is None):
            raise ValueError("give exactly one of count= or probability=")
        if count is not None and count < 0:
            raise ValueError(f"count must be >= 0, not {count}")
        if probability is not None and not 0.0 <= probability <= 1.0:
            raise ValueError(f"probability must be in [0, 1], not {probability}")
        return _ReplyFault(
            count=count or 0,
            probability=probability or 0.0,
            ids=None if ids is None else frozenset(ids),
        )

    def drop_replies(
        self,
        *,
        count: int | None = None,
        probability: float | None = None,
        ids: Iterable[int] | None = None,
    ) -> None:
        """Swallow the next `count` status packets, or each with `probability` (seeded).

        `ids` restricts the fault to those servos. The client sees a timeout.
        """
        with self._lock:
            self._drop = self._fault(count, probability, ids)

    def corrupt_replies(
        self,
        *,
        count: int | None = None,
        probability: float | None = None,
        ids: Iterable[int] | None = None,
    ) -> None:
        """Send the next `count` status packets (or each with `probability`) with a bad
        CRC. The client sees a corrupt packet."""
        with self._lock:
            self._corrupt = self._fault(count, probability, ids)

    def set_latency(self, seconds: float) -> None:
        """Delay every status packet by `seconds` on the emulator's clock (order is
        kept)."""
        if not seconds >= 0.0:
            raise ValueError(f"latency must be >= 0 s, not {seconds}")
        with self._lock:
            self._latency = seconds

    def set_baud_pacing(self, baud_rate: int | None) -> None:
        """Pace the bus like one half-duplex line at `baud_rate` (None: off): every
        request occupies it for bytes*10/baud, and each reply starts after the line is
        free plus the servo's Return Delay Time, then takes bytes*10/baud — so the
        six replies of a sync read arrive one after another, as on a real bus."""
        if baud_rate is not None and baud_rate <= 0:
            raise ValueError(f"baud rate must be positive, not {baud_rate}")
        with self._lock:
            self._pace_baud = baud_rate

    def inject_hardware_error(self, dxl_id: int, errors: HardwareError) -> None:
        """Latch hardware-error bits on a servo, as the firmware would on detecting them.

        Status packets from it then carry the alert bit (0x80); bits selected in its
        Shutdown register turn its torque off until REBOOT.
        """
        with self._lock:
            self._servo(dxl_id).inject(errors)

    def set_input_voltage(self, dxl_id: int, volts: float) -> None:
        """Supply voltage seen by a servo; outside its voltage limits -> input voltage
        error. Also scales the torque the motor can make."""
        with self._lock:
            self._servo(dxl_id).set_conditions(input_voltage=volts)

    def set_temperature(self, dxl_id: int, celsius: float) -> None:
        """Internal temperature; above Temperature Limit -> overheating error."""
        with self._lock:
            self._servo(dxl_id).set_conditions(temperature=celsius)

    def disconnect(self, dxl_id: int) -> None:
        """The servo stops hearing and answering the bus (a loose cable)."""
        with self._lock:
            self._disconnected.add(self._servo(dxl_id))

    def reconnect(self, dxl_id: int) -> None:
        """Undo `disconnect`."""
        with self._lock:
            self._disconnected.discard(self._servo(dxl_id))

    def disconnected(self) -> tuple[int, ...]:
        """IDs of the servos `disconnect` took off the bus, in chain order."""
        with self._lock:
            return tuple(s.id for s in self._servos if s in self._disconnected)

    def unplug(self) -> None:
        """Pull the adapter: the pty is closed, the client's port fails, serving ends."""
        self._unplug = True
        self._wake()
        self._join(5.0)
        self._close_fds()

    def clear_faults(self) -> None:
        """Remove drop/corrupt/latency/pacing faults and reconnect all servos (hardware
        errors stay latched until a REBOOT)."""
        with self._lock:
            self._drop = _ReplyFault()
            self._corrupt = _ReplyFault()
            self._latency = 0.0
            self._pace_baud = None
            self._disconnected.clear()

    # -- inspection -----------------------------------------------------------------

    def _servo(self, dxl_id: int) -> EmulatedServo:
        for s in self._servos:
            if s.id == dxl_id:
                return s
        raise KeyError(
            f"no servo with ID {dxl_id} on this bus (IDs: {[s.id for s in self._servos]})"
        )

    def register(self, dxl_id: int, name: str) -> int:
        """A register's value, read behind the bus (no packet, no time advance)."""
        with self._lock:
            return self._servo(dxl_id).get(name)

    def set_register(self, dxl_id: int, name: str, value: int) -> None:
        """Store a register value behind the bus, bypassing access rules."""
        with self._lock:
            self._servo(dxl_id).set(name, value)

    def joint_name(self, dxl_id: int) -> str:
        with self._lock:
            s = self._servo(dxl_id)
            return self._joint_of[self._initial_ids[self._servos.index(s)]]

    def joint_angle(self, dxl_id: int) -> float:
        """The MuJoCo joint angle (rad) driven by servo `dxl_id`."""
        return self.physics.joint_angle(self.joint_name(dxl_id))

    def advance(self, seconds: float) -> None:
        """Advance physics (any time mode; the one way time moves in ``"manual"``)."""
        self.physics.advance(seconds)

    def statistics(self) -> dict[str, float]:
        """Counters: packets, replies, dropped, corrupted, crc_errors (incoming),
        overflow_bytes, resyncs, discarded_bytes, plus physics time and slipped steps."""
        with self._lock:
            out: dict[str, float] = dict(self._stats)
            out["discarded_bytes"] = self._parser.discarded
            out["physics_time"] = self.physics.time
            out["slipped_steps"] = self.physics.slipped_steps
            return out
