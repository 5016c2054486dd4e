"""Driver registry keyed by (kind, `driver:` name).

Built-in drivers register with `@register("arm", "sim")`; third-party packages add an
entry point in the `cdrgp.drivers` group named "<kind>.<driver>" pointing at the class,
so a new device is one class plus one YAML file, with no edit to cdrgp.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Callable, TypeVar

from hal.errors import UnknownDriver

KINDS = ("camera", "arm", "gripper")
ENTRY_POINT_GROUP = "cdrgp.drivers"
# Built-in driver modules, imported lazily so one driver's optional dependency
# cannot break another's import.
_BUILTIN_MODULES = {
    ("camera", "sim"): "simulators.camera_twin",
    ("arm", "sim"): "simulators.arm_twin",
    ("gripper", "sim"): "simulators.gripper_twin",
    ("arm", "elite"): "hal.arms.elite",
    ("arm", "dobot"): "hal.arms.dobot",
    ("camera", "realsense"): "hal.cameras.realsense",
    ("camera", "ainstec"): "hal.cameras.ainstec",
    ("camera", "replay"): "hal.cameras.replay",
    ("gripper", "robotiq_modbus"): "hal.grippers.robotiq",
    ("gripper", "dh_modbus"): "hal.grippers.dh",
    ("gripper", "tool_io"): "hal.grippers.tool_io",
}

_registry: dict[tuple[str, str], type] = {}
T = TypeVar("T", bound=type)


def register(kind: str, name: str) -> Callable[[T], T]:
    if kind not in KINDS:
        raise ValueError(f"unknown device kind {kind!r}; expected one of {KINDS}")

    def deco(cls: T) -> T:
        _registry[(kind, name)] = cls
        return cls

    return deco


def _load_entry_points() -> None:
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        kind, _, name = ep.name.partition(".")
        if kind in KINDS and name and (kind, name) not in _registry:
            _registry[(kind, name)] = ep.load()


def available(kind: str) -> list[str]:
    _load_entry_points()
    names = {n for k, n in _registry if k == kind} | {n for k, n in _BUILTIN_MODULES if k == kind}
    return sorted(names)


def driver_class(kind: str, name: str) -> type:
    key = (kind, name)
    if key not in _registry and key in _BUILTIN_MODULES:
        importlib.import_module(_BUILTIN_MODULES[key])
    if key not in _registry:
        _load_entry_points()
    if key not in _registry:
        raise UnknownDriver(
            f"no {kind} driver named {name!r}; available: {', '.join(available(kind)) or 'none'}"
        )
    return _registry[key]
