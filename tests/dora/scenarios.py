"""Programs the dora tests run in a private network namespace (never in the host's):
``python tests/dora/scenarios.py NAME OUTDIR [ARGS...]`` prints one JSON line.

Each scenario runs a real dora dataflow through ``pipe.run(backend="dora")`` and
reports what the test asserts on; the flows used are in ``dora_flows.py``.
"""

from __future__ import annotations

import json
import os
import sys
from typing import Any

from retriever import replay
from retriever._program import load_module

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
canonical = load_module(os.path.join(ROOT, "deploy/agents/canonical.py"))


def _trace(res: Any) -> list[Any]:
    return [r.trace_key() for r in res.steps()]


def _first_diff(a: list[Any], b: list[Any]) -> Any:
    for x, y in zip(a, b, strict=False):
        if x != y:
            return [repr(x), repr(y)]
    return None if len(a) == len(b) else f"lengths {len(a)} != {len(b)}"


def canonical_run(out: str, until: str = "3", deploy: str = "") -> dict[str, Any]:
    log = os.path.join(out, "canonical.mcap")
    events = [(1.2, "teleop_event")]
    kw: dict[str, Any] = {"until": float(until), "seed": 4, "events": events}
    res = _run_dora(canonical.build(), log, deploy, **kw)
    sim = canonical.build().run(**kw)
    rep = replay(log, canonical.build())
    return {
        "same": _trace(res) == _trace(sim),
        "diff": _first_diff(_trace(res), _trace(sim)),
        "steps": len(_trace(res)),
        "late": sum(1 for r in res.steps() if r.late),
        "replay_steps": rep.steps,
        "divergences": len(rep.divergences),
        "log": log,
        "nodes": sorted(res.stats["nodes"]),
        "yaml": os.path.exists(log + ".dora/dataflow.yml"),
    }


def _run_dora(pipe: Any, log: str, deploy: str, **kw: Any) -> Any:
    if deploy:
        os.environ["RETRIEVER_DORA_DEPLOY"] = deploy
    return pipe.run(backend="dora", log=log, max_wait=1.0, **kw)


SCENARIOS = {"canonical": canonical_run}

if __name__ == "__main__":
    name, outdir, *rest = sys.argv[1:]
    print(json.dumps(SCENARIOS[name](outdir, *rest)))
