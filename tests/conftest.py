"""Suite-wide fixtures: every test must shut down every python-can bus it opens; the
hypothesis profile of the suite."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import can
import pytest


def pytest_configure(config: pytest.Config) -> None:
    """Property tests check behaviour, not speed (speed targets live in bench/): no
    per-example deadline, which a loaded CI machine would turn into a flaky failure. Only where
    hypothesis's plugin is loaded (the hil run in a slow guest leaves it out)."""
    if config.pluginmanager.has_plugin("hypothesispytest"):
        from hypothesis import settings

        settings.register_profile("suite", deadline=None)
        settings.load_profile("suite")


_open_buses: set[int] = set()
_orig_init = can.BusABC.__init__
_orig_shutdown = can.BusABC.shutdown


def _tracking_init(self: can.BusABC, *args: object, **kwargs: object) -> None:
    _orig_init(self, *args, **kwargs)  # type: ignore[arg-type]
    _open_buses.add(id(self))
    self._leak_check_label = f"{type(self).__name__}({getattr(self, 'channel_info', '?')})"


def _tracking_shutdown(self: can.BusABC) -> None:
    _open_buses.discard(id(self))
    _orig_shutdown(self)


@pytest.fixture(autouse=True)
def no_leaked_bus(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Fail a test that leaves a python-can bus open (and shut it down for the next test)."""
    monkeypatch.setattr(can.BusABC, "__init__", _tracking_init)
    monkeypatch.setattr(can.BusABC, "shutdown", _tracking_shutdown)
    before = set(_open_buses)
    yield
    leaked_ids = _open_buses - before
    if not leaked_ids:
        return
    leaked = [o for o in gc.get_objects() if isinstance(o, can.BusABC) and id(o) in leaked_ids]
    labels = [getattr(b, "_leak_check_label", type(b).__name__) for b in leaked]
    for bus in leaked:
        bus.shutdown()
    _open_buses.difference_update(leaked_ids)
    pytest.fail(f"test leaked {len(leaked_ids)} CAN bus(es): {', '.join(labels)}")
