"""Layering (docs/design.md §1): the core imports nothing from drivers/robots/sim and no
hardware SDK; agents never import sim; every public name is exported once."""

from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

import retriever

ROOT = pathlib.Path(__file__).resolve().parents[2]
SDKS = (
    "can",
    "dynamixel_sdk",
    "rtde_control",
    "rtde_receive",
    "mujoco",
    "serial",
    "dora",
    "trio",
    "mcap",
)

BLOCKER = """
import sys, importlib.abc
BLOCKED = {blocked!r}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked SDK {{name}}")
        return None
sys.meta_path.insert(0, Block())
"""


def test_import_retriever_loads_no_hardware_sdk() -> None:
    code = (
        BLOCKER.format(blocked=SDKS)
        + "import retriever, retriever.log, retriever.drivers, retriever.sim, retriever.robots\n"
        + "import retriever.agents, retriever.agents.drawer, retriever.sim.drawer\n"
        + "import retriever._cli\n"
        + f"loaded = sorted(m for m in sys.modules if m.split('.')[0] in {SDKS!r})\n"
        + "assert not loaded, loaded\n"
        + "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def _imports(path: pathlib.Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:
                names.add(node.module)
            elif node.level and node.module:
                names.add("." * node.level + node.module)
    return names


def test_core_never_imports_drivers_robots_or_sim() -> None:
    bad = {}
    for py in (ROOT / "retriever").rglob("*.py"):
        hits = {
            n
            for n in _imports(py)
            if n.startswith(("retriever.drivers", "retriever.robots", "retriever.sim"))
            or n.split(".")[0] in ("drivers", "robots", "sim")
        }
        if hits:
            bad[str(py.relative_to(ROOT))] = sorted(hits)
    assert bad == {}


def test_agents_use_the_public_core_and_drivers_never_sim() -> None:
    # Agents get their world and camera from the program that wires them.
    bad = {}
    for py in (ROOT / "agents").rglob("*.py"):
        hits = {
            n
            for n in _imports(py)
            if n.startswith(("retriever.sim", "retriever.robots", "retriever._"))
            or n.split(".")[0] in ("sim", "robots", "drivers", "deploy")
        }
        if hits:
            bad[str(py.relative_to(ROOT))] = sorted(hits)
    assert bad == {}
    assert any((ROOT / "agents").rglob("_flows.py"))  # the rule has something to check


def test_os_clock_is_read_in_one_module_only() -> None:
    offenders = []
    for py in (ROOT / "retriever").rglob("*.py"):
        if py.name == "_osclock.py":
            continue
        src = py.read_text()
        for needle in (
            "time.time(",
            "time.monotonic(",
            "time.perf_counter(",
            "time.time_ns(",
            "datetime.now(",
        ):
            for i, line in enumerate(src.splitlines(), 1):
                if needle in line and "noqa: clock" not in line:
                    offenders.append(f"{py.relative_to(ROOT)}:{i}: {line.strip()}")
    assert offenders == []


def test_every_public_name_is_exported_once() -> None:
    names = retriever.__all__
    assert len(names) == len(set(names))
    for n in names:
        assert hasattr(retriever, n), n
    # the public API of docs/design.md §2
    for n in (
        "Flow",
        "Source",
        "Pipeline",
        "Rate",
        "Trigger",
        "Latest",
        "Window",
        "Queue",
        "ActionChunking",
        "ActionChunk",
        "ActionWindow",
        "GraphError",
        "replay",
    ):
        assert n in names
    # nothing private leaks
    assert not [n for n in names if n.startswith("_") and n != "__version__"]


# -- the step engine and its backends ---------------------------------------------------
# Backends are schedulers over the engine: each imports the engine, never another
# backend; the engine imports no backend; and no backend reaches into the engine's
# private names (what a backend may use is the engine's public surface).

BACKENDS = {
    "sim": {"_sim"},
    "live": {"_live", "_rtproc", "_realtime"},  # trio, the realtime thread and process
    "replay": {"_replay"},
    "dora": {"_dora", "_dora_node"},  # the launcher and the node program
}
ENGINE = {"_engine", "_simfast", "_edges", "_records", "_runtime", "_flow", "_sync"}
PKG = ROOT / "retriever"


def _core_imports(module: str) -> set[str]:
    tree = ast.parse((PKG / f"{module}.py").read_text())
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            found.add(node.module.split(".")[0])
        elif (
            isinstance(node, ast.ImportFrom)
            and node.module
            and node.module.startswith("retriever.")
        ):
            found.add(node.module.split(".")[1])
    return found


def _private_names(module: str) -> set[str]:
    """Private attributes and methods the module's classes define."""
    tree = ast.parse((PKG / f"{module}.py").read_text())
    names: set[str] = set()
    for cls in (n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)):
        for node in ast.walk(cls):
            name = None
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                name = node.name
            elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
                name = node.attr
            if name and name.startswith("_") and not name.startswith("__"):
                names.add(name)
    return names


def test_backends_import_the_engine_and_never_each_other() -> None:
    for backend, modules in BACKENDS.items():
        others = set().union(*(m for b, m in BACKENDS.items() if b != backend))
        for mod in modules:
            bad = _core_imports(mod) & others
            assert not bad, f"backend module {mod} imports another backend's {sorted(bad)}"
    assert "_engine" in _core_imports("_sim") and "_engine" in _core_imports("_live")


def test_the_engine_imports_no_backend() -> None:
    backend_modules = set().union(*BACKENDS.values())
    for mod in ENGINE:
        bad = _core_imports(mod) & backend_modules
        assert not bad, f"engine module {mod} imports backend module(s) {sorted(bad)}"


def test_no_backend_touches_the_engines_private_names() -> None:
    private = _private_names("_engine")
    assert {"_skip", "_build", "_log_bind"} <= private  # the scan sees them
    for mod in set().union(*BACKENDS.values()):
        tree = ast.parse((PKG / f"{mod}.py").read_text())
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and node.attr in private
                and ast.unparse(node.value) != "self"
            ):
                raise AssertionError(
                    f"{mod}.py:{node.lineno}: {ast.unparse(node)} uses a private name of "
                    "the step engine; use (or add) a public method of Engine"
                )
