"""Determinism under hybrid dynamics: a bouncing ball, event time vs arrival time.

    python experiments/hybrid_dynamics.py [--runs N] --out DIR [--backends sim,trio,...]

A ball falls onto a paddle and bounces; the impact guard switches the computation
graph (free flight -> reflection). Three flows on three clocks:

  physics     200 Hz, latency 0: integrates ball and paddle, reads the newest command
  sensor       40 Hz, latency 5 ms: samples the ball and paddle state
  controller   20 Hz, phase 12.5 ms, latency 3 ms: commands the paddle's velocity
              (a realtime="process" flow on the ``process`` backend)

Every step sleeps a random time drawn from its own seeded generator (``self.rng``;
run r uses seed r) — a jittered step cost that changes no value. Each backend runs
N times under event-time semantics and N times under ``semantics="arrival"``.

Per run: the trace (every step's consumed message IDs), the physics ticks with an
impact, and the path gradient d(final height)/d(initial velocity) through the realized
graph: the step records say which message each step consumed, so the run's own
computation is rebuilt from them and differentiated with PyTorch (``pip install
'retriever[experiments]'``), checked against central finite differences on the same
realized graph. Before that, the rebuilt computation must reproduce every value the run
published, bit for bit: the graph differentiated is the one that ran.

Writes DIR/hybrid.json ``{backend: {"event"|"arrival": {"traces", "grad_mean",
"grad_std", "runs"}}}``, DIR/hybrid_runs.json (every run) and DIR/hybrid.png (the
gradients' histograms). The dora backend runs inside a private network namespace
(experiments/_netns.py); a backend that cannot run here is reported, not faked.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from retriever import Flow, Latest, Pipeline, Rate

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import _netns  # noqa: E402  (experiments/_netns.py)

BACKENDS = ("sim", "trio", "process", "dora")
SEMANTICS = {"event": "snapshot", "arrival": "arrival"}
UNTIL = 1.0  # s
G, RESTITUTION = 9.81, 0.8
H0, V0 = 0.5, 0.0  # initial ball height (m) and velocity (m/s): the gradient's input
DT = 1 / 200  # the physics period
GAIN, LEAD = 4.0, 0.3  # controller: the paddle tracks LEAD x the ball's height
FD_EPS = 1e-6
#: how long a live step waits past its deadline for an unfinished input (s): generous,
#: so event time holds on a loaded machine; a wait that runs out is recorded ``late``
MAX_WAIT = 0.1
#: the largest jitter (s) a step of each flow sleeps (each below its latency budget)
JITTER = {"physics": 0.001, "sensor": 0.003, "controller": 0.002}


# -- the dynamics: one code path for floats (the flows) and torch tensors (the gradient)
def physics_update(h: Any, v: Any, p: Any, u: Any) -> tuple[Any, Any, Any, bool]:
    """One explicit step of ball (h, v) and paddle (p, moving at u). The guard: when
    the ball is below the paddle and approaching it, the step reflects it instead."""
    p = p + u * DT
    v = v - G * DT
    h = h + v * DT
    if h < p and v < u:  # impact: the graph switches to the reflection
        h = p + (p - h)
        v = u - RESTITUTION * (v - u)
        return h, v, p, True
    return h, v, p, False


def control_law(h: Any, v: Any, p: Any) -> Any:
    return GAIN * (LEAD * h - p) + 0.1 * v


# -- the flows ---------------------------------------------------------------------------
class Jittered(Flow):
    def __init__(self, jitter: float) -> None:
        self.jitter = jitter

    def cost(self) -> None:
        time.sleep(float(self.rng.uniform(0.0, self.jitter)))


class Physics(Jittered):
    def __init__(self, jitter: float, v0: float = V0) -> None:
        super().__init__(jitter)
        self.v0 = v0

    def reset(self) -> None:
        self.h, self.v, self.p = H0, self.v0, 0.0

    def step(self, inp: Any) -> np.ndarray:
        self.cost()
        cmd = inp.controller
        u = 0.0 if cmd is None else float(cmd[0])
        self.h, self.v, self.p, hit = physics_update(self.h, self.v, self.p, u)
        return np.array([self.h, self.v, self.p, float(hit)])


class Sensor(Jittered):
    def step(self, inp: Any) -> np.ndarray | None:
        self.cost()
        x = inp.physics
        return None if x is None else np.array(x[:3])


class Controller(Jittered):
    def step(self, inp: Any) -> np.ndarray | None:
        self.cost()
        y = inp.sensor
        return None if y is None else np.array([control_law(y[0], y[1], y[2])])


class ProcessController(Controller):
    realtime: Any = "process"


def build(backend: str, v0: float = V0) -> Pipeline:
    ctrl_cls = ProcessController if backend == "process" else Controller
    phys = Physics(JITTER["physics"], v0, name="physics") @ Rate(hz=200)
    sens = Sensor(JITTER["sensor"], name="sensor") @ Rate(hz=40, latency=0.005)
    ctrl = ctrl_cls(JITTER["controller"], name="controller") @ Rate(
        hz=20, phase=0.0125, latency=0.003
    )
    with Pipeline("hybrid") as pipe:
        phys.then(sens, sync=Latest())
        sens.then(ctrl, sync=Latest())
        ctrl.then(phys, sync=Latest())
    return pipe


# -- the realized graph ------------------------------------------------------------------
class Realized:
    """A run's computation, rebuilt from its step records: which message each step
    consumed decides what it computed from; evaluated for any initial velocity, with
    floats or torch tensors."""

    def __init__(self, res: Any, v0: float = V0) -> None:
        self.v0 = v0
        self.steps = [r for r in res.steps() if r.skipped is None]
        self.by_out = {o: r for r in self.steps for o in r.outputs}
        self.physics = [r for r in self.steps if r.flow == "physics"]
        self.recorded = {m.id: m.value for m in res.messages()}
        self.trace = trace_hash(res)

    def evaluate(self, v0: Any) -> tuple[Any, list[int], dict[str, Any]]:
        """(final height, impact ticks, every message's value) for initial velocity v0."""
        vals: dict[str, Any] = {}
        impacts: list[int] = []

        def value(mid: str) -> Any:
            if mid not in vals:
                r = self.by_out[mid]
                if r.flow == "physics":  # physics is a chain: computed in tick order below
                    raise RuntimeError(f"{mid} consumed before it was computed (a cycle)")
                if r.flow == "sensor":
                    x = value(r.consumed["physics"][0])
                    vals[mid] = (x[0], x[1], x[2])
                else:
                    y = value(r.consumed["sensor"][0])
                    vals[mid] = (control_law(y[0], y[1], y[2]),)
            return vals[mid]

        h: Any = H0
        v: Any = v0
        p: Any = 0.0
        for r in self.physics:
            ids = r.consumed.get("controller") or []
            u = value(ids[0])[0] if ids else 0.0
            h, v, p, hit = physics_update(h, v, p, u)
            if hit:
                impacts.append(r.tick)
            vals[r.outputs[0]] = (h, v, p, float(hit))
        return h, impacts, vals

    def check(self) -> list[int]:
        """Rebuild at the run's own v0 and compare every value the run published (bit
        for bit); returns the impact ticks."""
        _h, impacts, vals = self.evaluate(self.v0)
        for mid, mine in vals.items():
            got = np.asarray(self.recorded[mid], dtype=np.float64)
            if got.shape != (len(mine),) or any(
                float(a) != float(b) for a, b in zip(got, mine, strict=True)
            ):
                raise AssertionError(f"the rebuilt graph gives {mine} for {mid}, the run {got}")
        return impacts

    def grad_fd(self, eps: float = FD_EPS) -> float:
        hp, ip, _ = self.evaluate(self.v0 + eps)
        hm, im, _ = self.evaluate(self.v0 - eps)
        if ip != im:
            raise AssertionError("a finite-difference step crossed an impact guard")
        return float((hp - hm) / (2 * eps))

    def grad_torch(self) -> float:
        import torch

        v0 = torch.tensor(self.v0, dtype=torch.float64, requires_grad=True)
        h, _, _ = self.evaluate(v0)
        h.backward()
        assert v0.grad is not None
        return float(v0.grad)


def trace_hash(res: Any) -> str:
    """The trace: every step's flow, tick, tag, consumed IDs and skip reason."""
    h = hashlib.blake2b(digest_size=12)
    for r in res.steps():
        consumed = sorted((k, tuple(v)) for k, v in r.consumed.items())
        h.update(repr((r.flow, r.tick, tuple(r.tag), consumed, r.skipped)).encode())
    return h.hexdigest()


def have_torch() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


def one_run(backend: str, semantics: str, seed: int, use_torch: bool) -> dict[str, Any]:
    pipe = build(backend)
    live = {} if backend == "sim" else {"max_wait": MAX_WAIT}
    res = pipe.run(
        backend="trio" if backend == "process" else backend,
        until=UNTIL,
        seed=seed,
        semantics=SEMANTICS[semantics],
        **live,
    )
    g = Realized(res)
    impacts = g.check()
    fd = g.grad_fd()
    out: dict[str, Any] = {"backend": backend, "semantics": semantics, "seed": seed,
                           "trace": g.trace, "impact_ticks": impacts, "grad_fd": fd,
                           "late": sum(c["late"] for c in res.counts.values())}  # fmt: skip
    if use_torch:
        gt = g.grad_torch()
        if abs(gt - fd) > 1e-5 * max(1.0, abs(fd)):
            raise AssertionError(f"torch gradient {gt} != finite differences {fd}")
        out["grad_torch"] = gt
    out["grad"] = out.get("grad_torch", fd)
    return out


def summarize(runs: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for r in runs:
        out.setdefault(r["backend"], {}).setdefault(r["semantics"], {"_": []})["_"].append(r)
    for sems in out.values():
        for key, cell in list(sems.items()):
            rs = cell.pop("_")
            grads = [r["grad"] for r in rs]
            sems[key] = {
                "traces": len({r["trace"] for r in rs}),
                "grad_mean": statistics.fmean(grads),
                "grad_std": statistics.pstdev(grads),
                "runs": len(rs),
            }
    return out


def unavailable(backend: str) -> str | None:
    if backend == "dora":
        from retriever._backends import _all

        if "dora" not in _all():
            return "retriever has no dora backend in this build"
        return _netns.available()
    return None


def run_local(backends: list[str], n: int, progress: Callable[[str], None]) -> list[dict[str, Any]]:
    use_torch = have_torch()
    runs = []
    for b in backends:
        for sem in SEMANTICS:
            t0 = time.monotonic()
            for seed in range(n):
                runs.append(one_run(b, sem, seed, use_torch))
            mine = [r for r in runs if r["backend"] == b and r["semantics"] == sem]
            c = summarize(mine)[b][sem]
            wall = time.monotonic() - t0
            on_time = {r["trace"] for r in mine if r["late"] == 0}
            progress(f"{b:>8} {sem:>8}: {c['traces']} trace(s), grad {c['grad_mean']:+.6f} "
                     f"± {c['grad_std']:.2e} over {n} runs ({wall:.0f} s); "
                     f"{sum(1 for r in mine if r['late'])} runs with late inputs, the "
                     f"others {len(on_time)} trace(s)")  # fmt: skip
    return runs


def run_isolated(backends: list[str], n: int) -> list[dict[str, Any]]:
    with tempfile.TemporaryDirectory(prefix="hybrid-netns-") as tmp:
        argv = [sys.executable, str(Path(__file__).resolve()), "--out", tmp, "--inside",
                "--runs", str(n), "--backends", ",".join(backends)]  # fmt: skip
        done = _netns.run_isolated(argv, timeout=120 + n * len(backends) * 2 * 20)
        sys.stdout.write(done.stdout)
        if done.returncode != 0:
            raise RuntimeError(
                f"{','.join(backends)} failed (exit {done.returncode}): "
                + " | ".join(done.stderr.strip().splitlines()[-5:])
            )
        runs: list[dict[str, Any]] = json.loads((Path(tmp) / "hybrid_runs.json").read_text())
        return runs


def plot(path: Path, runs: list[dict[str, Any]], backends: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    edges = np.histogram_bin_edges([r["grad"] for r in runs] or [0.0], bins=60)
    ref = [r["grad"] for r in runs if r["backend"] == "sim" and r["semantics"] == "event"]
    for ax, sem in zip(axes, SEMANTICS, strict=True):
        for i, b in enumerate(backends):
            g = [r["grad"] for r in runs if r["backend"] == b and r["semantics"] == sem]
            if g:
                n = len({r["trace"] for r in runs if r["backend"] == b and r["semantics"] == sem})
                ax.hist(g, bins=edges, histtype="step", linewidth=1.6, color=f"C{i}",
                        label=f"{b}: {len(g)} runs, {n} trace(s)")  # fmt: skip
        if ref:
            ax.axvline(ref[0], color="k", linestyle=":", linewidth=1, label="sim, event time")
        ax.set_title(f"{sem} semantics")
        ax.set_xlabel("d(final height) / d(initial velocity)")
        ax.ticklabel_format(axis="x", useOffset=False)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("runs")
    fig.suptitle("path gradient through the realized graph, per run")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="output directory")
    ap.add_argument("--runs", type=int, default=20, help="runs per backend and semantics")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    backends = _netns.backend_list(ap, args.backends, BACKENDS)
    if args.runs < 1:
        ap.error(f"--runs must be >= 1, got {args.runs}")
    args.out.mkdir(parents=True, exist_ok=True)
    if not have_torch():
        print("torch is not installed: gradients from finite differences only "
              "(pip install 'retriever[experiments]')", flush=True)  # fmt: skip

    def progress(line: str) -> None:
        print(line, flush=True)

    if args.inside:  # already in the private namespace
        runs = run_local(backends, args.runs, progress)
        (args.out / "hybrid_runs.json").write_text(json.dumps(runs))
        return
    runs = []
    skipped = {}
    for b in backends:
        why = unavailable(b)
        if why is not None:
            skipped[b] = why
            progress(f"{b:>8}: unavailable ({why}); no numbers")
        elif b == "dora":
            runs += run_isolated([b], args.runs)
        else:
            runs += run_local([b], args.runs, progress)
    table: dict[str, Any] = summarize(runs)
    for b, why in skipped.items():
        table[b] = {"unavailable": why}
    (args.out / "hybrid.json").write_text(json.dumps(table, indent=2))
    (args.out / "hybrid_runs.json").write_text(json.dumps(runs))
    plot(args.out / "hybrid.png", runs, [b for b in backends if b not in skipped])
    print(f"wrote {args.out / 'hybrid.json'}, hybrid_runs.json and hybrid.png")


if __name__ == "__main__":
    main()
