"""Build hook: the base-link dialect's pymavlink module is generated from ``dialect/rover_base.xml``.

Everything else about the distribution is in ``pyproject.toml``. This file only makes setuptools'
``build_py`` step run ``dialect/generate.py`` (the one generator, which ``make -C firmware`` uses
for the C headers), so the generated module ships in the wheel as
``companion/mavlink/_generated/rover_base.py`` and is never committed. For an editable install
(``pip install -e .``) it is generated into the source tree instead, where
``companion.mavlink.base_dialect`` regenerates it whenever the XML changes.

pymavlink, which the generator needs, is in ``[build-system].requires``.
"""

from __future__ import annotations

import importlib.util
import shutil
import tempfile
from pathlib import Path
from types import ModuleType

from setuptools import setup
from setuptools.command.build_py import build_py

SOURCE_DIR = Path(__file__).resolve().parent


def load_generator() -> ModuleType:
    """``dialect/generate.py`` as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location("_rover_base_generate", SOURCE_DIR / "dialect" / "generate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class BuildPyWithDialect(build_py):
    """``build_py`` that also generates the dialect module into the package."""

    def run(self) -> None:
        generator = load_generator()
        if self.editable_mode:
            generator.python_module_path()  # into the source tree, if stale
        else:
            target = Path(self.build_lib) / generator.PACKAGE_GENERATED_DIR
            with tempfile.TemporaryDirectory(prefix="rover-base-dialect-") as tmp:
                # Generated beside a scratch lock file, then copied: the wheel gets the module alone.
                out = generator.generate("Python3", Path(tmp) / "_generated", force=True)
                if target.exists():
                    shutil.rmtree(target)
                shutil.copytree(out, target)
        super().run()


setup(cmdclass={"build_py": BuildPyWithDialect})
