"""Tests of the base-link dialect: id range, no collisions, generation and real MAVLink 2 framing."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from companion.mavlink import base_dialect
from companion.mavlink.base_dialect import BASE_COMPONENT_ID, BASE_SYSTEM_ID, COMPANION_COMPONENT_ID

REPO = Path(__file__).resolve().parents[1]
DIALECT_XML = REPO / "dialect" / "rover_base.xml"
ID_RANGE = range(51200, 51210)


def _load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location("_gen_under_test", REPO / "dialect" / "generate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


GEN = _load_generator()


def _messages(xml_path: Path, seen: set[Path] | None = None) -> dict[int, str]:
    """Message id -> name of an XML and, recursively, of everything it includes."""
    seen = seen if seen is not None else set()
    if xml_path in seen:
        return {}
    seen.add(xml_path)
    root = ET.parse(xml_path).getroot()
    out: dict[int, str] = {}
    for inc in root.findall("include"):
        out.update(_messages(xml_path.parent / (inc.text or "").strip(), seen))
    for msg in root.iter("message"):
        out[int(msg.attrib["id"])] = msg.attrib["name"]
    return out


def _own_messages() -> dict[int, str]:
    root = ET.parse(DIALECT_XML).getroot()
    return {int(m.attrib["id"]): m.attrib["name"] for m in root.iter("message")}


def test_dialect_has_required_messages_in_reserved_range() -> None:
    own = _own_messages()
    assert set(own.values()) >= {
        "BASE_MOTOR_COMMAND",
        "BASE_STATUS",
        "BASE_KILL",
        "BASE_CLEAR_KILL",
        "BASE_LED",
    }
    assert all(msg_id in ID_RANGE for msg_id in own), own


@pytest.mark.parametrize("other", ["common.xml", "ardupilotmega.xml", "all.xml"])
def test_message_ids_and_names_collide_with_nothing_shipped(other: str) -> None:
    path = GEN.pymavlink_dialects_dir() / other
    theirs = _messages(path)
    assert len(theirs) > 100, f"{other} looks empty: {len(theirs)} messages"
    own = _own_messages()
    assert not set(own) & set(theirs), {i: theirs[i] for i in set(own) & set(theirs)}
    assert not set(own.values()) & set(theirs.values())
    # Nothing shipped uses any id of the whole reserved range either.
    assert not set(ID_RANGE) & set(theirs)


def test_generated_python_module_is_from_the_xml() -> None:
    mav = base_dialect.dialect
    assert mav.MAVLINK_MSG_ID_BASE_MOTOR_COMMAND == 51200
    assert mav.WIRE_PROTOCOL_VERSION == "2.0"
    # Loaded from the package (where the build puts it), not from beside the XML.
    assert Path(mav.__file__).resolve() == REPO / GEN.PACKAGE_GENERATED_DIR / "rover_base.py"
    assert GEN.PYTHON_OUT_DIR == REPO / GEN.PACKAGE_GENERATED_DIR
    stamp = GEN.PYTHON_OUT_DIR / GEN.STAMP_NAME
    assert stamp.read_text().strip() == GEN.source_fingerprint("Python3")


def test_a_changed_xml_is_regenerated_and_an_unchanged_one_is_not(tmp_path: Path, monkeypatch) -> None:
    """What keeps a checkout's module current after the XML is edited (no reinstall needed)."""
    xml = tmp_path / "xml" / "rover_base.xml"
    xml.parent.mkdir()
    xml.write_bytes(DIALECT_XML.read_bytes())
    monkeypatch.setattr(GEN, "DIALECT_XML", xml)
    out = GEN.generate("Python3", tmp_path / "out")
    module = out / "rover_base.py"
    first = module.stat().st_mtime_ns
    assert "BASE_TEST_PING" not in module.read_text()
    assert GEN.generate("Python3", tmp_path / "out") == out
    assert module.stat().st_mtime_ns == first, "regenerated although nothing changed"
    text = xml.read_text()
    ping = '<message id="51209" name="BASE_TEST_PING"><description>t</description>' \
        '<field type="uint8_t" name="n">n</field></message>'
    xml.write_text(text.replace("</messages>", ping + "</messages>", 1))
    GEN.generate("Python3", tmp_path / "out")
    assert "MAVLINK_MSG_ID_BASE_TEST_PING = 51209" in module.read_text()


def test_generator_without_pymavlink_says_what_to_run_in_one_line(tmp_path: Path) -> None:
    """`make -C firmware` in a fresh clone (no .venv) used to end in a Python traceback."""
    proc = subprocess.run(
        [sys.executable, "-S", str(REPO / "dialect" / "generate.py"), "--lang", "C", "--out", str(tmp_path / "c")],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "pymavlink is not installed" in lines[0] and "./dev test" in lines[0]


def test_regeneration_is_byte_identical(tmp_path: Path) -> None:
    """Two generations, one in a fresh interpreter (new hash seed), give the same bytes."""
    for lang in GEN.LANGUAGES:
        first = GEN.generate(lang, tmp_path / f"{lang}-a", force=True)
        second = tmp_path / f"{lang}-b"
        subprocess.run(
            [sys.executable, str(REPO / "dialect" / "generate.py"), "--lang", lang, "--out", str(second)],
            check=True,
            capture_output=True,
            env={**os.environ, "PYTHONHASHSEED": "12345"},
        )
        files_a = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
        files_b = sorted(p.relative_to(second) for p in second.rglob("*") if p.is_file())
        assert files_a == files_b
        for rel in files_a:
            assert (first / rel).read_bytes() == (second / rel).read_bytes(), rel
            text = (first / rel).read_text(errors="replace")
            assert str(tmp_path) not in text, f"machine path leaked into {rel}"


def test_c_headers_agree_with_python_module(tmp_path: Path) -> None:
    out = GEN.generate("C", tmp_path / "c", force=True)
    mav = base_dialect.dialect
    for msg_id, name in _own_messages().items():
        header = (out / "rover_base" / f"mavlink_msg_{name.lower()}.h").read_text()
        crc = re.search(rf"#define MAVLINK_MSG_ID_{name}_CRC (\d+)", header)
        length = re.search(rf"#define MAVLINK_MSG_ID_{name}_LEN (\d+)", header)
        assert crc and length, name
        cls = mav.mavlink_map[msg_id]
        assert int(crc.group(1)) == cls.crc_extra, name
        assert int(length.group(1)) == cls.unpacker.size, name


def _codec(src_component: int = COMPANION_COMPONENT_ID) -> Any:
    mav = base_dialect.dialect.MAVLink(None, srcSystem=BASE_SYSTEM_ID, srcComponent=src_component)
    mav.robust_parsing = True
    return mav


def test_round_trip_byte_by_byte() -> None:
    tx = _codec()
    frames = [
        tx.base_motor_command_encode(BASE_SYSTEM_ID, BASE_COMPONENT_ID, -1000, 1000, 65535, 1),
        tx.base_kill_encode(BASE_SYSTEM_ID, BASE_COMPONENT_ID),
        tx.base_clear_kill_encode(BASE_SYSTEM_ID, 0),
        tx.base_led_encode(BASE_SYSTEM_ID, BASE_COMPONENT_ID, 3),
        tx.base_status_encode(123456, 0x00010000, 0b1010, 2, -250, 250, 12600, -310, 420, 7, 9, 65535, 1, 2, 3, 8),
    ]
    wire = b"".join(f.pack(tx) for f in frames)
    assert wire[0] == 0xFD, "the base link must use MAVLink 2 framing"
    rx = _codec(BASE_COMPONENT_ID)
    got = []
    for i in range(len(wire)):
        got.extend(m for m in (rx.parse_buffer(wire[i : i + 1]) or []) if m.get_type() != "BAD_DATA")
    assert [m.get_type() for m in got] == [f.get_type() for f in frames]
    cmd, status = got[0], got[4]
    assert (cmd.left_permille, cmd.right_permille, cmd.seq, cmd.armed) == (-1000, 1000, 65535, 1)
    assert cmd.get_srcComponent() == COMPANION_COMPONENT_ID
    assert status.time_boot_ms == 123456 and status.left_current_ca == -310 and status.reset_cause == 8


def test_corrupted_frame_is_rejected_by_crc() -> None:
    tx = _codec()
    wire = bytearray(tx.base_motor_command_encode(1, BASE_COMPONENT_ID, 100, 100, 1, 1).pack(tx))
    wire[12] ^= 0x01  # flip a payload bit, keep the CRC
    rx = _codec(BASE_COMPONENT_ID)
    msgs = rx.parse_buffer(bytes(wire)) or []
    assert all(m.get_type() == "BAD_DATA" for m in msgs)
