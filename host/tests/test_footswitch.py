"""The foot switch's configuration and its reports decoded into presses (dome.footswitch), and hidapi itself on a
computer with no pedal."""
import subprocess
import sys
from pathlib import Path

import pytest

from dome import footswitch as fs

DATA = Path(__file__).resolve().parents[2] / "tests" / "data" / "footswitch"


def _presses(recording: str, kind: str, offset: int) -> list[list[str]]:
    tracker = fs.PressTracker(kind, offset)
    return [p for r in fs.read_recording(DATA / recording) if (p := tracker.feed(r.data))]


def test_a_button_pedal_s_reports_give_one_press_per_tap_however_long_held():
    """X-keys' layout (pedal bits in byte 1): left, middle (held over two reports), right, then left and middle
    together — the middle counts when it goes down, not again while the left is released."""
    assert _presses("xkeys-pedal.jsonl", "buttons", 1) == [["2"], ["3"], ["4"], ["2"], ["3"]]


def test_a_keyboard_pedal_s_reports_name_their_keys_and_ignore_rollover_errors():
    assert _presses("keyboard-pedal.jsonl", "keyboard", 0) == [["b"], ["f13"], ["a", "lshift"]]
    assert fs.inputs_down(bytes([0, 0, 0x73, 0, 0, 0, 0, 0]), "keyboard") == {"f24"}
    assert fs.inputs_down(bytes([0, 0, 0xE9, 0, 0, 0, 0, 0]), "keyboard") == {"usage-0xe9"}
    assert fs.inputs_down(bytes([1, 0b10000001, 0, 0, 0]), "buttons", 1) == {"1", "8"}


def test_configuration_is_checked_naming_the_key_and_what_it_takes():
    ok = fs.FootswitchConfig.from_dict({"device": "05f3:0268", "offset": 1, "actions": {"2": "light", "3": "next"}})
    assert ok.vid_pid() == (0x05F3, 0x0268, None) and ok.action_of() == {"2": "light", "3": "next"}
    kb = fs.FootswitchConfig.from_dict({"device": "0c45:7403:SN1", "report": "keyboard", "actions": {"B": "abort"}})
    assert kb.vid_pid() == (0x0C45, 0x7403, "SN1") and kb.action_of() == {"b": "abort"}
    bad = [({"device": "5f3:268", "actions": {"1": "next"}}, r"device = '5f3:268': give VID:PID in hex"),
           ({"device": "05f3:0268", "actions": {"1": "launch"}}, r"1 = 'launch': one of next, light, abort"),
           ({"device": "05f3:0268", "actions": {"b": "next"}}, r"b: a button number 1..32"),
           ({"device": "05f3:0268", "report": "keyboard", "actions": {"foo": "next"}}, r"foo: a key name"),
           ({"device": "05f3:0268", "report": "mouse", "actions": {"1": "next"}}, r"report = 'mouse'"),
           ({"device": "05f3:0268"}, r"\[footswitch.actions\] is empty"),
           ({"device": "05f3:0268", "actions": {"1": "next"}, "light": 3}, r"unknown \[footswitch\] key"),
           ({"device": "05f3:0268", "actions": {"1": "next"}, "light_level": 0}, r"light_level: 1..100")]
    for d, message in bad:
        with pytest.raises(ValueError, match=message):
            fs.FootswitchConfig.from_dict(d)


def test_a_recording_with_a_bad_line_is_refused_with_its_line(tmp_path):
    p = tmp_path / "r.jsonl"
    p.write_text('{"t": 0, "hex": "0002"}\n{"t": 1, "hex": "zz"}\n')
    with pytest.raises(ValueError, match=r"r.jsonl:2: not a recorded report"):
        fs.read_recording(p)


def test_hidapi_on_a_computer_without_the_pedal_says_it_is_not_plugged_in():
    """The real hidapi (the wheel's libusb backend): enumerating works, opening an absent pedal is a plain message."""
    listed = fs.list_devices()
    assert isinstance(listed, list) and all(len(d["device"]) == 9 for d in listed)
    cfg = fs.FootswitchConfig.from_dict({"device": "05f3:0268", "offset": 1, "actions": {"2": "light"}})
    if any(d["device"] == "05f3:0268" for d in listed):
        pytest.skip("an X-keys pedal is plugged in here")
    with pytest.raises(fs.FootswitchError, match=r"no foot switch 05f3:0268 is plugged in \(`dome footswitch list`"):
        fs.open_hidapi(cfg)


def test_the_cli_lists_hid_devices_and_says_plainly_when_the_pedal_to_watch_is_absent():
    r = subprocess.run([sys.executable, "-m", "dome.cli", "footswitch", "list"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and r.stdout.strip(), r.stderr
    r = subprocess.run([sys.executable, "-m", "dome.cli", "footswitch", "watch", "05f3:0268", "--offset", "1",
                        "--seconds", "1"], capture_output=True, text=True, timeout=60)
    if r.returncode == 0:
        pytest.skip("an X-keys pedal is plugged in here")
    assert r.returncode == 2 and "no foot switch 05f3:0268 is plugged in" in r.stderr


def test_the_documented_footswitch_section_loads_and_a_bad_one_is_refused_by_name(tmp_path):
    """docs/domed.toml's [footswitch] example, uncommented, is what domed reads; a wrong action names itself."""
    from dome.daemon.config import DaemonConfig

    doc = (DATA.parents[2] / "docs" / "domed.toml").read_text().splitlines()
    start = next(i for i, ln in enumerate(doc) if ln.startswith("# [footswitch]"))
    block = []
    for ln in doc[start:]:
        if not ln.startswith("#"):
            break
        body = ln[2:].split("  #")[0].rstrip()
        if body and not body.startswith(" "):
            block.append(body)
    conf = tmp_path / "domed.toml"
    conf.write_text("\n".join(block) + "\n")
    cfg = fs.FootswitchConfig.from_dict(DaemonConfig.load(conf).footswitch)
    assert cfg.device == "05f3:0268" and cfg.action_of() == {"2": "light", "3": "next", "4": "abort"}
    conf.write_text(conf.read_text().replace('4 = "abort"', '4 = "shoot"'))
    with pytest.raises(ValueError, match=r"domed.toml: \[footswitch.actions\] 4 = 'shoot': one of next, light"):
        DaemonConfig.load(conf)
