"""The base-link MAVLink dialect as a pymavlink module, generated from ``dialect/rover_base.xml``.

The pymavlink code is generated when the package is built (``setup.py`` runs ``dialect/generate.py``)
into ``companion/mavlink/_generated/``: in the wheel, or in the source tree for an editable
install. In a source checkout (``dialect/generate.py`` beside the package) importing this module
regenerates it first when the XML, the generator or pymavlink changed, so an edited XML is picked
up without a reinstall; an installed package only loads what its build made. The XML is the single
source for this module and for the firmware's C headers; nothing generated is committed.

``dialect`` is the generated module (message classes, ``MAVLink`` codec, enums). The constants
below are the addresses and limits of the Pi <-> base link, shared by the companion and the tests;
the firmware has the same numbers in ``firmware/base_logic.h``.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

#: The vehicle's MAVLink system id; both ends of the base link use it.
BASE_SYSTEM_ID = 1
#: Component id of the base (MAV_COMP_ID_PERIPHERAL).
BASE_COMPONENT_ID = 158
#: Component id of the companion on the base link (MAV_COMP_ID_ONBOARD_COMPUTER).
COMPANION_COMPONENT_ID = 191
#: Motor command range, per mille of full PWM (negative is reverse).
MOTOR_PERMILLE_MAX = 1000
#: The base goes neutral when no valid motor command arrived for this long.
WATCHDOG_TIMEOUT_S = 0.5
#: Serial speed of the base link.
BASE_BAUD = 115200

_MODULE_NAME = "companion.mavlink._rover_base_generated"
#: The module the build generated into the package.
_BUILT_MODULE = Path(__file__).resolve().parent / "_generated" / "rover_base.py"
#: The source tree, when this package is one (editable install or a checkout on sys.path).
_SOURCE_TREE = Path(__file__).resolve().parents[2]


def _source_generator() -> ModuleType | None:
    """``dialect/generate.py`` of the source tree this package sits in, or None for an installed package."""
    script = _SOURCE_TREE / "dialect" / "generate.py"
    if not (script.is_file() and (_SOURCE_TREE / "dialect" / "rover_base.xml").is_file()):
        return None
    spec = importlib.util.spec_from_file_location("_rover_base_dialect_generate", script)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def module_path() -> Path:
    """Path of the generated ``rover_base.py``: regenerated first if stale in a source checkout."""
    generator = _source_generator()
    if generator is not None:
        return generator.python_module_path()
    if not _BUILT_MODULE.is_file():
        raise ImportError(
            "the base-link dialect module was not built into this installation of rover-companion "
            f"({_BUILT_MODULE.parent.name}/{_BUILT_MODULE.name} is missing): reinstall it from its wheel or source "
            "(pip install .), whose build generates it from dialect/rover_base.xml"
        )
    return _BUILT_MODULE


def load_dialect() -> ModuleType:
    """Import the generated pymavlink module for the dialect (cached in sys.modules)."""
    cached = sys.modules.get(_MODULE_NAME)
    if cached is not None:
        return cached
    path = module_path()
    spec = importlib.util.spec_from_file_location(_MODULE_NAME, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[_MODULE_NAME] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[_MODULE_NAME]
        raise
    return module


dialect: Any = load_dialect()
