"""The ROS 1 node: topics, services and diagnostics around :class:`~dhlearn.ros.core.BridgeCore`.

Interface (node name ``dhlearn_bridge`` by default; ``~`` is the node's namespace):

========================  ==========================================  =======================
name                      type                                        direction
========================  ==========================================  =======================
``/joint_states``         sensor_msgs/JointState                      out, every MCU state
``~joint_command``        trajectory_msgs/JointTrajectory             in, joint targets
``~goal_point``           geometry_msgs/PointStamped                  in, tool position goal
``~goal_pose``            geometry_msgs/PoseStamped                   in, tool pose goal (IK)
``~estop``                std_msgs/Empty                              in, e-stop (no reply)
``~enable`` ...           std_srvs/Trigger: enable, disable, estop,   services
                          clear
``/diagnostics``          diagnostic_msgs/DiagnosticArray             out, 1 Hz and on change
``~rejected``             std_msgs/String                             out, why a message was
                                                                      refused
========================  ==========================================  =======================

Goals given in another frame than the robot's base frame are transformed with tf2 first.
Everything is checked (:mod:`dhlearn.ros.validate`) before it reaches the MCU.
"""

from __future__ import annotations

import threading
from typing import Callable

import numpy as np

from dhlearn.config import RobotConfig
from dhlearn.protocol.client import McuClient
from dhlearn.protocol.messages import JointState as McuJointState
from dhlearn.ros import require_ros
from dhlearn.ros.core import COMMANDS, LEVEL_OK, LEVEL_WARN, BridgeCore, Diagnostics
from dhlearn.ros.goals import GoalHandler
from dhlearn.ros.validate import RejectedMessage, check_point_goal, check_pose_goal
from dhlearn.rotations import matrix_to_quaternion, quaternion_to_matrix

__all__ = ["RosBridge", "BASE_FRAME", "TOOL_FRAME", "DIAGNOSTIC_NAME"]

BASE_FRAME = "base_link"  # the URDF's root link (dhlearn.urdf)
TOOL_FRAME = "tool0"  # the URDF's tool link
DIAGNOSTIC_NAME = "dhlearn: microcontroller"
_TF_TIMEOUT = 0.5  # s to wait for a transform of a goal given in another frame


class RosBridge:
    """The node. Call :meth:`spin` in the main thread after ``rospy.init_node``.

    Args:
        client: a handshaken MCU client.
        config: its robot config (joint names, limits, control rate).
        goal_handler: IK (default) or a policy (:mod:`dhlearn.ros.goals`).
        base_frame: frame goals are expressed in for the goal handler.
    """

    def __init__(self, client: McuClient, config: RobotConfig, goal_handler: GoalHandler, *,
                 base_frame: str = BASE_FRAME, rate_hz: float | None = None) -> None:
        require_ros()
        # lazy: ROS (optional), only on a ROS host
        import rospy
        import tf2_ros
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PointStamped, PoseStamped
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Empty, String
        from std_srvs.srv import Trigger
        from trajectory_msgs.msg import JointTrajectory

        self.rospy = rospy
        self.config = config
        self.base_frame = base_frame
        self._JointState, self._DiagnosticArray = JointState, DiagnosticArray
        self._names = list(config.joint_names)
        self.core = BridgeCore(client, config, goal_handler, on_state=self._publish_state,
                               on_diagnostics=self._publish_diag, log=self._log,
                               on_rejected=self._publish_rejected, rate_hz=rate_hz)
        self._pub_js = rospy.Publisher("/joint_states", JointState, queue_size=50)
        self._pub_diag = rospy.Publisher("/diagnostics", DiagnosticArray, queue_size=10)
        self._pub_rej = rospy.Publisher("~rejected", String, queue_size=10)
        self._tf_buffer = tf2_ros.Buffer()
        self._tf_listener = tf2_ros.TransformListener(self._tf_buffer)
        self._subs = [
            rospy.Subscriber("~joint_command", JointTrajectory, self._on_trajectory, queue_size=10),
            rospy.Subscriber("~goal_point", PointStamped, self._on_point, queue_size=10),
            rospy.Subscriber("~goal_pose", PoseStamped, self._on_pose, queue_size=10),
            rospy.Subscriber("~estop", Empty, lambda _m: self._fire("estop"), queue_size=10),
        ]
        self._srvs = [rospy.Service(f"~{c}", Trigger, self._service(c)) for c in COMMANDS]
        self._String = String

    # --------------------------------------------------------------- outgoing
    def _publish_state(self, st: McuJointState) -> None:
        m = self._JointState()
        m.header.stamp = self.rospy.Time.now()
        m.name = self._names
        m.position = list(st.positions)
        m.velocity = list(st.velocities)
        self._pub_js.publish(m)

    def _publish_diag(self, d: Diagnostics) -> None:
        # lazy: ROS (optional), only on a ROS host
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

        arr = self._DiagnosticArray()
        arr.header.stamp = self.rospy.Time.now()
        s = DiagnosticStatus(level=d.level, name=DIAGNOSTIC_NAME, message=d.message,
                             hardware_id=self.core.client.port_url)
        s.values = [KeyValue(key=k, value=v) for k, v in d.values.items()]
        arr.status = [s]
        self._pub_diag.publish(arr)

    def _publish_rejected(self, reason: str) -> None:
        self._pub_rej.publish(self._String(data=reason))

    def _log(self, level: int, text: str) -> None:
        {LEVEL_OK: self.rospy.loginfo, LEVEL_WARN: self.rospy.logwarn}.get(level, self.rospy.logerr)(text)

    # --------------------------------------------------------------- incoming
    def _on_trajectory(self, msg) -> None:  # type: ignore[no-untyped-def]
        points = [(p.positions, p.time_from_start.to_sec()) for p in msg.points]
        try:
            self.core.submit_trajectory(msg.joint_names, points)
        except RejectedMessage:
            pass  # already logged and published by the core

    def _in_base(self, header, xyz, quat=None):  # type: ignore[no-untyped-def]
        """Express a point (and orientation) given in ``header.frame_id`` in the base frame."""
        frame = header.frame_id.lstrip("/")
        if frame in ("", self.base_frame):
            return xyz, quat
        # lazy: ROS (optional), only on a ROS host
        import tf2_ros

        try:
            tr = self._tf_buffer.lookup_transform(self.base_frame, frame, self.rospy.Time(0),
                                                  self.rospy.Duration(_TF_TIMEOUT))
        except (tf2_ros.LookupException, tf2_ros.ConnectivityException, tf2_ros.ExtrapolationException) as e:
            raise RejectedMessage(f"cannot transform frame {frame!r} into {self.base_frame!r}: {e}") from None

        t, r = tr.transform.translation, tr.transform.rotation
        R = quaternion_to_matrix((r.x, r.y, r.z, r.w))
        p = R @ np.asarray(xyz, dtype=np.float64) + np.array([t.x, t.y, t.z])
        if quat is None:
            return p, None
        Rg = R @ quaternion_to_matrix(quat)
        return p, matrix_to_quaternion(Rg)

    def _on_point(self, msg) -> None:  # type: ignore[no-untyped-def]
        try:
            p = (msg.point.x, msg.point.y, msg.point.z)
            p, _ = self._in_base(msg.header, p)
            goal = check_point_goal(self.config, p)
        except RejectedMessage as e:
            self.core.reject(f"goal_point: {e}")
            return
        self._submit(goal)

    def _on_pose(self, msg) -> None:  # type: ignore[no-untyped-def]
        try:
            p, o = msg.pose.position, msg.pose.orientation
            xyz, quat = self._in_base(msg.header, (p.x, p.y, p.z), (o.x, o.y, o.z, o.w))
            goal = check_pose_goal(self.config, xyz, quat)
        except RejectedMessage as e:
            self.core.reject(f"goal_pose: {e}")
            return
        self._submit(goal)

    def _submit(self, goal) -> None:  # type: ignore[no-untyped-def]
        try:
            self.core.submit_goal(goal)
            self.rospy.loginfo(f"goal accepted: {np.round(goal.position, 4).tolist()} m ({self.core.goal_handler.name})")
        except RejectedMessage:
            pass

    def _fire(self, kind: str) -> None:
        threading.Thread(target=self.core.request, args=(kind,), daemon=True).start()

    def _service(self, kind: str) -> Callable:  # type: ignore[type-arg]
        # lazy: ROS (optional), only on a ROS host
        from std_srvs.srv import TriggerResponse

        def handle(_req):  # type: ignore[no-untyped-def]
            ok, message = self.core.request(kind)
            return TriggerResponse(success=ok, message=message)

        return handle

    # --------------------------------------------------------------- loop
    def spin(self) -> int:
        """Run the control loop in this thread until ROS shuts down; returns an exit code."""
        self.rospy.on_shutdown(self.core.stop)
        return self.core.run()
