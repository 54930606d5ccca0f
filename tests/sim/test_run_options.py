"""`cg-sim run` options parsed at the command line (no run started)."""

from __future__ import annotations

import argparse

import pytest

from sim.runner import RunConfig, obstacle_arg
from sim.world import BoxObstacle


def test_obstacle_option_builds_a_box_with_optional_yaw():
    assert obstacle_arg("2,1,3,0.5,0.5,3") == BoxObstacle((2.0, 1.0, 3.0), (0.5, 0.5, 3.0), 0.0)
    assert obstacle_arg("0,0,1,1,2,1,0.3").yaw_rad == 0.3
    assert RunConfig(obstacles=(obstacle_arg("2,1,3,0.5,0.5,3"),)).obstacles[0].center_enu_m == (2.0, 1.0, 3.0)


@pytest.mark.parametrize("text, match", [("1,2,3", "6 or 7 numbers"), ("a,b,c,d,e,f", "numbers"),
                                         ("1,2,3,0,1,1", "positive"), ("1,2,3,1,1,1,nan", "finite")])
def test_bad_obstacle_option_is_a_clear_argparse_error(text, match):
    with pytest.raises(argparse.ArgumentTypeError, match=match):
        obstacle_arg(text)


def test_a_stall_timeout_within_the_daemons_named_message_wait_is_refused():
    from planner.daemon import LOCKSTEP_NAMED_LOST_S
    with pytest.raises(ValueError, match="stall_timeout_s: need more than"):
        RunConfig(stall_timeout_s=LOCKSTEP_NAMED_LOST_S)
    assert RunConfig(stall_timeout_s=LOCKSTEP_NAMED_LOST_S + 1.0).stall_timeout_s > LOCKSTEP_NAMED_LOST_S
