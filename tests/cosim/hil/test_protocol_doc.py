"""``docs/hil-protocol.md`` kept honest against the code a driver author never reads: every layout
table (offsets, struct formats, datagram sizes) is protocol.py's, the version-3 test vector is what
keys.py computes, every drop reason, flag, kind and refuse reason is documented with its code, and
every command-line option the document names exists in the parser."""

from __future__ import annotations

import argparse
import re
import struct
from pathlib import Path

import pytest

from cosim.cli import _parser
from cosim.hil import keys
from cosim.hil import protocol as P

DOC = (Path(__file__).resolve().parents[3] / "docs" / "hil-protocol.md").read_text()
V3 = P.VERSION_3


def _section(title_start: str) -> str:
    """The text of the section whose heading starts with ``title_start``, up to the next heading."""
    m = re.search(rf"^#+ {re.escape(title_start)}.*?$(.*?)(?=^#+ |\Z)", DOC, flags=re.M | re.S)
    assert m, f"no section {title_start!r} in docs/hil-protocol.md"
    return m.group(0)


def _table(text: str) -> list[list[str]]:
    """The rows (cells stripped) of the first Markdown table in ``text``, header and rule excluded."""
    rows: list[str] = []
    for line in text.splitlines():
        if line.startswith("|"):
            rows.append(line)
        elif rows:
            break
    cells = [[c.strip() for c in row.strip("|").split("|")] for row in rows]
    return cells[2:]


def _code(cell: str) -> str:
    m = re.search(r"`([^`]*)`", cell)
    assert m, f"no `format` in {cell!r}"
    return m.group(1)


def _fields_format(rows: list[list[str]]) -> tuple[str, list[tuple[int, str]]]:
    """The struct format made of the rows' formats (tag row excluded) and each row's (offset, format)."""
    layout = [(int(r[0]), _code(r[2])) for r in rows if r[1] != "tag"]
    return "<" + "".join(f for _, f in layout), layout


def _heading(kind: str) -> re.Match:
    m = re.search(rf"^### {kind} \((?:adapter|driver) → (?:adapter|driver)\), (.*)$", DOC, flags=re.M)
    assert m, f"no layout heading for {kind}"
    return m


FIXED_KINDS = [P.Kind.HELLO, P.Kind.WELCOME, P.Kind.STATE, P.Kind.RESTART]


def test_the_header_table_is_the_header_format():
    rows = _table(_section("Datagram layout"))
    header_rows = [r for r in rows if r[1] not in ("payload", "tag")]
    fmt, layout = _fields_format(header_rows)
    assert struct.calcsize(fmt) == P.HEADER.size and fmt == P.HEADER.format
    offset = 0
    for at, f in layout:  # each row starts where the previous ones end
        assert at == offset, f"header row at {at}, expected {offset}"
        offset += struct.calcsize("<" + f)
    assert f"Header format `{P.HEADER.format}` ({P.HEADER.size} bytes); trailer {P.TAG_BYTES} bytes" in DOC


@pytest.mark.parametrize("kind", FIXED_KINDS, ids=lambda k: k.name)
def test_each_fixed_layout_table_is_the_v3_format_and_size(kind):
    heading = _heading(kind.name)
    fmt = P.PAYLOAD_FORMATS_V3[kind]
    m = re.match(r"payload `([^`]*)`, datagram (\d+) bytes$", heading.group(1))
    assert m, heading.group(0)
    assert m.group(1) == fmt.format and int(m.group(2)) == P.size_of(kind, version=V3)
    rows = _table(DOC[heading.end():])
    table_fmt, layout = _fields_format(rows)
    assert struct.calcsize(table_fmt) == fmt.size and table_fmt.replace("<", "") == fmt.format.replace("<", "")
    offset = P.HEADER.size
    for at, f in layout:
        assert at == offset, f"{kind.name}: a row at offset {at}, expected {offset}"
        offset += struct.calcsize("<" + f)
    tag = [r for r in rows if r[1] == "tag"]
    assert tag and int(tag[0][0]) == P.HEADER.size + fmt.size and _code(tag[0][2]) == f"{P.TAG_BYTES}s"


def test_the_command_and_bye_layouts_are_the_code_s():
    heading = _heading("COMMAND").group(1)
    head, point = P.PAYLOAD_FORMATS_V3[P.Kind.COMMAND], P.POINT
    fixed = P.size_of(P.Kind.COMMAND, 0, version=V3)
    assert heading == (f"payload `{head.format}` + n_points × `{point.format}`, datagram {fixed} + "
                       f"{point.size}·n_points bytes ({P.size_of(P.Kind.COMMAND, 1, version=V3)} … "
                       f"{P.size_of(P.Kind.COMMAND, P.PLAN_POINTS, version=V3)})")
    rows = _table(DOC[_heading("COMMAND").end():])
    head_rows = [r for r in rows if r[0].isdigit() and r[1] != "tag"]
    fmt, layout = _fields_format(head_rows)
    assert fmt == head.format and [a for a, _ in layout] == [24, 28, 36, 40]
    point_rows = [r for r in rows if "·j" in r[0]]
    assert [(r[0], _code(r[2])) for r in point_rows] == [("48 + 80·j", "5d"), ("88 + 80·j", "5d")]
    assert "<" + "".join(_code(r[2]) for r in point_rows) == point.format
    assert f"1 … {P.PLAN_POINTS}" in rows[2][3]  # n_points' range
    assert re.search(rf"^### BYE \(adapter → driver\), no payload, datagram {P.size_of(P.Kind.BYE, version=V3)} bytes$",
                     DOC, flags=re.M)


def test_the_v2_table_is_version_2_s_formats_and_sizes():
    rows = {r[0]: r for r in _table(_section("Version 2 drivers"))}
    for kind in (P.Kind.HELLO, P.Kind.WELCOME, P.Kind.STATE):
        assert _code(rows[kind.name][1]) == P.PAYLOAD_FORMATS[kind].format
        assert rows[kind.name][2] == f"{P.size_of(kind, version=P.VERSION)} bytes"
    assert rows["BYE"][2] == f"{P.size_of(P.Kind.BYE, version=P.VERSION)} bytes"
    assert P.Kind.RESTART not in P.PAYLOAD_FORMATS  # "no RESTART" in v2, as the section says
    assert "no RESTART" in _section("Version 2 drivers")


def test_kinds_flags_and_refuse_reasons_are_documented_with_their_codes():
    kinds = ", ".join(f"{k.value} {k.name}" for k in P.Kind)
    assert f"| 5 | kind | `B` | {kinds} |" in DOC
    layout = _section("Datagram layout")
    flag_rows = {r[0]: int(r[1]) for r in _table(layout[layout.index("| flag | bit |"):])}
    assert flag_rows == {f.name: f.value.bit_length() - 1 for f in P.Flag if f.value}
    reasons = "; ".join(f"{r.value} {r.name.lower()}" for r in P.RefuseReason)
    welcome = _table(DOC[_heading("WELCOME").end():])
    refuse = next(r for r in welcome if r[1] == "refuse_reason")[3]
    for r in P.RefuseReason:  # "0 accepted; 1 step_s is not 0.01; 2 busy (...); 3 fault (...)"
        word = {"STEP_S": "step_s"}.get(r.name, r.name.lower())
        assert re.search(rf"\b{r.value} {word}\b", refuse), (reasons, refuse)


def test_every_drop_reason_is_documented():
    checked = _section("What each side checks")
    missing = [r.value for r in P.DropReason if f"`{r.value}`" not in checked]
    assert not missing, f"drop reasons not in 'What each side checks': {missing}"
    auth = {m for m in re.findall(r"\[`(\w+)`, \*\*auth\*\*", checked)}
    assert auth == {r.value for r in P.AUTH_REASONS}


def test_the_v3_test_vector_is_what_the_code_computes():
    block = _section("Version 3 test vector").split("```", 2)[1]
    v = dict(re.findall(r"^(\w+)\s*=\s*([0-9a-f]+)\s*$", block, flags=re.M))
    psk, nonce_a, nonce_r = bytes.fromhex(v["psk"]), bytes.fromhex(v["nonce_a"]), bytes.fromhex(v["nonce_r"])
    session = int(v["session"], 16)
    assert keys.hello_key(psk, version=V3).hex() == v["hello_key"]
    key = keys.session_key(psk, session, nonce_a, nonce_r, version=V3)
    assert key.hex() == v["session_key"]
    bye = P.encode(P.Header(kind=P.Kind.BYE, session=session, seq=int(v["bye_seq"]), stamp_ns=int(v["bye_stamp"]),
                            version=V3), P.Bye(), key)
    assert bye.hex() == v["bye"] and bye[-16:].hex() == v["bye_tag"] and bye[4] == V3
    # the same vector as the wire format's own file
    pinned = dict(re.findall(r"^(\w+)\s*=\s*([0-9a-f]+)\s*$",
                             (Path(__file__).resolve().parents[3] / "docs" / "hil-protocol-v3-vectors.md").read_text(),
                             flags=re.M))
    assert pinned == v


def _options(command: str) -> set[str]:
    sub = next(a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction))
    return set(sub.choices[command]._option_string_actions)


@pytest.mark.parametrize("section, command", [("The emulator", "emulate"), ("The conformance checker", "hil-check")])
def test_every_option_the_document_names_exists(section, command):
    named = set(re.findall(r"(--[a-z][a-z0-9-]*)", _section(section)))
    assert named, section
    missing = sorted(named - _options(command))
    assert not missing, f"{section}: options not in 'python -m cosim {command}': {missing}"


def test_the_checker_section_lists_every_check_in_order():
    from cosim.hil.conformance import CHECK_NAMES

    text = _section("The conformance checker")
    listed = re.findall(r"`(\w+)`", text.split("Checks, in order:", 1)[1])
    assert listed == list(CHECK_NAMES)


def test_the_emulator_summary_keys_the_document_names_are_written():
    from cosim.hil.emulator import EmulatorConfig, ModelPlant, RobotEmulator

    bullet = _section("The emulator").split("`--summary-json F`", 1)[1]
    named = set(re.findall(r"`(\w+)`", bullet.split("`faults`", 1)[0])) | {"faults"}
    written = set(RobotEmulator(EmulatorConfig(port=0), ModelPlant(step_s=0.01)).summary_dict())
    assert len(named) > 15 and not named - written, f"documented but not written: {sorted(named - written)}"


def test_the_link_counters_the_document_names_are_the_adapter_s():
    from cosim.hil.link import HilLink, LinkConfig

    text = _section("The adapter")
    listed = text.split("a JSON object updated every", 1)[1].split("The master copies", 1)[0]
    named = set(re.findall(r"`(\w+)`", listed))
    assert named == set(HilLink(LinkConfig(port=47810)).link_counters())
