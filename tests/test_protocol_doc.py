"""docs/protocol.md is the generator's output from the schema table, and covers the whole table."""

from assistloc_host.link import codec, protocol_doc
from assistloc_protocol import schema


def test_document_matches_the_generator():
    assert protocol_doc.DOC.read_text(encoding="utf-8") == protocol_doc.generate(), (
        "docs/protocol.md drifted from the schema: run PYTHONPATH=host:protocol python -m "
        "assistloc_host.link.protocol_doc")


def test_check_mode_reports_drift(tmp_path):
    stale = tmp_path / "protocol.md"
    stale.write_text(protocol_doc.generate().replace("| 0x02 | [ODOM]", "| 0x02 | [ODOMETRY]"))
    assert protocol_doc.main(["--check", "--out", str(stale)]) == 1
    protocol_doc.main(["--out", str(stale)])
    assert protocol_doc.main(["--check", "--out", str(stale)]) == 0


def test_every_message_field_and_param_is_documented():
    text = protocol_doc.generate()
    for type_id, name, direction, _, fields, group, tail in schema.MESSAGES:
        assert f"| 0x{type_id:02x} | [{name}](#{name.lower()}) | {direction} |" in text
        assert f"### {name}\n" in text
        for f in fields + (group[2] if group else ()):
            assert f"| `{f[0]}` | {protocol_doc.wire_type(f[1])} |" in text
    for pid, name, *_ in schema.PARAMS:
        assert f"| {pid} | `{name}` |" in text
    assert "## Host link" in text and text.index("## Host link") > text.index("## Messages")


def test_documented_example_frames_decode():
    text = protocol_doc.generate()
    frames = [line.split("`")[1] for line in text.splitlines() if line.startswith("- frame on the wire:")]
    decoded = codec.StreamDecoder().feed(b"".join(bytes.fromhex(f) for f in frames))
    assert [m.name for m in decoded] == ["PING", "BATTERY", "CMD_WHEELS", "LOG"]
    assert decoded[1]["mv"] == 12.34 and decoded[0]["token"] == 0x01020304
    assert decoded[3]["text"] == "boot ok"
