"""Structure-aware fuzz of the pure firmware state machine (the executable specification), with
the spec-only fuzzer of :mod:`fuzz`: a smaller run of ``benchmarks/bench_protocol.py --fuzz``
(1,000,000 frames there). Budget: about 5 s."""

from __future__ import annotations

import os

import pytest

from fuzz import fuzz
from harness import paper6r_limits, paper6r_limits_hash

N_FRAMES = 12_000  # per case; the benchmark runs >= 1,000,000


def _firmware_target(key: bytes | None):  # type: ignore[no-untyped-def]
    from dhlearn.config import load_robot_config
    from dhlearn.mcu.firmware import Firmware, FirmwareSettings

    fw = Firmware(load_robot_config("paper6r"), FirmwareSettings(state_rate_hz=100), now=0.0, key=key)

    def probe():  # type: ignore[no-untyped-def]
        c = fw.counters
        return (fw.target.tobytes(), int(fw.state), int(fw.faults), fw.session_open, c.applied, c.targets_applied,
                c.gripper_applied, fw.gripper_target)

    return fw, probe


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_structure_aware_fuzz_applies_nothing_outside_a_session(signed):
    key = os.urandom(32) if signed else None
    fw, probe = _firmware_target(key)
    lower, upper, _ = paper6r_limits()
    s = fuzz(fw.step, probe, n_frames=N_FRAMES, seed=11 + signed, limits_hash=paper6r_limits_hash(), lower=lower,
             upper=upper, key=key, session_open=lambda: fw.session_open)
    assert s.crashes == 0, s.examples
    assert s.applied_outside_session == 0, s.examples
    assert s.replays > 1000 and s.replays_applied == 0
    assert s.non_finite_applied == 0
    # the run is not vacuous: the host's session works, and valid in-session mutations take effect
    assert s.legit_applied > 0.5 * s.legit_frames and s.sessions >= 1
    # unsigned: valid in-session mutations take effect; signed: no mutation carries a valid MAC
    assert (s.applied_in_session > 0) != signed and s.estops > 0
    assert all(v > 100 for v in s.by_kind.values()), s.by_kind
    assert s.by_class.get("invalid", 0) > 0.5 * N_FRAMES
