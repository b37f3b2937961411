"""The deployment description and the dataflow it becomes (no dora process here)."""

from __future__ import annotations

import pytest

from retriever import ConfigError
from retriever._dora import dataflow_yaml, load_deployment, wiring
from retriever._program import load_module

from .conftest import ROOT

canonical = load_module(f"{ROOT}/deploy/agents/canonical.py")


def _ir():
    return canonical.build().compile()


def test_without_a_deployment_every_flow_is_a_node_on_this_machine() -> None:
    dep = load_deployment(None, _ir())
    assert [n.name for n in dep.nodes] == sorted(f.name for f in _ir().flows)
    assert all(n.flows == (n.name,) for n in dep.nodes)
    assert not dep.distributed and dep.network == "private"


def test_the_canonical_deployment_file_groups_three_nodes() -> None:
    dep = load_deployment(f"{ROOT}/deploy/dora/canonical.toml", _ir())
    assert {n.name: n.flows for n in dep.nodes} == {
        "cognition": ("belief_memory_flow", "exec_monitor_flow", "teleop_flow",
                      "vla_skill_flow", "vlm_plan_flow"),
        "control": ("controller_flow",),
        "perception": ("camera_source",),
    }  # fmt: skip


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"nodez": []}, "unknown key(s) nodez"),
        ({"nodes": [{"name": "a", "flows": ["nope"]}]}, "node a: no flow 'nope'"),
        (
            {
                "nodes": [
                    {"name": "a", "flows": ["teleop_flow"]},
                    {"name": "b", "flows": ["teleop_flow"]},
                ]
            },
            "flow 'teleop_flow' is in nodes a and b",
        ),
        ({"nodes": [{"name": "a b", "flows": ["teleop_flow"]}]}, "name must match"),
        ({"nodes": [{"name": "a", "flows": []}]}, "node a: flows must be a non-empty list"),
        ({"network": "lan"}, "network must be 'private' or 'host'"),
        ({"start_delay": -1}, "start_delay must be seconds >= 0"),
        ({"shm_pool_mb": 0}, "shm_pool_mb must be an integer"),
    ],
)
def test_bad_deployments_name_the_culprit(table: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_deployment({"dora": table}, _ir())


def test_a_machine_makes_the_run_distributed_and_the_dataflow_says_where() -> None:
    ir = _ir()
    dep = load_deployment(
        {"nodes": [{"name": "robot", "flows": ["camera_source", "controller_flow"],
                    "machine": "robot-pc"}]},
        ir,
    )  # fmt: skip
    assert dep.distributed and dep.coordinator == "127.0.0.1"
    wired = wiring(ir, dep)
    yml = dataflow_yaml(ir, dep, wired, "/tmp/run dir")
    robot = yml[yml.index("  - id: robot") :]
    assert robot.splitlines()[1:3] == ["    deploy:", '      machine: "robot-pc"']
    assert 'RETRIEVER_DORA_RUNDIR: "/tmp/run dir"' in yml
    # The controller's chunks come from vla_skill_flow's node: data on the direct path,
    # its watermarks on the lossless daemon path.
    vla = wired["streams"]["vla_skill_flow.out"]
    assert wired["nodes"]["vla_skill_flow"]["bundles"][f"d{vla}"] == [vla]
    assert f"d{vla}: {{source: vla_skill_flow/d{vla}, queue_size: 100000}}" in robot
    assert (
        "w_vla_skill_flow: {source: vla_skill_flow/wm, queue_size: 100000, "
        "queue_policy: backpressure}" in robot
    )
    # Every node hears dora's timer, so its far waits need no timeout (docs/dora.md).
    assert yml.count("      wake: {source: dora/timer/millis/10, queue_size: 100000}") == len(
        wired["nodes"]
    )
    # The camera's frames go to the other nodes that read them.
    cam = wired["streams"]["camera_source.out"]
    assert wired["nodes"]["robot"]["outputs"] == [cam]
    assert wired["nodes"]["robot"]["bundles"] == {f"d{cam}": [cam]}


def test_streams_with_the_same_receivers_share_one_dora_output() -> None:
    from retriever import Flow, Latest, Pipeline, Rate, Source

    class Pair(Source):
        outputs = ("a", "b", "c")

        def step(self, inp: object) -> dict[str, int]:
            return {"a": 1, "b": 2, "c": 3}

    class Use(Flow):
        def step(self, inp: object) -> None:
            return None

    src = Pair(name="src") @ Rate(hz=10)
    u1, u2 = Use(name="u1") @ Rate(hz=10), Use(name="u2") @ Rate(hz=10)
    with Pipeline("bundles") as pipe:
        src["a"].then(u1, sync=Latest(), port="a")
        src["b"].then(u1, sync=Latest(), port="b")
        src["c"].then(u2, sync=Latest(), port="c")
    ir = pipe.compile()
    wired = wiring(ir, load_deployment(None, ir))
    sid = wired["streams"]
    a, b, c = sid["src.a"], sid["src.b"], sid["src.c"]
    assert wired["nodes"]["src"]["bundles"] == {f"d{a}": [a, b], f"d{c}": [c]}
    yml = dataflow_yaml(ir, load_deployment(None, ir), wired, "/tmp/run")
    u1_part = yml[yml.index("  - id: u1") : yml.index("  - id: u2")]
    assert f"d{a}: {{source: src/d{a}, queue_size: 100000}}" in u1_part
    assert f"d{c}:" not in u1_part


def test_the_two_machine_example_names_both_machines() -> None:
    dep = load_deployment(f"{ROOT}/deploy/dora/two_machines.toml", _ir())
    assert {n.name: n.machine for n in dep.nodes} == {"gpu": "gpu-host", "robot": "robot-pc"}
    assert dep.coordinator == "10.0.0.1" and dep.network == "host" and dep.distributed
