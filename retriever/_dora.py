"""The ``dora`` backend's launcher: one program across processes and machines on dora-rs.

docs/dora.md is the user's page; docs/design.md §5.4 the contract. In short:

- The deployment (:class:`Deployment`, from a TOML file under ``deploy/`` or a dict)
  groups flows into dora nodes (default: one node per flow) and may name a machine per
  node. The IR becomes a dora dataflow (``dataflow.yml``), written with everything the
  nodes read into the run directory next to the log (``<log>.dora/``).
- Every node is ``python -m retriever._dora_node RUNDIR NODE``: it rebuilds the program
  from the IR (class paths and recorded arguments, as replay does) and runs the step
  engine over its own flows from the run's common start time (:mod:`._dora_node`).
- One machine: ``dora run``. Machines named: ``dora start --attach`` on a coordinator
  whose daemons (one per ``--machine-id``) the operator started.
- After the dataflow ends, the nodes' MCAP parts are merged into one log of the usual
  format, and the run's :class:`~retriever.RunResult` is read back from it.

dora scouts by UDP multicast. Unless the deployment says ``network = "host"``, the
launcher refuses to start dora in the machine's initial network namespace (tests and
benchmarks run it in a private one, see :mod:`._netns`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import tomllib
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

from ._dora_node import WAKE, WAKE_MS
from ._engine import Engine, validate_events
from ._errors import ConfigError, RetrieverError
from ._ir import GraphIR
from ._optional import require
from ._osclock import monotonic_ns, sleep_until_ns, wall_ns
from ._pipeline import BUILTIN_EVENTS, Pipeline
from ._result import KEEP_DEFAULT, RunResult, parse_keep
from ._time import Clock

__all__ = [
    "DEPLOY_ENV",
    "Deployment",
    "DoraCluster",
    "DoraNodeError",
    "NodeSpec",
    "dataflow_yaml",
    "load_deployment",
    "merge_parts",
    "run_dora",
]

#: Environment variable naming the deployment TOML when ``pipe.run(backend="dora")``
#: is given none.
DEPLOY_ENV = "RETRIEVER_DORA_DEPLOY"
#: Environment variable that allows dora in the host network namespace ("host").
NETWORK_ENV = "RETRIEVER_DORA_NETWORK"
_NODE_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_-]*$")
INF_KEY = 1 << 62
#: dora input queue length: dora discards the oldest input beyond it, so it is large.
QUEUE_SIZE = 100_000  # "final forever" as a watermark (fits dora's i64 metadata)


class DoraNodeError(RetrieverError):
    """A dora node's step raised (``on_error="raise"``) or the node could not start;
    the message names the node, the flow and the original error."""


@dataclass(frozen=True)
class NodeSpec:
    """One dora node: its id, the flows it runs, the machine (daemon) it runs on."""

    name: str
    flows: tuple[str, ...]
    machine: str | None = None


@dataclass(frozen=True)
class Deployment:
    """How a program maps onto dora: nodes (flow groups, machines) and run settings.

    - ``nodes``: every flow in exactly one node (flows not named get a node each);
    - ``coordinator``: address of a running dora coordinator; required (default
      127.0.0.1) as soon as a node names a ``machine``; without machines the run uses
      ``dora run`` (a private coordinator-less daemon);
    - ``start_delay``: seconds from launch to the common start time t = 0;
    - ``network``: ``"private"`` (refuse the host network namespace) or ``"host"``;
    - ``grace``: seconds past ``until`` the launcher waits before stopping the dataflow;
    - ``lost_after``: seconds a producer may stay behind a consumer's deadlines before
      the consumer stops waiting for it (until it catches up);
    - ``shm_pool_mb``: each node's dora shared-memory pool (dora's default, 8 MB,
      cannot carry a message larger than itself; 160 MB carries 64 MB arrays).
    """

    nodes: tuple[NodeSpec, ...]
    coordinator: str | None = None
    coordinator_port: int = 6013
    start_delay: float = 2.0
    network: str = "private"
    grace: float = 15.0
    lost_after: float = 0.5
    shm_pool_mb: int = 160

    @property
    def distributed(self) -> bool:
        return self.coordinator is not None or any(n.machine for n in self.nodes)

    def node_of(self) -> dict[str, str]:
        return {f: n.name for n in self.nodes for f in n.flows}


def load_deployment(
    source: str | os.PathLike[str] | dict[str, Any] | None, ir: GraphIR
) -> Deployment:
    """The deployment for ``ir``: from a TOML file (its ``[dora]`` table), a dict of the
    same shape, or None (one node per flow, one machine). Unknown keys, unknown flows,
    flows in two nodes and bad node ids are :class:`ConfigError`s naming the culprit."""
    where = "deployment"
    if source is None:
        table: dict[str, Any] = {}
    elif isinstance(source, dict):
        table = dict(source.get("dora", source))
    else:
        where = os.fspath(source)
        try:
            with open(where, "rb") as f:
                doc = tomllib.load(f)
        except OSError as e:
            raise ConfigError(f"dora deployment {where}: cannot read it: {e}") from e
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"dora deployment {where}: not valid TOML: {e}") from e
        if "dora" not in doc or not isinstance(doc["dora"], dict):
            raise ConfigError(f"dora deployment {where}: no [dora] table")
        table = dict(doc["dora"])
    known = {
        "shm_pool_mb",
        "nodes",
        "coordinator",
        "coordinator_port",
        "start_delay",
        "network",
        "grace",
        "lost_after",
    }
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(
            f"dora deployment {where}: unknown key(s) {', '.join(unknown)}; "
            f"known: {', '.join(sorted(known))}"
        )
    flows = [f.name for f in ir.flows]
    taken: dict[str, str] = {}
    nodes: list[NodeSpec] = []
    for i, spec in enumerate(table.get("nodes", [])):
        if not isinstance(spec, dict):
            raise ConfigError(f"dora deployment {where}: nodes[{i}] must be a table")
        bad = sorted(set(spec) - {"name", "flows", "machine"})
        if bad:
            raise ConfigError(
                f"dora deployment {where}: nodes[{i}]: unknown key(s) {', '.join(bad)}"
            )
        name = spec.get("name")
        group = spec.get("flows")
        if not isinstance(name, str) or not _NODE_ID.match(name):
            raise ConfigError(
                f"dora deployment {where}: nodes[{i}]: name must match [A-Za-z0-9_-]+, got {name!r}"
            )
        if not isinstance(group, list) or not group or not all(isinstance(g, str) for g in group):
            raise ConfigError(
                f"dora deployment {where}: node {name}: flows must be a non-empty list of names"
            )
        for g in group:
            if g not in flows:
                raise ConfigError(
                    f"dora deployment {where}: node {name}: no flow {g!r} in pipeline {ir.name!r} "
                    f"(flows: {', '.join(flows)})"
                )
            if g in taken:
                raise ConfigError(
                    f"dora deployment {where}: flow {g!r} is in nodes {taken[g]} and {name}"
                )
            taken[g] = name
        machine = spec.get("machine")
        if machine is not None and (not isinstance(machine, str) or not machine):
            raise ConfigError(
                f"dora deployment {where}: node {name}: machine must be a non-empty string"
            )
        nodes.append(NodeSpec(name, tuple(sorted(group)), machine))
    names = {n.name for n in nodes}
    for fname in flows:
        if fname not in taken:
            if fname in names or not _NODE_ID.match(fname):
                raise ConfigError(
                    f"dora deployment {where}: flow {fname!r} needs a node; name one for it"
                )
            nodes.append(NodeSpec(fname, (fname,)))
            names.add(fname)
    if len(names) != len(nodes):
        raise ConfigError(f"dora deployment {where}: node names must be unique")
    network = table.get("network", "private")
    if network not in ("private", "host"):
        raise ConfigError(
            f"dora deployment {where}: network must be 'private' or 'host', got {network!r}"
        )
    num: dict[str, float] = {}
    for key, default in (("start_delay", 2.0), ("grace", 15.0), ("lost_after", 0.5)):
        v = table.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"dora deployment {where}: {key} must be seconds >= 0, got {v!r}")
        num[key] = float(v)
    shm = table.get("shm_pool_mb", 160)
    if isinstance(shm, bool) or not isinstance(shm, int) or not 1 <= shm <= 65536:
        raise ConfigError(f"dora deployment {where}: shm_pool_mb must be an integer of MB >= 1")
    coordinator = table.get("coordinator")
    if coordinator is not None and not isinstance(coordinator, str):
        raise ConfigError(f"dora deployment {where}: coordinator must be an address string")
    if coordinator is None and any(n.machine for n in nodes):
        coordinator = "127.0.0.1"
    port = table.get("coordinator_port", 6013)
    if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
        raise ConfigError(f"dora deployment {where}: coordinator_port must be a port number")
    return Deployment(
        nodes=tuple(sorted(nodes, key=lambda n: n.name)),
        coordinator=coordinator,
        coordinator_port=port,
        start_delay=num["start_delay"],
        network=network,
        grace=num["grace"],
        lost_after=num["lost_after"],
        shm_pool_mb=shm,
    )


# -- the dataflow -------------------------------------------------------------------------


def wiring(ir: GraphIR, dep: Deployment) -> dict[str, Any]:
    """Who sends what to whom: per node its remote streams (``m<i>``, sent on dora
    outputs ``d<stream>`` that bundle the streams with the same receivers),
    the nodes it hears watermarks and events from, and the event names it forwards."""
    node_of = dep.node_of()
    streams = sorted({f"{f.name}.{o}" for f in ir.flows for o in f.outputs})
    sid = {s: f"m{i}" for i, s in enumerate(streams)}
    subs: dict[str, set[str]] = {}  # event -> nodes with a Trigger flow on it
    for f in ir.flows:
        clk = f.clock or {}
        if clk.get("type") == "trigger":
            subs.setdefault(clk["event"], set()).add(node_of[f.name])
    nodes: dict[str, Any] = {}
    for n in dep.nodes:
        nodes[n.name] = {
            "flows": list(n.flows),
            "machine": n.machine,
            "outputs": set(),  # stream ids sent to other nodes
            "inputs": set(),  # stream ids received
            "wm_from": set(),  # nodes whose watermark this node waits on
            "events_to": {},  # event name -> receiving nodes
            "events_from": set(),
        }
    for e in ir.edges:
        p, c = node_of[e.producer], node_of[e.consumer]
        if p != c:
            s = sid[e.stream]
            nodes[p]["outputs"].add(s)
            nodes[c]["inputs"].add(s)
            nodes[c]["wm_from"].add(p)
    for f in ir.flows:
        p = node_of[f.name]
        for ev in f.emits:
            to = set(subs.get(ev, set()))
            if ev in BUILTIN_EVENTS:
                to |= set(nodes)  # estop / safety_reset act on every node's supervisor
            to.discard(p)
            if to:
                nodes[p]["events_to"].setdefault(ev, set()).update(to)
                for c in to:
                    nodes[c]["events_from"].add(p)
                    nodes[c]["wm_from"].add(p)
    # A node's streams with the same receiving nodes share one dora output (a bundle,
    # ``d<first stream id>``): a step's new messages to them travel as one dora message.
    receivers: dict[str, set[str]] = {}
    for name, d in nodes.items():
        for s in d["inputs"]:
            receivers.setdefault(s, set()).add(name)
    out: dict[str, Any] = {}
    for name, d in nodes.items():
        groups: dict[tuple[str, ...], list[str]] = {}
        for s in sorted(d["outputs"]):
            groups.setdefault(tuple(sorted(receivers[s])), []).append(s)
        out[name] = {
            "flows": d["flows"],
            "machine": d["machine"],
            "bundles": {f"d{ss[0]}": ss for ss in sorted(groups.values())},
            "outputs": sorted(d["outputs"]),
            "inputs": sorted(d["inputs"]),
            "wm_from": sorted(d["wm_from"]),
            "events_to": {k: sorted(v) for k, v in sorted(d["events_to"].items())},
            "events_from": sorted(d["events_from"]),
        }
    return {"streams": sid, "nodes": out}


def _producer_node(stream_id: str, sid: dict[str, str], node_of: dict[str, str]) -> str:
    name = next(s for s, i in sid.items() if i == stream_id)
    return node_of[name.rpartition(".")[0]]


def _bundle_of(
    stream_id: str, wired: dict[str, Any], node_of: dict[str, str], sid: dict[str, str]
) -> str:
    """The dora output (bundle) that carries remote stream ``stream_id``."""
    bundles = wired["nodes"][_producer_node(stream_id, sid, node_of)]["bundles"]
    return next(b for b, ss in bundles.items() if stream_id in ss)


def dataflow_yaml(ir: GraphIR, dep: Deployment, wired: dict[str, Any], rundir: str) -> str:
    """The dora dataflow: one node per group; its inputs are the remote streams it
    consumes (``m<i>``), the watermarks (``w_<node>``) and events (``e_<node>``) of the
    nodes it depends on and every other node's faults (``f_<node>``)."""
    node_of = dep.node_of()
    sid = wired["streams"]
    env = {
        "PYTHONPATH": os.pathsep.join(p for p in sys.path if p),
        "PYTHONUNBUFFERED": "1",
        "RETRIEVER_DORA_CWD": os.getcwd(),
        "DORA_NODE_SHM_POOL_SIZE": str(dep.shm_pool_mb << 20),
        # A node's next(timeout) that times out is an eyre error inside dora; with
        # RUST_BACKTRACE=1 (kept for panics) each one captured and formatted a
        # backtrace: 75-90 ms the first time, then ~0.3 ms of CPU per timed-out wait
        # (docs/dora.md "Waiting").
        "RUST_LIB_BACKTRACE": "0",
    }
    lines = [
        f"# dora dataflow of pipeline {ir.name!r}, written by Retriever (docs/dora.md).",
        "# Node programs: python -m retriever._dora_node (RETRIEVER_DORA_RUNDIR, _NODE)",
        "nodes:",
    ]
    names = sorted(wired["nodes"])
    for name in names:
        d = wired["nodes"][name]
        lines.append(f"  - id: {name}")
        if d["machine"]:
            lines.append("    deploy:")
            lines.append(f"      machine: {json.dumps(d['machine'])}")
        lines.append(f"    path: {json.dumps(sys.executable)}")
        lines.append('    args: "-m retriever._dora_node"')
        lines.append("    env:")
        # The run directory and the node name by environment: a path may hold spaces.
        for k, v in {**env, "RETRIEVER_DORA_RUNDIR": rundir, "RETRIEVER_DORA_NODE": name}.items():
            lines.append(f"      {k}: {json.dumps(v)}")
        outputs = [*d["bundles"], "wm", "ev", "fault", "t0", "nack"]
        lines.append(f"    outputs: [{', '.join(outputs)}]")
        inputs: list[tuple[str, str, bool]] = []  # (id, source, lossless control input)
        for b in sorted({_bundle_of(s, wired, node_of, sid) for s in d["inputs"]}):
            inputs.append((b, f"{_producer_node(b[1:], sid, node_of)}/{b}", False))
        for p in d["wm_from"]:
            inputs.append((f"w_{p}", f"{p}/wm", True))
        for p in d["events_from"]:
            inputs.append((f"e_{p}", f"{p}/ev", True))
        for p in names:
            if p != name:
                inputs.append((f"f_{p}", f"{p}/fault", True))
        for c in names:  # consumers of this node's streams ask it to resend lost ones
            if c != name and set(wired["nodes"][c]["inputs"]) & set(d["outputs"]):
                inputs.append((f"n_{c}", f"{c}/nack", True))
        if name != names[0]:  # the first node announces the common start time
            inputs.append(("t0", f"{names[0]}/t0", True))
        lines.append("    inputs:")
        # dora's timer wakes the node's waits that have no timeout (_dora_node.WAKE);
        # a node drains its ticks at every poll, so a long queue never fills (a full
        # one would log each tick it discards)
        timer = f"dora/timer/millis/{WAKE_MS}"
        lines.append(f"      {WAKE}: {{source: {timer}, queue_size: {QUEUE_SIZE}}}")
        for k, v, control in inputs:
            # Data takes dora's direct zenoh path (shared memory for large arrays),
            # which can drop under load: a consumer asks for what is missing (nack).
            # Control messages take the daemon path, which does not drop
            # ("backpressure"); they are small.
            policy = ", queue_policy: backpressure" if control else ""
            lines.append(f"      {k}: {{source: {v}, queue_size: {QUEUE_SIZE}{policy}}}")
    return "\n".join(lines) + "\n"


# -- network guard ---------------------------------------------------------------------------


def routes_off_machine(
    route: str = "/proc/net/route", route6: str = "/proc/net/ipv6_route"
) -> bool:
    """Whether this network namespace has a default route through a real interface
    (IPv4 or IPv6): then multicast scouting could leave the machine. A namespace from
    ``unshare -n`` or :class:`~retriever._netns.NetnsPair` has none."""
    try:
        with open(route) as f:
            for line in f.read().splitlines()[1:]:
                cols = line.split()
                if (
                    len(cols) >= 8
                    and cols[0] != "lo"
                    and cols[1] == "00000000"
                    and cols[7] == "00000000"
                ):
                    return True
    except OSError:
        return True  # cannot tell: assume it can
    try:
        with open(route6) as f:
            for line in f.read().splitlines():
                cols = line.split()
                if len(cols) >= 10 and cols[9] != "lo" and cols[1] == "00":
                    return True
    except OSError:
        pass  # no IPv6
    return False


def _check_network(dep: Deployment) -> None:
    if dep.network == "host" or os.environ.get(NETWORK_ENV) == "host":
        return
    if routes_off_machine():
        raise ConfigError(
            "run: the dora backend scouts by UDP multicast and this network namespace routes "
            "off the machine; run it in a private one (retriever._netns.private_argv, or "
            '`unshare -n` with lo up), or allow it with network = "host" in the deployment '
            f"(or {NETWORK_ENV}=host) on a robot's own network"
        )


def _dora_cli() -> str:
    here = os.path.join(os.path.dirname(sys.executable), "dora")
    found = here if os.access(here, os.X_OK) else shutil.which("dora")
    if found is None:
        raise ConfigError(
            "run: the dora backend needs the dora CLI (pip install 'retriever[dora]', "
            "which installs dora-rs-cli)"
        )
    return found


# -- merge --------------------------------------------------------------------------------


def merge_parts(
    parts: list[str],
    out_path: str,
    ir: GraphIR,
    metadata: dict[str, str],
    options: dict[str, Any] | None,
) -> dict[str, Any]:
    """Merge the nodes' MCAP parts into one log of the usual format at ``out_path``.

    Step records, messages, drops and statistics are copied; a fault logged by several
    nodes (the one that latched it and mirrors of it) is kept once. A part cut short by
    a dead node is read up to its last complete record (it says so: ``truncated``).
    Returns {part: {"steps", "messages", "truncated"}} (or {"error": ...})."""
    from .log import LogWriter
    from .log import open as open_log_file

    info: dict[str, Any] = {}
    seen_faults: set[tuple[Any, ...]] = set()
    seen_msgs: set[tuple[str, int]] = set()
    opts = dict(options or {})
    shared = _shared_streams(parts)
    with LogWriter(out_path, ir_json=ir.to_json(), metadata=metadata, **opts) as w:
        for part in parts:
            name = os.path.basename(part)
            try:
                r = open_log_file(part)
            except (OSError, RetrieverError) as e:
                info[name] = {"error": f"{type(e).__name__}: {e}"}
                continue
            try:
                n_msgs = n_steps = 0
                for m, data in r.encoded_messages():
                    if m.stream in shared:
                        if (m.stream, m.seq) in seen_msgs:
                            continue  # a dead node's message, also logged by a consumer
                        seen_msgs.add((m.stream, m.seq))
                    w.message(m, m.wall_ns, full=m.logged, encoded=data)
                    n_msgs += 1
                for s in r.steps():
                    w.step(s)
                    n_steps += 1
                for f in r.faults():
                    k = (f.kind, f.source, f.tag, f.cause)
                    if k not in seen_faults:
                        seen_faults.add(k)
                        w.fault(f)
                for d in r.drops():
                    w.drop(d)
                for st in r.stats():
                    w.stats(st, 0)
                info[name] = {"steps": n_steps, "messages": n_msgs, "truncated": r.truncated}
            finally:
                r.close()
    return info


def _shared_streams(parts: list[str]) -> set[str]:
    """The streams several of ``parts`` log. A message is in two parts only on such a
    stream (a consumer logs what a producer that died had sent it:
    ``_dora_node._log_dead_inputs``): the merge checks only these for copies, so it
    keeps no set of every message of the run. A part that cannot be read is left out
    (the merge says why)."""
    from .log import open as open_log_file

    logged_by: Counter[str] = Counter()
    for part in parts:
        try:
            r = open_log_file(part)
        except (OSError, RetrieverError):
            continue
        try:
            logged_by.update(r.streams())
        finally:
            r.close()
    return {s for s, n in logged_by.items() if n > 1}


def _result_from_log(
    path: str, ir: GraphIR, seed: int, semantics: str, until: float, keep: str
) -> RunResult:
    """The run's result, read from its merged log; with ``keep`` other than "all",
    counts are made in one streaming pass and only the last N records stay."""
    from .log import open as open_log_file

    n = parse_keep(keep)
    counts: dict[str, dict[str, int]] | None = None
    streams: dict[str, list[Any]] = {}
    r = open_log_file(path)
    try:
        if n is None:
            records = list(r.steps())
            streams = {f"{f.name}.{o}": [] for f in ir.flows for o in f.outputs}
            for s in r.streams():
                streams[s] = list(r.messages(s))
        else:
            counts = {f.name: {"steps": 0, "skipped": 0, "late": 0, "faults": 0} for f in ir.flows}
            tail: deque[Any] = deque(maxlen=n)
            for rec in r.steps():
                c = counts[rec.flow]
                c["steps"] += 1
                c["skipped"] += rec.skipped is not None
                c["late"] += bool(rec.late)
                if n:
                    tail.append(rec)
            records = list(tail)
        faults = sorted(r.faults(), key=lambda f: (f.tag, f.source))
        drops = r.drops()
    finally:
        r.close()
    return RunResult(
        ir=ir,
        seed=seed,
        backend="dora",
        semantics=semantics,
        until=until,
        records=records,
        streams=streams,
        faults=faults,
        drops=drops,
        counts=counts,
        keep=keep,
    )


# -- the run ----------------------------------------------------------------------------------


class _Launch:
    """The dora process of one run, its bounded wait and the signal forwarding.
    ``stop_cmd``: how to stop the dataflow on a coordinator (distributed runs)."""

    def __init__(
        self,
        cmd: list[str],
        cwd: str,
        env: dict[str, str],
        out_path: str,
        stop_cmd: list[str] | None = None,
    ) -> None:
        self.out = open(out_path, "ab")  # noqa: SIM115 - closed in close()
        self.env, self.cwd, self.stop_cmd = env, cwd, stop_cmd
        self.proc = subprocess.Popen(
            cmd, cwd=cwd, env=env, stdout=self.out, stderr=subprocess.STDOUT, start_new_session=True
        )
        self.stopped_by: str | None = None

    def interrupt(self) -> None:
        """Ask dora to stop the dataflow (it sends every node STOP)."""
        with contextlib.suppress(ProcessLookupError):
            self.proc.send_signal(signal.SIGINT)
        if self.stop_cmd is not None:
            threading.Thread(target=self._stop_on_coordinator, daemon=True).start()

    def _stop_on_coordinator(self) -> None:
        assert self.stop_cmd is not None
        with contextlib.suppress(OSError, subprocess.TimeoutExpired):
            subprocess.run(
                self.stop_cmd,
                cwd=self.cwd,
                env=self.env,
                stdout=self.out,
                stderr=subprocess.STDOUT,
                timeout=20,
                check=False,
            )

    def wait(self, timeout_s: float) -> int | None:
        end = monotonic_ns() + round(timeout_s * 1e9)
        while monotonic_ns() < end:
            try:
                return self.proc.wait(timeout=0.05)
            except subprocess.TimeoutExpired:
                continue
        return None

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=5)

    def close(self) -> None:
        self.out.close()


def run_dora(
    pipe: Pipeline,
    ir: GraphIR,
    *,
    until: float,
    log: str | None,
    seed: int,
    events: list[tuple[float, str]] | None,
    semantics: str,
    on_error: str,
    log_options: dict[str, Any] | None,
    max_wait: float | None = None,
    clock: Clock | None = None,
    deploy: str | os.PathLike[str] | dict[str, Any] | None = None,
    keep: str = KEEP_DEFAULT,
) -> RunResult:
    """Backend entry point for ``backend="dora"`` (docs/dora.md). ``deploy``: the
    deployment (a TOML path or a dict; default: ``$RETRIEVER_DORA_DEPLOY``, else one
    node per flow on this machine). ``keep``: the records the result holds in memory
    (each node's engine streams its records to its log part; the result is read from
    the merged log)."""
    require("dora", what="the dora backend", extra="dora", error=ConfigError)  # type: ignore[arg-type]
    if clock is not None:
        raise ConfigError(
            "run: the dora backend runs on the OS clock of each machine; clock= is for trio"
        )
    if max_wait is not None and (
        isinstance(max_wait, bool) or not isinstance(max_wait, int | float) or not max_wait >= 0
    ):
        raise ConfigError(f"run: max_wait must be seconds >= 0, got {max_wait!r}")
    Engine(
        pipe, ir, until=until, seed=seed, semantics=semantics, on_error=on_error, on_event=_no_event
    )
    sched = validate_events(ir, events or [])
    for f in ir.flows:
        if f.args is None:
            raise ConfigError(
                f"run: flow {f.name}: the dora backend rebuilds every flow in its node from the "
                "IR, but its constructor arguments are not JSON-serializable"
            )
        if "<locals>" in f.class_path:
            raise ConfigError(
                f"run: flow {f.name}: class {f.class_path} is defined inside a function; the "
                "dora backend imports it by path in each node: define it at module level"
            )
    if deploy is None:
        deploy = os.environ.get(DEPLOY_ENV) or None
    dep = load_deployment(deploy, ir)
    _check_network(dep)
    dora = _dora_cli()

    own_dir = log is None
    if log is None:
        rundir = tempfile.mkdtemp(prefix="retriever-dora-")
        merged = os.path.join(rundir, "run.mcap")
    else:
        merged = os.path.abspath(log)
        rundir = merged + ".dora"
        if os.path.isdir(rundir):
            shutil.rmtree(rundir)
        os.makedirs(rundir)
    failed = False
    try:
        return _launch(
            pipe,
            ir,
            dep,
            dora,
            rundir,
            merged,
            own_dir,
            until=until,
            seed=seed,
            events=sched,
            semantics=semantics,
            on_error=on_error,
            log_options=log_options,
            max_wait=max_wait,
            keep=keep,
        )
    except DoraNodeError:
        failed = True  # keep the run directory: the message points into it
        raise
    finally:
        if own_dir and not failed:
            shutil.rmtree(rundir, ignore_errors=True)


def _no_event(key: int, name: str) -> None:
    return None


def _launch(
    pipe: Pipeline,
    ir: GraphIR,
    dep: Deployment,
    dora: str,
    rundir: str,
    merged: str,
    own_dir: bool,
    *,
    until: float,
    seed: int,
    events: list[tuple[int, str]],
    semantics: str,
    on_error: str,
    log_options: dict[str, Any] | None,
    max_wait: float | None,
    keep: str,
) -> RunResult:
    ir = ir.with_log_dir(os.path.dirname(merged))
    wired = wiring(ir, dep)
    with open(os.path.join(rundir, "ir.json"), "w") as f:
        f.write(ir.to_json())
    yml = os.path.join(rundir, "dataflow.yml")
    with open(yml, "w") as f:
        f.write(dataflow_yaml(ir, dep, wired, rundir))
    start_wall = wall_ns() + round(dep.start_delay * 1e9)
    run = {
        "pipeline": ir.name,
        "log": merged,
        "until": float(until),
        "seed": seed,
        "semantics": semantics,
        "on_error": on_error,
        "events": events,
        "max_wait": max_wait,
        "start_wall_ns": start_wall,
        "lost_after": dep.lost_after,
        "log_options": {
            k: v for k, v in (log_options or {}).items() if isinstance(v, int | float | str | bool)
        },
        "wiring": wired,
    }
    with open(os.path.join(rundir, "run.json"), "w") as f:
        json.dump(run, f, indent=1)
    home = os.path.join(rundir, "home")
    os.makedirs(home, exist_ok=True)
    env = dict(os.environ)
    env["HOME"] = home  # dora keeps its state under ~/.config/dora
    env.setdefault("DORA_LOG_LEVEL", "warn")
    stop_cmd = None
    if dep.distributed:
        flow_name = f"retriever-{os.getpid()}-{wall_ns() % 10**9}"
        coord = [
            "--coordinator-addr",
            str(dep.coordinator),
            "--coordinator-port",
            str(dep.coordinator_port),
        ]
        cmd = [dora, "start", yml, "--attach", *coord, "--name", flow_name]
        stop_cmd = [dora, "stop", flow_name, *coord, "--grace-duration", "3s"]
    else:
        cmd = [dora, "run", yml]
    launch = _Launch(cmd, rundir, env, os.path.join(rundir, "dora.log"), stop_cmd)
    previous: dict[int, Any] = {}
    main = threading.current_thread() is threading.main_thread()

    def on_signal(signum: int, frame: Any) -> None:
        if launch.stopped_by is None:
            launch.stopped_by = signal.Signals(signum).name
        launch.interrupt()

    try:
        if main:
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, on_signal)
        budget = dep.start_delay + float(until) + dep.grace
        rc = launch.wait(budget)
        if rc is None and launch.stopped_by is None:
            launch.stopped_by = None  # the budget ran out: a node or machine is gone
        if rc is None:  # the dataflow outlived its budget: stop it, then end it
            launch.interrupt()
            rc = launch.wait(10.0)
            if rc is None:
                launch.kill()
                rc = launch.proc.returncode
    finally:
        if launch.proc.poll() is None:
            launch.kill()
        launch.close()
        for signum, h in previous.items():
            signal.signal(signum, h)
    nodes = sorted(wired["nodes"])
    status: dict[str, Any] = {}
    for n in nodes:
        p = os.path.join(rundir, f"{n}.status.json")
        try:
            with open(p) as f:
                status[n] = json.load(f)
        except (OSError, ValueError):
            status[n] = {"ended": "died"}  # no status written: the node process died
    parts = [
        os.path.join(rundir, f"{n}.mcap")
        for n in nodes
        if os.path.exists(os.path.join(rundir, f"{n}.mcap"))
    ]
    metadata = {
        "seed": str(seed),
        "semantics": semantics,
        "backend": "dora",
        "until": repr(float(until)),
        "dora_nodes": json.dumps({n: wired["nodes"][n]["flows"] for n in nodes}),
    }
    merge = merge_parts(parts, merged, ir, metadata, log_options)
    errors = [(n, s["error"]) for n, s in status.items() if s.get("error")]
    if errors:
        n, err = errors[0]
        raise DoraNodeError(
            f"dora node {n}: {err} (log: {merged}; dora output: {os.path.join(rundir, 'dora.log')})"
        )
    res = _result_from_log(merged, ir, seed, semantics, until, keep)
    res.log_path = None if own_dir else merged
    stopped = launch.stopped_by or next(
        (s["stopped_by"] for s in status.values() if s.get("stopped_by")), None
    )
    res.stats = {
        "dora_exit": rc,
        "nodes": status,
        "parts": merge,
        "run_dir": None if own_dir else rundir,
    }
    if stopped:
        res.stats["stopped_by"] = stopped
    return res


# -- a cluster of daemons for tests and experiments -------------------------------------------


class DoraCluster:
    """A dora coordinator and one daemon per machine, started inside network namespaces
    (``argv_in(i, argv)`` wraps a command for machine i, e.g. ``NetnsPair.argv``).
    The coordinator runs on machine 0 and binds ``addrs[0]``; daemon i is
    ``--machine-id machines[i]`` and listens for zenoh on ``addrs[i]:5456`` with
    multicast scouting off. :meth:`close` ends every process it started."""

    def __init__(
        self,
        argv_in: Any,
        addrs: tuple[str, ...],
        machines: tuple[str, ...],
        home: str,
        *,
        timeout: float = 30.0,
    ) -> None:
        self.dora = _dora_cli()
        self.addrs, self.machines = addrs, machines
        self.env = dict(os.environ, HOME=home)
        self.home = home
        os.makedirs(home, exist_ok=True)
        self.out = open(os.path.join(home, "cluster.log"), "ab")  # noqa: SIM115 - close()
        self.procs: list[subprocess.Popen[bytes]] = []
        self.daemons: list[subprocess.Popen[bytes]] = []
        self._argv_in = argv_in
        try:
            self._start(
                argv_in(
                    0,
                    [
                        self.dora,
                        "coordinator",
                        "--interface",
                        addrs[0],
                        "--store",
                        "memory",
                        "--quiet",
                    ],
                )
            )
            for i, (addr, machine) in enumerate(zip(addrs, machines, strict=True)):
                p = self._start(
                    argv_in(
                        i,
                        [
                            self.dora,
                            "daemon",
                            "--machine-id",
                            machine,
                            "--coordinator-addr",
                            addrs[0],
                            "--zenoh-no-multicast",
                            "--zenoh-listen",
                            f"{addr}:5456",
                        ],
                    )
                )
                self.daemons.append(p)
            self._wait_ready(timeout)
        except BaseException:
            self.close()
            raise

    def _start(self, argv: list[str]) -> subprocess.Popen[bytes]:
        p = subprocess.Popen(
            argv,
            cwd=self.home,  # daemons keep their nodes' working directories under it
            env=self.env,
            stdout=self.out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.procs.append(p)
        return p

    def _wait_ready(self, timeout: float) -> None:
        end = monotonic_ns() + round(timeout * 1e9)
        status = ""
        while monotonic_ns() < end:
            out = subprocess.run(
                self._argv_in(
                    0, [self.dora, "cluster", "status", "--coordinator-addr", self.addrs[0]]
                ),
                env=self.env,
                capture_output=True,
                text=True,
                timeout=20,
                check=False,
            )
            status = out.stdout
            lines = status.splitlines()
            if all(any(ln.startswith(f"{m}-") for ln in lines) for m in self.machines):
                return
            for p in self.procs:
                if p.poll() is not None:
                    raise ConfigError(f"dora cluster: {p.args!r} exited with {p.returncode}")
            sleep_until_ns(monotonic_ns() + 200_000_000)
        raise ConfigError(f"dora cluster: daemons not registered in {timeout} s: {status!r}")

    def kill_daemon(self, i: int) -> None:
        """SIGKILL machine i's daemon (its machine "disappears")."""
        p = self.daemons[i]
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=10)

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(self.procs):
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
        self.procs.clear()
        self.out.close()

    def __enter__(self) -> DoraCluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
