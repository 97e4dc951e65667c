"""The conformance fixture: one adversarial suite, every MCU implementation.

``mcu_impl`` is parametrized over every implementation registered in :mod:`harness`
(``sim-pty`` and ``sim-tcp`` today: ``dhlearn mcu-sim`` on a pty and on TCP). To plug in another
(e.g. the C firmware under QEMU): add ``tests/conformance/impl_<name>.py`` defining a subclass of
``harness.McuImpl`` (``transport``, ``start() -> port``, ``stop()``; optional ``restart()``,
``servo_period_s``; it starts with ``self.watchdog_periods``: the test build's unless the fixture
``mcu_shipping`` asks for the shipping one) decorated with ``@harness.register("<name>")``; it is
imported automatically. ``DHLEARN_MCU_IMPLS=sim-pty,qemu`` restricts a run to some of them.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # harness, spec_codec, impl_*, fuzz

import harness  # noqa: E402

IMPLEMENTATIONS = harness.load_implementations()


def _selected() -> list[str]:
    want = os.environ.get("DHLEARN_MCU_IMPLS")
    names = list(IMPLEMENTATIONS)
    if want:
        names = [n for n in want.split(",") if n]
        unknown = [n for n in names if n not in IMPLEMENTATIONS]
        if unknown:
            raise pytest.UsageError(f"DHLEARN_MCU_IMPLS names unknown implementations {unknown}; known: {list(IMPLEMENTATIONS)}")
    return names


@pytest.fixture(params=_selected())
def mcu_impl(request, tmp_path):  # type: ignore[no-untyped-def]
    """The implementation class and a factory: ``make(key_file=None)`` -> a started McuImpl,
    stopped at the end of the test whatever happens."""
    started: list[harness.McuImpl] = []

    def make(key_file: Path | None = None) -> harness.McuImpl:
        impl = IMPLEMENTATIONS[request.param](tmp_path, key_file)
        started.append(impl)
        impl.start()
        return impl

    try:
        yield make
    finally:
        for impl in started:
            impl.stop()


@pytest.fixture(params=_selected())
def mcu_shipping(request, tmp_path):  # type: ignore[no-untyped-def]
    """A started MCU (unsigned) with the shipping session watchdog (schema watchdog_periods), of
    its own, for the tests about the watchdog; every other test's MCU has the test build's."""
    impl = IMPLEMENTATIONS[request.param](tmp_path, None, harness.SHIPPING_WATCHDOG_PERIODS)
    try:
        impl.start()
        yield impl
    finally:
        impl.stop()


@pytest.fixture(scope="module", params=_selected())
def _shared_mcu(request, tmp_path_factory):  # type: ignore[no-untyped-def]
    impl = IMPLEMENTATIONS[request.param](tmp_path_factory.mktemp(request.param), None)
    try:
        impl.start()
        yield impl
    finally:
        impl.stop()


def _reset(impl: harness.McuImpl) -> None:
    """Back to boot-like state: no session, no latched fault, DISABLED (the position stays)."""
    h = harness.SpecHost(impl.connect())
    try:
        h.hello()
        r = h.command(harness.spec.CLEAR)
        assert r is not None and r.msg_type == harness.spec.ACK, r
        r = h.command(harness.spec.END_SESSION)
        assert r is not None and r.msg_type == harness.spec.ACK, r
    finally:
        h.link.close()


@pytest.fixture
def mcu(_shared_mcu):  # type: ignore[no-untyped-def]
    """A started MCU (unsigned), shared by a module's tests and reset before each (no session,
    no fault, DISABLED); every link a test opens with ``mcu.connect()`` is closed after it, so
    that a TCP implementation takes the next test's connection."""
    impl = _shared_mcu
    try:
        _reset(impl)
    except Exception:  # noqa: BLE001 - a wedged implementation: boot it again
        impl.restart()
        _reset(impl)
    links: list[harness.Link] = []
    connect = impl.connect

    def tracked() -> harness.Link:
        link = connect()
        links.append(link)
        return link

    impl.connect = tracked  # type: ignore[method-assign]
    try:
        yield impl
    finally:
        impl.connect = connect  # type: ignore[method-assign]
        for link in links:
            try:
                link.close()
            except OSError:
                pass


