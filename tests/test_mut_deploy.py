"""deploy at its edges (issue 16): what test_deploy_guards.py leaves open before ENABLE (the
goal's shape and dtype, the handshake's arguments, the watchdog bound where one ms is visible),
the end-of-run rules at and one step past each bound, and the control loop ``_run`` driven by a
scripted client at 1 kHz: every outcome (success, timeout, fault, refused, link lost,
interrupted), whether it disables the arm, the settle rule at ``need_us`` and one microsecond
short of it, and the re-handshake when the session ended before ENABLE.

The policy is the identity graph of tests/policy_stubs.py (q_target_next = q_target,
tool_position = goal, in float32): the tool is within float32 rounding (< 1e-7 m) of the goal,
so a tolerance of 1e-12 m is never met and the default 5 mm is met at once.
"""

from __future__ import annotations

import math
import time
from types import SimpleNamespace

import numpy as np
import pytest
from policy_stubs import LIMITS_HASH, N, RATE_HZ, write_policy

import dhlearn.deploy as D
from dhlearn.deploy import DeployError, deploy
from dhlearn.policy.runtime import PolicyRuntime
from dhlearn.protocol.client import ClientStats, McuClient, McuError, McuLinkError, McuNackError, McuTimeoutError
from dhlearn.protocol.messages import ErrorCode, McuState, Nack, StatusFlags

GOAL = [0.1, 0.2, 0.3]
FAST_HZ = 1000.0  # a 1 ms period keeps the loop tests short
NEVER_M = 1e-12  # below the identity policy's float32 rounding: never within


@pytest.fixture(scope="module")
def runtime(tmp_path_factory) -> PolicyRuntime:
    return PolicyRuntime(write_policy(tmp_path_factory.mktemp("mut_deploy")))


def info(**kw):  # type: ignore[no-untyped-def]
    base = dict(limits_hash=LIMITS_HASH, watchdog_ms=200, fw_version="0.3.0", servo_rate_hz=1000, state_rate_hz=0)
    base.update(kw)
    return SimpleNamespace(**base)


def state(state=McuState.ENABLED, status=StatusFlags.SESSION, t_us=0, q=(0.1, 0.2, 0.3), faults=0):  # type: ignore[no-untyped-def]
    return SimpleNamespace(state=state, status=status, t_us=t_us, q=np.asarray(q, dtype=np.float64), faults=faults)


class LoopClient(McuClient):
    """No link: answers from scripts. ``states``: what get_state returns in turn (the last one
    repeats); ``fail``: {call name: exception or list of them, raised at that call}."""

    def __init__(self, inf=None, states=None, *, fail=None, accept_t_us=0):  # type: ignore[no-untyped-def]  # noqa: D107
        self.port_url = "loop://mcu"
        self._closed = False
        self.inf = inf or info()
        self.states = list(states or [state()])
        self.fail = dict(fail or {})
        self.accept_t_us = accept_t_us
        self.calls: list = []
        self.targets: list = []
        self.timeouts: list = []  # (call, timeout) of every call that waits
        self._n_targets = 0

    def _maybe_fail(self, name: str) -> None:
        f = self.fail.get(name)
        if isinstance(f, list):
            f = f.pop(0) if f else None
        if f is not None:
            raise f

    @property
    def stats(self) -> ClientStats:  # type: ignore[override]
        return ClientStats(frames_tx=len(self.calls))

    def handshake(self, config, timeout=None):  # type: ignore[no-untyped-def]
        self.calls.append(("handshake", config, timeout))
        self._maybe_fail("handshake")
        return self.inf

    def get_state(self, timeout=None):  # type: ignore[no-untyped-def]
        self.calls.append("get_state")
        self.timeouts.append(("get_state", timeout))
        self._maybe_fail("get_state")
        return self.states.pop(0) if len(self.states) > 1 else self.states[0]

    def enable(self, timeout=None):  # type: ignore[no-untyped-def]
        self.calls.append("enable")
        self.timeouts.append(("enable", timeout))
        self._maybe_fail("enable")

    def disable(self, timeout=None):  # type: ignore[no-untyped-def]
        self.calls.append("disable")
        self.timeouts.append(("disable", timeout))
        self._maybe_fail("disable")

    def set_joint_targets(self, q, *, wait_ack=False, timeout=None):  # type: ignore[no-untyped-def]
        self.calls.append("targets")
        self._maybe_fail("targets")
        self.targets.append(np.array(q))
        self._n_targets += 1
        return self._n_targets

    def wait_state(self, counter, timeout=None):  # type: ignore[no-untyped-def]
        self.calls.append("wait_state")
        self.timeouts.append(("wait_state", timeout))
        self._maybe_fail("wait_state")
        return SimpleNamespace(t_us=self.accept_t_us)

    def close(self):  # pragma: no cover - deploy does not close a client it was handed
        raise AssertionError("deploy closed a client it was handed")


def nack(code: ErrorCode) -> McuNackError:
    return McuNackError(Nack(seq=1, msg_type=0x10, code=int(code), detail=0), "SET_JOINT_TARGETS")


def names(c: LoopClient) -> list[str]:
    return [x if isinstance(x, str) else x[0] for x in c.calls]


# ----------------------------------------------------------------------------- before ENABLE


@pytest.mark.parametrize("goal", [[[0.1], [0.2], [0.3]], [[0.1, 0.2, 0.3]], (np.float32(0.1), 0, 0), [0, 0, 1]])
def test_goal_of_any_shape_with_three_numbers_is_a_float64_vector(goal):
    g = D._check_goal(goal, 1.0)
    assert g.shape == (3,) and g.dtype == np.float64
    assert g.tolist() == np.asarray(goal, dtype=np.float64).reshape(-1).tolist()


def test_goal_given_as_text_numbers_is_read_as_float64():
    g = D._check_goal(["0.1", "0.2", "0.3"], 1.0)
    assert g.dtype == np.float64 and g.tolist() == [0.1, 0.2, 0.3]


def test_limits_that_cannot_be_hashed_are_named():
    meta = SimpleNamespace(raw={"robot": {"lower": [0.0, "x"], "upper": [1.0, 1.0], "velocity": [1.0, 1.0]}},
                           source="bad/policy.json", limits_hash=lambda: 0)
    with pytest.raises(DeployError) as e:
        D._check_limits_hash(meta)
    assert str(e.value).startswith("bad/policy.json: robot limits cannot be hashed: ")
    assert e.value.__cause__ is None and e.value.__suppress_context__


@pytest.mark.parametrize("link, want", [(0.2, 0.5), (0.5, 0.5), (0.75, 0.75)])
def test_handshake_gets_the_policys_metadata_and_at_least_half_a_second(runtime, link, want):
    c = LoopClient(fail={"get_state": McuTimeoutError("stop here")})
    with pytest.raises(DeployError, match="no JOINT_STATE from 'loop://mcu': stop here"):
        deploy(runtime, c, GOAL, link_timeout_s=link)
    ((_, config, timeout),) = [x for x in c.calls if isinstance(x, tuple)]
    assert config is runtime.meta and timeout == want


def test_watchdog_bound_where_one_ms_shows():
    """At 1 Hz the period is 1000 ms: 1000 is refused, 1001 passes (a 1001/1000 factor would refuse it)."""
    with pytest.raises(DeployError) as e:
        D._handshake(SimpleNamespace(meta=SimpleNamespace(limits_hash=lambda: 7)),
                     LoopClient(info(limits_hash=7, watchdog_ms=1000)), 1.0, 0.3)
    assert str(e.value) == ("the MCU's watchdog (1000 ms) is not longer than a control period (1000 ms): "
                            "the loop could not keep it fed")
    got = D._handshake(SimpleNamespace(meta=SimpleNamespace(limits_hash=lambda: 7)),
                       LoopClient(info(limits_hash=7, watchdog_ms=1001)), 1.0, 0.3)
    assert got.watchdog_ms == 1001


def test_deploy_passes_its_documented_defaults_to_the_loop(runtime, monkeypatch):
    seen = {}

    import inspect

    names_ = list(inspect.signature(D._run).parameters)

    def fake_run(*args, **kw):  # type: ignore[no-untyped-def]
        seen.update(dict(zip(names_, args)), **kw)
        return "ran"

    monkeypatch.setattr(D, "_run", fake_run)
    t_before = time.perf_counter()
    assert deploy(runtime, LoopClient(), GOAL) == "ran"
    assert seen["settle"] is True and seen["stop_on_success"] is True
    assert (seen["timeout_s"], seen["tol_m"], seen["hold_periods"], seen["link_timeout_s"]) == (10.0, 0.005, 1, 0.3)
    assert seen["dt"] == 1.0 / RATE_HZ and seen["port_name"] == "loop://mcu" and seen["echo"] is None
    assert isinstance(seen["t_wall"], float) and t_before <= seen["t_wall"] <= time.perf_counter()


def test_enable_answered_no_session_opens_one_new_session_and_checks_it(runtime):
    for code in (ErrorCode.NO_SESSION, ErrorCode.BAD_SESSION):
        c = LoopClient(fail={"enable": [nack(code)]})
        r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ)
        assert r.outcome == "success"
        assert names(c)[:5] == ["handshake", "get_state", "enable", "handshake", "enable"]
    # the second handshake is checked like the first
    c = LoopClient(fail={"enable": [nack(ErrorCode.NO_SESSION)]})
    c.handshake = lambda config, timeout=None: (c.calls.append("handshake"), info(watchdog_ms=1) if  # type: ignore[method-assign]
                                                names(c).count("handshake") > 1 else info())[1]
    with pytest.raises(DeployError, match=r"watchdog \(1 ms\) is not longer"):
        deploy(runtime, c, GOAL, rate_hz=FAST_HZ)
    assert names(c).count("enable") == 1


@pytest.mark.parametrize("code", [ErrorCode.FAULT_LATCHED, ErrorCode.NOT_HANDSHAKEN, ErrorCode.STALE_COUNTER])
def test_any_other_enable_refusal_is_a_deploy_error(runtime, code):
    c = LoopClient(fail={"enable": [nack(code)]})
    with pytest.raises(DeployError, match=rf"^the MCU refused ENABLE: "):
        deploy(runtime, c, GOAL, rate_hz=FAST_HZ)
    assert names(c) == ["handshake", "get_state", "enable"]
    c = LoopClient(fail={"enable": [nack(ErrorCode.NO_SESSION), McuTimeoutError("silent")]})
    with pytest.raises(DeployError, match=r"^the MCU refused ENABLE: silent$"):
        deploy(runtime, c, GOAL, rate_hz=FAST_HZ)


# ----------------------------------------------------------------------------- end-of-run rules


def test_end_of_period_at_each_bound():
    kw = dict(stop_on_success=True, hold_periods=3, timeout_s=2.0, tol_m=0.005)
    assert D._end_of_period(2, 0.0, **kw) is None
    assert D._end_of_period(3, 0.0, **kw) == ("success", "tool within 5 mm of the goal for 3 periods; arm disabled (holding)")
    assert D._end_of_period(4, 0.0, **kw)[0] == "success"
    assert D._end_of_period(0, math.nextafter(2.0, 0.0), **kw) is None
    assert D._end_of_period(0, 2.0, **kw) == ("timeout", "goal not reached within 2 s; arm disabled (holding)")
    one = dict(kw, hold_periods=1)
    assert D._end_of_period(1, 0.0, **one, where=" (on the MCU)") == (
        "success", "tool within 5 mm of the goal (on the MCU); arm disabled (holding)")
    assert D._end_of_period(0, 0.0, **one) is None
    assert D._end_of_period(2, 0.0, **dict(kw, hold_periods=2))[1] == (
        "tool within 5 mm of the goal for 2 periods; arm disabled (holding)")
    # a benchmark run: success is not a reason to stop, the time is, and it is a success
    bench = dict(kw, stop_on_success=False)
    assert D._end_of_period(99, 1.0, **bench) is None
    assert D._end_of_period(99, 2.0, **bench) == ("success", "ran 2 s as asked; arm disabled (holding)")


def test_left_enabled_text_for_each_state():
    st = lambda s: SimpleNamespace(state=s, faults=0, status=StatusFlags.SESSION)  # noqa: E731
    assert D._left_enabled_text(st(McuState.FAULT), 250, "/dev/x") == (
        "the MCU's watchdog tripped (no command for 250 ms); it holds the arm; clear it with dhlearn mcu clear --port /dev/x")
    assert D._left_enabled_text(st(McuState.ESTOP), 250, "/dev/x") == (
        "the MCU is in e-stop (latched); it holds the arm; clear it with dhlearn mcu clear --port /dev/x")
    assert D._left_enabled_text(st(McuState.DISABLED), 250, "/dev/x") == (
        "the MCU left ENABLED: it reports DISABLED with no fault latched, its session is still open: "
        "a DISABLE in this session; it holds the arm")


@pytest.mark.parametrize("code, outcome, disable", [(ErrorCode.FAULT_LATCHED, "fault", False),
                                                    (ErrorCode.ESTOPPED, "fault", False),
                                                    (ErrorCode.NOT_ENABLED, "refused", True),
                                                    (ErrorCode.OUT_OF_RANGE, "refused", True)])
def test_nack_outcome_disables_unless_a_latched_fault_holds_the_arm(code, outcome, disable):
    e = nack(code)
    got = D._nack_outcome(e, "/dev/x")
    assert got[0] == outcome and got[2] is disable
    if disable:
        assert got[1] == f"{e}; arm disabled (holding)"
    else:
        assert got[1] == f"{e}: the MCU holds the arm; clear it with dhlearn mcu clear --port /dev/x"


# ----------------------------------------------------------------------------- the loop


def test_success_at_once_disables_and_reports(runtime):
    c = LoopClient()
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ)
    assert r.outcome == "success" and r.ok and r.exit_code == 0
    assert r.message == "tool within 5 mm of the goal; arm disabled (holding)"
    assert names(c) == ["handshake", "get_state", "enable", "get_state", "disable"]
    assert r.steps == 0 and r.q.shape == (1, N) and r.tool.shape == (1, 3) and r.error_m < 1e-7
    assert r.mcu == {"fw_version": "0.3.0", "limits_hash": f"0x{LIMITS_HASH:08x}", "servo_rate_hz": 1000,
                     "state_rate_hz": 0, "watchdog_ms": 200}
    assert r.link == ClientStats(frames_tx=5).as_dict()
    assert 0 < r.wall_s < 5


def test_hold_periods_counts_consecutive_periods(runtime):
    c = LoopClient()
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, hold_periods=3)
    assert r.outcome == "success" and r.steps == 2 and len(r.t) == 3
    assert r.message == "tool within 5 mm of the goal for 3 periods; arm disabled (holding)"
    # the first target is the measured q in float32 (the env starts with q_target = q), then the policy's
    q0 = np.array([0.1, 0.2, 0.3])
    assert np.array_equal(c.targets[0], q0.astype(np.float32).astype(np.float64))
    assert np.array_equal(r.targets, np.stack(c.targets))
    assert np.all(np.diff(r.t) > 0) and r.t[0] >= 0.0


def test_timeout_when_never_within(runtime):
    c = LoopClient()
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, tol_m=NEVER_M, timeout_s=0.02)
    assert r.outcome == "timeout" and r.exit_code == 1 and r.steps >= 1
    assert r.message == "goal not reached within 0.02 s; arm disabled (holding)"
    assert names(c)[-1] == "disable" and r.t[-1] >= 0.02 and r.t[-2] < 0.02
    assert r.latency_s.shape == (r.steps,) and r.cycle_s.shape == (r.steps,) and np.all(r.cycle_s >= r.latency_s)
    assert r.accept_t_us.shape == (r.steps,) and r.mcu_t_us.shape == (r.steps + 1,)


def test_benchmark_run_goes_on_to_the_timeout_and_is_a_success(runtime):
    r = deploy(runtime, LoopClient(), GOAL, rate_hz=FAST_HZ, stop_on_success=False, timeout_s=0.02)
    assert r.outcome == "success" and r.message == "ran 0.02 s as asked; arm disabled (holding)" and r.steps >= 1


class FakeTime:
    """deploy's clock: sleeping advances it, nothing else does (a test may ``advance`` it)."""

    def __init__(self) -> None:
        self.t = 1000.0
        self.slept: list[float] = []

    def monotonic(self) -> float:
        return self.t

    perf_counter = monotonic

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += s

    def advance(self, s: float) -> None:
        self.t += s


@pytest.fixture
def clock(monkeypatch) -> FakeTime:
    c = FakeTime()
    monkeypatch.setattr(D, "time", c)
    return c


EXACT_HZ = 1024.0  # a period of 2**-10 s: the schedule's sums are exact in binary
DT = 1.0 / EXACT_HZ


def test_run_keeps_the_period_and_times_out_at_the_first_sample_past_it(runtime, clock):
    r = deploy(runtime, LoopClient(), GOAL, rate_hz=EXACT_HZ, tol_m=NEVER_M, timeout_s=8 * DT)
    assert r.t.tolist() == [k * DT for k in range(9)] and r.overruns == 0
    assert r.outcome == "timeout" and r.steps == 8
    assert clock.slept == [DT] * 8


@pytest.mark.parametrize("late, overruns", [(2 * DT, 0), (3 * DT, 1)])
def test_a_period_more_than_one_period_late_restarts_the_schedule(runtime, clock, late, overruns):
    c = LoopClient()
    real = c.wait_state

    def slow(counter, timeout=None):  # type: ignore[no-untyped-def]
        if counter == 2:
            clock.advance(late)
        return real(counter, timeout)

    c.wait_state = slow  # type: ignore[method-assign]
    r = deploy(runtime, c, GOAL, rate_hz=EXACT_HZ, tol_m=NEVER_M, timeout_s=6 * DT)
    assert r.overruns == overruns
    if overruns:  # restarted from the late moment: the next sample at once, then every period
        assert r.t[2] == DT + late and r.t[3] == r.t[2] + DT
    else:  # caught up: the next sample on the old grid, without a sleep
        assert r.t[2] == DT + late == 3 * DT and r.t[3] == 3 * DT and r.t[4] == 4 * DT


def test_progress_is_echoed_every_half_second(runtime, clock):
    lines = []
    r = deploy(runtime, LoopClient(), GOAL, rate_hz=64.0, tol_m=NEVER_M, timeout_s=1.25, echo=lines.append)
    # samples every 1/64 s; the first line at 0.5 s, the next 0.5 s after that line, none before
    assert [ln.split()[1] for ln in lines] == ["0.50", "1.00"]
    assert lines[0] == f"t  0.50 s  step {32 + 1:4d}  tool error {r.error_m * 1e3:8.2f} mm"


@pytest.mark.parametrize("s", [McuState.FAULT, McuState.ESTOP, McuState.DISABLED])
def test_a_state_that_is_not_enabled_ends_the_run_without_disable(runtime, s):
    c = LoopClient(states=[state(), state(), state(state=s)])
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, tol_m=NEVER_M)
    assert r.outcome == "fault" and r.exit_code == 4 and r.steps == 1
    assert r.message == D._left_enabled_text(SimpleNamespace(state=s, faults=0, status=StatusFlags.SESSION), 200, "loop://mcu")
    assert "disable" not in names(c)


@pytest.mark.parametrize("code, outcome, disabled", [(ErrorCode.ESTOPPED, "fault", False),
                                                     (ErrorCode.OUT_OF_RANGE, "refused", True)])
def test_a_refused_target_ends_the_run(runtime, code, outcome, disabled):
    e = nack(code)
    c = LoopClient(fail={"wait_state": [None, e]})
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, tol_m=NEVER_M)
    assert (r.outcome, r.message) == (outcome, D._nack_outcome(e, "loop://mcu")[1])
    assert ("disable" in names(c)) is disabled and r.steps == 1


@pytest.mark.parametrize("err", [McuTimeoutError("no answer"), McuLinkError("unplugged")])
def test_a_lost_link_ends_the_run_and_the_watchdog_holds(runtime, err):
    c = LoopClient(fail={"wait_state": [None, None, err]})
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, tol_m=NEVER_M)
    assert r.outcome == "link_lost" and r.exit_code == 3 and r.steps == 2
    assert r.message == (f"link lost after 2 steps: {err}. The MCU's watchdog (200 ms without a command) holds the "
                         "arm and latches a fault; restore the link, check the arm, then dhlearn mcu clear --port loop://mcu")
    assert "disable" not in names(c)


def test_ctrl_c_disables(runtime):
    c = LoopClient(fail={"get_state": [None, None, KeyboardInterrupt()]})
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, tol_m=NEVER_M)
    assert (r.outcome, r.exit_code) == ("interrupted", 130)
    assert r.message == "interrupted (Ctrl-C); arm disabled (holding)" and names(c)[-1] == "disable"


def test_a_refused_policy_step_disables(runtime):
    c = LoopClient(states=[state(), state(), state(q=(0.1, math.nan, 0.3))])
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, tol_m=NEVER_M)
    assert r.outcome == "refused" and r.message.startswith("policy step refused: ")
    assert r.message.endswith("; arm disabled (holding)") and names(c)[-1] == "disable" and r.steps == 1


def test_a_failing_disable_at_the_end_is_tolerated(runtime):
    c = LoopClient(fail={"disable": McuTimeoutError("gone")})
    assert deploy(runtime, c, GOAL, rate_hz=FAST_HZ).outcome == "success"


def test_a_closed_client_reports_no_link_counters(runtime):
    c = LoopClient()
    c._closed = True
    assert deploy(runtime, c, GOAL, rate_hz=FAST_HZ).link == {}


# need_us at 1 kHz with a 1 kHz servo: one period (1000 us) + one servo tick (1000 us)
NEED_US = 2000


@pytest.mark.parametrize("elapsed, waits", [(NEED_US - 1, 1), (NEED_US, 0), (0, 1)])
def test_settle_retakes_a_sample_taken_before_the_target_was_held_a_period(runtime, elapsed, waits):
    moving = StatusFlags.SESSION | StatusFlags.MOVING
    accept = 0xFFFFFF00  # the MCU clock wraps between accept and sample: elapsed is taken mod 2**32
    c = LoopClient(states=[state(), state(t_us=5), state(status=moving, t_us=(accept + elapsed) & 0xFFFFFFFF),
                           state(t_us=(accept + NEED_US) & 0xFFFFFFFF)], accept_t_us=accept)
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, hold_periods=2)
    assert r.outcome == "success" and r.settle_waits == waits
    assert names(c).count("get_state") == 1 + 2 + waits


def test_settle_waits_only_for_a_moving_arm_and_only_when_asked(runtime):
    still = [state(), state(t_us=5), state(t_us=6), state(t_us=7)]
    c = LoopClient(states=list(still), accept_t_us=0)
    assert deploy(runtime, c, GOAL, rate_hz=FAST_HZ, hold_periods=2).settle_waits == 0
    moving = [state(), state(t_us=5), state(status=StatusFlags.MOVING, t_us=6), state(t_us=7)]
    c = LoopClient(states=list(moving), accept_t_us=0)
    assert deploy(runtime, c, GOAL, rate_hz=FAST_HZ, hold_periods=2, settle=False).settle_waits == 0
    c = LoopClient(states=list(moving), accept_t_us=0)
    assert deploy(runtime, c, GOAL, rate_hz=FAST_HZ, hold_periods=2).settle_waits == 1


def test_settle_wait_sleeps_what_is_missing(runtime, clock):
    c = LoopClient(states=[state(), state(t_us=5), state(status=StatusFlags.MOVING, t_us=500), state(t_us=7)],
                   accept_t_us=0)
    deploy(runtime, c, GOAL, rate_hz=FAST_HZ, hold_periods=2)
    assert clock.slept == [pytest.approx(1.0 / FAST_HZ), pytest.approx((NEED_US - 500) * 1e-6)]


def test_every_wait_of_the_run_uses_the_link_timeout(runtime, clock):
    c = LoopClient()
    deploy(runtime, c, GOAL, rate_hz=EXACT_HZ, tol_m=NEVER_M, timeout_s=3 * DT, link_timeout_s=0.123)
    kinds = {k for k, _ in c.timeouts}
    assert kinds == {"get_state", "enable", "wait_state", "disable"}
    assert all(t == 0.123 for _, t in c.timeouts), c.timeouts
    # the re-handshake path too
    c = LoopClient(fail={"enable": [nack(ErrorCode.NO_SESSION)]})
    deploy(runtime, c, GOAL, rate_hz=EXACT_HZ, link_timeout_s=0.75)
    assert [t for k, t in c.timeouts if k == "enable"] == [0.75, 0.75]
    assert [x[2] for x in c.calls if isinstance(x, tuple)] == [0.75, 0.75]


@pytest.mark.parametrize("rate, servo, need", [(1.0, 1000, 1_001_000), (1.0, 3, 1_333_334), (2.0, 0, 1_500_000),
                                               (EXACT_HZ, 1000, 977 + 1000)])
@pytest.mark.parametrize("short", [1, 0])
def test_settle_bound_is_one_period_plus_one_servo_tick(runtime, clock, rate, servo, need, short):
    moving = StatusFlags.SESSION | StatusFlags.MOVING
    c = LoopClient(info(servo_rate_hz=servo, watchdog_ms=5000),
                   states=[state(), state(t_us=5), state(status=moving, t_us=need - short), state(t_us=need)],
                   accept_t_us=0)
    r = deploy(runtime, c, GOAL, rate_hz=rate, hold_periods=2)
    assert r.settle_waits == short


def test_a_moving_arm_before_any_target_is_not_waited_for(runtime, clock):
    moving = StatusFlags.SESSION | StatusFlags.MOVING
    c = LoopClient(states=[state(), state(status=moving, t_us=5), state(t_us=6)], accept_t_us=0)
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, hold_periods=2)
    assert r.outcome == "success" and r.settle_waits == 0


def test_each_settle_wait_is_counted_and_uses_the_link_timeout(runtime, clock):
    moving = StatusFlags.SESSION | StatusFlags.MOVING
    c = LoopClient(states=[state(), state(t_us=5), state(status=moving, t_us=10), state(t_us=NEED_US),
                           state(status=moving, t_us=20), state(t_us=NEED_US)], accept_t_us=0)
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, hold_periods=3, link_timeout_s=0.123)
    assert r.outcome == "success" and r.settle_waits == 2
    assert [t for k, t in c.timeouts if k == "get_state"] == [0.123] * 6


def test_the_success_radius_is_exclusive(runtime, clock):
    """|goal - tool| < tol_m: a tool exactly tol_m away is not within, one ulp more of radius is."""
    g = np.asarray(GOAL)
    q = np.array([0.1, 0.2, 0.3])
    d = float(np.linalg.norm(g - runtime.step(q, q, g).tool_position))  # the identity graph's float32 rounding
    assert d > 0
    r = deploy(runtime, LoopClient(), GOAL, rate_hz=EXACT_HZ, tol_m=d, timeout_s=2 * DT)
    assert r.outcome == "timeout"
    r = deploy(runtime, LoopClient(), GOAL, rate_hz=EXACT_HZ, tol_m=math.nextafter(d, math.inf), timeout_s=2 * DT)
    assert r.outcome == "success" and r.steps == 0


def test_echo_reports_the_tool_error_in_mm(runtime, clock, monkeypatch):
    from dhlearn.policy.runtime import PolicyStep

    real = runtime.step

    def off(q, q_target, goal, **kw):  # type: ignore[no-untyped-def]
        out = real(q, q_target, goal, **kw)
        return PolicyStep(out.q_target_next, np.asarray(goal) + np.array([0.0125, 0.0, 0.0]), out.action)

    monkeypatch.setattr(runtime, "step", off)
    lines: list[str] = []
    r = deploy(runtime, LoopClient(), GOAL, rate_hz=64.0, timeout_s=0.6, echo=lines.append)
    assert r.outcome == "timeout" and len(lines) == 1
    assert lines[0] == f"t  0.50 s  step {33:4d}  tool error {12.5:8.2f} mm"
    assert r.error_m == pytest.approx(0.0125)


def test_cycle_and_latency_are_measured_on_the_host_clock(runtime, clock):
    moving = StatusFlags.SESSION | StatusFlags.MOVING
    c = LoopClient(states=[state(), state(t_us=5), state(status=moving, t_us=500), state(t_us=7)], accept_t_us=0)
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, hold_periods=3)
    # the fake clock moves only in sleeps: the first period none, the second the settle wait
    assert r.latency_s.tolist() == [0.0, 0.0]
    assert r.cycle_s.tolist() == [0.0, pytest.approx((NEED_US - 500) * 1e-6)]


def test_every_late_period_is_an_overrun(runtime, clock):
    c = LoopClient()
    real = c.wait_state

    def slow(counter, timeout=None):  # type: ignore[no-untyped-def]
        if counter in (2, 5):
            clock.advance(3 * DT)
        return real(counter, timeout)

    c.wait_state = slow  # type: ignore[method-assign]
    assert deploy(runtime, c, GOAL, rate_hz=EXACT_HZ, tol_m=NEVER_M, timeout_s=12 * DT).overruns == 2


def test_result_arrays_have_their_dtypes_also_when_empty(runtime, clock):
    r = deploy(runtime, LoopClient(), GOAL, rate_hz=FAST_HZ)  # success at the first sample: no target sent
    assert r.accept_t_us.dtype == np.int64 and r.accept_t_us.shape == (0,)
    assert r.targets.shape == (0, N) and r.latency_s.shape == (0,) and r.mcu_t_us.dtype == np.int64
    c = LoopClient(states=[state(), state(state=McuState.DISABLED)])  # no sample at all
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ)
    assert r.mcu_t_us.dtype == np.int64 and r.mcu_t_us.shape == (0,) and r.q.shape == (0, N) and r.tool.shape == (0, 3)
    assert r.t.shape == (0,) and math.isnan(r.error_m) and r.final_q is None


def opening_client(base: type, opened: list) -> type:
    """A stand-in for ``McuClient(url, timeout=, key=)`` made from a scripted client class: each
    client it opens is recorded in ``opened`` (url, timeout, key, client); ``close()`` is a call."""

    class Own(base):  # type: ignore[misc, valid-type]
        def __init__(self, url, *, timeout, key=None):  # type: ignore[no-untyped-def]  # noqa: D107
            super().__init__()
            self.port_url = url
            opened.append(dict(url=url, timeout=timeout, key=key, client=self))

        def close(self):  # type: ignore[no-untyped-def]
            self.calls.append("close")

    return Own


def test_a_port_path_opens_its_own_client_with_the_link_timeout_and_key_and_closes_it(runtime, clock, monkeypatch):
    opened: list = []
    monkeypatch.setattr(D, "McuClient", opening_client(LoopClient, opened))
    from pathlib import Path

    r = deploy(runtime, Path("/dev/ttyFAKE0"), GOAL, rate_hz=FAST_HZ, link_timeout_s=0.25, key=b"k" * 32)
    (o,) = opened
    assert (o["url"], o["timeout"], o["key"]) == ("/dev/ttyFAKE0", 0.25, b"k" * 32)
    assert r.outcome == "success" and names(o["client"])[-1] == "close"


def test_a_port_that_cannot_be_opened_is_a_deploy_error_naming_it(runtime):
    with pytest.raises(DeployError) as e:
        deploy(runtime, "/nonexistent/ttyFAKE", GOAL)
    assert str(e.value).startswith("cannot open '/nonexistent/ttyFAKE': ")
    assert isinstance(e.value.__cause__, McuLinkError)


def test_ctrl_c_while_enable_is_answered_disables_and_propagates(runtime):
    """A Ctrl-C while ENABLE's ACK is awaited: the ENABLE may have got through, so DISABLE goes
    out before the interrupt reaches the caller (the CLI's exit 130); a DISABLE that fails then
    leaves the arm to the watchdog and the interrupt still propagates."""
    for disable_fails in (None, McuTimeoutError("gone")):
        c = LoopClient(fail={"enable": KeyboardInterrupt(), "disable": disable_fails})
        with pytest.raises(KeyboardInterrupt):
            deploy(runtime, c, GOAL, rate_hz=FAST_HZ, tol_m=NEVER_M, link_timeout_s=0.25)
        assert names(c)[-2:] == ["enable", "disable"] and c.timeouts[-1] == ("disable", 0.25)


# ----------------------------------------------------------------------------- pose goals: deploy's checks before the loop
def _as_pose_policy(runtime, angle_tol_deg: float = 2.0):  # type: ignore[no-untyped-def]
    """The same graph, with the metadata of a pose-reach policy (goal_pose); what deploy reads of it
    before the loop is only the metadata."""
    import copy
    import dataclasses

    from dhlearn.policy.metadata import GoalPoseSection

    rt = copy.copy(runtime)
    rt.meta = dataclasses.replace(runtime.meta, goal_pose=GoalPoseSection(angle_tol_deg=angle_tol_deg))
    return rt


def _loop_args(monkeypatch) -> dict:  # type: ignore[no-untyped-def]
    """deploy's arguments to its loop, captured in place of the loop."""
    import inspect

    seen: dict = {}
    names_ = list(inspect.signature(D._run).parameters)

    def fake_run(*args, **kw):  # type: ignore[no-untyped-def]
        seen.update(dict(zip(names_, args)), **kw)
        return "ran"

    monkeypatch.setattr(D, "_run", fake_run)
    return seen


R_GOAL = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # 90 deg about z


def test_a_pose_policy_needs_the_goal_orientation_and_a_position_policy_refuses_one(runtime, monkeypatch):
    seen = _loop_args(monkeypatch)
    pose = _as_pose_policy(runtime)
    with pytest.raises(DeployError) as e:
        deploy(pose, LoopClient(), GOAL)
    assert str(e.value) == (f"{pose.meta.source}: a pose-reach policy (goal_pose) needs the goal orientation "
                            "(--rpy R P Y)")
    with pytest.raises(DeployError) as e:
        deploy(runtime, LoopClient(), GOAL, rotation=R_GOAL)
    assert str(e.value) == f"{runtime.meta.source} reaches positions only (no goal_pose): it takes no goal orientation (--rpy)"
    assert not seen  # nothing reached the loop
    # a position policy without a rotation: no angle in the loop
    assert deploy(runtime, LoopClient(), GOAL) == "ran" and seen["rotation"] is None and seen["tol_rad"] is None


def test_the_angle_tolerance_is_the_trained_one_unless_given_and_reaches_the_loop(runtime, monkeypatch):
    seen = _loop_args(monkeypatch)
    pose = _as_pose_policy(runtime, angle_tol_deg=3.0)
    assert deploy(pose, LoopClient(), GOAL, rotation=R_GOAL) == "ran"
    assert seen["rotation"] is R_GOAL and seen["tol_rad"] == math.radians(3.0)
    assert deploy(pose, LoopClient(), GOAL, rotation=R_GOAL, tol_deg="0.5") == "ran"
    assert seen["tol_rad"] == math.radians(0.5)


@pytest.mark.parametrize("tol_deg", [0.0, -1.0, math.nan])
def test_an_angle_tolerance_that_is_not_positive_is_refused(runtime, monkeypatch, tol_deg):
    seen = _loop_args(monkeypatch)
    with pytest.raises(DeployError) as e:
        deploy(_as_pose_policy(runtime), LoopClient(), GOAL, rotation=R_GOAL, tol_deg=tol_deg)
    assert str(e.value) == f"tol_deg must be > 0, got {tol_deg!r}" and not seen


def test_the_smallest_angle_tolerances_are_accepted(runtime, monkeypatch):
    seen = _loop_args(monkeypatch)
    for tol_deg in (1e-300, 0.5, 1.0):  # > 0 is the bound: not >= 0, not > 1 (rad)
        assert deploy(_as_pose_policy(runtime), LoopClient(), GOAL, rotation=R_GOAL, tol_deg=tol_deg) == "ran"
        assert seen["tol_rad"] == math.radians(tol_deg) and seen["tol_rad"] > 0


# ----------------------------------------------------------------------------- a session lost under the run
def _session_nack(code: ErrorCode = ErrorCode.NO_SESSION) -> McuNackError:
    return McuNackError(Nack(seq=3, msg_type=0x10, code=int(code), detail=0), "SET_JOINT_TARGETS")


@pytest.mark.parametrize("code", [ErrorCode.NO_SESSION, ErrorCode.BAD_SESSION])
def test_a_session_lost_under_a_tripped_watchdog_is_the_latched_fault(code):
    from dhlearn.protocol.messages import FaultFlags

    e = _session_nack(code)
    c = LoopClient(states=[state(state=McuState.FAULT, status=0, faults=int(FaultFlags.WATCHDOG))])
    outcome, message, disable = D._nack_outcome(e, "/dev/ttyX", c, 250)
    assert (outcome, disable) == ("fault", False) and names(c) == ["get_state"]
    assert message == (f"{e}: the MCU's watchdog tripped (no command for 250 ms); it holds the arm; "
                       "clear it with dhlearn mcu clear --port /dev/ttyX")


def test_a_session_lost_to_another_host_names_what_the_mcu_reports():
    e = _session_nack()
    c = LoopClient(states=[state(state=McuState.DISABLED, status=0)])
    outcome, message, disable = D._nack_outcome(e, "/dev/ttyX", c, 250)
    assert (outcome, disable) == ("fault", False)
    assert message == (f"{e}: the MCU left ENABLED: it reports DISABLED with no fault latched, no session open: "
                       "another host's HELLO or END_SESSION ended it, or the MCU restarted; it holds the arm")


@pytest.mark.parametrize("st, reached", [(state(), True), ("silent", True), ("no client", False)])
def test_a_session_nack_the_mcu_state_does_not_explain_is_a_refusal_with_disable(st, reached):
    """Still ENABLED, or no state to read (a silent link, no client to ask): the plain refusal,
    with a DISABLE; the state is asked for only with a client."""
    e = _session_nack()
    if st == "no client":
        c = None
    elif st == "silent":
        c = LoopClient(fail={"get_state": McuTimeoutError("silent")})
    else:
        c = LoopClient(states=[st])
    got = D._nack_outcome(e, "/dev/ttyX", c, 250)
    assert got == ("refused", f"{e}; arm disabled (holding)", True)
    assert (c is not None and names(c) == ["get_state"]) == reached


def test_other_refusals_never_ask_for_the_state():
    c = LoopClient(states=[state(state=McuState.DISABLED, status=0)])
    e = nack(ErrorCode.OUT_OF_RANGE)
    assert D._nack_outcome(e, "/dev/ttyX", c, 250) == ("refused", f"{e}; arm disabled (holding)", True)
    assert c.calls == []


def test_the_default_watchdog_period_is_zero_in_the_fault_text():
    from dhlearn.protocol.messages import FaultFlags

    c = LoopClient(states=[state(state=McuState.FAULT, status=0, faults=int(FaultFlags.WATCHDOG))])
    assert "(no command for 0 ms)" in D._nack_outcome(_session_nack(), "/dev/ttyX", c)[1]


def test_the_run_gives_the_session_nack_its_client_and_watchdog_period(runtime):
    """A session lost under the loop (targets NACKed NO_SESSION): the run reads the MCU's state
    through its own client and names the MCU's watchdog period."""
    from dhlearn.protocol.messages import FaultFlags

    tripped = state(state=McuState.FAULT, status=0, faults=int(FaultFlags.WATCHDOG))
    c = LoopClient(info(watchdog_ms=321), states=[state(), state(), tripped], fail={"targets": [None, _session_nack()]})
    r = deploy(runtime, c, GOAL, rate_hz=FAST_HZ, tol_m=NEVER_M)
    assert r.outcome == "fault" and "(no command for 321 ms)" in r.message and names(c)[-1] == "get_state"


def test_left_enabled_text_names_an_open_session_by_its_status_bit():
    # the SESSION bit alone decides: another bit set is not a session
    other = StatusFlags(int(StatusFlags.SESSION) << 1) if int(StatusFlags.SESSION) << 1 in [int(f) for f in StatusFlags] else None
    st_open = state(state=McuState.DISABLED, status=StatusFlags.SESSION)
    assert "its session is still open: a DISABLE in this session" in D._left_enabled_text(st_open, 250, "p")
    if other is not None:
        st_other = state(state=McuState.DISABLED, status=other)
        assert "no session open" in D._left_enabled_text(st_other, 250, "p")


@pytest.mark.parametrize("end", ["success", "timeout", "ctrl_c", "nack", "refused_step"])
def test_every_disable_that_ends_the_run_waits_the_link_timeout(runtime, end):
    """Each way the loop ends with a DISABLE waits for its answer the link timeout, not the
    client's own default."""
    client = {
        "success": lambda: LoopClient(),
        "timeout": lambda: LoopClient(),
        "ctrl_c": lambda: LoopClient(fail={"get_state": [None, None, KeyboardInterrupt()]}),
        "nack": lambda: LoopClient(fail={"wait_state": [None, nack(ErrorCode.OUT_OF_RANGE)]}),
        "refused_step": lambda: LoopClient(states=[state(), state(), state(q=(0.1, math.nan, 0.3))]),
    }[end]()
    kw = {} if end == "success" else dict(tol_m=NEVER_M)
    if end == "timeout":
        kw["timeout_s"] = 3.0 / FAST_HZ
    r = deploy(runtime, client, GOAL, rate_hz=FAST_HZ, link_timeout_s=0.25, **kw)
    assert r.outcome == {"ctrl_c": "interrupted", "nack": "refused", "refused_step": "refused"}.get(end, end)
    assert names(client)[-1] == "disable" and client.timeouts[-1] == ("disable", 0.25)
