"""The garbage collector of a real-time loop: paused, and collected by the guard only once objects pile up."""

from __future__ import annotations

import gc

import pytest

from space_robot_control import collector

pytestmark = pytest.mark.unit


@pytest.fixture
def restore_collector():
    enabled = gc.isenabled()
    yield
    collector._paused = False
    if enabled:
        gc.enable()


def _cycles(n: int) -> None:
    for _ in range(n):
        a: list = []
        a.append(a)  # a reference cycle: freed by the collector only


def test_the_guard_collects_only_when_paused_and_past_its_limit(restore_collector):
    gc.collect()
    assert collector.guard(limit=10) is None and not collector.paused()  # not paused: the collector's own business
    collector.pause()
    assert collector.paused() and not gc.isenabled()
    gc.collect()
    _cycles(100)
    assert collector.guard(limit=10_000) is None  # below the limit: nothing done, the cycles still there
    assert gc.get_count()[0] >= 100
    took = collector.guard(limit=50)
    assert took is not None and took >= 0.0
    assert gc.get_count()[0] < 50  # collected: the cycles freed, the count reset
    assert not gc.isenabled()  # and still paused


def test_a_real_time_node_runs_with_the_collector_paused_a_lockstep_one_not(restore_collector):
    """run_node pauses the collector for a node whose ``realtime`` is true, after freezing the start-up objects."""
    from space_robot_control.ros import shutdown

    seen: dict[str, bool] = {}

    def node_of(realtime: bool):
        class Probe:
            def __init__(self) -> None:
                self.realtime = realtime
                self.nodes: list = []

            def run(self) -> None:
                seen[str(realtime)] = gc.isenabled()

            def close(self) -> None:
                pass

        return Probe

    for realtime in (False, True):
        assert shutdown.run_node(node_of(realtime), ["probe"], name="probe") == 0
    assert seen == {"False": True, "True": False}
