"""The dialect: committed bindings are exactly what pymavlink's generator makes of mqs.xml."""

import xml.etree.ElementTree as ET
from pathlib import Path

from mavwire.dialect.regenerate import DIALECT_XML, GENERATED_PY, regenerate
from mavwire.generated import mqs as mav


def test_committed_bindings_equal_a_fresh_regeneration(tmp_path: Path) -> None:
    fresh = regenerate(tmp_path / "elsewhere" / "mqs.py")
    assert fresh.read_bytes() == GENERATED_PY.read_bytes()


def test_custom_messages_are_private_documented_and_present_in_bindings() -> None:
    root = ET.parse(DIALECT_XML).getroot()
    assert [i.text for i in root.findall("include")] == ["common.xml"]
    messages = root.find("messages")
    assert messages is not None
    names = []
    for msg in messages.findall("message"):
        msg_id = int(msg.get("id", "0"))
        assert msg_id > 60100, msg.get("name")
        desc = msg.find("description")
        assert desc is not None and desc.text and len(desc.text) > 20
        for f in msg.findall("field"):
            assert f.text and len(f.text.strip()) > 5, (msg.get("name"), f.get("name"))
            if f.get("type", "").startswith("float") or f.get("name", "").startswith("time"):
                assert f.get("units"), (msg.get("name"), f.get("name"))
        names.append(msg.get("name"))
        assert mav.mavlink_map[msg_id].msgname == msg.get("name")
    assert len(names) == len(set(names)) >= 6


def test_bindings_know_common_messages_the_wire_uses() -> None:
    for name in (
        "HEARTBEAT",
        "LOCAL_POSITION_NED",
        "GLOBAL_POSITION_INT",
        "SET_POSITION_TARGET_LOCAL_NED",
        "ODOMETRY",
        "COMMAND_LONG",
        "COMMAND_ACK",
    ):
        assert hasattr(mav, f"MAVLink_{name.lower()}_message"), name
    assert mav.WIRE_PROTOCOL_VERSION == "2.0"


def test_vendored_common_xml_matches_the_installed_pymavlink_common() -> None:
    # pymavlink's wheel ships bindings generated from its common.xml: same ids, CRC extras and
    # fields mean the vendored XML is the same protocol, and mqs adds only private ids
    from pymavlink.dialects.v20 import common

    for msg_id, cls in common.mavlink_map.items():
        ours = mav.mavlink_map[msg_id]
        assert (ours.msgname, ours.crc_extra, ours.fieldnames) == (
            cls.msgname,
            cls.crc_extra,
            cls.fieldnames,
        )
    added = set(mav.mavlink_map) - set(common.mavlink_map)
    assert added and min(added) > 60100


def test_docs_describe_every_custom_message_and_field() -> None:
    doc = (Path(__file__).resolve().parents[1] / "docs" / "wire.md").read_text()
    messages = ET.parse(DIALECT_XML).getroot().find("messages")
    assert messages is not None
    for msg in messages.findall("message"):
        section = f"### {msg.get('id')} `{msg.get('name')}`"
        assert section in doc, section
        body = doc.split(section, 1)[1].split("\n### ", 1)[0]
        for f in msg.findall("field"):
            assert f.get("name") in body, (msg.get("name"), f.get("name"))
