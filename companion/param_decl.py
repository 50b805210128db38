"""How a parameter is declared: ``ParamDef`` and the dataclass field metadata a config declares its parameters with.

A parameter is declared once, beside what it feeds:

* a field of a navigation config (``FollowerConfig``, ``EstimatorConfig``) carries its parameter in its
  metadata (``param(...)``): name, MAV_PARAM_TYPE, range, units, group, description and, where the
  parameter's unit or meaning differs from the field's, a ``Conversion`` (percent -> duty, 0/1 -> bool).
  The default is the field's default, converted; a field fed by two parameters (``cruise_speed_mps`` by
  CRUISE_SPEED and WP_SPEED) declares both with one combining conversion (``params(...)``);
* a field holding a shared value type (``PidGains``, ``MixerLimits``) declares its members' parameters on
  the holding field (``nested(...)``): those types are generic (the paper's follower has ``MixerLimits``
  that no parameter reaches), so the parameter belongs to the config that uses them, not to the type;
* a parameter read directly by a module (the vehicle's failsafes, the runtime's identity) is a ``ParamDef``
  with an explicit default and ``consumer``, the module that reads it (``companion.params`` lists them).

``companion.params`` builds the table, the docs and the value <-> config mappings from these declarations
(``config_from``, ``values_from_config``). This module has no MAVLink or IO dependency so that ``nav/`` can
declare beside its configs; the type numbers are MAVLink's MAV_PARAM_TYPE (a test checks them).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    "FLAG",
    "INT8",
    "INT16",
    "INT32",
    "PERCENT",
    "REAL32",
    "SAME",
    "Conversion",
    "FieldParams",
    "NestedParams",
    "Param",
    "ParamDef",
    "config_from",
    "config_from_values",
    "declared_defs",
    "declared_fields",
    "nested",
    "param",
    "params",
    "values_from_config",
]

# MAV_PARAM_TYPE (common.xml): the integer widths we use and REAL32.
INT8 = 2
INT16 = 4
INT32 = 6
REAL32 = 9
_INT_LIMITS = {INT8: (-(2**7), 2**7 - 1), INT16: (-(2**15), 2**15 - 1), INT32: (-(2**31), 2**31 - 1)}
TYPE_NAMES = {INT8: "INT8", INT16: "INT16", INT32: "INT32", REAL32: "REAL32"}
PARAM_ID_MAX_CHARS = 16
_NAME_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_")
#: The key of a config field's metadata that holds its parameter declaration.
METADATA_KEY = "rover_param"


def fmt_number(value: float) -> str:
    """A value as the table and status texts write it (whole numbers without a point)."""
    if value == math.floor(value) and abs(value) < 1e15:
        return str(int(value))
    return f"{value:.7g}"


@dataclass(frozen=True, slots=True)
class ParamDef:
    """One parameter. ``min_value``/``max_value`` bound what PARAM_SET and the file may set;
    ``values`` lists the meaning of enumerated values (docs and status texts only);
    ``reboot_required`` means a change is stored but acts only when the companion restarts;
    ``consumer`` names the module that reads a parameter no config field declares ("" for a config's)."""

    name: str
    param_type: int
    default: float
    min_value: float
    max_value: float
    units: str
    description: str
    group: str
    values: str = ""
    reboot_required: bool = False
    consumer: str = ""

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= PARAM_ID_MAX_CHARS or not set(self.name) <= _NAME_CHARS:
            raise ValueError(f"parameter name {self.name!r}: 1..16 characters of A-Z, 0-9, _")
        if self.param_type not in TYPE_NAMES:
            raise ValueError(f"{self.name}: unsupported MAV_PARAM_TYPE {self.param_type}")
        if not self.min_value <= self.default <= self.max_value:
            raise ValueError(f"{self.name}: default {self.default} outside [{self.min_value}, {self.max_value}]")
        if self.is_integer:
            lo, hi = _INT_LIMITS[self.param_type]
            if not lo <= self.min_value <= self.max_value <= hi:
                raise ValueError(f"{self.name}: range does not fit {TYPE_NAMES[self.param_type]}")
            if any(v != math.floor(v) for v in (self.default, self.min_value, self.max_value)):
                raise ValueError(f"{self.name}: an integer parameter needs whole default and range")

    @property
    def is_integer(self) -> bool:
        return self.param_type != REAL32

    @property
    def type_name(self) -> str:
        return TYPE_NAMES[self.param_type]

    def range_text(self) -> str:
        return f"{fmt_number(self.min_value)}..{fmt_number(self.max_value)}"


# ---------------------------------------------------------------------------------------------
# Declarations on config fields


@dataclass(frozen=True, slots=True)
class Param:
    """A parameter as a config field declares it: everything but the default, which is the field's."""

    name: str
    param_type: int
    min_value: float
    max_value: float
    units: str
    group: str
    description: str
    values: str = ""
    reboot_required: bool = False

    def definition(self, default: float) -> ParamDef:
        return ParamDef(self.name, self.param_type, default, self.min_value, self.max_value, self.units,
                        self.description, self.group, self.values, self.reboot_required)


@dataclass(frozen=True, slots=True)
class Conversion:
    """Between a parameter's value and its field's: ``to_field(value)`` and its inverse ``to_param(field)``."""

    to_field: Callable[[float], Any]
    to_param: Callable[[Any], float]


#: The field holds the parameter's value itself.
SAME = Conversion(float, float)
#: A percentage parameter (ArduPilot's MOT_THR_*) feeding a duty fraction (0..1).
PERCENT = Conversion(lambda v: v / 100.0, lambda duty: float(round(duty * 100.0)))
#: A 0/1 integer parameter feeding a bool.
FLAG = Conversion(lambda v: v != 0.0, lambda on: 1.0 if on else 0.0)


@dataclass(frozen=True, slots=True)
class FieldParams:
    """The parameters that feed one field: ``to_field(*values)`` in ``params`` order gives the field's value,
    ``to_params(field)`` the values that give it back."""

    params: tuple[Param, ...]
    to_field: Callable[..., Any]
    to_params: Callable[[Any], tuple[float, ...]]


@dataclass(frozen=True, slots=True)
class NestedParams:
    """The parameters of a field that holds a dataclass value (``PidGains``): one ``FieldParams`` per member."""

    members: Mapping[str, FieldParams]


def param(name: str, param_type: int, lo: float, hi: float, units: str, group: str, description: str, *,
          values: str = "", convert: Conversion = SAME, reboot_required: bool = False) -> dict[str, FieldParams]:
    """Field metadata declaring the one parameter that feeds this field."""
    decl = Param(name, param_type, lo, hi, units, group, description, values, reboot_required)
    return {METADATA_KEY: FieldParams((decl,), convert.to_field, lambda v: (convert.to_param(v),))}


def params(*decls: Param, to_field: Callable[..., Any],
           to_params: Callable[[Any], tuple[float, ...]]) -> dict[str, FieldParams]:
    """Field metadata declaring several parameters that together feed this field."""
    return {METADATA_KEY: FieldParams(tuple(decls), to_field, to_params)}


def nested(**members: dict[str, FieldParams]) -> dict[str, NestedParams]:
    """Field metadata declaring the parameters of the members of the dataclass this field holds, e.g.
    ``nested(kp=param("XTRK_P", ...), ...)`` on a ``PidGains`` field."""
    return {METADATA_KEY: NestedParams({k: md[METADATA_KEY] for k, md in members.items()})}


def declared_fields(config_type: type) -> Iterator[tuple[tuple[str, ...], FieldParams]]:
    """``(path, declaration)`` of every declared field of a config class, in field order; ``path`` is
    ``("cruise_speed_mps",)`` or ``("xtrack_gains", "kp")``."""
    for f in dataclasses.fields(config_type):
        decl = f.metadata.get(METADATA_KEY)
        if isinstance(decl, FieldParams):
            yield (f.name,), decl
        elif isinstance(decl, NestedParams):
            for member, member_decl in decl.members.items():
                yield (f.name, member), member_decl


def _at(config: Any, path: tuple[str, ...]) -> Any:
    for name in path:
        config = getattr(config, name)
    return config


def declared_defs(config_type: type) -> Iterator[ParamDef]:
    """The ``ParamDef`` of every parameter a config class declares, defaults from its default instance."""
    default = config_type()
    for path, decl in declared_fields(config_type):
        values = decl.to_params(_at(default, path))
        for p, value in zip(decl.params, values, strict=True):
            yield p.definition(value)


def config_from(config_type: type, value_of: Callable[[str], float], base: Any = None) -> Any:
    """A ``config_type`` whose declared fields come from the parameter values ``value_of(name)``; fields no
    parameter covers keep ``base``'s value (default: the class's default)."""
    b = base if base is not None else config_type()
    top: dict[str, Any] = {}
    members: dict[str, dict[str, Any]] = {}
    for path, decl in declared_fields(config_type):
        value = decl.to_field(*(value_of(p.name) for p in decl.params))
        if len(path) == 1:
            top[path[0]] = value
        else:
            members.setdefault(path[0], {})[path[1]] = value
    for name, changes in members.items():
        top[name] = dataclasses.replace(getattr(b, name), **changes)
    return dataclasses.replace(b, **top)


@functools.cache
def _declared_defaults(config_type: type) -> Mapping[str, float]:
    return types.MappingProxyType({d.name: d.default for d in declared_defs(config_type)})


def config_from_values(config_type: type, params: Mapping[str, float]) -> Any:
    """``config_from`` for a mapping of parameter values, where a name it lacks reads as its default."""
    defaults = _declared_defaults(config_type)
    return config_from(config_type, lambda name: float(params.get(name, defaults[name])))


def values_from_config(config: Any) -> dict[str, float]:
    """The parameter values that give ``config`` (the inverse of ``config_from``)."""
    out: dict[str, float] = {}
    for path, decl in declared_fields(type(config)):
        values = decl.to_params(_at(config, path))
        out.update({p.name: float(v) for p, v in zip(decl.params, values, strict=True)})
    return out
