"""The ROS message checks at every edge: each limit exactly at the limit and one representable
step past it (trajectory length, time_from_start, joint limits, the workspace radius straight
up, the quaternion norm), NaN and inf in every numeric field, every message checked; joint
name order as a property (Hypothesis). Pure NumPy: no ROS needed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dhlearn.config import load_robot_config, reach_bound
from dhlearn.ros.validate import (
    LIMIT_MARGIN_RAD,
    check_joint_target,
    MAX_TIME_FROM_START,
    MAX_TRAJECTORY_POINTS,
    QUATERNION_NORM_TOL,
    RejectedMessage,
    check_joint_trajectory,
    check_point_goal,
    check_pose_goal,
    quaternion_to_matrix,
)

CFG = load_robot_config("paper6r")
NAMES = list(CFG.joint_names)
HOME = list(CFG.home)
LO, HI = np.array(CFG.lower), np.array(CFG.upper)


def traj(points, names=NAMES):
    return check_joint_trajectory(CFG, names, points)


@pytest.mark.parametrize(
    "names, message",
    [
        (NAMES[:5], r"^joint_names has 5 names \['j1', 'j2', 'j3', 'j4', 'j5'\], the robot has 6: \['j1',"),
        (NAMES + ["j7"], r"^joint_names has 7 names"),
        (NAMES[:5] + ["j1"], r"^joint_names has duplicates: \['j1', 'j2', 'j3', 'j4', 'j5', 'j1'\]$"),
        (NAMES[:5] + ["elbow"], r"^unknown joint names \['elbow'\]; the robot's joints are \['j1', 'j2', 'j3', 'j4', 'j5', 'j6'\]$"),
    ],
)
def test_joint_name_errors(names, message):
    with pytest.raises(RejectedMessage, match=message):
        traj([(HOME, 0.0)], names)


def test_trajectory_length_at_and_past_its_bound():
    with pytest.raises(RejectedMessage, match=r"^trajectory has no points$"):
        traj([])
    ok = traj([(HOME, 0.0)] * MAX_TRAJECTORY_POINTS)
    assert len(ok) == MAX_TRAJECTORY_POINTS
    with pytest.raises(RejectedMessage, match=rf"^trajectory has {MAX_TRAJECTORY_POINTS + 1} points \(at most {MAX_TRAJECTORY_POINTS}\)$"):
        traj([(HOME, 0.0)] * (MAX_TRAJECTORY_POINTS + 1))


@pytest.mark.parametrize("t", [0.0, -0.0, 1e-300, MAX_TIME_FROM_START])
def test_time_from_start_at_its_bounds_is_accepted(t):
    (p,) = traj([(HOME, t)])
    assert p.time_from_start == t


@pytest.mark.parametrize("t", [-1e-300, -1.0, math.nextafter(MAX_TIME_FROM_START, math.inf), math.nan, math.inf, -math.inf])
def test_time_from_start_past_its_bounds_is_rejected(t):
    with pytest.raises(RejectedMessage, match=rf"^point 1: time_from_start {t} s is not in \[0, {MAX_TIME_FROM_START}\]$"):
        traj([(HOME, 0.0), (HOME, t)])


def test_times_may_repeat_but_never_go_back():
    assert [p.time_from_start for p in traj([(HOME, 1.0), (HOME, 1.0), (HOME, 2.0)])] == [1.0, 1.0, 2.0]
    before = math.nextafter(1.0, 0.0)
    with pytest.raises(RejectedMessage, match=rf"^point 2: time_from_start {before} s is before the previous point's 1.0 s$"):
        traj([(HOME, 0.5), (HOME, 1.0), (HOME, before)])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_positions_name_the_joints(bad):
    q = list(HOME)
    q[2] = bad
    q[5] = bad
    with pytest.raises(RejectedMessage, match=r"^point 1: non-finite position for joint\(s\) \['j3', 'j6'\]$"):
        traj([(HOME, 0.0), (q, 1.0)])
    # named in the message's order, not the robot's
    rev = NAMES[::-1]
    with pytest.raises(RejectedMessage, match=r"joint\(s\) \['j4', 'j1'\]$"):
        traj([(q, 0.0)], rev)


def test_position_count_and_type_errors():
    with pytest.raises(RejectedMessage, match=r"^point 0: 5 positions for 6 joints$"):
        traj([(HOME[:5], 0.0)])
    with pytest.raises(RejectedMessage, match=r"^point 0: 7 positions for 6 joints$"):
        traj([(HOME + [0.0], 0.0)])
    with pytest.raises(RejectedMessage, match=r"^point 0: positions are not numbers"):
        traj([(["a"] * 6, 0.0)])
    with pytest.raises(RejectedMessage, match=r"^point 0: positions are not numbers"):
        traj([(None, 0.0)])


def test_limits_exactly_and_one_ulp_past():
    at = traj([(list(LO), 0.0), (list(HI), 1.0)])
    assert [p.clamped for p in at] == [False, False]
    np.testing.assert_array_equal(at[0].q, LO)
    np.testing.assert_array_equal(at[1].q, HI)
    for j in range(6):
        for lim, toward in ((LO, -math.inf), (HI, math.inf)):
            q = list(HOME)
            q[j] = math.nextafter(lim[j], toward)
            (p,) = traj([(q, 0.0)])
            assert p.clamped, j
            assert p.q[j] == lim[j]
            np.testing.assert_array_equal(np.delete(p.q, j), np.delete(np.array(HOME), j))


def test_limit_margin_exactly_and_one_ulp_past():
    """Up to LIMIT_MARGIN_RAD past a limit the target is clamped (the MCU's rule); one ulp further
    the whole trajectory is rejected, naming the joint."""
    for j in range(6):
        for lim, sign, toward in ((LO, -1.0, -math.inf), (HI, 1.0, math.inf)):
            edge = lim[j] + sign * LIMIT_MARGIN_RAD
            q = list(HOME)
            q[j] = edge
            (p,) = traj([(q, 0.0)])
            assert p.clamped and p.q[j] == lim[j]
            q[j] = math.nextafter(edge, toward)
            with pytest.raises(RejectedMessage, match=rf"^point 1: joint {NAMES[j]} target .* rad is beyond its limits"):
                traj([(HOME, 0.0), (q, 1.0)])


@settings(max_examples=15, deadline=None)
@given(st.permutations(list(range(6))), st.lists(st.floats(-4.0, 4.0), min_size=6, max_size=6))
def test_any_name_order_gives_the_robots_order(perm, q):
    names = [NAMES[i] for i in perm]
    positions = [q[i] for i in perm]  # positions follow the message's names
    qa = np.array(q)
    if np.any((qa < LO - LIMIT_MARGIN_RAD) | (qa > HI + LIMIT_MARGIN_RAD)):
        with pytest.raises(RejectedMessage, match="is beyond its limits"):
            traj([(positions, 0.0)], names)
        return
    (p,) = traj([(positions, 0.0)], names)
    np.testing.assert_array_equal(p.q, np.clip(q, LO, HI))
    assert p.clamped == bool(np.any(np.clip(q, LO, HI) != qa))


# ---------------------------------------------------------------- Cartesian goals


def test_workspace_radius_straight_up_at_and_past_the_bound():
    bound = reach_bound(CFG)
    assert np.array_equal(check_point_goal(CFG, [0.0, 0.0, bound]).position, [0.0, 0.0, bound])
    past = math.nextafter(bound, math.inf)
    with pytest.raises(RejectedMessage, match=rf"^goal \[0\.0, 0\.0, {round(past, 4)}\] m is {past:.3f} m from the base, "
                                              rf"outside the workspace \(reach <= {bound:.3f} m\)$"):
        check_point_goal(CFG, [0.0, 0.0, past])
    with pytest.raises(RejectedMessage, match="outside the workspace"):
        check_pose_goal(CFG, [0.0, 0.0, -past], [0.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize("xyz", [[0.1, 0.2], [0.1, 0.2, 0.3, 0.4], [0.1, math.nan, 0.2], [math.inf, 0.0, 0.0]])
def test_goal_position_must_be_three_finite_numbers(xyz):
    with pytest.raises(RejectedMessage, match=r"^goal position must be 3 finite numbers, got \["):
        check_point_goal(CFG, xyz)


def test_quaternion_norm_at_and_past_its_tolerance():
    p = [0.2, 0.1, 0.3]
    for s in (1.0 - 0.999 * QUATERNION_NORM_TOL, 1.0 + 0.999 * QUATERNION_NORM_TOL):
        g = check_pose_goal(CFG, p, [0.0, 0.0, 0.0, s])
        np.testing.assert_allclose(g.rotation, np.eye(3), atol=1e-15)  # renormalised
        g = check_pose_goal(CFG, p, [s * math.sin(0.4), 0.0, 0.0, s * math.cos(0.4)])
        np.testing.assert_allclose(g.rotation @ g.rotation.T, np.eye(3), atol=1e-15)
    for s in (1.0 - 1.001 * QUATERNION_NORM_TOL, 1.0 + 1.001 * QUATERNION_NORM_TOL, 0.0):
        with pytest.raises(RejectedMessage, match=rf"^goal orientation quaternion has norm {s:.6f}, not 1"):
            check_pose_goal(CFG, p, [0.0, 0.0, 0.0, s])
    for bad in ([0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0, 0.0], [math.nan, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, math.inf]):
        with pytest.raises(RejectedMessage, match=r"^goal orientation must be 4 finite numbers \(x, y, z, w\), got \["):
            check_pose_goal(CFG, p, bad)
    g = check_pose_goal(CFG, p, [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(g.position, p)


@pytest.mark.parametrize("axis", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.48, -0.6, 0.64]])
@pytest.mark.parametrize("angle", [0.0, 0.3, -2.0, math.pi])
def test_quaternion_to_matrix_equals_rodrigues(axis, angle):
    """Reference: R = I + sin(t) K + (1 - cos(t)) K^2 for the quaternion (sin(t/2) a, cos(t/2))."""
    a = np.array(axis) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    quat = [*(math.sin(angle / 2) * a), math.cos(angle / 2)]
    np.testing.assert_allclose(quaternion_to_matrix(quat), R, atol=1e-15)


def test_goal_position_is_float64_and_named_to_four_decimals():
    g = check_point_goal(CFG, [0, 0, 1 // 2])  # ints from a careless publisher
    assert g.position.dtype == np.float64
    with pytest.raises(RejectedMessage, match=r"^goal \[0\.3, 0\.4, 0\.5123\] m is 0\.716 m from the base"):
        check_point_goal(CFG, [0.3, 0.4, 0.51234567])


def test_single_joint_target_errors_name_the_joint_without_a_prefix():
    q = np.array(HOME)
    q[1] = HI[1] + 2 * LIMIT_MARGIN_RAD
    with pytest.raises(RejectedMessage, match=r"^joint j2 target 1\.0672 rad is beyond its limits \[-2\.3562, 1\.0472\] rad "
                                              r"by more than the MCU's margin \(0\.01 rad\)$"):
        check_joint_target(CFG, q)
    np.testing.assert_array_equal(check_joint_target(CFG, np.array(HOME)), HOME)
