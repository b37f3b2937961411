"""The canonical wiring on dora: the sim's trace, an exactly replayable merged log."""

from __future__ import annotations

import subprocess
import sys

from .conftest import ROOT, env, run_private, scenario


def test_canonical_on_dora_one_node_per_flow_gives_the_sim_trace(tmp_path) -> None:
    r = scenario("canonical", str(tmp_path), "3")
    assert r["nodes"] == sorted(
        [
            "camera_source",
            "vla_skill_flow",
            "controller_flow",
            "belief_memory_flow",
            "vlm_plan_flow",
            "exec_monitor_flow",
            "teleop_flow",
        ]
    )
    assert r["late"] == 0
    assert r["same"], r["diff"]
    assert r["steps"] > 700
    assert r["divergences"] == 0 and r["replay_steps"] > 600
    assert r["yaml"]  # the dataflow is kept next to the log
    info = subprocess.run(
        [sys.executable, "-m", "retriever._cli", "log", "info", r["log"]],
        capture_output=True,
        text=True,
        env=env(),
        cwd=ROOT,
        timeout=60,
        check=False,
    )
    assert info.returncode == 0, info.stderr
    assert "backend dora" in info.stdout
    assert "controller_flow     200 Hz                600" in info.stdout


def test_retriever_run_backend_dora_with_grouped_nodes(tmp_path) -> None:
    log = tmp_path / "run.mcap"
    done = run_private(
        [
            sys.executable,
            "-m",
            "retriever._cli",
            "run",
            "deploy/agents/canonical.py",
            "--backend",
            "dora",
            "--deploy",
            "deploy/dora/canonical.toml",
            "--until",
            "1.5",
            "--log",
            str(log),
        ],
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.startswith("Agent: ")
    assert "(backend=dora, seed=0)" in done.stdout.splitlines()[0]
    rep = subprocess.run(
        [sys.executable, "-m", "retriever._cli", "replay", str(log)],
        capture_output=True,
        text=True,
        env=env(),
        cwd=ROOT,
        timeout=60,
        check=False,
    )
    assert rep.returncode == 0, rep.stdout + rep.stderr
    assert "0 divergences" in rep.stdout
    nodes = (tmp_path / "run.mcap.dora" / "dataflow.yml").read_text()
    assert "id: perception" in nodes and "id: cognition" in nodes and "id: control" in nodes


def test_dora_refuses_a_namespace_that_routes_off_the_machine(monkeypatch) -> None:
    import pytest

    import retriever
    from retriever import _dora
    from retriever._program import load_module

    monkeypatch.setattr(_dora, "routes_off_machine", lambda: True)
    monkeypatch.delenv("RETRIEVER_DORA_NETWORK", raising=False)
    pipe = load_module(f"{ROOT}/deploy/agents/canonical.py").build()
    with pytest.raises(retriever.ConfigError, match="scouts by UDP multicast"):
        pipe.run(backend="dora", until=0.1)  # refused before any dora process starts


def test_default_routes_are_what_counts_as_off_the_machine(tmp_path) -> None:
    from retriever._dora import routes_off_machine

    head = "Iface\tDestination\tGateway\tFlags\tRefCnt\tUse\tMetric\tMask\tMTU\tWindow\tIRTT\n"
    host = tmp_path / "route"
    host.write_text(head + "eth0\t00000000\t010200C0\t0003\t0\t0\t0\t00000000\t0\t0\t0\n")
    veth = tmp_path / "route_veth"
    veth.write_text(head + "v0\t004DE70A\t00000000\t0001\t0\t0\t0\t00FFFFFF\t0\t0\t0\n")
    lo6 = tmp_path / "ipv6"
    lo6.write_text(
        "00000000000000000000000000000000 00 00000000000000000000000000000000 00 "
        "00000000000000000000000000000000 ffffffff 00000001 00000000 00200200       lo\n"
    )
    eth6 = tmp_path / "ipv6_eth"
    eth6.write_text(
        "00000000000000000000000000000000 00 00000000000000000000000000000000 00 "
        "fd000000000000000000000000000001 00000400 00000003 00000000 00000003     eth0\n"
    )
    assert routes_off_machine(str(host), str(lo6))
    assert not routes_off_machine(str(veth), str(lo6))
    assert routes_off_machine(str(veth), str(eth6))
    assert not routes_off_machine(str(veth), str(tmp_path / "absent"))
