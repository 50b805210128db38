"""The package installs like any other: a wheel built from the source, installed outside the tree.

The commands are docs/raspberry-pi.md's: ``pip wheel --no-deps -w dist .`` (the build generates the
base dialect's module from dialect/rover_base.xml in pip's isolated build environment, with the
build requirements of pyproject.toml), ``python3 -m venv``, ``pip install rover_companion-*.whl``,
then ``pip install 'rover_companion-*.whl[sim]'``. One difference: the scratch venv gets its
third-party dependencies from this test's own environment (a ``.pth`` file naming a folder of links
to exactly the distributions the wheel's metadata asks for, and ``--no-index``), so the test
downloads nothing but the build requirements and a dependency the metadata forgets fails the
install or the run.

Checked: the plain install runs the rover's program (``run``: a HEARTBEAT reaches a ground
station, SIGTERM ends it), ``sim`` on a plain install says in one line how to get the extra, and
with ``[sim]`` one mission is driven with ``sim`` and plotted. Everything runs with the working
directory outside the source tree.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from pymavlink import mavutil

REPO = Path(__file__).resolve().parents[1]
GENERATED_MODULE = "companion/mavlink/_generated/rover_base.py"

pytestmark = [pytest.mark.slow, pytest.mark.install]


@dataclass(frozen=True)
class ScratchInstall:
    """A virtual environment outside the source tree, and the wheel to install into it."""

    root: Path
    wheel: Path
    venv: Path
    env: dict[str, str]

    def bin(self, name: str) -> str:
        return str(self.venv / "bin" / name)

    def run(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(list(args), cwd=self.root, env=self.env, capture_output=True, text=True,
                              timeout=timeout)

    def provide(self, distributions: set[str], name: str) -> None:
        """Make these distributions of this test's environment importable (and installed, to pip) here."""
        folder = self.root / name
        _link_distributions(distributions, folder)
        site = next(self.venv.glob("lib/python3*/site-packages"))
        (site / f"{name}.pth").write_text(f"{folder}\n")


def _copy_source(dest: Path) -> None:
    """The working tree's files (tracked or not, minus what git ignores) without .git and build output."""
    listing = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                             capture_output=True, check=False)
    if listing.returncode != 0:  # not a git checkout (an unpacked sdist, say)
        shutil.copytree(REPO, dest, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info",
                                                                   "_generated", "__pycache__", "firmware"))
        return
    for rel in filter(None, listing.stdout.decode().split("\0")):
        src = REPO / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def _wheel_requirements(wheel: Path) -> list[Requirement]:
    with zipfile.ZipFile(wheel) as zf:
        name = next(n for n in zf.namelist() if n.endswith(".dist-info/METADATA"))
        text = zf.read(name).decode()
    prefix = "Requires-Dist:"
    return [Requirement(line[len(prefix):].strip()) for line in text.splitlines() if line.startswith(prefix)]


def _closure(requirements: list[Requirement], extras: set[str]) -> set[str]:
    """Distribution names, installed here, that ``requirements`` (with ``extras``) need, transitively."""
    wanted: set[str] = set()
    todo = [(r, frozenset(extras)) for r in requirements]
    while todo:
        req, active = todo.pop()
        envs = [{"extra": e} for e in active] or [{"extra": ""}]
        if req.marker is not None and not any(req.marker.evaluate(e) for e in envs):
            continue
        key = canonicalize_name(req.name)
        if key in wanted or key == "rover-companion":
            continue
        wanted.add(key)
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            continue  # pip --no-index will refuse the install, naming it
        todo += [(Requirement(r), frozenset(req.extras)) for r in dist.requires or []]
    return wanted


def _link_distributions(names: set[str], folder: Path) -> None:
    """Make ``folder`` a site directory holding (links to) exactly these installed distributions."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue  # pip --no-index refuses the install, naming it
        site = Path(dist.locate_file(""))
        tops = {Path(str(f)).parts[0] for f in dist.files or []}
        for top in tops - {"..", "__pycache__"}:
            link = folder / top
            if (site / top).exists() and not link.exists():
                link.symlink_to(site / top)


def _clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel, built as docs/raspberry-pi.md says, from a copy of the source tree."""
    root = tmp_path_factory.mktemp("build")
    src = root / "src"
    _copy_source(src)
    dist = root / "dist"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(dist), "."],
                           cwd=src, env=_clean_env(), capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    (built,) = dist.glob("rover_companion-*.whl")
    return built


@pytest.fixture
def scratch(wheel: Path, tmp_path: Path) -> ScratchInstall:
    """A fresh venv (``python3 -m venv``) in a folder outside the source tree."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], cwd=tmp_path, env=_clean_env(), check=True,
                   timeout=300)
    return ScratchInstall(root=tmp_path, wheel=wheel, venv=venv, env=_clean_env())


def test_the_wheel_carries_the_generated_dialect_and_no_build_leftovers(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        module = zf.read(GENERATED_MODULE).decode()
    assert "MAVLINK_MSG_ID_BASE_MOTOR_COMMAND = 51200" in module
    assert str(REPO) not in module and str(wheel.parent) not in module
    assert not [n for n in names if n.endswith(".lock") or "/.gen-" in n], names
    assert "companion/data/courses/mdrs_urc.plan" in names


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_plain_install_runs_the_rover_program_and_points_sim_at_the_extra(scratch: ScratchInstall) -> None:
    core = _closure(_wheel_requirements(scratch.wheel), set())
    assert "matplotlib" not in core and "scipy" not in core, core
    scratch.provide(core, "deps-core")
    install = scratch.run(scratch.bin("pip"), "install", "-q", "--no-index", str(scratch.wheel))
    assert install.returncode == 0, install.stdout + install.stderr

    where = scratch.run(scratch.bin("python"), "-c", "import companion, matplotlib")
    assert "No module named 'matplotlib'" in where.stderr, where.stderr  # the plain install has no plots
    assert scratch.run(scratch.bin("rover-companion"), "run", "--help").returncode == 0

    plan = REPO / "companion" / "data" / "courses" / "mdrs_urc.plan"
    sim = scratch.run(scratch.bin("rover-companion"), "sim", "--plan", str(plan), "--report", "r.json")
    assert sim.returncode == 2
    assert sim.stderr.strip().splitlines() == [sim.stderr.strip()], sim.stderr  # one line, no traceback
    assert "pip install 'rover-companion[sim]'" in sim.stderr and "`sim`" in sim.stderr

    port = _free_udp_port()
    config = scratch.root / "rover.toml"
    config.write_text(f'gcs = ["udpout:127.0.0.1:{port}"]\ngps = "{scratch.root}/no-gps:9600"\n'
                      f'base = "{scratch.root}/no-base:115200"\nstate_dir = "{scratch.root}/state"\n')
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    proc = subprocess.Popen([scratch.bin("rover-companion"), "run", "--config", str(config)], cwd=scratch.root,
                            env=scratch.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        heartbeat = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
        assert heartbeat is not None, "no HEARTBEAT from the installed companion"
        assert heartbeat.get_srcSystem() == 1 and heartbeat.type == mavutil.mavlink.MAV_TYPE_GROUND_ROVER
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        gcs.close()
    assert proc.returncode == 0, out
    assert "Traceback" not in out, out


def test_sim_extra_drives_one_mission(scratch: ScratchInstall) -> None:
    requirements = _wheel_requirements(scratch.wheel)
    core = _closure(requirements, set())
    extra = _closure(requirements, {"sim"}) - core
    assert "matplotlib" in extra
    scratch.provide(core, "deps-core")
    scratch.provide(extra, "deps-sim")
    install = scratch.run(scratch.bin("pip"), "install", "-q", "--no-index", f"{scratch.wheel}[sim]")
    assert install.returncode == 0, install.stdout + install.stderr

    # The course shipped in the package, found through the installed package's own path.
    find = scratch.run(scratch.bin("python"), "-c",
                       "from companion.cli import bundled_course; print(bundled_course('mdrs_urc.plan'))")
    plan = Path(find.stdout.strip())
    assert find.returncode == 0 and plan.is_relative_to(scratch.venv), find.stdout + find.stderr
    started = time.monotonic()
    # A perfect receiver: no dropouts for the vehicle's failsafes to hold on; this test is about the install.
    sim = scratch.run(scratch.bin("rover-companion"), "sim", "--plan", str(plan), "--seed", "1", "--gps", "perfect",
                      "--report", "report.json", "--plot", "track.png", timeout=300)
    assert sim.returncode == 0, sim.stdout + sim.stderr
    report = json.loads((scratch.root / "report.json").read_text())
    assert report["reached"] is True, report
    assert report["final_stop_error_m"] < 1.0, report
    assert (scratch.root / "track.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    print(f"sim from the wheel: {time.monotonic() - started:.1f} s wall")
