"""Every check deploy makes before ENABLE, each reached by a test of its own.

In the end-to-end deploy tests the client's own handshake refuses a wrong limits hash first,
so deploy's comparisons behind it (limits hash, watchdog longer than a control period) are never
reached. Here a stub client answers the handshake with chosen values, and every refusal is
checked to come before ENABLE (the stub fails the test if ENABLE is sent). Limits are tried at
the limit and one step past it: the watchdog at exactly one period (refused) and one ms more,
the goal exactly at the reach bound and one ulp beyond (straight up), each option at 0 and at
the smallest positive value.
"""

from __future__ import annotations

import math
import re
from types import SimpleNamespace

import pytest
from policy_stubs import LIMITS_HASH, RATE_HZ, REACH_M, write_policy

from dhlearn.deploy import DeployError, deploy
from dhlearn.policy.runtime import PolicyRuntime
from dhlearn.protocol.client import HandshakeError, McuClient, McuError
from dhlearn.protocol.messages import FaultFlags, McuState

PERIOD_MS = 1000.0 / RATE_HZ  # 50 ms


class Reached(Exception):
    """Raised by the stub at the first call after the checks under test: they passed."""


class StubClient(McuClient):
    """A client with no link: handshake answers ``info`` (or raises ``error``), get_state
    answers ``state`` (or raises Reached), enable fails the test."""

    def __init__(self, info=None, *, error: Exception | None = None, state=None):  # noqa: D107 - no link to open
        self.port_url = "stub://mcu"
        self.info, self.error, self.state = info, error, state
        self.calls: list[str] = []

    def handshake(self, config, timeout=None):  # type: ignore[no-untyped-def]
        self.calls.append("handshake")
        if self.error is not None:
            raise self.error
        return self.info

    def get_state(self, timeout=None):  # type: ignore[no-untyped-def]
        self.calls.append("get_state")
        if self.state is None:
            raise Reached()
        return self.state

    def enable(self, timeout=None):  # type: ignore[no-untyped-def]
        self.calls.append("enable")
        raise AssertionError("ENABLE sent although a check should have refused")

    def close(self):  # pragma: no cover - deploy does not close a client it was handed
        self.calls.append("close")


def info(**kw):
    base = dict(limits_hash=LIMITS_HASH, watchdog_ms=200, fw_version="0.0.0", servo_rate_hz=1000, state_rate_hz=0)
    base.update(kw)
    return SimpleNamespace(**base)


@pytest.fixture(scope="module")
def runtime(tmp_path_factory) -> PolicyRuntime:
    return PolicyRuntime(write_policy(tmp_path_factory.mktemp("deploy_guards")))


GOAL = [0.1, 0.2, 0.3]


def test_watchdog_of_exactly_one_period_is_refused_one_ms_more_passes(runtime):
    c = StubClient(info(watchdog_ms=int(PERIOD_MS)))
    with pytest.raises(DeployError, match=r"^the MCU's watchdog \(50 ms\) is not longer than a control period "
                                          r"\(50 ms\): the loop could not keep it fed$"):
        deploy(runtime, c, GOAL)
    assert c.calls == ["handshake"]
    c = StubClient(info(watchdog_ms=int(PERIOD_MS) + 1))
    with pytest.raises(Reached):
        deploy(runtime, c, GOAL)
    assert c.calls == ["handshake", "get_state"]


def test_watchdog_is_compared_with_the_period_actually_run(runtime):
    """rate_hz given: the period is 1 / rate_hz, not the policy's."""
    with pytest.raises(DeployError, match=r"watchdog \(100 ms\) is not longer than a control period \(100 ms\)"):
        deploy(runtime, StubClient(info(watchdog_ms=100)), GOAL, rate_hz=10.0)
    with pytest.raises(Reached):
        deploy(runtime, StubClient(info(watchdog_ms=101)), GOAL, rate_hz=10.0)
    with pytest.raises(Reached):
        deploy(runtime, StubClient(info(watchdog_ms=21)), GOAL, rate_hz=50.0)


def test_limits_hash_is_compared_even_when_the_handshake_let_it_through(runtime):
    for other in (LIMITS_HASH + 1, LIMITS_HASH ^ 0x80000000, 0):
        c = StubClient(info(limits_hash=other))
        with pytest.raises(DeployError, match=rf"^MCU limits hash 0x{other:08x} != policy's 0x{LIMITS_HASH:08x}$"):
            deploy(runtime, c, GOAL)
        assert "enable" not in c.calls


def test_handshake_refusal_names_the_policys_arm(runtime):
    c = StubClient(error=HandshakeError("limits differ"))
    with pytest.raises(DeployError, match=rf"^handshake refused: limits differ; the policy was exported for toy3 "
                                          rf"\(limits hash 0x{LIMITS_HASH:08x}, .*policy\.json\)$"):
        deploy(runtime, c, GOAL)
    c = StubClient(error=McuError("timed out"))
    with pytest.raises(DeployError, match=r"^no MCU answering on 'stub://mcu': timed out$"):
        deploy(runtime, c, GOAL)


@pytest.mark.parametrize("state, faults, text", [
    (McuState.FAULT, FaultFlags.WATCHDOG, r"the MCU's watchdog tripped \(no command for 200 ms\); it holds the arm"),
    (McuState.FAULT, FaultFlags.RESTART, r"the MCU restarted \(its hardware watchdog or a reset, latched\); it holds the arm"),
    (McuState.ESTOP, FaultFlags.ESTOP, r"the MCU is in e-stop \(latched\); it holds the arm")])
def test_latched_fault_is_refused_before_enable(runtime, state, faults, text):
    c = StubClient(info(), state=SimpleNamespace(state=state, faults=faults))
    with pytest.raises(DeployError, match=rf"^{text}; check the arm, then clear it \(dhlearn mcu clear --port stub://mcu\)"):
        deploy(runtime, c, GOAL)
    assert c.calls == ["handshake", "get_state"]


def test_goal_at_the_reach_bound_straight_up_and_one_ulp_beyond(runtime):
    with pytest.raises(Reached):
        deploy(runtime, StubClient(info()), [0.0, 0.0, REACH_M])
    past = math.nextafter(REACH_M, math.inf)
    c = StubClient(info())
    with pytest.raises(DeployError, match=rf"^goal \[0\.0, 0\.0, {past}\] m is 1\.000 m from the base, beyond the "
                                          rf"arm's reach \(1\.000 m\)$"):
        deploy(runtime, c, [0.0, 0.0, past])
    assert c.calls == []  # refused before talking to the MCU


@pytest.mark.parametrize("goal", [[0.1, 0.2], [0.1, 0.2, 0.3, 0.4], [0.1, math.nan, 0.2], [math.inf, 0, 0]])
def test_goal_must_be_three_finite_numbers(runtime, goal):
    c = StubClient(info())
    with pytest.raises(DeployError, match=r"^the goal must be 3 finite numbers \(x y z, m\), got "):
        deploy(runtime, c, goal)
    assert c.calls == []


@pytest.mark.parametrize("option", ["tol_m", "timeout_s", "link_timeout_s"])
def test_positive_options_at_zero_and_the_smallest_positive(runtime, option):
    c = StubClient(info())
    with pytest.raises(DeployError, match=r"^tol_m, timeout_s and link_timeout_s must be > 0 and hold_periods >= 1$"):
        deploy(runtime, c, GOAL, **{option: 0.0})
    assert c.calls == []
    with pytest.raises(DeployError, match="must be > 0"):
        deploy(runtime, c, GOAL, **{option: -1.0})
    with pytest.raises(Reached):
        deploy(runtime, StubClient(info()), GOAL, **{option: 5e-324})


def test_hold_periods_at_zero_and_one(runtime):
    with pytest.raises(DeployError, match="hold_periods >= 1"):
        deploy(runtime, StubClient(info()), GOAL, hold_periods=0)
    with pytest.raises(Reached):
        deploy(runtime, StubClient(info()), GOAL, hold_periods=1)


@pytest.mark.parametrize("rate", [0.0, -20.0, math.nan, math.inf])
def test_rate_must_be_finite_and_positive(runtime, rate):
    c = StubClient(info())
    with pytest.raises(DeployError, match=rf"^rate_hz must be > 0, got {rate!r}$"):
        deploy(runtime, c, GOAL, rate_hz=rate)
    assert c.calls == []


def test_a_policy_that_cannot_load_is_a_deploy_error(tmp_path):
    with pytest.raises(DeployError, match=r"no such policy file"):
        deploy(tmp_path / "missing.onnx", StubClient(info()), GOAL)


def test_geometry_check_agrees_differs_and_missing():
    """check_geometry: the policy's geometry hash against the MCU's config (a calibrated arm
    passes the limits hash but not this)."""
    from dhlearn.calibrate.geometry import geometry_hash
    from dhlearn.config import RobotConfig, load_robot_config
    from dhlearn.deploy import check_geometry

    cfg = load_robot_config("paper6r")
    meta = SimpleNamespace(geometry_hash=geometry_hash(cfg), source="policy.json")
    assert check_geometry(meta, cfg) is None and check_geometry(meta, cfg, strict=True) is None
    d = cfg.to_dict()
    d["joints"][2]["a"] = math.nextafter(d["joints"][2]["a"], 1.0)  # one ulp of a2: a calibrated arm
    other = RobotConfig.from_dict(d, source="calibrated.yaml")
    msg = check_geometry(meta, other)
    want = (rf"^the policy was trained on geometry {geometry_hash(cfg)[:12]} but the MCU's config calibrated\.yaml has "
            rf"{geometry_hash(other)[:12]} \(a different DH table or tool, e\.g\. a calibrated arm\): re-export or retrain on it$")
    assert msg is not None and re.match(want, msg)
    with pytest.raises(DeployError, match=want):
        check_geometry(meta, other, strict=True)
    old = SimpleNamespace(geometry_hash=None, source="old/policy.json")
    none = r"^old/policy\.json carries no geometry hash \(exported before it existed\); cannot check it against calibrated\.yaml$"
    assert re.match(none, check_geometry(old, other))
    with pytest.raises(DeployError, match=none):
        check_geometry(old, other, strict=True)


def test_recorded_limits_hash_must_be_the_hash_of_the_recorded_limits(tmp_path):
    """A policy.json whose limits were edited after export (the hash no longer matches them) is
    refused before the MCU is asked anything."""
    for wrong in (LIMITS_HASH ^ 1, 0):
        rt = PolicyRuntime(write_policy(tmp_path / f"edited{wrong}", limits_hash=wrong))
        c = StubClient(info(limits_hash=wrong))
        with pytest.raises(DeployError, match=rf"policy\.json: robot\.limits_hash 0x{wrong:08x} is not the hash of its "
                                              rf"robot\.lower/upper/velocity \(0x{LIMITS_HASH:08x}\): the limits were "
                                              rf"edited after export; re-export$"):
            deploy(rt, c, GOAL)
        assert c.calls == []
