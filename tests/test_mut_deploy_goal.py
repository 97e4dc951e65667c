"""Goals-only deploy (``deploy --on-mcu``) at its edges (issue 16), with the scripted client and
fake clock of test_mut_deploy.py: every check before ENABLE (each option at 0, an MCU without
the POLICY_ON_MCU flag, a latched fault), a refused goal that disables, and every outcome of the
watch loop, with whether it disables the arm."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from policy_stubs import RATE_HZ, write_policy
from test_mut_deploy import NEVER_M, FakeTime, LoopClient, info, nack, names, opening_client, state

import dhlearn.deploy_goal as DG
from dhlearn.deploy import DEFAULT_TOL_M, DeployError
from dhlearn.deploy_goal import deploy_on_mcu
from dhlearn.policy.runtime import PolicyRuntime
from dhlearn.protocol.client import McuLinkError, McuTimeoutError
from dhlearn.protocol.messages import ErrorCode, Implementation, InfoFlags, McuState, StatusFlags

GOAL = [0.1, 0.2, 0.3]  # the stub graph's FK is the origin: 0.37 m away, never within 5 mm
AT_TOOL = [0.0, 0.0, 0.0]  # where the stub's tool point is: within at once
DT = 1.0 / RATE_HZ  # 50 ms: goals-only mode runs at the policy's own rate
GOAL_STATUS = StatusFlags.SESSION | StatusFlags.GOAL_MODE


@pytest.fixture(scope="module")
def runtime(tmp_path_factory) -> PolicyRuntime:
    return PolicyRuntime(write_policy(tmp_path_factory.mktemp("mut_deploy_goal")))


@pytest.fixture
def clock(monkeypatch) -> FakeTime:
    c = FakeTime()
    c.t = 0.0
    monkeypatch.setattr(DG, "time", c)
    return c


def ginfo(**kw):  # type: ignore[no-untyped-def]
    base = dict(flags=int(InfoFlags.POLICY_ON_MCU), implementation=Implementation.PYTHON_SIM)
    base.update(kw)
    return info(**base)


class GoalClient(LoopClient):
    def __init__(self, inf=None, states=None, **kw):  # type: ignore[no-untyped-def]  # noqa: D107
        super().__init__(inf or ginfo(), states or [state(status=GOAL_STATUS)], **kw)
        self.goals: list = []

    def heartbeat(self):  # type: ignore[no-untyped-def]
        self.calls.append("heartbeat")
        self._maybe_fail("heartbeat")
        return 0

    def set_goal(self, goal, timeout=None):  # type: ignore[no-untyped-def]
        self.calls.append("set_goal")
        self.timeouts.append(("set_goal", timeout))
        self._maybe_fail("set_goal")
        self.goals.append(np.array(goal))


# ----------------------------------------------------------------------------- before ENABLE


def test_an_mcu_without_an_on_board_policy_is_refused_before_enable(runtime):
    c = GoalClient(ginfo(flags=int(InfoFlags.SIGNING_REQUIRED)))
    with pytest.raises(DeployError) as e:
        deploy_on_mcu(runtime, c, GOAL)
    assert str(e.value) == ("the MCU on 'loop://mcu' (PYTHON_SIM) carries no policy (INFO flag POLICY_ON_MCU unset): "
                            "build the firmware with make POLICY=dir, or run dhlearn mcu-sim --policy policy.onnx; "
                            "nothing was enabled")
    assert names(c) == ["handshake"]


@pytest.mark.parametrize("option", ["tol_m", "timeout_s", "link_timeout_s"])
def test_positive_options_at_zero_and_the_smallest_positive(runtime, option, clock):
    c = GoalClient()
    with pytest.raises(DeployError, match=r"^tol_m, timeout_s and link_timeout_s must be > 0 and hold_periods >= 1$"):
        deploy_on_mcu(runtime, c, GOAL, **{option: 0.0})
    assert c.calls == []
    r = deploy_on_mcu(runtime, GoalClient(), GOAL, **{option: 5e-324})
    assert r.outcome in ("success", "timeout")


def test_hold_periods_at_zero_and_one(runtime, clock):
    with pytest.raises(DeployError, match="hold_periods >= 1"):
        deploy_on_mcu(runtime, GoalClient(), GOAL, hold_periods=0)
    assert deploy_on_mcu(runtime, GoalClient(), AT_TOOL, hold_periods=1).outcome == "success"


@pytest.mark.parametrize("goal", [[0.1, 0.2], [0.1, math.nan, 0.3], [0.0, 0.0, 1.0 + 1e-9]])
def test_the_goal_is_checked_before_the_mcu_is_asked(runtime, goal):
    c = GoalClient()
    with pytest.raises(DeployError, match=r"^(the goal must be 3 finite numbers|goal \[)"):
        deploy_on_mcu(runtime, c, goal)
    assert c.calls == []


@pytest.mark.parametrize("s, text", [(McuState.FAULT, "watchdog tripped"), (McuState.ESTOP, "e-stop")])
def test_a_latched_fault_is_refused_before_enable(runtime, s, text):
    c = GoalClient(states=[state(state=s)])
    with pytest.raises(DeployError, match=rf"{text}.*check the arm, then clear it \(dhlearn mcu clear --port loop://mcu\)"):
        deploy_on_mcu(runtime, c, GOAL)
    assert names(c) == ["handshake", "get_state"]


def test_no_state_before_enable_is_a_deploy_error(runtime):
    c = GoalClient(fail={"get_state": McuTimeoutError("silent")})
    with pytest.raises(DeployError, match=r"^no JOINT_STATE from 'loop://mcu': silent$"):
        deploy_on_mcu(runtime, c, GOAL, link_timeout_s=0.2)
    assert c.calls[0] == ("handshake", runtime.meta, 0.5)


@pytest.mark.parametrize("where", ["enable", "set_goal"])
def test_a_refused_enable_or_goal_disables_and_is_a_deploy_error(runtime, where):
    c = GoalClient(fail={where: nack(ErrorCode.NO_POLICY)})
    with pytest.raises(DeployError, match=r"^the MCU refused the goal: "):
        deploy_on_mcu(runtime, c, GOAL)
    assert names(c)[-1] == "disable"
    c = GoalClient(fail={where: nack(ErrorCode.NO_POLICY), "disable": McuTimeoutError("gone")})
    with pytest.raises(DeployError, match=r"^the MCU refused the goal: "):
        deploy_on_mcu(runtime, c, GOAL)


def test_the_goal_sent_is_the_checked_float64_goal(runtime, clock):
    c = GoalClient()
    deploy_on_mcu(runtime, c, [[0.1], [0.2], [0.3]])
    (g,) = c.goals
    assert g.dtype == np.float64 and g.tolist() == [0.1, 0.2, 0.3]


# ----------------------------------------------------------------------------- the watch loop


def test_success_heartbeats_every_period_and_disables(runtime, clock):
    c = GoalClient()
    r = deploy_on_mcu(runtime, c, AT_TOOL, hold_periods=3)
    assert r.outcome == "success" and r.steps == 0 and r.targets.shape == (0, 3)
    assert r.message == "tool within 5 mm of the goal (policy on the MCU) for 3 periods; arm disabled (holding)"
    assert names(c) == ["handshake", "get_state", "enable", "set_goal"] + ["heartbeat", "get_state"] * 3 + ["disable"]
    assert r.t.tolist() == [0.0, DT, 2 * DT] and clock.slept == [DT, DT]
    assert r.mcu == {"fw_version": "0.3.0", "implementation": "PYTHON_SIM", "limits_hash": r.mcu["limits_hash"],
                     "servo_rate_hz": 1000, "state_rate_hz": 0, "watchdog_ms": 200, "mode": "on_mcu"}
    assert r.q.shape == (3, 3) and r.tool.shape == (3, 3) and r.wall_s >= 0
    assert r.cycle_s.tolist() == [0.0, 0.0, 0.0]  # the fake clock moves only in the sleeps between periods


def test_timeout_and_benchmark_runs(runtime, clock):
    c = GoalClient()
    r = deploy_on_mcu(runtime, c, GOAL, tol_m=NEVER_M, timeout_s=4 * DT)
    assert r.outcome == "timeout" and names(c)[-1] == "disable"
    assert r.t[-1] >= 4 * DT > r.t[-2] and len(r.t) in (5, 6)
    assert r.message == f"goal not reached within {4 * DT:g} s; arm disabled (holding)"
    r = deploy_on_mcu(runtime, GoalClient(), GOAL, stop_on_success=False, timeout_s=2 * DT)
    assert r.outcome == "success" and r.message == f"ran {2 * DT:g} s as asked; arm disabled (holding)"


@pytest.mark.parametrize("s", [McuState.FAULT, McuState.DISABLED])
def test_leaving_enabled_ends_without_disable(runtime, clock, s):
    c = GoalClient(states=[state(status=GOAL_STATUS), state(status=GOAL_STATUS), state(state=s)])
    r = deploy_on_mcu(runtime, c, GOAL, tol_m=NEVER_M)
    assert r.outcome == "fault" and r.message == DG._left_enabled_text(SimpleNamespace(state=s, faults=0, status=StatusFlags.SESSION), 200, "loop://mcu")
    assert "disable" not in names(c) and len(r.t) == 1


def test_leaving_goal_mode_ends_with_disable(runtime, clock):
    c = GoalClient(states=[state(status=GOAL_STATUS), state(status=GOAL_STATUS), state(status=StatusFlags.SESSION)])
    r = deploy_on_mcu(runtime, c, GOAL, tol_m=NEVER_M)
    assert r.outcome == "fault" and names(c)[-1] == "disable" and len(r.t) == 2
    assert r.message == "the MCU left goals-only mode (its policy output was refused?); it holds the arm"


@pytest.mark.parametrize("code, outcome, disabled", [(ErrorCode.ESTOPPED, "fault", False),
                                                     (ErrorCode.BAD_SESSION, "refused", True)])
def test_a_nack_in_the_loop(runtime, clock, code, outcome, disabled):
    e = nack(code)
    c = GoalClient(fail={"heartbeat": [None, e]})
    r = deploy_on_mcu(runtime, c, GOAL, tol_m=NEVER_M)
    assert (r.outcome, r.message) == (outcome, DG._nack_outcome(e, "loop://mcu")[1])
    assert (names(c)[-1] == "disable") is disabled


@pytest.mark.parametrize("err", [McuTimeoutError("late"), McuLinkError("unplugged")])
def test_link_lost(runtime, clock, err):
    c = GoalClient(fail={"get_state": [None, None, None, err]})
    r = deploy_on_mcu(runtime, c, GOAL, tol_m=NEVER_M)
    assert r.outcome == "link_lost" and "disable" not in names(c) and len(r.t) == 2
    assert r.message == (f"link lost: {err}. The MCU's watchdog (200 ms without a command) holds the arm and "
                         "latches a fault; restore the link, check the arm, then dhlearn mcu clear --port loop://mcu")


def test_ctrl_c_disables(runtime, clock):
    c = GoalClient(fail={"heartbeat": [None, KeyboardInterrupt()]})
    r = deploy_on_mcu(runtime, c, GOAL, tol_m=NEVER_M)
    assert r.outcome == "interrupted" and names(c)[-1] == "disable"


def test_echo_every_half_second(runtime, clock):
    lines: list[str] = []
    deploy_on_mcu(runtime, GoalClient(), GOAL, tol_m=NEVER_M, timeout_s=1.2, echo=lines.append)
    ts = [float(ln.split()[1]) for ln in lines]
    assert len(ts) == 2 and 0.5 <= ts[0] <= 0.5 + DT and 0.5 <= ts[1] - ts[0] <= 0.5 + DT
    assert lines[0].endswith("mm (policy on the MCU)") and "tool error   374.17 mm" in lines[0]


def _second_state_late(clock: FakeTime, late: float) -> GoalClient:
    """A client whose second period's state comes ``late`` s late (the fake clock moves on)."""
    c = GoalClient()
    k = {"n": 0}
    real = c.get_state

    def slow(timeout=None):  # type: ignore[no-untyped-def]
        k["n"] += 1
        if k["n"] == 3:  # the second period's state comes late
            clock.advance(late)
        return real(timeout)

    c.get_state = slow  # type: ignore[method-assign]
    return c


# 0.05 s is not exact in binary: the bound itself (late == 2 periods) is tried at 1024 Hz in test_mut_deploy
@pytest.mark.parametrize("late, overruns", [(1.5 * DT, 0), (2.5 * DT, 1)])
def test_a_late_period_restarts_the_schedule(runtime, clock, late, overruns):
    c = _second_state_late(clock, late)
    r = deploy_on_mcu(runtime, c, GOAL, tol_m=NEVER_M, timeout_s=6 * DT)
    assert r.overruns == overruns


def test_every_wait_uses_the_link_timeout(runtime, clock):
    c = GoalClient()
    deploy_on_mcu(runtime, c, AT_TOOL, link_timeout_s=0.123)
    assert {k for k, _ in c.timeouts} == {"get_state", "enable", "set_goal", "disable"}
    assert all(t == 0.123 for _, t in c.timeouts), c.timeouts
    c = GoalClient(fail={"set_goal": nack(ErrorCode.NO_POLICY)})
    with pytest.raises(DeployError):
        deploy_on_mcu(runtime, c, AT_TOOL, link_timeout_s=0.123)
    assert c.timeouts[-1] == ("disable", 0.123)


def test_the_success_radius_is_exclusive(runtime, clock):
    d = float(np.linalg.norm(np.asarray(GOAL) - runtime.tool_position(np.array([0.1, 0.2, 0.3]))))
    assert d == pytest.approx(0.374165738677, rel=1e-9)  # the stub's tool point is the origin
    assert deploy_on_mcu(runtime, GoalClient(), GOAL, tol_m=d, timeout_s=2 * DT).outcome == "timeout"
    r = deploy_on_mcu(runtime, GoalClient(), GOAL, tol_m=math.nextafter(d, math.inf), timeout_s=2 * DT)
    assert r.outcome == "success"


# ----------------------------------------------------------------------------- what the survivors showed
# (mutmut 3 on deploy_goal.py; scripts/mutation_notes.d/deploy_goal.toml lists each and its killer)

FAST_HZ = 64.0  # a period of 2**-6 s: the schedule's sums and the echo's half second are exact in binary
FDT = 1.0 / FAST_HZ
T0 = 1024.0  # the host clock does not start at 0: times are measured from the loop's t0, wall_s from the call


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory):  # type: ignore[no-untyped-def]
    return write_policy(tmp_path_factory.mktemp("mut_deploy_goal_path"))


@pytest.fixture(scope="module")
def fast(tmp_path_factory) -> PolicyRuntime:
    path = write_policy(tmp_path_factory.mktemp("mut_deploy_goal_fast"))
    meta = path.with_name("policy.json")
    d = json.loads(meta.read_text())
    d["control"]["rate_hz"] = FAST_HZ  # not in the limits hash nor the graph's SHA-256
    meta.write_text(json.dumps(d))
    return PolicyRuntime(path)


def test_a_policy_with_goal_time_inputs_is_refused_naming_its_source(runtime, monkeypatch):
    monkeypatch.setattr(PolicyRuntime, "goal_input_names", property(lambda self: ["q_ik"]))
    c = GoalClient()
    with pytest.raises(DeployError) as e:
        deploy_on_mcu(runtime, c, GOAL)
    assert runtime.meta.source.endswith("policy.json")
    assert str(e.value) == f"{runtime.meta.source}: {DG.NOT_ON_MCU}" and c.calls == []


def test_a_policy_path_is_loaded_and_a_bad_one_is_a_deploy_error(policy_path, clock):
    r = deploy_on_mcu(policy_path, GoalClient(), AT_TOOL)
    assert r.outcome == "success" and r.q.shape == (1, 3)
    missing = policy_path.parent / "nothing" / "policy.onnx"
    with pytest.raises(DeployError) as e:
        deploy_on_mcu(missing, GoalClient(), AT_TOOL)
    assert str(e.value) == f"{missing}: no such policy file (dhlearn export writes policy.onnx)"
    assert isinstance(e.value.__cause__, DG.PolicyError)


def test_a_port_path_opens_its_own_client_with_the_link_timeout_and_key_and_closes_it(runtime, clock, monkeypatch):
    opened: list = []
    monkeypatch.setattr(DG, "McuClient", opening_client(GoalClient, opened))
    r = deploy_on_mcu(runtime, Path("/dev/ttyFAKE0"), AT_TOOL, link_timeout_s=0.25, key=b"k" * 32)
    (o,) = opened
    assert (o["url"], o["timeout"], o["key"]) == ("/dev/ttyFAKE0", 0.25, b"k" * 32)
    assert r.outcome == "success" and names(o["client"])[-2:] == ["disable", "close"]


def test_a_port_that_cannot_be_opened_is_a_deploy_error_naming_it(runtime):
    with pytest.raises(DeployError) as e:
        deploy_on_mcu(runtime, "/nonexistent/ttyFAKE", GOAL)
    assert str(e.value).startswith("cannot open '/nonexistent/ttyFAKE': ")
    assert isinstance(e.value.__cause__, McuLinkError)


def test_a_latched_watchdog_fault_names_the_mcus_watchdog_period(runtime):
    c = GoalClient(ginfo(watchdog_ms=250), states=[state(state=McuState.FAULT)])
    with pytest.raises(DeployError) as e:
        deploy_on_mcu(runtime, c, GOAL)
    assert str(e.value) == ("the MCU's watchdog tripped (no command for 250 ms); it holds the arm; check the arm, "
                            "then clear it (dhlearn mcu clear --port loop://mcu) and deploy again")


def test_ctrl_c_message(runtime, clock):
    r = deploy_on_mcu(runtime, GoalClient(fail={"heartbeat": [None, KeyboardInterrupt()]}), GOAL, tol_m=NEVER_M)
    assert (r.outcome, r.message) == ("interrupted", "interrupted (Ctrl-C); arm disabled (holding)")


def test_a_session_lost_under_a_tripped_watchdog_is_a_fault_read_from_the_mcu(runtime, clock):
    """BAD_SESSION in the loop: _nack_outcome reads the MCU's state with this client; a latched
    watchdog fault is the outcome (nothing to disable), with the MCU's own watchdog period."""
    e = nack(ErrorCode.BAD_SESSION)
    c = GoalClient(ginfo(watchdog_ms=250), states=[state(status=GOAL_STATUS), state(status=GOAL_STATUS),
                                                   state(state=McuState.FAULT)], fail={"heartbeat": [None, e]})
    r = deploy_on_mcu(runtime, c, GOAL, tol_m=NEVER_M)
    assert r.outcome == "fault" and "disable" not in names(c)
    assert r.message == (f"{e}: the MCU's watchdog tripped (no command for 250 ms); it holds the arm; "
                         "clear it with dhlearn mcu clear --port loop://mcu")


def test_link_counters_when_the_client_is_open_and_none_when_closed(runtime, clock):
    c = GoalClient()
    r = deploy_on_mcu(runtime, c, AT_TOOL)
    assert r.link == c.stats.as_dict() and r.link["frames_tx"] == len(c.calls) == 7  # LoopClient counts every call
    c = GoalClient()
    c._closed = True
    assert deploy_on_mcu(runtime, c, AT_TOOL).link == {}


def test_result_arrays_have_their_shapes_and_dtypes_also_when_empty(runtime, clock):
    r = deploy_on_mcu(runtime, GoalClient(), [[0.0], [0.0], [0.0]])  # success at the first sample
    assert r.goal.dtype == np.float64 and r.goal.tolist() == [0.0, 0.0, 0.0]
    assert r.targets.shape == (0, 3) and r.latency_s.shape == (0,) and r.latency_s.dtype == np.float64
    assert r.q.shape == (1, 3) and r.tool.shape == (1, 3) and r.t.shape == (1,) and r.cycle_s.shape == (1,)
    c = GoalClient(states=[state(status=GOAL_STATUS), state(state=McuState.DISABLED)])  # no sample at all
    r = deploy_on_mcu(runtime, c, GOAL)
    assert r.q.shape == (0, 3) and r.tool.shape == (0, 3) and r.t.shape == (0,) and r.latency_s.shape == (0,)
    assert all(a.dtype == np.float64 for a in (r.q, r.tool, r.t, r.cycle_s, r.latency_s, r.targets))
    assert math.isnan(r.error_m)


def test_times_and_the_tool_error_on_the_host_clock_and_the_echo_at_each_half_second(fast, clock, monkeypatch):
    """At 64 Hz every sample time is exact: t from the loop's start, the first echo line at 0.50 s
    exactly (>= 0.5), the next 0.5 s after it; the tool error |goal - p| of a tool 12.5 mm off."""
    off = np.array([0.0125, 0.0, 0.0])
    monkeypatch.setattr(fast, "tool_position", lambda q: np.asarray(GOAL) + off)
    clock.t = T0
    lines: list[str] = []
    r = deploy_on_mcu(fast, GoalClient(), GOAL, timeout_s=1.25, echo=lines.append)
    assert r.outcome == "timeout" and r.t.tolist() == [k * FDT for k in range(81)]
    assert lines == [f"t {t:5.2f} s  tool error    12.50 mm (policy on the MCU)" for t in (0.5, 1.0)]
    assert r.error_m == pytest.approx(0.0125, abs=1e-15)
    assert r.wall_s == clock.t - T0 == 80 * FDT


@pytest.mark.parametrize("late, overruns", [(2 * FDT, 0), (3 * FDT, 1)])
def test_a_period_late_by_exactly_two_periods_is_not_an_overrun(fast, clock, late, overruns):
    c = _second_state_late(clock, late)
    clock.t = T0
    r = deploy_on_mcu(fast, c, GOAL, tol_m=NEVER_M, timeout_s=6 * FDT)
    assert r.overruns == overruns
    # the second sample is taken late; then either the old grid is caught up without a sleep, or
    # (more than two periods late) the schedule restarts from that moment
    assert r.t[1] == FDT + late
    if overruns:
        assert r.t.tolist()[:4] == [0.0, 4 * FDT, 4 * FDT, 5 * FDT]
    else:
        assert r.t.tolist()[:5] == [0.0, 3 * FDT, 3 * FDT, 3 * FDT, 4 * FDT]


def test_every_late_period_is_an_overrun(fast, clock):
    c = GoalClient()
    k = {"n": 0}
    real = c.get_state

    def slow(timeout=None):  # type: ignore[no-untyped-def]
        k["n"] += 1
        if k["n"] in (3, 6):
            clock.advance(3 * FDT)
        return real(timeout)

    c.get_state = slow  # type: ignore[method-assign]
    assert deploy_on_mcu(fast, c, GOAL, tol_m=NEVER_M, timeout_s=12 * FDT).overruns == 2


def test_a_joint_state_the_hosts_fk_refuses_disables_and_is_a_result(runtime, clock):
    """A NaN joint position in JOINT_STATE: the stop test cannot be computed; the run ends
    'refused' with a DISABLE, as host-mode deploy does (not a PolicyError out of deploy_on_mcu)."""
    c = GoalClient(states=[state(status=GOAL_STATUS), state(status=GOAL_STATUS),
                           state(status=GOAL_STATUS, q=(0.1, math.nan, 0.3))])
    r = deploy_on_mcu(runtime, c, GOAL, tol_m=NEVER_M)
    assert r.outcome == "refused" and names(c)[-1] == "disable" and len(r.t) == 1
    assert r.message == ("the MCU's joint state was refused: input 'q' has non-finite values: [[0.1, nan, 0.3]]; "
                         "arm disabled (holding)")


@pytest.mark.parametrize("where", ["enable", "set_goal"])
def test_ctrl_c_while_enable_or_the_goal_is_answered_disables_and_propagates(runtime, where):
    """A Ctrl-C while ENABLE's or SET_GOAL's ACK is awaited: the ENABLE may have got through, so
    DISABLE goes out before the interrupt reaches the caller; a failing DISABLE leaves the arm to
    the watchdog and the interrupt still propagates."""
    for disable_fails in (None, McuTimeoutError("gone")):
        c = GoalClient(fail={where: KeyboardInterrupt(), "disable": disable_fails})
        with pytest.raises(KeyboardInterrupt):
            deploy_on_mcu(runtime, c, GOAL, link_timeout_s=0.25)
        assert names(c)[-2:] == [where, "disable"] and c.timeouts[-1] == ("disable", 0.25)


@pytest.mark.parametrize("end", ["success", "goal_mode_left", "ctrl_c", "nack", "refused_state"])
def test_every_disable_that_ends_the_watch_waits_the_link_timeout(runtime, clock, end):
    """Each way the watch loop ends with a DISABLE waits for its answer the link timeout, not the
    client's own default."""
    goal = AT_TOOL if end == "success" else GOAL
    client = {
        "success": lambda: GoalClient(),
        "goal_mode_left": lambda: GoalClient(states=[state(status=GOAL_STATUS), state(status=GOAL_STATUS),
                                                     state(status=StatusFlags.SESSION)]),
        "ctrl_c": lambda: GoalClient(fail={"heartbeat": [None, KeyboardInterrupt()]}),
        "nack": lambda: GoalClient(fail={"heartbeat": [None, nack(ErrorCode.BAD_SESSION)]}),
        "refused_state": lambda: GoalClient(states=[state(status=GOAL_STATUS), state(status=GOAL_STATUS),
                                                    state(status=GOAL_STATUS, q=(0.1, math.nan, 0.3))]),
    }[end]()
    deploy_on_mcu(runtime, client, goal, tol_m=NEVER_M if goal is GOAL else DEFAULT_TOL_M, link_timeout_s=0.25)
    assert names(client)[-1] == "disable" and client.timeouts[-1] == ("disable", 0.25)
