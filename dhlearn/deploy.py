"""The closed loop on the microcontroller: an exported policy driving the arm over the protocol.

Torch-free: NumPy, ONNX Runtime (:class:`dhlearn.policy.runtime.PolicyRuntime`) and the protocol
client (:class:`dhlearn.protocol.client.McuClient`). Everything the host computes per period is
the exported graph, which holds the env's own observation code (FK inside); nothing here
rebuilds an observation.

Before anything moves:

1. ``policy.json`` is read and the goal checked (3 finite numbers, within the arm's reach); the
   limits hash is recomputed from the limits the metadata records (so limits widened by hand
   with the old hash kept are refused);
2. HELLO with the policy's limits hash and joint count (the metadata serves as the handshake's
   config, so no robot YAML is needed) opens a session: a mismatch raises :class:`DeployError`
   and the MCU opens no session (it refuses ENABLE); the INFO's hash is compared with the
   metadata once more, and the watchdog must be longer than a control period;
3. a latched fault or e-stop is not cleared here: the operator clears it (``dhlearn mcu clear``);
4. the goal-time inputs, for a policy that has any (:mod:`dhlearn.policy.goal_inputs`), are
   solved from the measured joints: for a policy trained with ``env.lm_ik`` the goal's LM IK
   answer ``q_ik``. A goal LM finds no in-limit answer for (valid flag 0) is refused here,
   naming the goal: the policy was trained with that answer in view, and without it (its IK
   slices 0) it falls back to a greedy move that training never had to make precise. Training
   keeps such goals (flag 0) because it draws them from reachable configurations, where LM
   missing one is a solver miss; a goal typed on a command line may simply be unreachable.
   This import of torch (the LM solver) happens only for such policies. A pose-reach policy
   (``goal_pose``) takes the goal orientation as well (``rotation``, ``dhlearn deploy --rpy``; its
   ``q_ik`` is the full-pose answer) and succeeds only within ``tol_deg`` of it too, the angle of
   ``R_goal R^T`` from the graph's ``tool_rotation`` output.

Then ENABLE, and one period per control step (``1 / control.rate_hz``, 50 ms for paper6r)::

    state  = GET_STATE                     -> q (rad, measured)
    out    = graph(q, q_target, goal[, q_ik]) -> q_target_next, tool point of q
    stop?  |goal - p| < tol for hold_periods periods in a row -> success
    SET_JOINT_TARGETS(q_target_next)        (the MCU's echo confirms it was accepted)

The env's step holds each target for exactly one period before it samples ``q``; so that the
deployed trajectory is the env's on an unloaded host, a state sample taken
while the joints are still moving and less than one period plus one servo tick after the MCU
accepted the target (measured on the MCU's clock, ``t_us``) is taken again once that time has
passed (``settle``). Such waits happen only on saturated moves and cost at most about 2 ms.
A sample that lands later still (a loaded host) finds a saturated joint further on; the result
records the MCU's clock at each sample and acceptance (``mcu_t_us``, ``accept_t_us``), so the
tests check the trajectory against the servo-tick model instead of wall-clock alignment.

It stops safely on

- success: DISABLE (the MCU holds the arm where it is);
- timeout or Ctrl-C: DISABLE;
- link loss (no answer within ``link_timeout_s``, or the port fails): nothing more can be sent;
  the MCU's watchdog (``watchdog_ms`` of INFO) holds the arm and latches a fault;
- a fault or e-stop reported by the MCU: it already holds the arm.

:func:`deploy` returns a :class:`DeployResult` in every one of these cases (it raises only
:class:`DeployError`, before enabling); ``dhlearn deploy`` maps outcomes to exit codes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dhlearn.calibrate.geometry import geometry_hash
from dhlearn.policy.goal_inputs import ik_valid
from dhlearn.policy.metadata import PolicyError
from dhlearn.policy.runtime import PolicyRuntime
from dhlearn.protocol.client import (
    HandshakeError,
    McuClient,
    McuError,
    McuLinkError,
    McuNackError,
    McuTimeoutError,
)
from dhlearn.protocol.limits import limits_hash
from dhlearn.protocol.messages import ErrorCode, FaultFlags, JointState, McuState, StatusFlags

__all__ = ["deploy", "check_geometry", "DeployResult", "DeployError", "OUTCOMES", "EXIT_CODES", "DEFAULT_TOL_M", "DEFAULT_HOLD_PERIODS"]

DEFAULT_TOL_M = 0.005  # m: success radius of the tool point
# consecutive periods within the radius: 1 is the env's success (its episode ends there), so a
# policy that passes through the ball without settling still succeeds; `dhlearn demo` asks for
# 10 (the shipped policy settles: runs/reach_ppo/eval.json has its final distances).
DEFAULT_HOLD_PERIODS = 1
DEFAULT_TIMEOUT_S = 10.0  # s: give up on the goal after this
DEFAULT_LINK_TIMEOUT_S = 0.3  # s: no answer within this = link lost
OUTCOMES = ("success", "timeout", "interrupted", "link_lost", "fault", "refused")
EXIT_CODES = {"success": 0, "timeout": 1, "refused": 2, "link_lost": 3, "fault": 4, "interrupted": 130}


class DeployError(RuntimeError):
    """Deployment refused before the arm was enabled (nothing moved)."""


@dataclass
class DeployResult:
    """What happened. Arrays: K targets sent, K + 1 states sampled (the first before any target).

    Attributes:
        outcome: one of :data:`OUTCOMES`; ``message`` says it in words.
        goal: (3,) m.
        q: (K + 1, n) measured joint positions at each period (rad).
        tool: (K + 1, 3) tool point of each ``q`` (m), from the graph.
        t: (K + 1,) host time of each sample, from the first (s).
        targets: (K, n) joint targets sent (rad).
        mcu_t_us: (K + 1,) the MCU's clock (``t_us`` of its JOINT_STATE, wrapping at 2**32) at
            each sample, and ``accept_t_us``: (K,) at which it accepted each target (its reply):
            with the servo rate, what the MCU did can be replayed tick by tick.
        latency_s: (K,) one step: state received -> observation -> ONNX -> frame written (s).
        cycle_s: (K,) the host's whole period: GET_STATE sent -> state received -> ... -> frame
            written (s), settle waits included.
        settle_waits: samples retaken because the MCU had not held the target for a period.
        overruns: periods that started late by more than a period (schedule reset).
    """

    outcome: str
    message: str
    goal: np.ndarray
    q: np.ndarray
    tool: np.ndarray
    t: np.ndarray
    targets: np.ndarray
    latency_s: np.ndarray
    cycle_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mcu_t_us: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    accept_t_us: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    settle_waits: int = 0
    overruns: int = 0
    wall_s: float = 0.0
    mcu: dict[str, Any] = field(default_factory=dict)
    link: dict[str, int] = field(default_factory=dict)
    goal_inputs: dict[str, np.ndarray] = field(default_factory=dict)  # fixed for the goal (q_ik), fed every step
    angle: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,) rad, pose-reach policies: tool angle from the goal

    @property
    def ok(self) -> bool:
        return self.outcome == "success"

    @property
    def steps(self) -> int:
        """Targets sent (K)."""
        return int(self.targets.shape[0])

    @property
    def final_q(self) -> np.ndarray | None:
        """(n,) the last measured joint positions (rad), None if no state was read."""
        return self.q[-1] if len(self.q) else None

    @property
    def error_m(self) -> float:
        """Distance of the last measured tool point from the goal (m); NaN if none."""
        return float(np.linalg.norm(self.goal - self.tool[-1])) if len(self.tool) else math.nan

    @property
    def angle_rad(self) -> float:
        """Pose-reach policies: the last measured tool orientation's angle from the goal's (rad); NaN otherwise."""
        return float(self.angle[-1]) if len(self.angle) else math.nan

    @property
    def rate_hz(self) -> float:
        """Mean control rate achieved over the run (Hz)."""
        return (len(self.t) - 1) / (self.t[-1] - self.t[0]) if len(self.t) > 1 and self.t[-1] > self.t[0] else math.nan

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.outcome]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: scalars, the MCU's INFO, link counters and the trajectories as lists."""
        return {
            "outcome": self.outcome, "message": self.message, "exit_code": self.exit_code,
            "goal_m": self.goal.tolist(), "error_m": self.error_m, "steps": self.steps, "wall_s": self.wall_s,
            "rate_hz": self.rate_hz, "settle_waits": self.settle_waits, "overruns": self.overruns,
            "latency_s": self.latency_s.tolist(), "cycle_s": self.cycle_s.tolist(), "q": self.q.tolist(), "tool_m": self.tool.tolist(),
            "t_s": self.t.tolist(), "targets": self.targets.tolist(), "mcu_t_us": self.mcu_t_us.tolist(),
            "accept_t_us": self.accept_t_us.tolist(), "mcu": self.mcu, "link": self.link,
            "goal_inputs": {k: np.asarray(v).tolist() for k, v in self.goal_inputs.items()},
            **({"angle_rad": self.angle.tolist(), "error_deg": math.degrees(self.angle_rad)} if len(self.angle) else {}),
        }

    def summary(self) -> str:
        lat = self.latency_s
        s = (f"{self.outcome}: {self.message}\n"
             f"final tool error {self.error_m * 1e3:.2f} mm"
             + (f", {math.degrees(self.angle_rad):.3f} deg" if len(self.angle) else "")
             + f" after {self.steps} steps in {self.wall_s:.2f} s "
             f"({self.rate_hz:.1f} Hz)")
        if lat.size:
            s += (f"\nstep latency (state in -> frame out) p50 {np.median(lat) * 1e3:.3f} ms, "
                  f"p99 {np.quantile(lat, 0.99) * 1e3:.3f} ms; settle waits {self.settle_waits}, overruns {self.overruns}")
        return s


def _check_goal(goal: Any, reach: float) -> np.ndarray:
    g = np.asarray(goal, dtype=np.float64).reshape(-1)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise DeployError(f"the goal must be 3 finite numbers (x y z, m), got {goal!r}")
    r = float(np.linalg.norm(g))
    if r > reach:
        raise DeployError(f"goal {g.tolist()} m is {r:.3f} m from the base, beyond the arm's reach ({reach:.3f} m)")
    return g


def _check_limits_hash(meta: Any) -> None:
    """The recorded hash must be the hash of the recorded limits (docs/protocol.md section 5.1)."""
    r = meta.raw["robot"]
    try:
        h = limits_hash(r["lower"], r["upper"], r["velocity"])
    except (TypeError, ValueError) as e:
        raise DeployError(f"{meta.source}: robot limits cannot be hashed: {e}") from None
    if h != meta.limits_hash():
        raise DeployError(f"{meta.source}: robot.limits_hash 0x{meta.limits_hash():08x} is not the hash of its "
                          f"robot.lower/upper/velocity (0x{h:08x}): the limits were edited after export; re-export")


def _fault_text(st: JointState, watchdog_ms: int) -> str:
    if st.state == McuState.ESTOP:
        return "the MCU is in e-stop (latched); it holds the arm"
    if st.faults & FaultFlags.RESTART and not st.faults & FaultFlags.WATCHDOG:
        return "the MCU restarted (its hardware watchdog or a reset, latched); it holds the arm"
    return (f"the MCU's watchdog tripped (no command for {watchdog_ms} ms); it holds the arm")


def _left_enabled_text(st: JointState, watchdog_ms: int, port_name: str) -> str:
    """Why a run ends when a state frame no longer reads ENABLED (the arm holds either way)."""
    if st.state in (McuState.FAULT, McuState.ESTOP):
        return f"{_fault_text(st, watchdog_ms)}; clear it with dhlearn mcu clear --port {port_name}"
    # the MCU says what it is in, nothing more: no guess about who disabled it
    how = ("its session is still open: a DISABLE in this session" if st.status & StatusFlags.SESSION else
           "no session open: another host's HELLO or END_SESSION ended it, or the MCU restarted")
    return f"the MCU left ENABLED: it reports {McuState(st.state).name} with no fault latched, {how}; it holds the arm"


def _end_of_period(within: int, t: float, *, stop_on_success: bool, hold_periods: int, timeout_s: float,
                   tol_m: float, where: str = "") -> tuple[str, str] | None:
    """``(outcome, message)`` when the run ends after this period (then disable the arm), else None.

    ``within``: periods in a row inside ``tol_m``; ``t``: seconds since the run started."""
    if stop_on_success and within >= hold_periods:
        return "success", (f"tool within {tol_m * 1e3:g} mm of the goal{where}"
                           + (f" for {hold_periods} periods" if hold_periods > 1 else "") + "; arm disabled (holding)")
    if t >= timeout_s:
        return ("timeout" if stop_on_success else "success",
                f"goal not reached within {timeout_s:g} s; arm disabled (holding)" if stop_on_success
                else f"ran {timeout_s:g} s as asked; arm disabled (holding)")
    return None


def _disable_holding(client: McuClient, timeout_s: float) -> None:
    """DISABLE at the end of a run, or after an ENABLE that may have got through; if it does not
    get through (a lost link), the MCU's watchdog holds the arm."""
    try:
        client.disable(timeout=timeout_s)
    except McuError:
        pass


def _nack_outcome(e: McuNackError, port_name: str, client: McuClient | None = None,
                  watchdog_ms: int = 0) -> tuple[str, str, bool]:
    """``(outcome, message, disable)`` for a refused command: a latched fault or e-stop already holds
    the arm (nothing to disable); any other refusal ends the run with a DISABLE.

    A session that ended under the run (NO_SESSION, BAD_SESSION) is explained by the MCU's own
    state, read here (GET_STATE needs no session): a watchdog trip has latched FAULT by then,
    though the last state read before the refused command may still have shown ENABLED."""
    if e.code in (ErrorCode.FAULT_LATCHED, ErrorCode.ESTOPPED):
        return "fault", f"{e}: the MCU holds the arm; clear it with dhlearn mcu clear --port {port_name}", False
    if e.code in (ErrorCode.NO_SESSION, ErrorCode.BAD_SESSION) and client is not None:
        try:
            st = client.get_state()
        except McuError:
            st = None
        if st is not None and st.state != McuState.ENABLED:
            return "fault", f"{e}: {_left_enabled_text(st, watchdog_ms, port_name)}", False
    return "refused", f"{e}; arm disabled (holding)", True


def deploy(
    policy: str | Path | PolicyRuntime,
    port: str | McuClient,
    goal: Any,
    *,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    tol_m: float = DEFAULT_TOL_M,
    hold_periods: int = DEFAULT_HOLD_PERIODS,
    rate_hz: float | None = None,
    link_timeout_s: float = DEFAULT_LINK_TIMEOUT_S,
    settle: bool = True,
    stop_on_success: bool = True,
    echo: Callable[[str], None] | None = None,
    key: bytes | None = None,
    rotation: Any = None,
    tol_deg: float | None = None,
) -> DeployResult:
    """Drive the arm to ``goal`` with an exported policy. See the module docstring.

    Args:
        policy: ``policy.onnx`` path or a loaded :class:`PolicyRuntime`.
        port: device / pty path / pyserial URL, or an open :class:`McuClient` (not closed here).
        goal: (3,) goal of the tool point in the base frame (m).
        timeout_s: give up (outcome ``"timeout"``) after this long (s).
        tol_m: success radius (m); ``hold_periods``: consecutive periods within it.
        rate_hz: control rate (default: the policy's ``control.rate_hz``; others are for
            benchmarks: the policy was trained at its own rate).
        link_timeout_s: an answer later than this means the link is lost (s).
        settle: retake early samples of a still-moving arm (env-exact periods, see above).
        stop_on_success: False runs until ``timeout_s`` (benchmarks).
        echo: progress lines (e.g. ``print``); None: silent.
        key: the MCU's signing key (when ``port`` is a path), None: unsigned.
        rotation: (3, 3) goal orientation of the tool (base frame), for a pose-reach policy
            (``policy.json`` ``goal_pose``; required there, refused for a position policy); success
            then also needs the tool within ``tol_deg`` (default: the angle it was trained for) of it.

    Returns:
        :class:`DeployResult`. Raises :class:`DeployError` (nothing enabled) on a bad goal, a
        policy/MCU mismatch, a latched fault, or a port that cannot be opened.
    """
    t_wall = time.perf_counter()
    try:
        rt = policy if isinstance(policy, PolicyRuntime) else PolicyRuntime(policy)
        rt.prepare_goal_inputs()  # before the session opens: the goal IK's imports take longer than a watchdog
    except PolicyError as e:
        raise DeployError(str(e)) from e
    meta = rt.meta
    _check_limits_hash(meta)
    g = _check_goal(goal, meta.reach)
    if not (tol_m > 0 and hold_periods >= 1 and timeout_s > 0 and link_timeout_s > 0):
        raise DeployError("tol_m, timeout_s and link_timeout_s must be > 0 and hold_periods >= 1")
    tol_rad = None
    if (meta.goal_pose is None) != (rotation is None):
        raise DeployError(f"{meta.source}: a pose-reach policy (goal_pose) needs the goal orientation (--rpy R P Y)"
                          if rotation is None else
                          f"{meta.source} reaches positions only (no goal_pose): it takes no goal orientation (--rpy)")
    if meta.goal_pose is not None:  # pose reach: the goal has an orientation, success an angle
        tol_rad = math.radians(meta.goal_pose.angle_tol_deg if tol_deg is None else float(tol_deg))
        if not tol_rad > 0:
            raise DeployError(f"tol_deg must be > 0, got {tol_deg!r}")
    rate = float(rate_hz) if rate_hz is not None else meta.rate_hz
    if not (math.isfinite(rate) and rate > 0):
        raise DeployError(f"rate_hz must be > 0, got {rate_hz!r}")
    dt = 1.0 / rate

    own = not isinstance(port, McuClient)
    if own:
        try:
            client = McuClient(str(port), timeout=link_timeout_s, key=key)
        except McuLinkError as e:
            raise DeployError(str(e)) from e
    else:
        client = port
    port_name = client.port_url
    try:
        return _run(rt, client, g, dt, timeout_s, tol_m, hold_periods, link_timeout_s, settle, stop_on_success,
                    echo, t_wall, port_name, rotation, tol_rad)
    finally:
        if own:
            client.close()  # ends the session (the MCU holds, disables); harmless on a dead link


def check_geometry(meta: Any, mcu_config: Any, strict: bool = False) -> str | None:
    """Compare the geometry a policy was trained on with the arm's config as the MCU runs it.

    The handshake's limits hash does not see the DH table or the tool, so a policy trained on the
    nominal arm passes it on a calibrated one (same limits) and vice versa. Returns None when the
    geometry hashes agree, else the warning text; with ``strict`` a difference (or a policy that
    carries no geometry hash) raises :class:`DeployError` instead.

    Args:
        meta: the policy's :class:`~dhlearn.policy.metadata.PolicyMetadata`.
        mcu_config: the :class:`~dhlearn.config.RobotConfig` the MCU was configured from.
    """
    want, have = meta.geometry_hash, geometry_hash(mcu_config)
    if want == have:
        return None
    if want is None:
        msg = f"{meta.source} carries no geometry hash (exported before it existed); cannot check it against {mcu_config.source}"
    else:
        msg = (f"the policy was trained on geometry {want[:12]} but the MCU's config {mcu_config.source} has "
               f"{have[:12]} (a different DH table or tool, e.g. a calibrated arm): re-export or retrain on it")
    if strict:
        raise DeployError(msg)
    return msg


def _handshake(rt: PolicyRuntime, client: McuClient, dt: float, link_timeout_s: float) -> Any:
    meta = rt.meta
    try:
        info = client.handshake(meta, timeout=max(link_timeout_s, 0.5))
    except HandshakeError as e:
        raise DeployError(f"handshake refused: {e}; the policy was exported for {meta.name} "
                          f"(limits hash 0x{meta.limits_hash():08x}, {meta.source})") from e
    except McuError as e:
        raise DeployError(f"no MCU answering on {client.port_url!r}: {e}") from e
    if info.limits_hash != meta.limits_hash():  # handshake() checked it; say so explicitly here too
        raise DeployError(f"MCU limits hash 0x{info.limits_hash:08x} != policy's 0x{meta.limits_hash():08x}")
    if info.watchdog_ms <= dt * 1000:
        raise DeployError(f"the MCU's watchdog ({info.watchdog_ms} ms) is not longer than a control period "
                          f"({dt * 1000:.0f} ms): the loop could not keep it fed")
    return info


def _solve_goal_inputs(rt: PolicyRuntime, goal: np.ndarray, q: np.ndarray, rotation: Any = None) -> dict[str, np.ndarray]:
    """The policy's goal-time inputs from the measured joints (step 4 of the module docstring);
    :class:`DeployError` for a goal whose IK did not converge (before ENABLE)."""
    try:
        fixed = rt.goal_inputs(goal, q, rotation)
    except PolicyError as e:
        raise DeployError(str(e)) from e
    valid = ik_valid(rt.meta, fixed)
    if valid is not None and not bool(valid):
        gi = rt.meta.goal_ik
        assert gi is not None
        raise DeployError(f"goal {goal.tolist()} m has no in-limit IK answer: LM ({gi.seeds} warm starts from the "
                          f"measured joints, {gi.reseeds} re-seeds, tolerance {gi.tol_m:g} m) did not converge; the "
                          "policy needs that answer (goal_ik), so the goal is refused (is it reachable?)")
    return fixed


def _run(rt: PolicyRuntime, client: McuClient, goal: np.ndarray, dt: float, timeout_s: float, tol_m: float,
         hold_periods: int, link_timeout_s: float, settle: bool, stop_on_success: bool,
         echo: Callable[[str], None] | None, t_wall: float, port_name: str, rotation: Any = None,
         tol_rad: float | None = None) -> DeployResult:
    info = _handshake(rt, client, dt, link_timeout_s)
    mcu = {"fw_version": info.fw_version, "limits_hash": f"0x{info.limits_hash:08x}", "servo_rate_hz": info.servo_rate_hz,
           "state_rate_hz": info.state_rate_hz, "watchdog_ms": info.watchdog_ms}
    try:
        st = client.get_state(timeout=link_timeout_s)
    except McuError as e:
        raise DeployError(f"no JOINT_STATE from {port_name!r}: {e}") from e
    if st.state in (McuState.FAULT, McuState.ESTOP):
        raise DeployError(f"{_fault_text(st, info.watchdog_ms)}; check the arm, then clear it "
                          f"(dhlearn mcu clear --port {port_name}) and deploy again")
    fixed = _solve_goal_inputs(rt, goal, st.q, rotation)  # the arm is disabled and holds: these joints are the start
    R_goal = None if tol_rad is None else np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    try:
        try:
            client.enable(timeout=link_timeout_s)
        except McuNackError as e:
            if e.code not in (ErrorCode.NO_SESSION, ErrorCode.BAD_SESSION):
                raise
            # the session ended before ENABLE (this host stalled past the MCU's watchdog, or
            # another host's HELLO): open a new one, once, and check it as the first
            info = _handshake(rt, client, dt, link_timeout_s)
            client.enable(timeout=link_timeout_s)
    except McuError as e:
        raise DeployError(f"the MCU refused ENABLE: {e}") from e
    except KeyboardInterrupt:  # while ENABLE's ACK was awaited: it may have got through
        _disable_holding(client, link_timeout_s)
        raise

    n = rt.n
    need_us = int(round(dt * 1e6)) + int(math.ceil(1e6 / max(info.servo_rate_hz, 1)))  # one period + one servo tick
    qs: list[np.ndarray] = []
    ps: list[np.ndarray] = []
    ts: list[float] = []
    t_mcu: list[int] = []
    t_acc: list[int] = []
    sent: list[np.ndarray] = []
    lat: list[float] = []
    cyc: list[float] = []
    angles: list[float] = []
    waits = overruns = 0
    within = 0
    q_target: np.ndarray | None = None
    t_accept_us: int | None = None  # MCU time at which the last target was accepted
    outcome, message = "timeout", ""
    t0 = time.monotonic()
    t_next = t0
    last_echo = t0

    try:
        while True:
            now = time.monotonic()
            if t_next > now:
                time.sleep(t_next - now)
            t_req = time.perf_counter()
            st = client.get_state(timeout=link_timeout_s)
            if settle and t_accept_us is not None and st.status & StatusFlags.MOVING:
                elapsed = (st.t_us - t_accept_us) & 0xFFFFFFFF
                if elapsed < need_us:
                    time.sleep((need_us - elapsed) * 1e-6)
                    st = client.get_state(timeout=link_timeout_s)
                    waits += 1
            t_in = time.perf_counter()
            if st.state != McuState.ENABLED:
                outcome, message = "fault", _left_enabled_text(st, info.watchdog_ms, port_name)
                break
            q = st.q
            if q_target is None:
                q_target = q.astype(np.float32).astype(np.float64)  # the env starts with q_target = q
            out = rt.step(q, q_target, goal, **fixed)
            d = float(np.linalg.norm(goal - out.tool_position))
            qs.append(q)
            ps.append(out.tool_position)
            ts.append(time.monotonic() - t0)
            t_mcu.append(st.t_us)
            inside = d < tol_m
            if R_goal is not None:  # pose reach: the angle of R_goal R^T (geodesic), from the graph's tool_rotation
                M = R_goal @ out.tool_rotation.T  # type: ignore[union-attr]
                v = 0.5 * np.array((M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]))
                angles.append(math.atan2(float(np.linalg.norm(v)), 0.5 * (float(np.trace(M)) - 1.0)))
                inside = inside and angles[-1] < tol_rad  # type: ignore[operator]
            within = within + 1 if inside else 0
            end = _end_of_period(within, ts[-1], stop_on_success=stop_on_success, hold_periods=hold_periods,
                                 timeout_s=timeout_s, tol_m=tol_m,
                                 where="" if tol_rad is None else f" and {math.degrees(tol_rad):g} deg of its orientation")
            if end is not None:
                outcome, message = end
                _disable_holding(client, link_timeout_s)
                break
            counter = client.set_joint_targets(out.q_target_next)
            t_out = time.perf_counter()
            lat.append(t_out - t_in)
            cyc.append(t_out - t_req)
            reply = client.wait_state(counter, timeout=link_timeout_s)
            t_accept_us = reply.t_us
            q_target = out.q_target_next
            sent.append(q_target)
            t_acc.append(t_accept_us)
            if echo is not None and ts[-1] - (last_echo - t0) >= 0.5:
                last_echo = time.monotonic()
                echo(f"t {ts[-1]:5.2f} s  step {len(sent):4d}  tool error {d * 1e3:8.2f} mm"
                     + (f"  {math.degrees(angles[-1]):7.3f} deg" if angles else ""))
            t_next += dt
            now = time.monotonic()
            if t_next < now - dt:  # more than a period late: restart the schedule, do not burst
                overruns += 1
                t_next = now
    except KeyboardInterrupt:
        outcome, message = "interrupted", "interrupted (Ctrl-C); arm disabled (holding)"
        _disable_holding(client, link_timeout_s)
    except McuNackError as e:
        outcome, message, disable = _nack_outcome(e, port_name, client, info.watchdog_ms)
        if disable:
            _disable_holding(client, link_timeout_s)
    except (McuTimeoutError, McuLinkError) as e:
        outcome = "link_lost"
        message = (f"link lost after {len(sent)} steps: {e}. The MCU's watchdog ({info.watchdog_ms} ms without a "
                   f"command) holds the arm and latches a fault; restore the link, check the arm, then "
                   f"dhlearn mcu clear --port {port_name}")
    except PolicyError as e:
        outcome, message = "refused", f"policy step refused: {e}; arm disabled (holding)"
        _disable_holding(client, link_timeout_s)
    stats = client.stats.as_dict() if client.is_open else {}
    return DeployResult(
        outcome=outcome, message=message, goal=goal,
        q=np.asarray(qs, dtype=np.float64).reshape(-1, n), tool=np.asarray(ps, dtype=np.float64).reshape(-1, 3),
        t=np.asarray(ts, dtype=np.float64), targets=np.asarray(sent, dtype=np.float64).reshape(-1, n),
        latency_s=np.asarray(lat, dtype=np.float64), cycle_s=np.asarray(cyc, dtype=np.float64), settle_waits=waits, overruns=overruns,
        mcu_t_us=np.asarray(t_mcu, dtype=np.int64), accept_t_us=np.asarray(t_acc, dtype=np.int64),
        wall_s=time.perf_counter() - t_wall, mcu=mcu, link=stats, goal_inputs=fixed, angle=np.asarray(angles),
    )
