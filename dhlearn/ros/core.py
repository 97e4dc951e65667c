"""The bridge's control loop, without ROS: one thread owns the MCU client.

:class:`BridgeCore` is what the rospy node (:mod:`dhlearn.ros.bridge`) drives; it is plain
Python + NumPy so that it is tested against the simulated firmware without ROS.

Threads. The protocol client is single-threaded, so only the loop thread (:meth:`run` /
:meth:`spin_once`) touches it. ROS callbacks run in rospy's threads: they *check* messages
there (:func:`~dhlearn.ros.validate.check_joint_trajectory`, the goal handler's IK) and hand
the checked result to the loop through a queue; services wait for the loop's answer.

Each control tick (``rate_hz``, the config's control rate by default) the loop sends the
current joint target while the MCU is ENABLED (which also feeds its watchdog), else a
HEARTBEAT, in the protocol session the client opened. When that session ends (the MCU's
watchdog, another host's HELLO) the loop stops sending; ``enable`` and ``clear`` open a new one
first (a new handshake), so only an explicit request ever restarts motion. Every JOINT_STATE the MCU streams is handed to ``on_state``. Faults (watchdog,
e-stop), NACKs, rejected messages and link errors go to ``on_diagnostics`` at once and at
``diag_rate_hz``. A fault or e-stop drops the active goal and trajectory, so that CLEAR +
ENABLE never resumes an old motion.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from dhlearn.config import RobotConfig
from dhlearn.protocol.client import McuClient, McuError, McuLinkError
from dhlearn.protocol.messages import ErrorCode, FaultFlags, JointState, McuState, StatusFlags
from dhlearn.ros.goals import GoalHandler
from dhlearn.ros.validate import (
    CartesianGoal,
    RejectedMessage,
    TrajectoryPoint,
    check_joint_target,
    check_joint_trajectory,
)

__all__ = ["BridgeCore", "Diagnostics", "COMMANDS", "LEVEL_OK", "LEVEL_WARN", "LEVEL_ERROR"]

LEVEL_OK, LEVEL_WARN, LEVEL_ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels
COMMANDS = ("enable", "disable", "estop", "clear")
_POLL_SLEEP = 0.002  # s between polls of the link: well under the 10 ms of a 100 Hz state stream


@dataclass
class Diagnostics:
    """One report: ``level`` (LEVEL_*), a one-line ``message`` and key/value ``values``."""

    level: int
    message: str
    values: dict[str, str] = field(default_factory=dict)


@dataclass
class _Request:
    kind: str
    payload: object = None
    done: threading.Event = field(default_factory=threading.Event)
    ok: bool = False
    message: str = ""


class BridgeCore:
    """The MCU side of the bridge.

    Args:
        client: a handshaken :class:`~dhlearn.protocol.client.McuClient` (``handshake(config)``
            done; the core never enables by itself).
        config: the robot the client was handshaken with.
        goal_handler: turns Cartesian goals into joint targets (:mod:`dhlearn.ros.goals`).
        on_state: called with every new :class:`~dhlearn.protocol.messages.JointState`.
        on_diagnostics: called with a :class:`Diagnostics` on every change and periodically.
        log: ``log(level, text)`` (LEVEL_* as for diagnostics).
        rate_hz: control ticks per second (targets or heartbeats); default the config's rate.
        diag_rate_hz: periodic diagnostics.
    """

    def __init__(
        self, client: McuClient, config: RobotConfig, goal_handler: GoalHandler, *,
        on_state: Callable[[JointState], None] = lambda s: None,
        on_diagnostics: Callable[[Diagnostics], None] = lambda d: None,
        log: Callable[[int, str], None] = lambda level, text: None,
        on_rejected: Callable[[str], None] = lambda reason: None,
        rate_hz: float | None = None, diag_rate_hz: float = 1.0,
    ) -> None:
        self.client, self.config, self.goal_handler = client, config, goal_handler
        self.on_state, self.on_diagnostics, self.log, self.on_rejected = on_state, on_diagnostics, log, on_rejected
        self.period = 1.0 / float(rate_hz or config.control.rate_hz)
        self.diag_period = 1.0 / float(diag_rate_hz)
        self.lower = np.asarray(config.lower, dtype=np.float64)
        self.upper = np.asarray(config.upper, dtype=np.float64)
        self._queue: queue.Queue[_Request] = queue.Queue()
        self._q: np.ndarray | None = None  # latest measured joints (rad); read by callbacks
        self._state: JointState | None = None
        self._target: np.ndarray | None = None  # what is streamed while ENABLED
        self._schedule: list[tuple[float, TrajectoryPoint]] = []  # (monotonic due time, point)
        self._goal_active = False
        self._next_tick = 0.0
        self._next_diag = 0.0
        self._last_state_time = float("nan")
        self._fault_key: tuple[int, int] | None = None
        self._nacks_seen = 0
        self.rejected = 0
        self.last_rejection = ""
        self.last_nack = ""
        self.link_error = ""
        self.targets_sent = 0
        self.stopped = threading.Event()

    # ------------------------------------------------------------ callers in any thread
    @property
    def joint_positions(self) -> np.ndarray | None:
        """(n,) latest measured joint positions (rad), None before the first state."""
        q = self._q
        return None if q is None else q.copy()

    def reject(self, reason: str) -> None:
        """Record and report a refused message (nothing is forwarded)."""
        self.rejected += 1
        self.last_rejection = reason
        self.log(LEVEL_WARN, f"rejected: {reason}")
        self.on_rejected(reason)
        self._queue.put(_Request("diag"))

    def submit_trajectory(self, joint_names: Sequence[str], points: Sequence[tuple[Sequence[float], float]]) -> list[TrajectoryPoint]:
        """Check a joint trajectory and hand it to the loop (replaces any goal or trajectory).
        Raises :class:`RejectedMessage` (already reported) if it is refused."""
        try:
            checked = check_joint_trajectory(self.config, joint_names, points)
        except RejectedMessage as e:
            self.reject(f"JointTrajectory: {e}")
            raise
        if any(p.clamped for p in checked):
            self.log(LEVEL_WARN, "JointTrajectory: targets outside the joint limits were clamped into them")
        self._queue.put(_Request("trajectory", checked))
        return checked

    def submit_goal(self, goal: CartesianGoal) -> None:
        """Let the goal handler accept ``goal`` (IK runs here, in the caller's thread), then
        activate it in the loop. Raises :class:`RejectedMessage` (already reported)."""
        q = self.joint_positions
        try:
            if q is None:
                raise RejectedMessage("no joint state from the MCU yet")
            self.goal_handler.set_goal(goal, q)
        except RejectedMessage as e:
            self.reject(f"goal: {e}")
            raise
        self._queue.put(_Request("goal"))

    def request(self, kind: str, timeout: float = 2.0) -> tuple[bool, str]:
        """Run a command (:data:`COMMANDS`) in the loop and wait for ``(ok, message)``."""
        if kind not in COMMANDS:
            return False, f"unknown command {kind!r}; expected one of {COMMANDS}"
        r = _Request(kind)
        self._queue.put(r)
        if not r.done.wait(timeout):
            return False, f"{kind}: no answer from the control loop within {timeout} s"
        return r.ok, r.message

    def stop(self) -> None:
        self.stopped.set()

    # ------------------------------------------------------------ the loop thread
    def run(self) -> int:
        """Loop until :meth:`stop`; returns 0, or 1 after a link error (reported)."""
        while not self.stopped.is_set():
            try:
                self.spin_once(time.monotonic())
            except McuLinkError as e:
                self.link_error = str(e)
                self.log(LEVEL_ERROR, f"MCU link lost: {e}")
                self._report(time.monotonic(), force=True)
                return 1
            time.sleep(_POLL_SLEEP)
        return 0

    def spin_once(self, now: float) -> None:
        """One pass: queued requests, the control tick when due, the link, diagnostics."""
        force = False
        while True:
            try:
                r = self._queue.get_nowait()
            except queue.Empty:
                break
            force |= self._handle(r, now)
        if now >= self._next_tick:
            self._next_tick = max(self._next_tick + self.period, now)
            self._tick(now)
        self.client.poll()
        st = self.client.latest_state
        if st is not None and self.client.latest_state_time != self._last_state_time:
            self._last_state_time = self.client.latest_state_time
            force |= self._new_state(st)
        n = len(self.client.nacks)
        total = self.client.stats.nacks
        if total != self._nacks_seen:
            new = min(total - self._nacks_seen, n)
            for nack in list(self.client.nacks)[n - new:]:
                try:
                    code = ErrorCode(nack.code).name
                except ValueError:
                    code = f"error {nack.code}"
                self.last_nack = f"{code} (seq {nack.seq}, msg 0x{nack.msg_type:02x}, detail {nack.detail})"
                self.log(LEVEL_WARN, f"MCU NACK: {self.last_nack}")
            self._nacks_seen = total
            force = True
        self._report(now, force)

    def _new_state(self, st: JointState) -> bool:
        self._state = st
        self._q = np.asarray(st.positions, dtype=np.float64)
        self.on_state(st)
        key = (int(st.state), int(st.faults))
        changed = key != self._fault_key
        if changed and self._fault_key is not None:
            self.log(LEVEL_ERROR if st.faults else LEVEL_OK,
                     f"MCU state {McuState(st.state).name}, faults {FaultFlags(st.faults)!s}")
        self._fault_key = key
        if st.state != McuState.ENABLED and self._target is not None:
            self._drop_motion()  # fault, e-stop or disable: never resume an old motion
        if not st.status & StatusFlags.SESSION and self.client.session_id:
            self.client.forget_session()  # ended on the MCU (watchdog, another host): stop sending
            changed = True
        return changed

    def _drop_motion(self) -> None:
        self._target = None
        self._schedule.clear()
        self._goal_active = False
        self.goal_handler.cancel()

    def _tick(self, now: float) -> None:
        enabled = self._state is not None and self._state.state == McuState.ENABLED and self._target is not None
        if enabled:
            while self._schedule and self._schedule[0][0] <= now:
                self._target = self._schedule.pop(0)[1].q
            if self._goal_active and self._q is not None:
                try:
                    t = self.goal_handler.step(self._q)
                except Exception as e:  # noqa: BLE001 - a failing policy drops its goal, the arm holds
                    t = None
                    self._goal_active = False
                    self.goal_handler.cancel()
                    self.reject(f"goal handler {self.goal_handler.name!r} failed: {e}; goal dropped")
                if t is not None:
                    t = np.asarray(t, dtype=np.float64).reshape(-1)
                    if t.shape != (self.config.n_joints,) or not np.all(np.isfinite(t)):
                        self._goal_active = False
                        self.goal_handler.cancel()
                        self.reject(f"goal handler {self.goal_handler.name!r} produced an invalid target {t.tolist()}; goal dropped")
                    else:
                        try:
                            self._target = check_joint_target(self.config, t)
                        except RejectedMessage as e:
                            self._goal_active = False
                            self.goal_handler.cancel()
                            self.reject(f"goal handler {self.goal_handler.name!r}: {e}; goal dropped")
            if self.client.session_id:
                self.client.set_joint_targets(self._target)
                self.targets_sent += 1
        elif self.client.session_id:
            self.client.heartbeat()

    def _handle(self, r: _Request, now: float) -> bool:
        if r.kind == "diag":
            return True
        if r.kind == "trajectory":
            if not self._motion_allowed("JointTrajectory"):
                return True
            self._goal_active = False
            self.goal_handler.cancel()
            self._schedule = [(now + p.time_from_start, p) for p in r.payload]  # type: ignore[union-attr]
            return False
        if r.kind == "goal":
            if not self._motion_allowed("goal"):
                self.goal_handler.cancel()
                return True
            self._schedule.clear()
            self._goal_active = True
            return False
        try:
            if r.kind in ("enable", "clear") and not self.client.session_id:
                self.client.handshake(self.config)  # the old session ended: an explicit request opens a new one
            if r.kind == "enable":
                self.client.enable()
                st = self.client.get_state()
                self._new_state(st)
                self._target = np.asarray(st.positions, dtype=np.float64)  # hold where it is
                self._schedule.clear()
                r.message = "enabled; holding the current position"
            elif r.kind == "disable":
                if self.client.session_id:
                    self.client.disable()
                self._drop_motion()
                r.message = "disabled"
            elif r.kind == "estop":
                self.client.estop()  # needs no session: it always reaches the MCU
                self._drop_motion()
                r.message = "e-stop latched; call clear, then enable"
            elif r.kind == "clear":
                self.client.clear()
                r.message = "faults cleared; the MCU is DISABLED"
            r.ok = True
            self.log(LEVEL_OK, r.message)
        except McuLinkError:
            r.ok, r.message = False, f"{r.kind}: MCU link lost"
            r.done.set()
            raise
        except McuError as e:
            r.ok, r.message = False, f"{r.kind} failed: {e}"
            self.log(LEVEL_WARN, r.message)
        r.done.set()
        return True

    def _motion_allowed(self, what: str) -> bool:
        st = self._state
        if st is None or st.state != McuState.ENABLED or self._target is None:
            state = "no state yet" if st is None else McuState(st.state).name
            self.reject(f"{what}: the MCU is not enabled ({state}); call the enable service first")
            return False
        return True

    def diagnostics(self) -> Diagnostics:
        """The current report (also what is published)."""
        st = self._state
        stats = self.client.stats
        values = {
            "port": self.client.port_url,
            "session": "open" if self.client.session_id else "none",
            "signing": "on" if self.client.signing else "off",
            "rejected_messages": str(self.rejected),
            "last_rejection": self.last_rejection,
            "nacks": str(stats.nacks),
            "last_nack": self.last_nack,
            "targets_sent": str(self.targets_sent),
            "goal_mode": self.goal_handler.name,
            "frames_rx": str(stats.frames_rx),
            "frames_dropped": str(stats.dropped),
            "frames_lost": str(stats.frames_lost),
        }
        if self.link_error:
            return Diagnostics(LEVEL_ERROR, f"MCU link lost: {self.link_error}", values)
        if st is None:
            return Diagnostics(LEVEL_WARN, "no joint state from the MCU yet", values)
        faults = FaultFlags(st.faults)
        values.update(state=McuState(st.state).name, faults=str(faults), mcu_rx_dropped=str(st.rx_dropped))
        age = time.monotonic() - self.client.latest_state_time
        values["state_age_s"] = f"{age:.3f}"
        if st.state == McuState.ESTOP or faults & FaultFlags.ESTOP:
            return Diagnostics(LEVEL_ERROR, "e-stop latched (call clear, then enable)", values)
        if st.state == McuState.FAULT or faults & FaultFlags.WATCHDOG:
            return Diagnostics(LEVEL_ERROR, "watchdog fault latched: the MCU got no command in time (call clear)", values)
        if not self.client.session_id:
            return Diagnostics(LEVEL_WARN, f"{McuState(st.state).name}; no protocol session (it ended): call enable", values)
        if age > 10 * self.period:
            return Diagnostics(LEVEL_WARN, f"joint state stream stale ({age:.2f} s old)", values)
        if self.last_nack:
            return Diagnostics(LEVEL_WARN, f"{McuState(st.state).name}; last NACK {self.last_nack}", values)
        return Diagnostics(LEVEL_OK, McuState(st.state).name, values)

    def _report(self, now: float, force: bool) -> None:
        if force or now >= self._next_diag:
            self._next_diag = now + self.diag_period
            self.on_diagnostics(self.diagnostics())
