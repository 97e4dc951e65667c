"""INFO.implementation: each MCU says which implementation answered (docs/protocol.md 4, the
Implementation table), and `dhlearn mcu status` prints it. Written from the spec: the byte is
read by :mod:`spec_codec` at payload offset 19 of INFO; the expected values are the spec's."""

from __future__ import annotations

import os
import subprocess
import sys

import harness
import spec_codec as spec
from harness import ROOT, TEST_WATCHDOG_PERIODS, SpecHost

# docs/protocol.md, the Implementation table (the registered name of each harness implementation)
EXPECTED = {"sim-pty": ("PYTHON_SIM", 1), "sim-tcp": ("PYTHON_SIM", 1), "qemu": ("QEMU_MPS2_AN386", 2)}
CLI_TIMEOUT_S = 60.0  # s: a cold `python -m dhlearn.cli` on a loaded machine


def test_info_says_which_implementation_answered(mcu):
    name, value = EXPECTED[mcu.name]
    h = SpecHost(mcu.connect())
    try:
        info = h.hello()
        assert info["hello_ok"] == 1
        assert info["implementation"] == value, (mcu.name, info)
        # a refused HELLO (wrong hash) says it too, and opens nothing
        bad = h.hello(limits_hash=info["limits_hash"] ^ 1)
        assert bad["hello_ok"] == 0 and bad["session_id"] == 0 and bad["implementation"] == value
        st = h.state()
        assert not st["status"] & spec.ST_SESSION
    finally:
        h.link.close()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-m", "dhlearn.cli", "mcu", "status", "--port", mcu.port],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=CLI_TIMEOUT_S)
    assert out.returncode == 0, out.stderr
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("answered"))
    assert line.split()[1] == name, out.stdout



def test_the_watchdog_is_the_test_builds(mcu):
    """Every test but the watchdog's runs on a test build's watchdog (the schema's
    test_watchdog_periods; the watchdog's test checks the shipping one): INFO says which it is."""
    assert mcu.watchdog_periods == TEST_WATCHDOG_PERIODS > harness.SHIPPING_WATCHDOG_PERIODS
    h = SpecHost(mcu.connect())
    try:
        assert h.hello()["watchdog_ms"] == round(mcu.watchdog_s * 1e3), mcu.name
    finally:
        h.link.close()
