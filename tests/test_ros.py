"""The ROS 1 bridge.

Part 1 needs no ROS: the message checks and the bridge's control loop against the simulated
firmware in-process (bad messages never reach it). Part 2 starts a real roscore on a free port,
robot_state_publisher with the checked-in URDF, ``dhlearn mcu-sim`` and ``dhlearn ros-bridge``
as separate processes, and checks tf against dhlearn's FK, a goal reached, and refusals.
Without ROS, part 2 FAILS (CI installs ROS through scripts/setup.sh). Budget: about 30 s.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dhlearn.config import load_robot_config
from dhlearn.mcu.firmware import Firmware, FirmwareSettings
from dhlearn.protocol.client import McuClient
from dhlearn.protocol.messages import McuState
from dhlearn.ros import ROBOT_STATE_PUBLISHER, RosUnavailable, require_ros
from dhlearn.ros.core import LEVEL_ERROR, BridgeCore
from dhlearn.ros.goals import PolicyGoalHandler
from dhlearn.ros.validate import (
    CartesianGoal,
    RejectedMessage,
    LIMIT_MARGIN_RAD,
    check_joint_trajectory,
    check_point_goal,
    check_pose_goal,
    quaternion_to_matrix,
    reach_bound,
)

ROOT = Path(__file__).resolve().parent.parent
URDF = ROOT / "configs" / "robots" / "paper6r.urdf"
TF_FK_TOL = 1e-6  # m (and rad-ish on rotation entries): tf from robot_state_publisher vs dhlearn FK
REACH_TOL = 5e-3  # m: the arm at the goal
STARTUP_TIMEOUT = 30.0  # s: roscore, torch import in the bridge
MOVE_TIMEOUT = 20.0  # s: the slowest joint moves 1.5 rad/s

CFG = load_robot_config("paper6r")
NAMES = list(CFG.joint_names)


# ----------------------------------------------------------------------------- part 1: no ROS
def test_ros_package_imports_without_ros():
    code = ("import sys, dhlearn.ros, dhlearn.ros.core, dhlearn.ros.goals, dhlearn.ros.validate, dhlearn.cli;"
            "assert 'rospy' not in sys.modules, 'rospy imported'; "
            "assert '/usr/lib/python3/dist-packages' not in sys.path")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_require_ros_error_names_the_packages(monkeypatch, tmp_path):
    monkeypatch.setenv("DHLEARN_ROS_PYTHONPATH", str(tmp_path))  # an empty dir: no ROS there
    code = ("import sys; sys.path = [p for p in sys.path if 'dist-packages' not in p]\n"
            "from dhlearn.ros import require_ros, RosUnavailable\n"
            "try:\n    require_ros()\nexcept RosUnavailable as e:\n    print(e)\nelse:\n    print('NO ERROR')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert "ROS 1 not found" in out and "python3-rospy" in out and "ros-core" in out, out


def test_trajectory_reordered_and_clamped():
    order = [5, 0, 1, 2, 3, 4]
    q = np.array([0.1, -0.2, 0.3, -0.4, 0.5, CFG.upper[5] + 0.9 * LIMIT_MARGIN_RAD])  # j6 just past its limit
    pts = check_joint_trajectory(CFG, [NAMES[i] for i in order], [(q[order], 0.0), (q[order], 1.5)])
    assert len(pts) == 2 and pts[1].time_from_start == 1.5
    np.testing.assert_array_equal(pts[0].q[:5], q[:5])
    assert pts[0].q[5] == CFG.upper[5] and pts[0].clamped
    assert LIMIT_MARGIN_RAD == Firmware(CFG).settings.range_tolerance == 0.01  # the MCU's margin, one source


@pytest.mark.parametrize("index, value", [(0, 1e30), (5, 9.0), (1, CFG.lower[1] - 1.1 * 0.01), (0, -1e30)])
def test_trajectory_beyond_the_mcu_margin_is_rejected(index, value):
    q = [0.0] * 6
    q[index] = value
    with pytest.raises(RejectedMessage) as e:
        check_joint_trajectory(CFG, NAMES, [([0.0] * 6, 0.0), (q, 1.0)])
    assert f"point 1: joint {NAMES[index]} target" in str(e.value) and "margin" in str(e.value)


@pytest.mark.parametrize("names, points, why", [
    (NAMES[:5], [([0.0] * 5, 0.0)], "has 5 names"),
    (NAMES[:5] + ["j1"], [([0.0] * 6, 0.0)], "duplicates"),
    (NAMES[:5] + ["wrist"], [([0.0] * 6, 0.0)], "unknown joint names"),
    (NAMES, [], "no points"),
    (NAMES, [([0.0] * 5, 0.0)], "5 positions for 6 joints"),
    (NAMES, [([0.0, math.nan, 0, 0, 0, 0], 0.0)], "non-finite position for joint(s) ['j2']"),
    (NAMES, [([0.0, 0, 0, 0, 0, math.inf], 0.0)], "non-finite"),
    (NAMES, [([0.0] * 6, 1.0), ([0.0] * 6, 0.5)], "before the previous"),
    (NAMES, [([0.0] * 6, -1.0)], "time_from_start"),
])
def test_trajectory_rejections(names, points, why):
    with pytest.raises(RejectedMessage, match=None) as e:
        check_joint_trajectory(CFG, names, points)
    assert why in str(e.value)


def test_cartesian_goal_checks():
    assert 0.55 < reach_bound(CFG) < 0.56  # a2 + d2 + d4 = 0.557 m
    np.testing.assert_array_equal(check_point_goal(CFG, (0.3, 0.1, -0.2)).position, [0.3, 0.1, -0.2])
    for bad in [(2.0, 0.0, 0.0), (math.nan, 0, 0), (0, 0)]:
        with pytest.raises(RejectedMessage):
            check_point_goal(CFG, bad)
    with pytest.raises(RejectedMessage, match="norm"):
        check_pose_goal(CFG, (0.3, 0.0, 0.0), (0, 0, 0, 0))
    R = check_pose_goal(CFG, (0.3, 0.0, 0.0), (0, 0, math.sin(0.25), math.cos(0.25))).rotation
    np.testing.assert_allclose(R, [[math.cos(0.5), -math.sin(0.5), 0], [math.sin(0.5), math.cos(0.5), 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix((0, 0, 0, 1)), np.eye(3))


def test_ik_goal_handler_reaches_and_refuses():
    import torch

    import dhlearn
    from dhlearn.ros.goals import IkGoalHandler

    robot = dhlearn.load_robot("paper6r")
    h = IkGoalHandler(robot)
    q_goal = torch.tensor([0.6, -0.9, -0.6, 0.5, -1.1, 0.4], dtype=torch.float64)
    T = robot.fk(q_goal).numpy()
    h.set_goal(check_point_goal(CFG, T[:3, 3]), np.asarray(CFG.home))
    q = h.step(np.asarray(CFG.home))
    assert h.step(q) is None  # one target per goal
    assert np.all(q >= np.asarray(CFG.lower)) and np.all(q <= np.asarray(CFG.upper))
    assert np.linalg.norm(robot.fk(torch.tensor(q)).numpy()[:3, 3] - T[:3, 3]) < 1e-4
    # the base origin is inside the reach sphere but no configuration reaches it (|p_xy| >= d2)
    with pytest.raises(RejectedMessage, match="outside the workspace"):
        h.set_goal(check_point_goal(CFG, (0.0, 0.0, 0.0)), np.asarray(CFG.home))
    # a full pose goal
    h.set_goal(CartesianGoal(T[:3, 3], T[:3, :3]), np.asarray(CFG.home))
    Tq = robot.fk(torch.tensor(h.step(np.asarray(CFG.home)))).numpy()
    np.testing.assert_allclose(Tq, T, atol=1e-4)


class _FirmwareSerial:
    """A pyserial stand-in that runs the simulated firmware in-process on a fake clock."""

    def __init__(self, fw: Firmware, clock) -> None:
        self.fw, self.clock, self.out = fw, clock, bytearray()

    def write(self, data: bytes) -> int:
        self.out += self.fw.step(bytes(data), self.clock())
        return len(data)

    def read(self, n: int) -> bytes:
        self.out += self.fw.step(b"", self.clock())
        data, self.out = bytes(self.out[:n]), self.out[n:]
        return data

    def close(self) -> None:
        pass


@pytest.fixture
def sim_core():
    t = [100.0]
    fw = Firmware(CFG, FirmwareSettings(), now=t[0])
    client = McuClient("inproc", serial_port=_FirmwareSerial(fw, lambda: t[0]), timeout=0.2)
    client.handshake(CFG)
    policy_out = {"q": None}
    rejected, diags = [], []
    core = BridgeCore(client, CFG, PolicyGoalHandler(lambda q, g: policy_out["q"]),
                      on_rejected=rejected.append, on_diagnostics=diags.append)

    def advance(seconds: float, dt: float = 0.005) -> None:
        for _ in range(int(round(seconds / dt))):
            t[0] += dt
            core.spin_once(t[0])

    advance(0.05)
    advance.clock = t
    return fw, core, advance, rejected, diags, policy_out


def _request(core, advance, kind):
    """core.request() blocks until the loop answers: run it in a thread, spin the loop here."""
    import threading

    res = {}
    th = threading.Thread(target=lambda: res.update(r=core.request(kind, timeout=2.0)))
    th.start()
    while th.is_alive():
        advance(0.005)
    return res["r"]


def test_core_forwards_checked_targets_and_refuses_bad_ones(sim_core):
    fw, core, advance, rejected, diags, policy_out = sim_core
    # not enabled yet: a valid trajectory is checked, then refused by the loop, not forwarded
    core.submit_trajectory(NAMES, [([0.0] * 6, 0.0)])
    advance(0.05)
    assert "not enabled" in rejected[-1] and fw.counters.targets_applied == 0
    rejected.clear()

    ok, msg = _request(core, advance, "enable")
    assert ok, msg
    assert fw.state == McuState.ENABLED
    applied0 = fw.counters.targets_applied
    target_before = fw.target.copy()

    bad = [
        (NAMES[:5], [([0.0] * 5, 0.0)]),
        (NAMES, [([0.0, math.nan, 0, 0, 0, 0], 0.0)]),
        (list(reversed(NAMES)), [([0.0] * 5 + [math.inf], 0.0)]),
    ]
    for names, pts in bad:
        with pytest.raises(RejectedMessage):
            core.submit_trajectory(names, pts)
    advance(0.3)
    assert len(rejected) == 3
    np.testing.assert_array_equal(fw.target, target_before)  # nothing reached the MCU
    assert fw.counters.rx_rejected == 0 and fw.state == McuState.ENABLED  # watchdog fed meanwhile
    assert fw.counters.targets_applied > applied0  # the hold target kept streaming

    # a policy that outputs NaN: dropped with a reason, the MCU keeps the last target
    policy_out["q"] = np.full(6, math.nan)
    core.submit_goal(check_point_goal(CFG, (0.3, 0.0, -0.1)))
    advance(0.2)
    assert "invalid target" in rejected[-1]
    np.testing.assert_array_equal(fw.target, target_before)
    assert fw.counters.rx_rejected == 0

    # a policy that raises (e.g. PolicyError on a non-finite output): dropped, the loop goes on
    def boom(q, g):  # type: ignore[no-untyped-def]
        raise ValueError("policy output 'q_target_next' is not finite")

    core.goal_handler.policy = boom
    core.submit_goal(check_point_goal(CFG, (0.3, 0.0, -0.1)))
    advance(0.2)
    assert "failed" in rejected[-1] and "not finite" in rejected[-1]
    np.testing.assert_array_equal(fw.target, target_before)
    assert fw.state == McuState.ENABLED  # the loop kept feeding the watchdog

    # an absurd target (j1 = 1e30): rejected with the reason, nothing sent, the arm holds
    n_rej = len(rejected)
    with pytest.raises(RejectedMessage):
        core.submit_trajectory(NAMES, [([1e30, -0.6, -0.2, 0.1, -0.8, 0.0], 0.0)])
    advance(0.2)
    assert len(rejected) == n_rej + 1 and "joint j1 target 1e+30 rad is beyond its limits" in rejected[-1]
    np.testing.assert_array_equal(fw.target, target_before)
    # a policy output beyond the margin: dropped with the reason, never clamped into a full-range move
    core.goal_handler.policy = lambda q, g: np.array([0.0, 0.0, 0.0, 0.0, 0.0, 7.0])
    core.submit_goal(check_point_goal(CFG, (0.3, 0.0, -0.1)))
    advance(0.2)
    assert "joint j6 target 7 rad is beyond its limits" in rejected[-1] and "goal dropped" in rejected[-1]
    np.testing.assert_array_equal(fw.target, target_before)

    # a good trajectory, with a value just past the limit (within the margin): clamped as the MCU would
    q_goal = np.array([0.2, -0.6, -0.2, 0.1, -0.8, CFG.upper[5] + 0.005])
    core.submit_trajectory(NAMES, [(q_goal, 0.0)])
    advance(3.0)
    want = np.minimum(q_goal, CFG.upper)
    np.testing.assert_allclose(fw.target, want, atol=1e-6)  # float32 on the wire
    np.testing.assert_allclose(core.joint_positions, want, atol=1e-5)
    assert fw.counters.rx_rejected == 0

    # e-stop: latched, motion dropped, reported as an error; motion refused until enabled again
    ok, msg = _request(core, advance, "estop")
    advance(0.05)
    assert ok and fw.state == McuState.ESTOP
    d = core.diagnostics()
    assert d.level == LEVEL_ERROR and "e-stop" in d.message
    n_rej = len(rejected)
    core.submit_trajectory(NAMES, [([0.0] * 6, 0.0)])
    advance(0.05)
    assert len(rejected) == n_rej + 1 and "not enabled (ESTOP)" in rejected[-1]
    assert _request(core, advance, "clear")[0] and _request(core, advance, "enable")[0]
    assert fw.state == McuState.ENABLED


def test_core_reports_watchdog_fault(sim_core):
    fw, core, advance, rejected, diags, _ = sim_core
    assert _request(core, advance, "enable")[0]
    advance.clock[0] += 1.0  # the bridge stalled for 1 s: nothing sent, the watchdog trips
    advance(0.05)
    d = core.diagnostics()
    assert fw.state == McuState.FAULT and d.level == LEVEL_ERROR and "watchdog" in d.message
    assert diags[-1].level == LEVEL_ERROR  # published at once, not only at 1 Hz
    # the watchdog ended the session: the loop stops sending in it (no NACK storm)
    assert core.client.session_id == 0 and not fw.session_open
    rx = fw.counters.rx_frames
    advance(0.5)
    assert fw.counters.rx_frames == rx
    # clear opens a new session first (an explicit request), then enable works again
    assert _request(core, advance, "clear")[0] and fw.state == McuState.DISABLED
    assert _request(core, advance, "enable")[0] and fw.state == McuState.ENABLED and fw.session_open


# ----------------------------------------------------------------------------- part 2: real ROS
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(procs: list[subprocess.Popen]) -> None:
    """SIGINT every process group (newest first), then SIGKILL what is left after 5 s."""
    for p in reversed(procs):
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + 5.0
    for p in reversed(procs):
        try:
            p.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


def _wait(cond, timeout: float, what: str, procs=()):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        for p in procs:
            if p.poll() is not None:
                pytest.fail(f"{what}: process {' '.join(map(str, p.args[:5]))} exited with {p.returncode}")
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def ros_stack(tmp_path_factory):
    """roscore, robot_state_publisher, mcu-sim (pty) and the bridge; the test's own node."""
    try:
        require_ros()
    except RosUnavailable as e:
        pytest.fail(f"ROS 1 is needed for this test; install it with `bash scripts/setup.sh none`: {e}")
    for exe in ("roscore", ROBOT_STATE_PUBLISHER):
        if not shutil.which(exe):
            pytest.fail(f"{exe} not found; install ROS 1 with `bash scripts/setup.sh none` (see docs/ros.md)")
    import rosgraph
    import rospy

    tmp = tmp_path_factory.mktemp("ros")
    port = _free_port()
    uri = f"http://127.0.0.1:{port}"
    env = dict(os.environ, ROS_MASTER_URI=uri, ROS_HOSTNAME="127.0.0.1", ROS_HOME=str(tmp / "home"),
               ROS_LOG_DIR=str(tmp / "log"), PYTHONUNBUFFERED="1")
    env.pop("ROS_IP", None)
    saved = {k: os.environ.get(k) for k in ("ROS_MASTER_URI", "ROS_HOSTNAME", "ROS_HOME", "ROS_LOG_DIR", "ROS_IP")}
    os.environ.update({k: env[k] for k in ("ROS_MASTER_URI", "ROS_HOSTNAME", "ROS_HOME", "ROS_LOG_DIR")})
    os.environ.pop("ROS_IP", None)
    dhlearn_exe = [sys.executable, "-m", "dhlearn.cli"]
    procs: list[subprocess.Popen] = []
    logs = {}

    def start(name, cmd, **kw):  # type: ignore[no-untyped-def]
        logs[name] = open(tmp / f"{name}.log", "w")
        p = subprocess.Popen(cmd, env=env, cwd=ROOT, stderr=logs[name], start_new_session=True,
                             stdout=kw.pop("stdout", logs[name]), **kw)
        procs.append(p)
        return p

    try:
        start("roscore", ["roscore", "-p", str(port)])
        _wait(lambda: rosgraph.is_master_online(uri), STARTUP_TIMEOUT, "roscore", procs)
        rospy.set_param("/robot_description", URDF.read_text())
        start("rsp", [ROBOT_STATE_PUBLISHER])
        sim = start("mcu_sim", dhlearn_exe + ["mcu-sim"], stdout=subprocess.PIPE, text=True)
        pty_path = sim.stdout.readline().strip()
        assert pty_path.startswith("/dev/"), f"mcu-sim printed {pty_path!r} on line 1"
        start("bridge", dhlearn_exe + ["ros-bridge", "--port", pty_path, "--timeout", "2", "--connect-timeout", "15"])
        rospy.init_node("test_dhlearn_ros", anonymous=True, disable_signals=True)
        yield {"procs": procs, "tmp": tmp, "rospy": rospy}
    finally:
        try:
            import rospy as _r

            _r.signal_shutdown("test done")
        except Exception:
            pass
        _stop(procs)
        for f in logs.values():
            f.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        bridge_log = tmp / "bridge.log"
        if bridge_log.exists():
            sys.stderr.write("---- bridge log (tail) ----\n" + "".join(bridge_log.read_text().splitlines(True)[-30:]))


def test_ros_bridge_end_to_end(ros_stack):
    import tf2_ros
    import torch
    from geometry_msgs.msg import PointStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    import dhlearn

    rospy, procs = ros_stack["rospy"], ros_stack["procs"]
    robot = dhlearn.load_robot("paper6r")
    states: list = []
    rejected: list[str] = []
    rospy.Subscriber("/joint_states", JointState, states.append, queue_size=200)
    rospy.Subscriber("/dhlearn_bridge/rejected", String, lambda m: rejected.append(m.data), queue_size=20)
    buf = tf2_ros.Buffer(cache_time=rospy.Duration(30))
    tf2_ros.TransformListener(buf)
    # robot_state_publisher skips joint states that come faster than its publish_frequency; a
    # lookup at a skipped stamp would interpolate. Compare FK only at stamps it published.
    from tf2_msgs.msg import TFMessage

    tf_stamps: set = set()
    rospy.Subscriber("/tf", TFMessage, lambda m: tf_stamps.update(
        t.header.stamp for t in m.transforms if t.child_frame_id == "link6"), queue_size=200)

    _wait(lambda: states, STARTUP_TIMEOUT, "the first /joint_states from the bridge", procs)
    assert list(states[-1].name) == NAMES
    q_home = np.array(states[-1].position)
    np.testing.assert_allclose(q_home, CFG.home, atol=1e-6)  # the sim boots at home (float32)

    def tf_vs_fk(msg) -> tuple[np.ndarray, float]:  # type: ignore[no-untyped-def]
        tr = buf.lookup_transform("base_link", "tool0", msg.header.stamp, rospy.Duration(3.0))
        t, r = tr.transform.translation, tr.transform.rotation
        T = robot.fk(torch.tensor(msg.position, dtype=torch.float64)).numpy()
        p_tf = np.array([t.x, t.y, t.z])
        err_p = float(np.abs(p_tf - T[:3, 3]).max())
        err_R = float(np.abs(quaternion_to_matrix((r.x, r.y, r.z, r.w)) - T[:3, :3]).max())
        return p_tf, max(err_p, err_R)

    def published(msgs):  # type: ignore[no-untyped-def]
        return [m for m in msgs if m.header.stamp in tf_stamps]

    _wait(lambda: published(states), 10.0, "a joint state on /tf", procs)
    _, err = tf_vs_fk(published(states)[-1])
    assert err < TF_FK_TOL, f"tf tool0 vs dhlearn FK at home: {err:.3e}"

    enable = rospy.ServiceProxy("/dhlearn_bridge/enable", Trigger)
    rospy.wait_for_service("/dhlearn_bridge/enable", timeout=STARTUP_TIMEOUT)
    r = enable()
    assert r.success, r.message

    # malformed messages: refused with a reason, the arm does not move
    traj_pub = rospy.Publisher("/dhlearn_bridge/joint_command", JointTrajectory, queue_size=10)
    goal_pub = rospy.Publisher("/dhlearn_bridge/goal_point", PointStamped, queue_size=10)
    _wait(lambda: traj_pub.get_num_connections() and goal_pub.get_num_connections(), 10.0, "bridge subscriptions")
    traj_pub.publish(JointTrajectory(joint_names=NAMES, points=[JointTrajectoryPoint(positions=[0.0, math.nan, 0, 0, 0, 0])]))
    traj_pub.publish(JointTrajectory(joint_names=NAMES[:5], points=[JointTrajectoryPoint(positions=[0.0] * 5)]))
    traj_pub.publish(JointTrajectory(joint_names=NAMES, points=[JointTrajectoryPoint(positions=[1e30, 0, 0, 0, 0, 0])]))
    far = PointStamped()
    far.header.frame_id = "base_link"
    far.point.x, far.point.y, far.point.z = 2.0, 0.0, 0.0
    goal_pub.publish(far)
    _wait(lambda: len(rejected) >= 4, 10.0, "four rejections on ~rejected")
    assert any("non-finite" in x for x in rejected) and any("has 5 names" in x for x in rejected)
    assert any("joint j1 target 1e+30 rad is beyond its limits" in x for x in rejected), rejected
    assert any("outside the workspace" in x for x in rejected), rejected
    time.sleep(0.3)
    moved = float(np.abs(np.array(states[-1].position) - q_home).max())
    assert moved < 1e-6, f"the arm moved {moved} rad after refused messages"

    # a reachable goal: FK of an in-limit configuration away from home
    q_goal = torch.tensor([0.6, -0.9, -0.6, 0.5, -1.1, 0.4], dtype=torch.float64)
    p_goal = robot.fk(q_goal)[:3, 3].numpy()
    goal = PointStamped()
    goal.header.frame_id = "base_link"
    goal.point.x, goal.point.y, goal.point.z = (float(v) for v in p_goal)
    goal_pub.publish(goal)

    def at_goal():  # type: ignore[no-untyped-def]
        m = states[-1]
        T = robot.fk(torch.tensor(m.position, dtype=torch.float64))
        return m if float(np.linalg.norm(T[:3, 3].numpy() - p_goal)) < REACH_TOL * 0.2 else None

    _wait(at_goal, MOVE_TIMEOUT, "the arm at the goal", procs)
    time.sleep(0.2)
    final = published(states)[-1]
    p_tf, err = tf_vs_fk(final)
    assert err < TF_FK_TOL, f"tf tool0 vs dhlearn FK at the goal: {err:.3e}"
    dist = float(np.linalg.norm(p_tf - p_goal))
    assert dist < REACH_TOL, f"tool frame on tf {dist * 1000:.2f} mm from the goal"
    print(f"\nros: tf vs FK {err:.2e} m at the goal; tool frame {dist * 1000:.4f} mm from the goal")
    # tf agrees with FK along the way too (states recorded while moving)
    moving = [m for m in published(states) if max(abs(v) for v in m.velocity) > 0.1]
    assert len(moving) > 10, "no published states while moving"
    worst = max(tf_vs_fk(m)[1] for m in moving[::5])
    assert worst < TF_FK_TOL, f"tf tool0 vs dhlearn FK while moving: {worst:.3e}"

    # e-stop service: latched, reported on /diagnostics as an error
    from diagnostic_msgs.msg import DiagnosticArray

    diags: list = []
    rospy.Subscriber("/diagnostics", DiagnosticArray, diags.append, queue_size=20)
    r = rospy.ServiceProxy("/dhlearn_bridge/estop", Trigger)()
    assert r.success, r.message
    _wait(lambda: any(s.level == 2 and "e-stop" in s.message for d in diags for s in d.status), 5.0,
          "an e-stop error on /diagnostics")
    for p in procs:
        assert p.poll() is None, f"{p.args[:3]} died"


def test_launch_file_resolves(tmp_path):
    """roslaunch parses launch/dhlearn.launch and finds every node (with and without the sim)."""
    if not shutil.which("roslaunch"):
        pytest.fail("roslaunch not found; install ROS 1 with `bash scripts/setup.sh none` (see docs/ros.md)")
    env = dict(os.environ, ROS_PACKAGE_PATH=str(ROOT / "launch"), ROS_HOME=str(tmp_path))
    launch = str(ROOT / "launch" / "dhlearn.launch")
    out = subprocess.run(["roslaunch", "--nodes", launch], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert set(out.stdout.split()) == {"/robot_state_publisher", "/mcu_sim", "/dhlearn_bridge"}
    out = subprocess.run(["roslaunch", "--args", "/dhlearn_bridge", launch, "sim:=false", "port:=/dev/ttyACM0"],
                         env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "--port /dev/ttyACM0" in out.stdout and "--enable false" in out.stdout, out.stdout
