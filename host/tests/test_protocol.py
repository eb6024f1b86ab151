"""The Python codec against the shared vectors, byte for byte, and the host-side checks."""
import subprocess
import sys
from pathlib import Path

import pytest

from dome.protocol import codec, digest, messages

from . import vectors

ALL = vectors.load()
FRAMES = [v for v in ALL if "expect" in v]


def test_vector_file_has_every_kind():
    names = {v["name"] for v in ALL}
    assert {"crc_check_value", "bad_crc", "too_long", "stream_resync", "lamp_out_of_range"} <= names
    assert len(FRAMES) > 30
    # every message in the table appears in a vector
    assert {messages.BY_NAME[v["msg"]].id for v in FRAMES if "msg" in v} >= {
        m.id for m in messages.BY_NAME.values() if m.kind != "reply" or m.name in ("OK", "ERROR", "IDENTITY")}


def test_crc_and_cobs_anchors():
    crc = [v for v in ALL if "crc" in v]
    assert crc and all(codec.crc16(v["crc_input"]) == v["crc"] for v in crc)
    cobs_vectors = [v for v in ALL if "raw" in v]
    assert len(cobs_vectors) == 5
    for v in cobs_vectors:
        assert codec.cobs.encode(v["raw"]) == v["encoded"]
        assert codec.cobs.decode(v["encoded"]) == v["raw"]


def test_sequence_digest_covers_the_bytes_of_the_shared_vector():
    v = next(v for v in ALL if v["name"] == "seq_digest_example")
    config = dict(seq_id=513, trigger="CONTROLLER", pacing="HOST_ACK", focus_lead_ms=0, release_ms=20, interval_ms=0,
                  frames=[(37, 500, 2000, 5000), (0, 10, 30000, 50)])
    assert digest.digest_bytes(**config) == v["crc_input"]
    assert digest.sequence_digest(**config) == v["crc"]
    # every part counts: another lamp, pulse, release time or sequence id gives another digest
    for change in (dict(frames=[(37, 500, 2000, 5000), (1, 10, 30000, 50)]), dict(frames=[(37, 501, 2000, 5000),
                   (0, 10, 30000, 50)]), dict(release_ms=21), dict(seq_id=514), dict(pacing="FREE_RUN")):
        assert digest.sequence_digest(**{**config, **change}) != v["crc"], change


@pytest.mark.parametrize("v", FRAMES, ids=lambda v: v["name"])
def test_frame_vector(v):
    items = codec.StreamDecoder().feed(v["wire"])
    if v["expect"] == "NONE":
        assert items == []
        return
    assert len(items) == 1
    item = items[0]
    if v["expect"] != "READY":
        assert isinstance(item, codec.FrameError) and item.code == v["expect"]
        return
    assert isinstance(item, codec.Frame)
    assert item.seq == v["seq"]
    if "msg" in v:
        assert item.name == v["msg"]
        assert item.fields == v["fields"]
        assert codec.encode(v["seq"], v["msg"], **v["fields"]) == v["wire"]  # and back, byte for byte
    else:
        assert item.msg_id == v["msg_id"]


@pytest.mark.parametrize("v", [v for v in FRAMES if "reply" in v], ids=lambda v: v["name"])
def test_reply_vector_decodes(v):
    (reply,) = codec.StreamDecoder().feed(v["reply"])
    assert isinstance(reply, codec.Frame) and reply.fields is not None
    if v["expect"] != "READY":
        assert reply.name == "ERROR" and reply.seq == 0 and reply.fields["cmd"] == 0
        assert messages.ERROR_NAMES[reply.fields["code"]] == v["expect"]
    elif "error" in v:
        code, field = v["error"]
        assert reply.name == "ERROR" and reply.seq == v["seq"]
        assert (messages.ERROR_NAMES[reply.fields["code"]], reply.fields["field"]) == (code, field)


@pytest.mark.parametrize("v", [v for v in FRAMES if "error" in v], ids=lambda v: v["name"])
def test_host_refuses_what_firmware_refuses(v):
    (frame,) = codec.StreamDecoder().feed(v["wire"])
    assert messages.check_command(frame.msg_id, frame.payload) == v["error"]
    spec = messages.BY_ID.get(frame.msg_id)
    if v["error"][0] == "RANGE":
        values = dict(zip(spec.field_names, spec.struct.unpack(frame.payload)))
        with pytest.raises(messages.RangeError) as err:
            codec.encode(1, spec.name, **values)
        assert err.value.field_index == v["error"][1]


def test_valid_commands_pass_the_host_check():
    for v in FRAMES:
        if "msg" in v and messages.BY_NAME[v["msg"]].kind == "command" and "error" not in v:
            (frame,) = codec.StreamDecoder().feed(v["wire"])
            assert messages.check_command(frame.msg_id, frame.payload) is None, v["name"]


def test_stream_resynchronises():
    (v,) = [v for v in ALL if "frames" in v]
    items = codec.StreamDecoder().feed(v["wire"])
    assert sum(isinstance(i, codec.Frame) for i in items) == v["frames"]
    assert sum(isinstance(i, codec.FrameError) for i in items) == v["errors"]
    # byte at a time gives the same result
    dec, items2 = codec.StreamDecoder(), []
    for b in v["wire"]:
        items2 += dec.feed(bytes([b]))
    assert [type(i) for i in items2] == [type(i) for i in items]


def test_enum_names_accepted_and_checked():
    wire = codec.encode(1, "SEQ_CONFIG", seq_id=1, frame_count=1, trigger="HOST", pacing="FREE_RUN",
                        focus_lead_ms=0, release_ms=10, interval_ms=0)
    (f,) = codec.StreamDecoder().feed(wire)
    assert f.fields["trigger"] == 1 and f.fields["pacing"] == 1
    with pytest.raises(ValueError, match="not one of"):
        codec.encode(1, "SEQ_CONFIG", seq_id=1, frame_count=1, trigger="SOMETIMES", pacing=0,
                     focus_lead_ms=0, release_ms=10, interval_ms=0)
    with pytest.raises(TypeError, match="missing fields"):
        codec.encode(1, "SEQ_START")


def test_generated_tables_are_current():
    root = Path(__file__).resolve().parents[2]
    r = subprocess.run([sys.executable, str(root / "protocol" / "gen.py"), "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
