"""Strategies side by side (satellite_sim.run.parallel): same bags as one after the other, Ctrl-C finalises every
bag."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from satellite_sim.analysis.figures import load_run
from satellite_sim.analysis.summary import summarize_bag
from satellite_sim.bag.info import bag_info
from satellite_sim.bag.reader import read_messages
from satellite_sim.run.parallel import check_jobs, default_jobs, run_strategies
from satellite_sim.run.progress import SimRate, eta_text
from satellite_sim.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]
QUICK = REPO / "config" / "scenarios" / "quick.yaml"
STRATEGIES = ["momentum_dumping", "com_control"]


@pytest.mark.unit
def test_jobs_are_checked():
    assert default_jobs("realtime", 2) == 1
    assert 1 <= default_jobs("lockstep", 2) <= 2
    assert default_jobs("offline", 1) == 1
    with pytest.raises(ValueError, match="jobs must be >= 1"):
        check_jobs("offline", 0)
    with pytest.raises(ValueError, match="one at a time"):
        check_jobs("realtime", 2)
    with pytest.raises(ValueError, match="mode must be"):
        check_jobs("fast", 1)


@pytest.mark.unit
def test_progress_rate_leaves_out_the_start_up():
    """The bars' "x real time" counts from the first move of the simulated time (the nodes' start-up, seconds of
    wall time at t = 0, made a real-time run show 0.6x), and the ETA follows from it."""
    rate = SimRate()
    assert [rate(0.0, w) for w in (0.0, 3.0, 8.0)] == [0.0, 0.0, 0.0]
    assert rate(0.5, 9.0) == 0.0  # the anchor
    assert rate(2.5, 10.0) == pytest.approx(2.0) and rate(4.5, 11.0) == pytest.approx(2.0)
    assert eta_text(4.5, 250.0, 2.0) == "  ETA 2:03"  # 122.75 s left
    assert eta_text(250.0, 250.0, 2.0) == eta_text(1.0, 250.0, 0.0) == ""


@pytest.mark.unit
def test_cli_refuses_parallel_real_time(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "satellite_sim.cli", "experiment", "--scenario", str(QUICK),
                           "--mode", "realtime", "--jobs", "2", "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "one at a time" in proc.stderr
    assert not (tmp_path / "out" / "com_control").exists()


@pytest.mark.system
def test_side_by_side_offline_runs_write_the_same_bags(tmp_path):
    scenario_file = tmp_path / "short.yaml"
    scenario_file.write_text("duration: 1.2\ncontacts:\n  - {start: 0.3, duration: 0.2, force: [-40.0, 0.0, 0.0]}\n")
    scenario = load_scenario(scenario_file)
    one = run_strategies(scenario, STRATEGIES, tmp_path / "one", mode="offline", jobs=1, progress=False)
    two = run_strategies(scenario, STRATEGIES, tmp_path / "two", mode="offline", jobs=2, progress=False,
                         analyse=True)
    assert not one.errors and not two.errors and not one.interrupted and not two.interrupted
    assert list(one.bags) == list(two.bags) == STRATEGIES  # in the order asked for
    for strategy in STRATEGIES:
        a = list(read_messages(one.bags[strategy], raw=True))
        b = list(read_messages(two.bags[strategy], raw=True))
        assert len(a) > 1200 * 9  # 9 to 10 topics per simulated ms
        assert a == b, strategy  # every topic, log time and byte
    # analyse: each worker read its own finished bag, as this process reads it
    assert list(two.summaries) == list(two.runs) == STRATEGIES and not one.summaries and not one.runs
    for strategy in STRATEGIES:
        assert two.summaries[strategy] == summarize_bag(two.bags[strategy], scenario)
        mine = load_run(two.bags[strategy], name=strategy)
        theirs = two.runs[strategy]
        assert theirs.name == strategy and list(theirs.series) == list(mine.series)
        for key, series in mine.series.items():
            np.testing.assert_array_equal(theirs.series[key].t, series.t)
            np.testing.assert_array_equal(theirs.series[key].y, series.y)
        assert len(mine.series["com"].t) > 100
    # the two strategies differ (the runs did not write into each other's bags)
    assert list(read_messages(two.bags["com_control"], topics=["/satellite/wrench_cmd"], raw=True)) != list(
        read_messages(two.bags["momentum_dumping"], topics=["/satellite/wrench_cmd"], raw=True))


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text in (entry / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(entry.name))
            except OSError:
                continue
    return pids


@pytest.mark.system
@pytest.mark.parametrize("how", ["ctrl_c", "sigterm_to_runner"])
def test_ctrl_c_finalises_both_lockstep_bags_and_ends_every_node(tmp_path, how):
    """``ctrl_c``: SIGINT to the whole process group, as a terminal sends it. ``sigterm_to_runner``: SIGTERM to the
    runner alone (``kill``, ``timeout``, a supervisor): it forwards the stop to its workers. Before, the workers
    never heard of it: the runs went on for the 300 s of ``finalise_timeout``, and a SIGTERM ended the runner at
    once with its workers still running."""
    out = tmp_path / "run"
    # SIGINT back to its default in the child: a test run started in the background by a non-interactive shell
    # inherits SIGINT ignored, and Python then keeps ignoring it (no KeyboardInterrupt), as a terminal would not
    proc = subprocess.Popen([sys.executable, "-m", "satellite_sim.cli", "experiment", "--scenario", str(QUICK),
                             "--out", str(out), "--jobs", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        # wait until both suites are simulating (their bags hold joint states), then Ctrl-C the process group,
        # as a terminal does
        deadline = time.monotonic() + 180
        started = set()
        while len(started) < 2 and time.monotonic() < deadline and proc.poll() is None:
            for strategy in STRATEGIES:
                mcap = out / strategy / f"{strategy}_0.mcap"
                if mcap.exists() and mcap.stat().st_size > 200_000:  # chunks of the running simulation
                    started.add(strategy)
            time.sleep(0.5)
        assert started == set(STRATEGIES), "the two suites did not start"
        time.sleep(2.0)
        if how == "ctrl_c":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, stderr[-3000:]
    assert "interrupted" in stderr
    assert "Traceback" not in stderr, stderr[-3000:]
    for strategy in STRATEGIES:
        info = bag_info(out / strategy)
        assert info["complete"] and info["source"] == "metadata.yaml", strategy
        assert info["topics"]["/arm/joint_states"]["count"] > 100, strategy
    assert (out / "summary.json").exists()
    time.sleep(1.0)
    assert _processes_mentioning(str(out)) == [], "node processes left behind"


RUNNER = """
import sys
from satellite_sim.scenario import load_scenario
from satellite_sim.run.suite import run_suite
run_suite(load_scenario(sys.argv[1]), "com_control", sys.argv[2])
"""


@pytest.mark.system
def test_a_runner_killed_outright_leaves_no_node_running(tmp_path):
    """SIGKILL of the runner alone (not its process group): its nodes get SIGTERM from the kernel
    (space_robot_control.ros.shutdown.die_with_parent) and stop as on Ctrl-C, the recorder finalising its bag.
    Before, they ran on. Also: every thread of the lockstep nodes runs under the policy the bag names."""
    out = tmp_path / "run"
    bag = out / "bag"
    proc = subprocess.Popen([sys.executable, "-c", RUNNER, str(QUICK), str(bag)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 180
        mcap = bag / "bag_0.mcap"
        while time.monotonic() < deadline and proc.poll() is None:
            if mcap.exists() and mcap.stat().st_size > 200_000:  # the simulation runs
                break
            time.sleep(0.5)
        assert proc.poll() is None and mcap.exists(), proc.stderr.read() if proc.poll() is not None else "no bag"
        nodes = [pid for pid in _processes_mentioning(str(out)) if pid != proc.pid]
        assert len(nodes) == 2, nodes  # the recorder and the facility with the controller (lockstep's layout)
        # lockstep, one suite: every thread of every node (DDS's included, started after the policy was set) under
        # the policy this host permits (node_scheduling, tested below), the recorder below the others under FIFO
        from satellite_sim.run.suite import node_priority, node_scheduling

        sched, _ = node_scheduling("lockstep")
        policies = {}
        for pid in nodes:
            for tid in Path(f"/proc/{pid}/task").iterdir():
                try:
                    policies[pid, int(tid.name)] = os.sched_getscheduler(int(tid.name))
                except ProcessLookupError:  # a thread that ended meanwhile
                    pass
        assert len(policies) > 2 * 5, policies
        want = sched[0] if sched is not None else os.SCHED_OTHER
        assert set(policies.values()) == {want}, policies
        if want == os.SCHED_FIFO:
            recorder = [pid for pid in nodes if "recorder" in Path(f"/proc/{pid}/cmdline").read_text()]
            priorities = {pid: os.sched_getparam(pid).sched_priority for pid in nodes}
            assert len(recorder) == 1 and priorities[recorder[0]] == node_priority(sched, "recorder_node")[1]
            assert {p for pid, p in priorities.items() if pid != recorder[0]} == {sched[1]}, priorities
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 60
        while _processes_mentioning(str(out)) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert _processes_mentioning(str(out)) == [], "node processes left behind"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in _processes_mentioning(str(out)):
            os.kill(pid, signal.SIGKILL)
    info = bag_info(bag)
    assert info["complete"] and info["source"] == "metadata.yaml"
    assert info["topics"]["/arm/joint_states"]["count"] > 100
    assert info["custom_data"]["run.scheduling"] == node_scheduling("lockstep")[1]


@pytest.mark.unit
def test_the_nodes_scheduling_fifo_where_permitted_batch_when_suites_fill_the_cores(monkeypatch):
    from satellite_sim.run.suite import (
        DEFAULT_RT_PRIORITY,
        LOCKSTEP_SCHED_ENV,
        RT_PRIORITY_ENV,
        _cores,
        node_priority,
        node_scheduling,
    )

    monkeypatch.delenv(LOCKSTEP_SCHED_ENV, raising=False)
    monkeypatch.delenv(RT_PRIORITY_ENV, raising=False)
    batch = ((os.SCHED_BATCH, 0), "batch")
    # suites that fill the cores: SCHED_BATCH (never FIFO: their chains would starve the recorders below them)
    assert node_scheduling("lockstep", side_by_side=_cores()) == batch
    monkeypatch.setenv(LOCKSTEP_SCHED_ENV, "batch")
    assert node_scheduling("lockstep") == batch
    monkeypatch.setenv(LOCKSTEP_SCHED_ENV, "other")
    assert node_scheduling("lockstep") == (None, "other")
    monkeypatch.setenv(LOCKSTEP_SCHED_ENV, "fast")
    with pytest.raises(ValueError, match="auto, fifo, batch, other"):
        node_scheduling("lockstep")
    monkeypatch.delenv(LOCKSTEP_SCHED_ENV)
    # real time: a woken node must run at once; SCHED_FIFO where this process may set it (probed independently)
    old, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(DEFAULT_RT_PRIORITY))
        os.sched_setscheduler(0, old, old_param)
        permitted = True
    except PermissionError:
        permitted = False
    sched, text = node_scheduling("realtime")
    alone = node_scheduling("lockstep", side_by_side=1)
    if _cores() == 1:
        assert alone == batch  # one suite fills one core
    elif permitted:  # a suite alone: as in real time
        assert alone == (sched, text)
    else:
        assert alone == batch
    monkeypatch.setenv(LOCKSTEP_SCHED_ENV, "fifo")  # asked for: FIFO even side by side, else batch saying why
    forced = node_scheduling("lockstep", side_by_side=8)
    assert forced == (sched, text) if permitted else (forced[0] == batch[0] and "refused" in forced[1]), forced
    monkeypatch.delenv(LOCKSTEP_SCHED_ENV)
    if permitted:
        assert sched == (os.SCHED_FIFO, DEFAULT_RT_PRIORITY)
        assert text == f"fifo {DEFAULT_RT_PRIORITY} (recorder_node 40)"  # the contact node: in the facility's process
        split = node_scheduling("realtime", "split")[1]
        assert split == f"fifo {DEFAULT_RT_PRIORITY} (recorder_node 40, contact_node 45)"
        # the loops at the priority, the nodes that follow them below it (never under 1)
        assert node_priority(sched, "arm_node") == node_priority(sched, "controller_node") == sched
        assert node_priority(sched, "recorder_node") == (os.SCHED_FIFO, DEFAULT_RT_PRIORITY - 10)
        assert node_priority((os.SCHED_FIFO, 3), "recorder_node") == (os.SCHED_FIFO, 1)
    else:
        assert sched is None and text.startswith(f"other (SCHED_FIFO {DEFAULT_RT_PRIORITY} refused: "), text
    assert os.sched_getscheduler(0) == old  # the probe left this process as it was
    monkeypatch.setenv(RT_PRIORITY_ENV, "0")
    assert node_scheduling("realtime") == (None, "other")
    assert node_scheduling("lockstep") == batch  # FIFO declined: the lockstep default without it
    for bad in ("100", "-1", "high"):
        monkeypatch.setenv(RT_PRIORITY_ENV, bad)
        with pytest.raises(ValueError, match="integer in 0-99"):
            node_scheduling("realtime")
    assert node_scheduling("offline") == (None, "other")
    assert node_priority((os.SCHED_BATCH, 0), "recorder_node") == (os.SCHED_BATCH, 0)
    assert node_priority(None, "recorder_node") is None
