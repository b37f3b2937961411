"""A live run (trio backend, real time) on the emulated UR5e with the real ur_rtde (in
a child process): a ``realtime`` command flow sends servoJ at the e-Series rate of
500 Hz, consuming ActionChunks from a 10 Hz policy; the arm tracks the chunked
trajectory, and the field log then replays exactly without the arm.

Stated tracking error: reference q(t) = home + A (1 - cos(2 pi 0.5 Hz t)), A = 0.1..0.2 rad
(peak 0.63 rad/s); from 1 s on, every joint within 0.03 rad of q(t) at the time each
state sample was read, 0.01 rad RMS (measured here: 0.006-0.010 rad max; 0.02-0.04
before the live backend kept the cyclic GC off the program, when a full collection
held the GIL for 28-55 ms mid-run). What is left is servoJ's smoothing
(lookahead 0.03 s, gain 1000: a 9 ms lag), the emulated joint servo, and commands the
busy machine delayed (each one is sent for its tick's time).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
pytest.importorskip("rtde_control")
pytest.importorskip("mujoco")

from retriever.sim.ur import emulator_process
from ur_arm import run_child

MAX_ERROR, RMS_ERROR = 0.03, 0.01

LIVE = """
import retriever, retriever.log
from retriever import ActionChunk, ActionChunking, Flow, Latest, Pipeline, Rate
from retriever.drivers import CommandSink, StateSource, replay_flows
HOME = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
AMP = np.array([0.2, 0.15, 0.15, 0.1, 0.1, 0.2])
class Reference(Flow):
    outputs = ("out",)
    output_types = {"out": ActionChunk}
    def ref(self, t):
        t = np.asarray(t, dtype=np.float64)[..., None]
        # Starts at rest: the first command (a few ticks in, once the first chunk is
        # there) stays within the velocity limit's per-tick step.
        return HOME + AMP * (1 - np.cos(2 * np.pi * 0.5 * t))
    def step(self, inp):
        # 1 s chunks: a policy step delayed by this busy machine does not underrun.
        times = self.now + np.arange(101) * 0.01
        return ActionChunk(self.now, 0.01, self.ref(times))
log = sys.argv[2]
d = driver().open()
d.move_to(HOME)
with Pipeline("live_ur") as pipe:
    state = StateSource(d, name="ur_state") @ Rate(hz=100)
    policy = Reference(name="policy") @ Rate(hz=10)
    ctrl = CommandSink(d, name="ur_cmd", max_missed=50) @ Rate(hz=500)
    state.then(policy, sync=Latest()).then(ctrl, sync=ActionChunking(horizon_ms=50))
res = pipe.run(backend="trio", until=3.0, log=log)
st = d.statistics()
d.close()
msgs = list(res.messages("ur_state.out"))
# When each sample was read, in the run's time: its tick time plus how late the read
# ran (its stamp against the least-delayed sample's), so a read that a busy machine
# delayed is compared with where the arm should be at that moment.
t0 = min(m.value.stamp_ns - m.t_ns for m in msgs)
samples = [((m.value.stamp_ns - t0) / 1e9, m.value.position) for m in msgs]
result["read_delay_max_ms"] = max(m.value.stamp_ns - t0 - m.t_ns for m in msgs) / 1e6
err = np.array([np.abs(q - policy.ref(t)) for t, q in samples if t >= 1.0])
result["faults"] = [(f.kind, f.cause) for f in res.faults]
result["counts"] = res.counts["ur_cmd"]
result["writes"] = st["writes"]
result["clamped"] = st["clamped"]
result["last_clamp"] = st["last_clamp"]
sent = [(m.t_ns, m.value.position) for m in res.messages("ur_cmd.out")]
steps = [(t / 1e9, float(np.abs(q - p).max())) for (t, q), (_, p) in zip(sent[1:], sent)]
jumps = [s for s in steps if s[1] > 0.0025]
result["jumps"] = jumps[:5]
result["timeouts"] = st["timeouts"]
result["n_err"] = len(err)
result["max_err"] = err.max(axis=0).tolist()
result["rms_err"] = np.sqrt((err ** 2).mean(axis=0)).tolist()
result["moved"] = np.ptp([q for _, q in samples], axis=0).tolist()
result["replay_flows"] = replay_flows(pipe)
report = retriever.replay(log, pipe, flows=replay_flows(pipe))
result["replay_steps"] = report.steps
result["divergences"] = len(report.divergences)
result["logged_cmd_steps"] = retriever.log.open(log).step_count("ur_cmd")
"""


def test_servoj_at_500hz_tracks_chunks_and_the_log_replays(tmp_path: Path) -> None:
    log = tmp_path / "live_ur.mcap"
    with emulator_process(extra=["--unlock-delay", "0"]) as host:
        rc, r, err = run_child(LIVE, f"{host} {log}", tmp=tmp_path, timeout=100)
    assert rc == 0, err
    print({k: r[k] for k in ("max_err", "rms_err", "writes", "counts", "read_delay_max_ms")})
    assert r["faults"] == [], r
    assert r["counts"]["steps"] == 1500 and r["counts"]["skipped"] == 0, r
    assert r["writes"] >= 1450 and r["timeouts"] == 0, r
    assert r["clamped"] == 0, (r["last_clamp"], r["jumps"])
    assert r["n_err"] >= 190
    assert max(r["max_err"]) <= MAX_ERROR, r["max_err"]
    assert max(r["rms_err"]) <= RMS_ERROR, r["rms_err"]
    assert all(m > 0.19 for m in r["moved"]), r["moved"]  # every joint swung (2 A)
    assert r["replay_flows"] == ["policy"]
    assert r["replay_steps"] == 30 and r["divergences"] == 0, r
    assert r["logged_cmd_steps"] == 1500


SPEED = """
from retriever.drivers import Command
d = driver(mode="speed", speed_acceleration=4.0).open()
result["dashboard"] = d.dashboard("safetystatus")
q0 = d.read().position
qd = np.array([0.3, 0, 0, 0, 0, -0.3])
t0 = time.monotonic()
while time.monotonic() - t0 < 0.5:  # speedJ at 500 Hz for 0.5 s
    sent = d.write(Command(velocity=qd))
    time.sleep(0.002)
result["sent"] = sent.velocity.tolist()
result["moved"] = (d.read().position - q0).tolist()
d.safe_stop()  # stopj
time.sleep(0.5)
a = d.read().position
time.sleep(0.1)
result["after_stop_speed"] = float(np.abs(d.read().velocity).max())
result["drift_after_stop"] = float(np.abs(d.read().position - a).max())
d.close()
"""


def test_speedj_mode_moves_and_stopj_stops(tmp_path: Path) -> None:
    with emulator_process(extra=["--unlock-delay", "0"]) as host:
        rc, r, err = run_child(SPEED, host, tmp=tmp_path, timeout=60)
    assert rc == 0, err
    assert r["dashboard"] == "Safetystatus: NORMAL"
    assert r["sent"] == [0.3, 0, 0, 0, 0, -0.3]
    # ~0.5 s at 0.3 rad/s after a 0.075 s ramp: about 0.14 rad on joints 0 and 5.
    assert 0.08 < r["moved"][0] < 0.2 and -0.2 < r["moved"][5] < -0.08, r["moved"]
    assert max(abs(v) for v in r["moved"][1:5]) < 0.01
    assert r["after_stop_speed"] < 0.01 and r["drift_after_stop"] < 0.002, r
