"""Goals-only deployment: the policy runs on the MCU, the host sends only the goal.

``dhlearn deploy --on-mcu`` (docs/protocol.md 6.5, SET_GOAL). The MCU carries the exported step
(``dhlearn export --target c`` compiled in with ``make -C firmware POLICY=dir``; ``dhlearn
mcu-sim --policy policy.onnx`` for the Python simulator) and, once a goal is accepted, runs it
by itself every control period: observation with FK from its own joint state -> MLP -> targets
clipped to the limits -> actuator. The host:

1. checks the policy metadata and the goal exactly as host-mode deploy does (limits hash
   recomputed from the recorded limits, goal finite and within reach); a policy with goal-time
   inputs (``q_ik``, the goal's LM IK answer of an ``env.lm_ik`` run) is refused before
   connecting: the MCU runs no LM solver and SET_GOAL carries only the goal, so such a policy
   deploys in host mode (:func:`dhlearn.deploy.deploy`, which solves ``q_ik`` on the host);
2. HELLO: INFO must match the policy's limits hash and joint count and carry the
   POLICY_ON_MCU flag (else :class:`~dhlearn.deploy.DeployError`: nothing is enabled);
3. ENABLE, SET_GOAL; then every control period a HEARTBEAT (the watchdog still applies: a host
   that stops heartbeating gets a held arm and a latched fault) and a GET_STATE, whose tool
   point (FK of the measured ``q``, through the same exported graph, on the host) is the stop test;
4. stops on success (DISABLE: hold), timeout, Ctrl-C, link loss, fault or e-stop, or a joint
   state whose FK the host refuses (a NaN position: DISABLE, outcome ``refused``), as
   :func:`dhlearn.deploy.deploy` does, and returns the same :class:`~dhlearn.deploy.DeployResult`
   (``targets`` is empty: the targets never cross the link).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dhlearn.deploy import DEFAULT_HOLD_PERIODS, DEFAULT_LINK_TIMEOUT_S, DEFAULT_TIMEOUT_S, DEFAULT_TOL_M
from dhlearn.deploy import (DeployError, DeployResult, _check_goal, _check_limits_hash, _disable_holding, _end_of_period,
                            _fault_text, _handshake, _left_enabled_text, _nack_outcome)
from dhlearn.policy.goal_inputs import NOT_ON_MCU
from dhlearn.policy.metadata import PolicyError
from dhlearn.policy.runtime import PolicyRuntime
from dhlearn.protocol.client import McuClient, McuError, McuLinkError, McuNackError, McuTimeoutError
from dhlearn.protocol.messages import InfoFlags, McuState, StatusFlags

__all__ = ["deploy_on_mcu", "refuse_goal_inputs_on_mcu"]


def refuse_goal_inputs_on_mcu(rt: PolicyRuntime) -> None:
    """:class:`~dhlearn.deploy.DeployError` for a policy the MCU cannot run by itself: one whose
    graph takes goal-time inputs (``q_ik``: the goal's LM IK answer, solved on a host)."""
    if rt.goal_input_names:
        raise DeployError(f"{rt.meta.source}: {NOT_ON_MCU}")


def deploy_on_mcu(
    policy: str | Path | PolicyRuntime,
    port: str | McuClient,
    goal: Any,
    *,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    tol_m: float = DEFAULT_TOL_M,
    hold_periods: int = DEFAULT_HOLD_PERIODS,
    link_timeout_s: float = DEFAULT_LINK_TIMEOUT_S,
    stop_on_success: bool = True,
    echo: Callable[[str], None] | None = None,
    key: bytes | None = None,
) -> DeployResult:
    """Send ``goal`` (3,) m to an MCU that runs the policy itself and watch it get there.

    Args and result as :func:`dhlearn.deploy.deploy` (the policy is used on the host only for
    its metadata and the FK of the stop test). Raises :class:`~dhlearn.deploy.DeployError`
    before ENABLE on a bad goal, a mismatching MCU, or an MCU without an on-board policy.
    """
    t_wall = time.perf_counter()
    try:
        rt = policy if isinstance(policy, PolicyRuntime) else PolicyRuntime(policy)
    except PolicyError as e:
        raise DeployError(str(e)) from e
    meta = rt.meta
    refuse_goal_inputs_on_mcu(rt)
    _check_limits_hash(meta)
    g = _check_goal(goal, meta.reach)
    if not (tol_m > 0 and hold_periods >= 1 and timeout_s > 0 and link_timeout_s > 0):
        raise DeployError("tol_m, timeout_s and link_timeout_s must be > 0 and hold_periods >= 1")
    dt = 1.0 / meta.rate_hz
    own = not isinstance(port, McuClient)
    if own:
        try:
            client = McuClient(str(port), timeout=link_timeout_s, key=key)
        except McuLinkError as e:
            raise DeployError(str(e)) from e
    else:
        client = port
    try:
        return _run(rt, client, g, dt, timeout_s, tol_m, hold_periods, link_timeout_s, stop_on_success, echo, t_wall)
    finally:
        if own:
            client.close()


def _run(rt: PolicyRuntime, client: McuClient, goal: np.ndarray, dt: float, timeout_s: float, tol_m: float,
         hold_periods: int, link_timeout_s: float, stop_on_success: bool, echo: Callable[[str], None] | None,
         t_wall: float) -> DeployResult:
    port_name = client.port_url
    info = _handshake(rt, client, dt, link_timeout_s)
    if not info.flags & InfoFlags.POLICY_ON_MCU:
        raise DeployError(f"the MCU on {port_name!r} ({info.implementation.name}) carries no policy (INFO flag "
                          "POLICY_ON_MCU unset): build the firmware with make POLICY=dir, or run "
                          "dhlearn mcu-sim --policy policy.onnx; nothing was enabled")
    mcu = {"fw_version": info.fw_version, "implementation": info.implementation.name,
           "limits_hash": f"0x{info.limits_hash:08x}", "servo_rate_hz": info.servo_rate_hz,
           "state_rate_hz": info.state_rate_hz, "watchdog_ms": info.watchdog_ms, "mode": "on_mcu"}
    try:
        st = client.get_state(timeout=link_timeout_s)
    except McuError as e:
        raise DeployError(f"no JOINT_STATE from {port_name!r}: {e}") from e
    if st.state in (McuState.FAULT, McuState.ESTOP):
        raise DeployError(f"{_fault_text(st, info.watchdog_ms)}; check the arm, then clear it "
                          f"(dhlearn mcu clear --port {port_name}) and deploy again")
    try:
        client.enable(timeout=link_timeout_s)
        client.set_goal(goal, timeout=link_timeout_s)
    except (McuError, KeyboardInterrupt) as e:
        # an ENABLE that got through (a Ctrl-C while its ACK was awaited, a refused goal) is undone
        _disable_holding(client, link_timeout_s)
        if isinstance(e, KeyboardInterrupt):
            raise
        raise DeployError(f"the MCU refused the goal: {e}") from e

    n = rt.n
    qs: list[np.ndarray] = []
    ps: list[np.ndarray] = []
    ts: list[float] = []
    cyc: list[float] = []
    overruns = within = 0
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
            client.heartbeat()  # the watchdog is the host's to feed, policy on the MCU or not
            st = client.get_state(timeout=link_timeout_s)
            cyc.append(time.perf_counter() - t_req)
            if st.state != McuState.ENABLED:
                outcome, message = "fault", _left_enabled_text(st, info.watchdog_ms, port_name)
                break
            q = st.q
            p = rt.tool_position(q)
            d = float(np.linalg.norm(goal - p))
            qs.append(q)
            ps.append(p)
            ts.append(time.monotonic() - t0)
            if not st.status & StatusFlags.GOAL_MODE:
                outcome, message = "fault", "the MCU left goals-only mode (its policy output was refused?); it holds the arm"
                _disable_holding(client, link_timeout_s)
                break
            within = within + 1 if d < tol_m else 0
            end = _end_of_period(within, ts[-1], stop_on_success=stop_on_success, hold_periods=hold_periods,
                                 timeout_s=timeout_s, tol_m=tol_m, where=" (policy on the MCU)")
            if end is not None:
                outcome, message = end
                _disable_holding(client, link_timeout_s)
                break
            if echo is not None and ts[-1] - (last_echo - t0) >= 0.5:
                last_echo = time.monotonic()
                echo(f"t {ts[-1]:5.2f} s  tool error {d * 1e3:8.2f} mm (policy on the MCU)")
            t_next += dt
            now = time.monotonic()
            if t_next < now - dt:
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
        message = (f"link lost: {e}. The MCU's watchdog ({info.watchdog_ms} ms without a command) holds the arm "
                   f"and latches a fault; restore the link, check the arm, then dhlearn mcu clear --port {port_name}")
    except PolicyError as e:  # the host's FK of the measured q (a NaN position): no stop test without it
        outcome, message = "refused", f"the MCU's joint state was refused: {e}; arm disabled (holding)"
        _disable_holding(client, link_timeout_s)
    stats = client.stats.as_dict() if client.is_open else {}
    return DeployResult(
        outcome=outcome, message=message, goal=goal,
        q=np.asarray(qs, dtype=np.float64).reshape(-1, n), tool=np.asarray(ps, dtype=np.float64).reshape(-1, 3),
        t=np.asarray(ts, dtype=np.float64), targets=np.zeros((0, n)), latency_s=np.zeros(0),
        cycle_s=np.asarray(cyc, dtype=np.float64), overruns=overruns, wall_s=time.perf_counter() - t_wall,
        mcu=mcu, link=stats,
    )

