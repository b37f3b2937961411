"""Robot definitions: TOML files read into frozen dataclasses (docs/design.md §8, STYLE 14-16).

A definition names the robot's joints, which driver drives each joint group and over
which hardware resource, the limits (position, velocity, effort, max step change),
the safe action and the simulation model::

    [robot]
    name = "arm6"
    rate_hz = 200                 # the control rate; the bus must sustain it
    sim_model = "arm6.xml"        # retriever.sim's models folder, or relative to this file

    [resources.bus]               # declared once, referenced by id
    kind = "serial"
    path = "/dev/ttyUSB0"

    [groups.arm]
    driver = "dynamixel"          # a name in the driver registry
    resource = "bus"
    safe_action = "hold"          # or "torque_off"
    baud_rate = 1_000_000         # ... and the driver family's own options

    [[groups.arm.joints]]
    name = "waist"                # the joint's name (and its MJCF joint, unless sim_joint)
    id = 1                        # ... the family's per-joint options
    model = "XL430-W250"
    position = [-2.6, 2.6]        # rad
    velocity = 4.0                # rad/s
    effort = 1.0                  # the driver's effort unit (A for Dynamixel)
    max_step = 0.1                # rad per command

Validation (:func:`validate`) is a pure function run before any hardware opens. It
reports every problem at once, each naming where (``groups.arm.joints.elbow.velocity``),
what was expected and found, and the fix: unknown keys (with a "did you mean"), wrong
types, a resource claimed twice, unknown drivers, limits outside what the joint's
device can do (the driver family's own checks against its model tables) and a rate
the bus cannot sustain. Nothing is read implicitly from ``~`` or the environment.
"""

from __future__ import annotations

import difflib
import math
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, TypeGuard

import numpy as np
from retriever.drivers import REQUIRED, Driver, Option, available_drivers, driver_class

from retriever import Clock, ConfigError, Diagnostic, JointLimits

__all__ = [
    "RESOURCE_KINDS",
    "BringupSettings",
    "Group",
    "Joint",
    "Resource",
    "Robot",
    "RobotDefinitionError",
    "builtin_robots",
    "load_robot",
    "parse_robot",
    "validate",
]

#: Resource kinds and the keys each takes.
RESOURCE_KINDS: Mapping[str, Mapping[str, Option]] = MappingProxyType(
    {
        "serial": {"path": Option(str, help="device path, e.g. /dev/ttyUSB0")},
        "can": {
            "interface": Option(str, help="python-can interface, e.g. socketcan"),
            "channel": Option(str, help="e.g. can0"),
            "bitrate": Option(int, 1_000_000, "bit/s"),
        },
        "network": {
            "host": Option(str, help="address of the device"),
            "port": Option(int, 0, "TCP port (0: the driver's default)"),
        },
    }
)

_ROBOT_KEYS = {
    "name": Option(str, help="the robot's name"),
    "description": Option(str, "", "one line for people"),
    "rate_hz": Option(float, help="control rate the drivers must sustain, Hz"),
    "sim_model": Option(str, "", "MJCF model for --sim"),
}
_TOP_KEYS = ("robot", "resources", "groups", "bringup")
_GROUP_KEYS = {
    "driver": Option(str, help="driver name (registry)"),
    "resource": Option(str, help="id of a [resources] entry"),
    "safe_action": Option(str, "hold", "what the driver does on a fault"),
    "on_violation": Option(
        str, "clamp", "clamp or fault on out-of-limit commands", ("clamp", "fault")
    ),
    "min_firmware": Option(int, 0, "lowest device firmware version accepted"),
    "joints": Option(list, help="[[groups.<name>.joints]] tables"),
}
_JOINT_KEYS = {
    "name": Option(str, help="joint name"),
    "position": Option(list, help="[lower, upper] rad"),
    "velocity": Option(float, None, "max |velocity|, rad/s"),
    "effort": Option(float, None, "max |effort|, the driver's effort unit"),
    "max_step": Option(float, None, "max change between two commands, rad"),
    "sim_joint": Option(str, "", "MJCF joint name (default: name)"),
}
_BRINGUP_KEYS = {
    "move": Option(float, 0.1, "how far bring-up moves each joint, rad"),
    "tolerance": Option(float, 0.03, "how close a move must land, rad"),
    "timeout": Option(float, 2.0, "how long a move may take, s"),
}


class RobotDefinitionError(ConfigError):
    """A robot definition is invalid; ``.diagnostics`` lists every problem."""

    def __init__(self, source: str, diagnostics: Sequence[Diagnostic]) -> None:
        self.source = source
        self.diagnostics = tuple(diagnostics)
        n = len(self.diagnostics)
        lines = "\n".join(f"  - {d}" for d in self.diagnostics)
        super().__init__(
            f"{n} problem{'s' if n != 1 else ''} in robot definition {source}:\n{lines}"
        )


# -- the values -------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Resource:
    """A hardware resource (a tty, a CAN channel, an address), declared once."""

    id: str
    kind: str
    options: Mapping[str, Any]

    def __getitem__(self, key: str) -> Any:
        return self.options[key]


@dataclass(frozen=True, kw_only=True)
class Joint:
    """One joint: limits in SI units and the driver family's per-joint options."""

    name: str
    lower: float
    upper: float
    velocity: float | None = None
    effort: float | None = None
    max_step: float | None = None
    sim_joint: str = ""
    options: Mapping[str, Any] = field(default_factory=dict)

    @property
    def mjcf_joint(self) -> str:
        return self.sim_joint or self.name


@dataclass(frozen=True, kw_only=True)
class Group:
    """Joints driven by one driver over one resource."""

    name: str
    driver: str
    resource: str
    safe_action: str
    on_violation: str
    min_firmware: int
    options: Mapping[str, Any]
    joints: tuple[Joint, ...]

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    def limits(self) -> JointLimits:
        js = self.joints

        def vec(attr: str) -> np.ndarray | None:
            vals = [getattr(j, attr) for j in js]
            if all(v is None for v in vals):
                return None
            return np.array([np.inf if v is None else v for v in vals], dtype=np.float64)

        return JointLimits(
            lower=np.array([j.lower for j in js]),
            upper=np.array([j.upper for j in js]),
            velocity=vec("velocity"),
            max_step=vec("max_step"),
        )

    def effort_limit(self) -> np.ndarray | None:
        vals = [j.effort for j in self.joints]
        if all(v is None for v in vals):
            return None
        return np.array([np.inf if v is None else v for v in vals], dtype=np.float64)

    def driver_class(self) -> type[Driver]:
        return driver_class(self.driver)


@dataclass(frozen=True, kw_only=True)
class BringupSettings:
    move: float = 0.1
    tolerance: float = 0.03
    timeout: float = 2.0


@dataclass(frozen=True, kw_only=True)
class Robot:
    """A validated robot definition. ``make_drivers()`` builds one driver per group
    (no I/O); ``ports`` overrides resources' paths (e.g. an emulator's pty)."""

    name: str
    description: str
    rate_hz: float
    sim_model: Path | None
    resources: Mapping[str, Resource]
    groups: tuple[Group, ...]
    bringup: BringupSettings
    source: str = "<string>"

    @property
    def joints(self) -> tuple[Joint, ...]:
        return tuple(j for g in self.groups for j in g.joints)

    def group(self, name: str) -> Group:
        for g in self.groups:
            if g.name == name:
                return g
        raise KeyError(f"robot {self.name} has no group {name!r}")

    def make_driver(
        self,
        group: Group,
        *,
        path: str | None = None,
        overrides: Mapping[str, Any] | None = None,
        clock: Clock | None = None,
    ) -> Driver:
        """The (unopened) driver of ``group``; ``path`` replaces its resource's path,
        ``overrides`` some of the group's driver options; ``clock`` its time source
        (default :data:`~retriever.OS_CLOCK`)."""
        res = self.resources[group.resource]
        options = dict(res.options)
        if path is not None:
            options["path"] = path
        driver = group.driver_class().from_definition(
            name=group.name,
            resource=options,
            options={**group.options, **(overrides or {})},
            joints=group.joint_names,
            joint_options=[j.options for j in group.joints],
            limits=group.limits(),
            effort_limit=group.effort_limit(),
            safe_action=group.safe_action,
            on_violation=group.on_violation,
            period=1.0 / self.rate_hz,
            clock=clock,
        )
        return driver

    def make_drivers(self, ports: Mapping[str, str] | None = None) -> dict[str, Driver]:
        """{group name: driver}, none opened. ``ports``: {resource id: path}."""
        ports = ports or {}
        return {g.name: self.make_driver(g, path=ports.get(g.resource)) for g in self.groups}


# -- loading ------------------------------------------------------------------------------


def builtin_robots() -> tuple[str, ...]:
    """Names of the definitions shipped in ``retriever.robots``."""
    return tuple(
        sorted(
            p.name.removesuffix(".toml")
            for p in resources.files(__package__).iterdir()
            if p.name.endswith(".toml")
        )
    )


def load_robot(robot: str | Path) -> Robot:
    """Read and validate a definition: a path to a ``.toml`` file, or the name of a
    shipped one (``"arm6"``). Raises :class:`RobotDefinitionError` listing every
    problem."""
    path = Path(robot)
    if not path.suffix and not path.exists():
        if str(robot) not in builtin_robots():
            close = difflib.get_close_matches(str(robot), builtin_robots(), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(
                f"no robot definition {str(robot)!r}{hint}: give a .toml path or one of "
                f"{', '.join(builtin_robots())}"
            )
        text = resources.files(__package__).joinpath(f"{robot}.toml").read_text()
        return parse_robot(text, source=f"{robot}.toml", base=None)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"cannot read robot definition {path}: {e}") from e
    return parse_robot(text, source=str(path), base=path.parent)


def parse_robot(text: str, *, source: str = "<string>", base: Path | None = None) -> Robot:
    """Parse and validate TOML text (``base``: folder for relative ``sim_model``)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RobotDefinitionError(source, [Diagnostic("toml", f"not valid TOML: {e}")]) from e
    problems = validate(data, base=base)
    if problems:
        raise RobotDefinitionError(source, problems)
    return _build(data, source=source, base=base)


# -- validation ---------------------------------------------------------------------------


def _suggest(key: str, allowed: Sequence[str]) -> str:
    close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


class _Checker:
    def __init__(self) -> None:
        self.out: list[Diagnostic] = []

    def add(self, where: str, message: str) -> None:
        self.out.append(Diagnostic(where, message))

    def table(self, where: str, value: Any) -> bool:
        if not isinstance(value, dict):
            self.add(where, f"expected a table, found {type(value).__name__} {value!r}")
            return False
        return True

    def keys(
        self,
        where: str,
        data: Mapping[str, Any],
        specs: Mapping[str, Option],
        *,
        unknown: bool = True,
    ) -> None:
        """Unknown keys (with a suggestion; ``unknown=False``: not checked, when the
        allowed keys are not known), missing required keys, wrong types, and numbers
        that are not finite (TOML's ``inf`` and ``nan``)."""
        allowed = list(specs)
        for key in data:
            if unknown and key not in specs:
                self.add(
                    f"{where}.{key}" if where else key,
                    f"unknown field {key!r}{_suggest(key, allowed)}; allowed: {', '.join(allowed)}",
                )
        for key, spec in specs.items():
            at = f"{where}.{key}" if where else key
            if key not in data:
                if spec.default is REQUIRED:
                    self.add(at, f"missing; expected {spec.type_name} ({spec.help})")
                continue
            if data[key] is None and spec.default is None:
                continue
            problem = spec.check(data[key])
            if problem is not None:
                self.add(at, problem)
            elif isinstance(data[key], float) and not math.isfinite(data[key]):
                self.add(at, f"expected a finite number, found {data[key]!r}")


def _sim_model_path(name: str, base: Path | None) -> Path:
    p = Path(name)
    if p.is_absolute():
        return p
    if base is not None and (base / p).exists():
        return base / p
    from retriever.sim import MODELS_DIR

    return MODELS_DIR / p


#: The most of a ``sim_model`` file the loader reads to check it is MJCF.
_MJCF_MAX_BYTES = 16 << 20


class _NoDoctype(ET.TreeBuilder):
    """Refuses a DOCTYPE (and so any ENTITY declaration): MJCF has none, and entity
    expansion is how a small XML file becomes a huge one."""

    def doctype(self, name: str, pubid: str | None, system: str | None) -> None:
        raise ValueError("a DOCTYPE declaration")


def _mjcf_problem(path: Path) -> str | None:
    """None if ``path`` is an XML file whose root element is ``<mujoco>``, else what it
    is instead. Reads at most :data:`_MJCF_MAX_BYTES`; runs nothing, expands no
    entities."""
    try:
        with path.open("rb") as f:
            data = f.read(_MJCF_MAX_BYTES + 1)
    except OSError as e:
        return f"cannot be read ({e.strerror or e})"
    if len(data) > _MJCF_MAX_BYTES:
        return f"is larger than {_MJCF_MAX_BYTES >> 20} MiB, too large for an MJCF model file"
    parser = ET.XMLParser(target=_NoDoctype())
    try:
        parser.feed(data)
        root = parser.close()
    except (ET.ParseError, LookupError) as e:  # LookupError: an unknown encoding
        return f"is not an XML file ({e})"
    except ValueError as e:
        return f"has {e}, which MJCF files do not have"
    if root.tag != "mujoco":
        return f"has root element <{root.tag}>, not <mujoco>"
    return None


def _number(v: Any) -> TypeGuard[float]:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def validate(data: Mapping[str, Any], *, base: Path | None = None) -> list[Diagnostic]:
    """Every problem in a parsed definition (pure: no hardware, no SDK), section by
    section in the file's order: the top-level tables, [robot], [bringup],
    [resources], then each group."""
    c = _Checker()
    for key in data:
        if key not in _TOP_KEYS:
            c.add(
                key,
                f"unknown table [{key}]{_suggest(key, _TOP_KEYS)}; allowed: {', '.join(_TOP_KEYS)}",
            )
    rate = _check_robot(c, data.get("robot"), base)
    _check_bringup(c, data.get("bringup", {}))
    res_data = data.get("resources", {})
    resources_ok = _check_resources(c, res_data)
    groups = data.get("groups")
    if groups is None:
        c.add("groups", "missing; add at least one [groups.<name>] table")
        return c.out
    if not c.table("groups", groups):
        return c.out
    claimed: dict[str, str] = {}  # resource id -> the group that uses it
    joint_names: dict[str, str] = {}  # joint name -> its group
    drivers = available_drivers()
    for gname, g in groups.items():
        gw = f"groups.{gname}"
        if not c.table(gw, g):
            continue
        cls = _check_group_keys(c, gw, g, drivers)
        rid = g.get("resource")
        if isinstance(rid, str):
            driver = (g.get("driver"), cls)
            _check_group_resource(c, gw, gname, rid, driver, res_data, resources_ok, claimed)
        ok_joints = _check_joints(c, gw, gname, g, cls, joint_names)
        if cls is not None and ok_joints:  # check what can be checked
            resource = res_data.get(rid) if isinstance(rid, str) else None
            if not (isinstance(resource, dict) and resources_ok.get(str(rid))):
                resource = None
            _family_checks(c, gw, cls, g, ok_joints, rate, resource)
    return c.out


def _check_robot(c: _Checker, robot: Any, base: Path | None) -> float | None:
    """The [robot] table; returns its rate when that is valid."""
    rate: float | None = None
    if robot is None:
        c.add("robot", "missing; add a [robot] table with name and rate_hz")
        return rate
    if not c.table("robot", robot):
        return rate
    c.keys("robot", robot, _ROBOT_KEYS)
    r = robot.get("rate_hz")
    if _number(r):
        if r <= 0:
            c.add("robot.rate_hz", f"expected a rate > 0 Hz, found {r}")
        else:
            rate = float(r)
    sim = robot.get("sim_model")
    if isinstance(sim, str) and sim:
        sim_path = _sim_model_path(sim, base)
        if not sim_path.exists():
            c.add(
                "robot.sim_model",
                f"file {sim!r} not found (looked next to the definition "
                "and in retriever.sim's models folder)",
            )
        elif (problem := _mjcf_problem(sim_path)) is not None:
            c.add(
                "robot.sim_model",
                f"expected an MJCF model (an XML file with a <mujoco> root element), "
                f"but {sim_path} {problem}; name the robot's MuJoCo model file",
            )
    return rate


def _check_bringup(c: _Checker, bringup: Any) -> None:
    """The [bringup] table: known keys, positive values, a tolerance below the move."""
    if not c.table("bringup", bringup):
        return
    c.keys("bringup", bringup, _BRINGUP_KEYS)
    for k in _BRINGUP_KEYS:
        v = bringup.get(k)
        if _number(v) and v <= 0:
            c.add(f"bringup.{k}", f"expected a value > 0, found {v}")
    move, tol = bringup.get("move", 0.1), bringup.get("tolerance", 0.03)
    if _number(move) and _number(tol) and 0 < move <= tol:
        c.add(
            "bringup.tolerance",
            f"{tol} rad is not below move {move} rad: a joint that does not move at all "
            "would pass; use a tolerance smaller than the move",
        )


def _check_resources(c: _Checker, res_data: Any) -> dict[str, str]:
    """The [resources.*] tables; returns {id: kind} of those with a known kind (each
    device declared once)."""
    resources_ok: dict[str, str] = {}
    if not c.table("resources", res_data):
        return resources_ok
    claims: dict[tuple[str, Any], str] = {}
    for rid, r in res_data.items():
        where = f"resources.{rid}"
        if not c.table(where, r):
            continue
        kind = r.get("kind")
        if kind not in RESOURCE_KINDS:
            c.add(
                f"{where}.kind",
                f"expected one of {', '.join(map(repr, RESOURCE_KINDS))}, "
                f"found {kind!r}{_suggest(str(kind), list(RESOURCE_KINDS))}",
            )
            continue
        c.keys(where, r, {"kind": Option(str), **RESOURCE_KINDS[kind]})
        _check_resource_numbers(c, where, r)
        resources_ok[rid] = kind
        ident = (kind, r.get("path") or (r.get("channel"), r.get("host"), r.get("port")))
        if ident in claims:
            c.add(
                where,
                f"the same device as resources.{claims[ident]} ({ident[1]!r}); a "
                "hardware resource is declared once and referenced by id",
            )
        claims.setdefault(ident, rid)
    return resources_ok


def _check_group_keys(
    c: _Checker, gw: str, g: Mapping[str, Any], drivers: Sequence[str]
) -> type[Driver] | None:
    """A group's driver and its keys (the driver's own options included); returns the
    driver class when it is known."""
    dname = g.get("driver")
    cls: type[Driver] | None = None
    group_specs = dict(_GROUP_KEYS)
    if "driver" not in g:
        group_specs["driver"] = Option(str, "")  # reported here, not by keys()
        c.add(
            f"{gw}.driver",
            f"missing; expected the name of a registered driver "
            f"({', '.join(drivers)}){_guess_driver(g, drivers)}",
        )
    elif isinstance(dname, str):
        if dname in drivers:
            cls = driver_class(dname)
        else:
            c.add(
                f"{gw}.driver",
                f"unknown driver {dname!r}{_suggest(dname, drivers)}; "
                f"registered: {', '.join(drivers)}",
            )
    if cls is not None:
        group_specs |= cls.group_options
        group_specs["safe_action"] = Option(str, "hold", "", tuple(cls.safe_actions))
    # Without a known driver its options cannot be told from typos: the one error
    # is the driver, not a line for each of its options.
    c.keys(gw, g, group_specs, unknown=cls is not None)
    mf = g.get("min_firmware")
    if _number(mf) and mf < 0:
        c.add(f"{gw}.min_firmware", f"expected a version >= 0, found {mf}")
    return cls


def _check_group_resource(
    c: _Checker,
    gw: str,
    gname: str,
    rid: str,
    driver: tuple[Any, type[Driver] | None],
    res_data: Mapping[str, Any],
    resources_ok: Mapping[str, str],
    claimed: dict[str, str],
) -> None:
    """The resource a group names: declared, not claimed by another group, of the
    kind its driver (name, class if known) needs."""
    dname, cls = driver
    if rid not in resources_ok and rid not in res_data:
        c.add(
            f"{gw}.resource",
            f"no resource {rid!r}{_suggest(rid, list(res_data))}; "
            f"declare it under [resources.{rid}]",
        )
    elif rid in claimed:
        c.add(
            f"{gw}.resource",
            f"resource {rid!r} is already claimed by group "
            f"{claimed[rid]}; two drivers cannot share one device — give each its own "
            "resource",
        )
    elif cls is not None and resources_ok.get(rid) not in (None, cls.resource_kind):
        c.add(
            f"{gw}.resource",
            f"driver {dname!r} needs a {cls.resource_kind!r} "
            f"resource, {rid!r} is {resources_ok[rid]!r}",
        )
    claimed.setdefault(rid, gname)


def _check_joints(
    c: _Checker,
    gw: str,
    gname: str,
    g: Mapping[str, Any],
    cls: type[Driver] | None,
    joint_names: dict[str, str],
) -> list[dict[str, Any]]:
    """A group's [[joints]]: tables with unique names, known keys and sane limits;
    returns the joints without a problem (what the driver's own checks can use)."""
    joints = g.get("joints")
    if not isinstance(joints, list) or not joints:
        if "joints" in g:
            c.add(f"{gw}.joints", "expected [[groups.<name>.joints]] tables")
        return []
    joint_specs = dict(_JOINT_KEYS)
    if cls is not None:
        joint_specs |= cls.joint_options
    ok_joints: list[dict[str, Any]] = []
    for i, j in enumerate(joints):
        jw = f"{gw}.joints[{i}]"
        if not c.table(jw, j):
            continue
        if isinstance(j.get("name"), str):
            jw = f"{gw}.joints.{j['name']}"
            if j["name"] in joint_names:
                c.add(
                    f"{jw}.name",
                    f"joint {j['name']!r} is already defined in group "
                    f"{joint_names[j['name']]}; joint names are unique in a robot",
                )
            joint_names.setdefault(j["name"], gname)
        n0 = len(c.out)
        c.keys(jw, j, joint_specs, unknown=cls is not None)
        _check_limits(c, jw, j)
        if len(c.out) == n0:
            ok_joints.append(j)
    return ok_joints


def _guess_driver(g: Mapping[str, Any], drivers: Sequence[str]) -> str:
    """ " (did you mean driver = 'x'?)" when the group's other keys are x's options."""
    keys = set(g)
    for j in g.get("joints", ()) if isinstance(g.get("joints"), list) else ():
        if isinstance(j, dict):
            keys |= set(j)
    keys -= set(_GROUP_KEYS) | set(_JOINT_KEYS)
    best, score = "", 0
    for name in drivers:
        cls = driver_class(name)
        n = len(keys & (set(cls.group_options) | set(cls.joint_options)))
        if n > score:
            best, score = name, n
    return f" (did you mean driver = {best!r}? its options are set here)" if best else ""


def _check_resource_numbers(c: _Checker, where: str, r: Mapping[str, Any]) -> None:
    bitrate, port = r.get("bitrate"), r.get("port")
    if _number(bitrate) and bitrate <= 0:
        c.add(f"{where}.bitrate", f"expected a bit rate > 0 bit/s, found {bitrate}")
    if _number(port) and not 0 <= port <= 65535:
        c.add(f"{where}.port", f"expected a TCP port 0..65535, found {port}")


def _check_limits(c: _Checker, jw: str, j: Mapping[str, Any]) -> None:
    pos = j.get("position")
    if isinstance(pos, list):
        if len(pos) != 2 or not all(_number(v) for v in pos):
            c.add(f"{jw}.position", f"expected [lower, upper] in rad, found {pos!r}")
        elif float(pos[0]) >= float(pos[1]):
            c.add(f"{jw}.position", f"lower {pos[0]} must be below upper {pos[1]}")
    for key in ("velocity", "effort", "max_step"):
        v = j.get(key)
        if _number(v) and v <= 0:
            c.add(f"{jw}.{key}", f"expected a limit > 0, found {v}")
    # A step limit wider than the whole range never binds: it is a slip (degrees for
    # radians, a huge number for "no limit"), and the safety layer would enforce nothing.
    step = j.get("max_step")
    if (
        _number(step)
        and step > 0
        and isinstance(pos, list)
        and len(pos) == 2
        and all(_number(v) for v in pos)
        and pos[1] > pos[0]
        and step > pos[1] - pos[0]
    ):
        span = float(pos[1]) - float(pos[0])
        c.add(
            f"{jw}.max_step",
            f"{step:g} rad per command is more than the joint's whole position range "
            f"{span:g} rad, so it would limit nothing; use max_step < {span:g} rad (it is "
            "in rad, not degrees) or leave it out for no step limit",
        )


def _family_checks(
    c: _Checker,
    gw: str,
    cls: type[Driver],
    g: Mapping[str, Any],
    joints: list[dict[str, Any]],
    rate: float | None,
    resource: Mapping[str, Any] | None,
) -> None:
    names = [j["name"] for j in joints]
    group_opts = {k: v for k, v in g.items() if k in cls.group_options}
    joint_opts = [{k: v for k, v in j.items() if k in cls.joint_options} for j in joints]
    tmp = Group(
        name="",
        driver="",
        resource="",
        safe_action="hold",
        on_violation="clamp",
        min_firmware=0,
        options={},
        joints=tuple(_joint(j) for j in joints),
    )
    try:
        limits: JointLimits | None = tmp.limits()
    except ConfigError as e:
        c.add(gw, str(e))
        return
    effort = tmp.effort_limit()
    # The family's options already passed their type checks, unless reported above;
    # a wrongly typed option must not hide the other problems.
    bad = {d.where for d in c.out}
    if any(f"{gw}.{k}" in bad for k in cls.group_options):
        return
    # The constructor's own checks first: an option it rejects (a timeout of -1) is
    # reported at that option and left out of the family checks that follow.
    unplaced: list[str] = []
    if (
        resource is not None
        and not any(
            d.where == f"{gw}.resource" or d.where.startswith(f"{gw}.joints.") for d in c.out
        )
        and len(joints) == len(g.get("joints", ()))
        and getattr(cls.from_definition, "__func__", None)
        is not getattr(Driver.from_definition, "__func__", None)
    ):
        unplaced = _construction_checks(
            c, gw, cls, g, names, group_opts, joint_opts, limits, effort, rate, resource
        )
    found = cls.check_definition(
        options=group_opts,
        joints=names,
        joint_options=joint_opts,
        limits=limits,
        effort_limit=None if effort is None else [float(v) for v in effort],
        rate_hz=rate,
    )
    for where, message in found:
        if where.startswith("joint "):
            joint, _, key = where[len("joint ") :].partition(".")
            at = f"{gw}.joints.{joint}.{key}" if key else f"{gw}.joints.{joint}"
        elif where == "rate_hz":
            at = "robot.rate_hz"
            message = f"group {gw.split('.', 1)[1]}: {message}"
        else:
            at = f"{gw}.{where}"
        c.add(at, message)
    if not found:
        for text in unplaced:
            c.add(gw, text)


def _construction_checks(
    c: _Checker,
    gw: str,
    cls: type[Driver],
    g: Mapping[str, Any],
    names: list[str],
    group_opts: dict[str, Any],
    joint_opts: list[dict[str, Any]],
    limits: JointLimits | None,
    effort: np.ndarray | None,
    rate: float | None,
    resource: Mapping[str, Any],
) -> list[str]:
    """What the family's constructor checks beyond ``check_definition`` (value domains
    such as a reply timeout > 0): build the driver (no I/O) and report its ConfigError
    at the option it names; then again without that option (dropped from
    ``group_opts``/``joint_opts``), so every such problem is reported at once. Returns
    the problems that name no option (``check_definition`` may report them better)."""
    gname = gw.split(".", 1)[1]
    safe, on_violation = g.get("safe_action", "hold"), g.get("on_violation", "clamp")
    for _ in range(len(group_opts) + sum(map(len, joint_opts)) + 1):
        try:
            cls.from_definition(
                name=gname,
                resource={k: v for k, v in resource.items() if k != "kind"},
                options=group_opts,
                joints=names,
                joint_options=joint_opts,
                limits=limits,
                effort_limit=effort,
                # (wrong values of these two are reported by keys())
                safe_action=safe if safe in cls.safe_actions else cls.safe_actions[0],
                on_violation=on_violation if on_violation in ("clamp", "fault") else "clamp",
                period=None if rate is None else 1.0 / rate,
            )
            return []
        except ConfigError as e:
            lines = [
                t
                for line in str(e).splitlines()
                if (
                    t := line.strip()
                    .removeprefix("- ")
                    .removeprefix(f"{gname}: ")
                    .removeprefix(f"{cls.__name__}: ")
                )
                and not t.endswith(":")  # the header of a multi-line message
            ]
        dropped = False
        unplaced: list[str] = []
        for text in lines:
            key = text.split(" ", 1)[0]
            joint, _, rest = text.removeprefix("joint ").partition(": ")
            jkey = rest.split(" ", 1)[0]
            if text.startswith("joint ") and joint in names and jkey in cls.joint_options:
                c.add(f"{gw}.joints.{joint}.{jkey}", rest)
                dropped = joint_opts[names.index(joint)].pop(jkey, None) is not None or dropped
            elif key in group_opts:
                c.add(f"{gw}.{key}", text)
                del group_opts[key]
                dropped = True
            else:
                unplaced.append(text)
        if not dropped:
            return unplaced
    return []


# -- building -----------------------------------------------------------------------------


def _joint(j: Mapping[str, Any]) -> Joint:
    def num(k: str) -> float | None:
        return None if j.get(k) is None else float(j[k])

    return Joint(
        name=j["name"],
        lower=float(j["position"][0]),
        upper=float(j["position"][1]),
        velocity=num("velocity"),
        effort=num("effort"),
        max_step=num("max_step"),
        sim_joint=j.get("sim_joint", ""),
        options=MappingProxyType({k: v for k, v in j.items() if k not in _JOINT_KEYS}),
    )


def _build(data: Mapping[str, Any], *, source: str, base: Path | None) -> Robot:
    robot = data["robot"]
    sim = robot.get("sim_model", "")
    groups = []
    for gname, g in data["groups"].items():
        groups.append(
            Group(
                name=gname,
                driver=g["driver"],
                resource=g["resource"],
                safe_action=g.get("safe_action", "hold"),
                on_violation=g.get("on_violation", "clamp"),
                min_firmware=int(g.get("min_firmware", 0)),
                options=MappingProxyType({k: v for k, v in g.items() if k not in _GROUP_KEYS}),
                joints=tuple(_joint(j) for j in g["joints"]),
            )
        )
    b = data.get("bringup", {})
    return Robot(
        name=robot["name"],
        description=robot.get("description", ""),
        rate_hz=float(robot["rate_hz"]),
        sim_model=_sim_model_path(sim, base) if sim else None,
        resources=MappingProxyType(
            {
                rid: Resource(
                    id=rid,
                    kind=r["kind"],
                    options=MappingProxyType({k: v for k, v in r.items() if k != "kind"}),
                )
                for rid, r in data.get("resources", {}).items()
            }
        ),
        groups=tuple(groups),
        bringup=BringupSettings(**{k: float(v) for k, v in b.items()}),
        source=source,
    )
