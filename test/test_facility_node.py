"""The composed facility (``facility_node``): the same lockstep run as the one-process-per-node layout, byte for byte,
and as the single-process layout (``facility_node --controller``: the controller node in the facility's process).

The composed process hands the ``/sim/`` coupling over in process and drives both parts from one loop; the split
layout exchanges the same messages over DDS between three processes. Both must make the same steps in the same
order, so every recorded message but the wall-clock ``/diagnostics`` is the same payload, byte for byte, at the same
position of its topic (read with the ``mcap`` library alone; the log times of an unstamped topic are the recorder's
times of receipt). The scenario has a contact and the facility's effects
(noise streams, delays, saturation), so the schedule, the seeds and the delay lines are all in the comparison.
"""

from __future__ import annotations

import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest
from mcap.reader import make_reader

from satellite_sim.bag.info import bag_info
from satellite_sim.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]


def _payloads(bag: Path) -> dict[str, list[bytes]]:
    """Per topic, the payload of every message in log-time order (a stamped message carries its stamp; the
    log time of an unstamped one is the recorder's time of receipt, so it is not compared)."""
    out: dict[str, list[bytes]] = defaultdict(list)
    (mcap_file,) = bag.glob("*.mcap")
    with open(mcap_file, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            out[channel.topic].append(bytes(message.data))
    return out


@pytest.mark.system
def test_composed_split_and_single_lockstep_bags_are_byte_identical(tmp_path):
    from satellite_sim.run.suite import run_suite

    scenario_file = tmp_path / "s.yaml"
    scenario_file.write_text(
        "duration: 0.8\ncontacts:\n  - {start: 0.2, duration: 0.1, force: [-40.0, 10.0, 0.0]}\n"
        "effects: {base: facility, seed: 5}\n")
    scenario = load_scenario(scenario_file)
    layouts = ("composed", "split", "single")  # single: the controller in the facility's process too
    bags = {layout: run_suite(scenario, "com_control", tmp_path / layout / "bag", layout=layout) for layout in layouts}
    for layout, bag in bags.items():
        assert bag_info(bag)["custom_data"]["run.layout"] == layout
    logs = {layout: {p.name for p in (tmp_path / layout / "logs" / "com_control").iterdir()} for layout in layouts}
    assert "facility_node.log" in logs["composed"] and "arm_node.log" not in logs["composed"], logs
    assert "controller_node.log" in logs["composed"] and "controller_node.log" not in logs["single"], logs
    a = _payloads(bags["composed"])
    for other in ("split", "single"):
        b = _payloads(bags[other])
        assert set(a) == set(b), (other, set(a) ^ set(b))
        compared = 0
        for topic in sorted(a):
            if topic == "/diagnostics":  # wall-clock rates and lateness
                continue
            n = min(len(a[topic]), len(b[topic]))  # each suite stops its clock master a varying few steps late
            if topic in ("/arm/joint_states", "/arm/effort_cmd"):
                assert n >= 800, (other, topic, n)
            assert a[topic][:n] == b[topic][:n], (other, topic)
            compared += n
        assert compared > 7_000  # 0.8 s: 800 steps of ten 1 kHz topics, 200 of five 250 Hz ones
        # the contact was applied and recorded in both (100 steps of the contact, and the zero after it)
        assert len(a["/contact/wrench"]) == len(b["/contact/wrench"]) == 101, other


@pytest.mark.ros
def test_facility_node_refuses_bad_arguments_and_mixed_modes(tmp_path, ros_domain):
    """A params file that does not exist is named, and arm and satellite in different modes are refused, before
    anything runs (exit code 2)."""
    cmd = [sys.executable, "-m", "satellite_sim.facility_node"]
    proc = subprocess.run([*cmd, "--arm", str(tmp_path / "missing.yaml")], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "missing.yaml: no such file" in proc.stderr, proc.stderr
    mixed = tmp_path / "realtime.yaml"
    mixed.write_text("/**:\n  ros__parameters:\n    mode: realtime\n    use_sim_time: false\n")
    proc = subprocess.run([*cmd, "--arm", str(REPO / "config" / "arm.yaml"), str(mixed)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "refused" in proc.stderr and "differ" in proc.stderr, proc.stderr
    # the controller composed in (the single-process layout) in another mode than the facility's
    proc = subprocess.run([*cmd, "--controller", str(REPO / "config" / "controller.yaml"), str(mixed)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "controller_node mode 'realtime'" in proc.stderr, proc.stderr


@pytest.mark.system
def test_composed_real_time_publishes_every_step_and_follows_the_lockstep_loop(tmp_path):
    """Real time, composed: every step's joint state and every tick's odometry is in the bag on its grid stamp (a
    late one too), the controller (a step per joint state) answers with the states' stamps and a state it never
    answered is counted as a miss, the loop's lateness is reported, and the closed loop is the lockstep one: the
    base impulse within 15 % (the issue's bound; a miss holds the older command for a step, measured 1.000x on an
    idle host)."""
    from satellite_sim.analysis.summary import summarize_bag
    from satellite_sim.bag.reader import read_messages
    from satellite_sim.bag.schemas import cdr_leading_stamp_ns
    from satellite_sim.run.suite import run_suite

    scenario_file = tmp_path / "s.yaml"
    scenario_file.write_text("duration: 2.0\ncontacts:\n  - {start: 0.5, duration: 0.1, force: [100.0, 0.0, 0.0]}\n")
    scenario = load_scenario(scenario_file)
    rt = run_suite(scenario, "com_control", tmp_path / "rt" / "bag", mode="realtime")
    ls = run_suite(scenario, "com_control", tmp_path / "ls" / "bag")
    stamps = {topic: sorted(cdr_leading_stamp_ns(m) for _, _, _, m in read_messages(rt, [topic], raw=True))
              for topic in ("/arm/joint_states", "/satellite/odom", "/arm/effort_cmd")}
    js, odom = stamps["/arm/joint_states"], stamps["/satellite/odom"]
    base = js[0]
    assert odom[0] == base  # one grid: step k stamped base + k ms, tick j base + 4 j ms
    assert js == list(range(base, js[-1] + 1, 1_000_000)) and js[-1] - base >= 1_990_000_000
    assert odom == list(range(base, odom[-1] + 1, 4_000_000))
    # the answers carry the states' stamps; a state never answered (the controller stalled: it answers the newest
    # state it has) is a step whose command did not come in time, so the arm counted it as a miss (those of the
    # steps the facility made while the runner stopped it aside)
    summary = summarize_bag(rt, scenario)
    health = summary["node_health"]
    end = base + round(scenario.duration * 1e9)
    answered = set(stamps["/arm/effort_cmd"])
    assert len(answered & set(js)) >= len(js) // 2
    unanswered = [t for t in js[1:] if t <= end and t not in answered]
    assert health["arm_node"]["faults"].get("misses", 0) >= len(unanswered), (health["arm_node"], len(unanswered))
    for name in ("arm_node", "satellite_node", "controller_node"):  # (the controller's: its commands' against stamps)
        late = health[name]["lateness_us"]
        assert 0.0 <= late["median"] <= late["p99"] <= late["max"], (name, late)
    assert health["controller_node"]["lateness_us"]["median"] > 0.0  # an answer takes time after its state
    assert bag_info(rt)["custom_data"]["run.layout"] == "composed"
    reference = summarize_bag(ls, scenario)["base_force_impulse_total_Ns"]
    assert reference > 5.0  # the push is 10 N s
    assert summary["base_force_impulse_total_Ns"] == pytest.approx(reference, rel=0.15)
