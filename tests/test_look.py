"""The operator's frame and the look (occupancy/look.py): pure, no map."""

import math

import pytest

from occupancy.look import Look, LookSettings, wrap

DT = 1.0 / 30.0


def test_off_the_operator_frame_is_the_vehicles_and_the_yaw_rate_passes_through():
    look = Look(LookSettings(rate_radps=0.0))
    for yaw in (0.0, 1.0, -2.5):
        assert look.begin_step(yaw, 0.8, DT) == 0.0
        assert look.to_h(0.5, 0.2) == (0.5, 0.2)
        look.decide(True, math.pi / 2, math.pi / 2, True, True, True, 1.0)
        assert look.target_rad is None
        assert look.yaw_rate(0.8) == 0.8


def test_the_operators_heading_integrates_its_yaw_rate_and_the_offset_is_the_vehicles_lead():
    look = Look()
    look.begin_step(0.3, 0.0, DT)  # the first step: the operator's heading is the vehicle's
    assert look.offset_rad == 0.0
    for _ in range(30):  # the operator turns 0.5 rad/s for 1 s; the vehicle turned 0.45 (lag)
        look.begin_step(0.3, 0.5, DT)
    assert look.begin_step(0.3 + 0.45, 0.0, DT) == pytest.approx(-0.05, abs=1e-9)


def test_a_command_of_the_operators_frame_keeps_its_world_direction_when_the_camera_turns():
    look = Look()
    look.begin_step(0.0, 0.0, DT)
    look.begin_step(math.pi / 2, 0.0, DT)  # the vehicle turned 90 degrees left, the operator did not
    x, y = look.to_h(0.0, 0.5)  # the operator strafes left: along the vehicle's new forward axis
    assert (x, y) == (pytest.approx(0.5), pytest.approx(0.0, abs=1e-12))


def test_it_leads_toward_an_unknown_direction_turns_there_and_keeps_it_while_the_operator_does():
    look = Look()
    look.begin_step(0.0, 0.0, DT)
    look.decide(True, math.pi / 2, math.pi / 2, True, False, False, None)  # a strafe left into space not seen free
    # first past the direction (the far flank of the path), then back
    assert look.kind == "lead" and look.target_rad == pytest.approx(math.radians(90.0 + 20.0))
    assert look.turning_to_lead()
    assert look.yaw_rate(0.0) == pytest.approx(1.0)  # at most rate_radps
    yaw, furthest, waited = 0.0, 0.0, 0
    for _ in range(200):
        yaw += look.yaw_rate(0.0) * DT
        offset = look.begin_step(yaw, 0.0, DT)
        furthest = max(furthest, offset)
        waited += look.turning_to_lead()
        # seen now, the strafe is ahead in H; the lead stays latched while the operator strafes
        look.decide(True, wrap(math.pi / 2 - offset), wrap(math.pi / 2 - offset), False, False, False, None)
    assert furthest == pytest.approx(math.radians(90.0 + 20.0), abs=math.radians(3.5))
    assert look.offset_rad == pytest.approx(math.pi / 2, abs=math.radians(1.5))
    assert 60 < waited < 120  # 110 degrees out at 1 rad/s, then back within the deadband: 2-4 s, not for ever
    assert not look.turning_to_lead() and look.kind == "lead"
    forward_h = wrap(0.0 - look.offset_rad)  # the operator flies forward again
    look.decide(True, forward_h, forward_h, False, False, False, None)
    assert look.target_rad is None and look.yaw_rate(0.0) < 0.0  # back toward the operator's heading


def test_no_turn_for_what_is_in_view_nor_without_a_horizontal_command():
    look = Look()
    look.begin_step(0.0, 0.0, DT)
    look.decide(True, math.radians(10.0), math.radians(10.0), True, False, False, None)
    assert look.target_rad is None
    look.decide(False, math.pi / 2, math.pi / 2, True, True, True, -1.0)
    assert look.target_rad is None and look.yaw_rate(0.1) == 0.1


def turn(look: Look, yaw: float, steps: int, decide) -> float:
    """Fly the look's yaw rate for `steps` steps (the vehicle turns as told), calling decide(look) each step."""
    for _ in range(steps):
        yaw += look.yaw_rate(0.0) * DT
        look.begin_step(yaw, 0.0, DT)
        decide(look)
    return yaw


def test_a_search_starts_when_stopped_and_looks_side_to_side_while_no_way_is_known():
    look = Look(LookSettings(search_max_deg=90.0, dwell_s=1.0))
    look.begin_step(0.0, 0.0, DT)
    look.decide(True, 0.0, 0.0, False, False, True, math.radians(-60.0))  # blocked but still moving: no search
    assert look.target_rad is None
    look.decide(True, 0.0, 0.0, False, True, True, math.radians(-170.0))  # stopped: the side of the plan, not behind
    assert look.kind == "search" and look.target_rad == pytest.approx(math.radians(-90.0))

    def blocked(lk: Look) -> None:  # the command stays forward in O: in H it is minus the offset
        lk.decide(True, wrap(-lk.offset_rad), wrap(-lk.offset_rad), False, True, True, math.radians(30.0))

    assert not look.searched_around
    yaw = turn(look, 0.0, 110, blocked)  # 3.7 s: turned (~2 s) and held 1 s: now the other side
    assert look.kind == "search" and look.target_rad == pytest.approx(math.radians(90.0))
    assert not look.searched_around  # one side seen: the avoidance does not go elsewhere to look yet
    yaw = turn(look, yaw, 150, blocked)  # and back again: what is near is seen every few seconds
    assert look.kind == "search" and look.target_rad == pytest.approx(math.radians(-90.0))
    assert look.searched_around  # both sides seen from here: a viewpoint may be worth the trip
    # the operator asks for another direction: a new search, beside that one
    look.decide(True, math.radians(90.0) - look.offset_rad, math.radians(90.0) - look.offset_rad, False, True, True,
                0.5)
    assert look.kind == "search" and abs(look.target_rad - math.radians(90.0)) > math.radians(80.0)
    assert not look.searched_around


def test_a_search_without_a_plan_through_unknown_space_still_looks_side_to_side():
    # No way, not even through unknown space: held still and looking ahead, a vehicle whose estimate
    # drifts crabs unseen into what is beside it. It looks at both sides in turn all the same.
    look = Look(LookSettings(search_max_deg=90.0, dwell_s=1.0))
    look.begin_step(0.0, 0.0, DT)

    def blocked(lk: Look) -> None:
        lk.decide(True, wrap(-lk.offset_rad), wrap(-lk.offset_rad), False, True, True, None)

    blocked(look)
    assert look.kind == "search" and abs(look.target_rad) == pytest.approx(math.radians(90.0))
    first = look.target_rad
    turn(look, 0.0, 110, blocked)
    assert look.kind == "search" and look.target_rad == pytest.approx(-first)


def test_a_search_ends_once_a_way_is_known_for_a_few_steps_not_at_one_flicker():
    look = Look()
    look.begin_step(0.0, 0.0, DT)
    look.decide(True, 0.0, 0.0, False, True, True, 1.0)
    assert look.kind == "search"
    look.decide(True, 0.0, 0.0, False, False, False, None)  # one step with a way: a flicker
    look.decide(True, 0.0, 0.0, False, True, True, 1.0)
    assert look.kind == "search"
    for _ in range(5):
        look.decide(True, 0.0, 0.0, False, False, False, None)
    assert look.kind == "" and look.target_rad is None


def test_a_lead_straight_behind_settles_on_one_side_when_the_direction_flips_across_the_back():
    look = Look()
    look.begin_step(0.0, 0.0, DT)
    yaw, offsets = 0.0, []
    for step in range(400):  # backing straight away: the direction in O wobbles across +-180 degrees
        behind_o = math.pi - 0.02 if step % 2 else -math.pi + 0.02
        look.decide(True, wrap(behind_o - look.offset_rad), wrap(behind_o - look.offset_rad), True, False, False, None)
        yaw += look.yaw_rate(0.0) * DT
        offsets.append(look.begin_step(yaw, 0.0, DT))
    settled = offsets[-100:]
    assert max(settled) - min(settled) < math.radians(2.0)  # still, not swinging round
    assert abs(settled[-1]) == pytest.approx(math.radians(175.0), abs=math.radians(1.5))
    assert not look.turning_to_lead()  # so the vehicle may go


def test_a_target_behind_is_approached_from_one_side_without_flipping():
    look = Look()
    look.begin_step(0.0, 0.0, DT)
    # straight back: clamped to 175 degrees left
    look.decide(True, math.pi - 0.01, math.pi - 0.01, True, False, False, None)
    yaw, rates = 0.0, []
    for _ in range(400):
        rates.append(look.yaw_rate(0.0))
        yaw += rates[-1] * DT
        offset = look.begin_step(yaw, 0.0, DT)
        look.decide(True, wrap(math.pi - 0.01 - offset), wrap(math.pi - 0.01 - offset), False, False, False, None)
    assert min(rates) >= 0.0
    assert look.offset_rad == pytest.approx(math.radians(175.0), abs=math.radians(1.5))
