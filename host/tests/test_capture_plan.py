"""The capture's plan (dome.capture.plan): pure functions, checked without a simulator."""
from dome.capture.plan import ShotList, check_lamp, check_spacing, shot_list, space_needed


def test_a_check_shot_comes_every_so_many_frames_and_at_the_end():
    plan = shot_list(list(range(10, 50)), check=10, every=16)
    checks = [i for i, k in enumerate(plan.kinds) if k == "check"]
    assert [plan.lamps[i] for i in checks] == [10, 10, 10]
    assert [sum(1 for k in plan.kinds[:i] if k == "frame") for i in checks] == [16, 32, 40]
    assert [k for k, kind in zip(plan.lamps, plan.kinds) if kind == "frame"] == list(range(10, 50))


def test_no_check_lamp_means_frames_only_and_no_lamps_a_check_shot_alone():
    assert shot_list([3, 4], check=None, every=16) == ShotList([3, 4], ["frame", "frame"])
    assert shot_list([], check=0, every=16) == ShotList([0], ["check"])


def test_a_quick_camera_spreads_the_check_shots_so_their_lamp_recovers():
    # 55 ms a frame against a 1 s re-fire interval: 19 frames between check shots, more than 16
    spacing = check_spacing(1000, 0.055)
    assert spacing == 19
    plan = shot_list(list(range(64)), check=0, every=16, spacing=spacing)
    at = [sum(1 for k in plan.kinds[:i] if k == "frame") for i, k in enumerate(plan.kinds) if k == "check"]
    assert at == [21, 43, 64]
    assert check_spacing(1000, None) == 0 and check_spacing(None, 0.5) == 0


def test_the_check_lamp_is_the_first_unless_check_shots_are_off():
    assert check_lamp([7, 8, 9], 16) == 7
    assert check_lamp([7, 8, 9], 0) is None and check_lamp([7, 8, 9], 0, owed=True) == 7
    assert check_lamp([], 16) is None


def test_space_needed_counts_frames_with_their_copies_and_the_check_shots():
    assert space_needed(frame_bytes=10, original_bytes=3, frames_left=40, check_shot_every=16) == 400 + 2 * 3
    assert space_needed(10, 3, 40, 0) == 400
