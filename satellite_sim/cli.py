"""``space-robot``: the project's command line (model summary, and the experiments as they land).

Subcommands:

* ``space-robot model [--urdf PATH] [--joints q1 ... q7] [--json]``: masses, CoM, reach and manipulability
  (eq. 29) of the robot model at a pose (default: the home pose of the experiments).
* ``space-robot experiment [--scenario PATH] [--strategy paper|all|S1,S2,...] [--out DIR]
  [--mode lockstep|realtime|offline] [--jobs N] [--controller-backend python|native|auto] [--rt-priority N]
  [--layout composed|split|single] [--compression C] [--param NAME=VALUE ...] [--controller ours|external
  [--domain-id N] [--wait S]]``: the paper's experiments (satellite_sim.run): one bag per strategy under
  ``DIR/<strategy>/``, the figures ``DIR/*.png`` (``fuel.png``: the strategies per contact), ``DIR/summary.json``
  and a table (and a comparison of the strategies); ``--controller external``: a user's controller instead
  (``DIR/external/``, the telemetry reconstructed from the facility's states).
* ``space-robot info BAG [--check] [--json]``: what ``ros2 bag info`` shows (from ``metadata.yaml`` or, without
  one, from the MCAP summary or a scan); ``--check`` also verifies the files (magic, footer, summary, every
  chunk's CRC, the indexes, the counts of ``metadata.yaml``: :mod:`satellite_sim.bag.integrity`), and reports an
  empty bag, gaps and rate drops per topic, topics logged on another clock, and the fault counters the nodes
  recorded in ``/diagnostics``; exit 1 if it finds anything.
* ``space-robot plot BAG [BAG ...] [--out DIR] [--allow-damaged]``: the paper's figures from bags alone
  (satellite_sim.analysis.figures); a damaged bag is refused (exit 1) unless ``--allow-damaged``.
* ``space-robot reindex BAG [--force]``: finish a bag whose writer was killed (summary, indexes, ``metadata.yaml``)
  from its whole chunks; ``--force`` also recovers a finished bag that ``info --check`` finds damaged.
* ``space-robot param list|get|set|describe|dump NODE [NAME [VALUE]] [--timeout S]``: a running node's parameters
  over its parameter services, as ``ros2 param`` (:mod:`satellite_sim.run.param`): any node, in the environment's
  ``ROS_DOMAIN_ID``; exit 1 if the node refuses a value (its reason shown) or has no such parameter, 2 if the node
  is not found within ``--timeout`` (5 s); ``dump`` prints a params file.
* ``space-robot build-native [--verbose]``: compile the native core (:mod:`satellite_sim.native`: the split plant,
  the estimator, the control step) into its cache and print its path; the offline runs do it on first use.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from satellite_sim.run.options import EXTERNAL_STRATEGY
from satellite_sim.scenario import HOME_JOINTS
from space_robot_control.control import STRATEGIES
from space_robot_control.model import SpaceRobotModel


def _cmd_model(args: argparse.Namespace) -> int:
    try:
        robot = SpaceRobotModel.from_urdf(args.urdf) if args.urdf else SpaceRobotModel.default()
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    joints = np.array(args.joints if args.joints else HOME_JOINTS, dtype=float)
    if joints.shape != (robot.n,):
        print(f"error: --joints needs {robot.n} values, got {joints.size}", file=sys.stderr)
        return 2
    bad = [f"{robot.joint_names[i]} = {joints[i]}" for i in np.flatnonzero(~np.isfinite(joints))]
    if bad:
        print(f"error: --joints must be finite: {', '.join(bad)}", file=sys.stderr)
        return 2
    q = robot.configuration(joints)
    summary = robot.summary(q)
    summary["joint_positions_rad"] = joints.tolist()
    straight = robot.state(robot.neutral())
    summary["manipulability_straight_arm"] = straight.manipulability
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    vec = lambda x: "[" + ", ".join(f"{v:+.4f}" for v in x) + "]"  # noqa: E731
    print(f"robot model          {summary['urdf']}")
    print(f"joints               {', '.join(summary['joints'])}")
    print(f"mass                 total {robot.mass:.3f} kg = satellite {robot.base_mass:.3f}"
          f" + arm {robot.arm_mass:.3f}")
    print(f"pose (rad)           {vec(joints)}")
    print(f"system CoM (world)   {vec(summary['com_world_m'])} m")
    print(f"flange (world)       {vec(summary['ee_position_world_m'])} m")
    print(f"arm reach            {summary['arm_reach_m']:.4f} m (mount to flange, arm straight)")
    print(f"manipulability       {summary['manipulability']:.5f} (eq. 29; straight arm: "
          f"{summary['manipulability_straight_arm']:.2e}, singular)")
    print(f"armature (kg m^2)    {vec(summary['armature_kg_m2'])}")
    return 0


NOMINAL_RATES: dict[str, float | None] = {
    "/arm/joint_states": 1000.0, "/satellite/odom": 250.0, "/arm/effort_cmd": 1000.0, "/satellite/wrench_cmd": 250.0,
    "/satellite/wrench_applied": 250.0,
    # not periodic by design: contacts come in bursts, diagnostics from several nodes, latched topics once
    "/contact/wrench": None, "/diagnostics": None, "/controller/target": None, "/controller/target_pose": None,
    "/sim/contact_schedule": None, "/sim/satellite_config": None,
}
"""Nominal rates (Hz) that ``info --check`` holds these topics to (None: not checked); other topics: their own
median interval. Topics whose type has no header stamp (std_msgs/Float64, the Float64MultiArray ``/sim/``
coupling topics) are not checked either: their log time is the recorder's estimate at receipt (see
:mod:`satellite_sim.recorder_node`), which shows how busy the recorder was, not a gap in the data (a lost message
is counted by the recorder itself, in its log and ``/diagnostics``)."""


def _on_bag(call: Any, bag: str) -> Any:
    """``call(bag)``, or None after printing the error (a missing or unreadable bag: the caller exits 2)."""
    try:
        return call(bag)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None


def _cmd_info(args: argparse.Namespace) -> int:
    from satellite_sim.bag.check import check_bag
    from satellite_sim.bag.info import bag_info, chunk_stats, format_info

    info = _on_bag(bag_info, args.bag)
    if info is None:
        return 2
    chunks = chunk_stats(info)
    if chunks is not None:
        info["chunks"] = chunks
    from satellite_sim.analysis.telemetry import RECONSTRUCTED, STATE_TOPICS, telemetry_source

    # the source of the CoM, momenta, end effector and manipulability the summary and the figures take
    info["telemetry"] = telemetry_source({name: t.get("count", 0) for name, t in info["topics"].items()})
    findings = []
    if args.check:
        from satellite_sim.bag.schemas import has_leading_stamp

        expected: dict[str, float | None] = {}
        for name, topic in info["topics"].items():
            try:
                stamped = has_leading_stamp(topic["type"])
            except (OSError, ValueError):  # a type without a definition here: checked on its own intervals
                stamped = True
            if not stamped:
                expected[name] = None
            elif name in NOMINAL_RATES:
                expected[name] = NOMINAL_RATES[name]
        findings = check_bag(args.bag, expected_rates=expected)
        if any(f.topic == "(bag)" and f.kind in ("truncated", "incomplete") for f in findings):
            info["complete"] = False  # (metadata.yaml may say otherwise: the file lost its end)
        if "/diagnostics" in info["topics"]:
            from satellite_sim.analysis.summary import fault_findings

            findings += fault_findings(args.bag)
    if args.json:
        info = dict(info)
        if args.check:
            info["findings"] = [str(f) for f in findings]
        print(json.dumps(info, indent=2, default=str))
    else:
        print(format_info(info))
        states = " and ".join(STATE_TOPICS)
        print("Telemetry:         " + ("controller (/controller/*)" if info["telemetry"] != RECONSTRUCTED else
                                      f"reconstructed (no controller telemetry: computed from {states} by the "
                                      "analysis)"))
        if args.check:
            print(f"Check:             {len(findings)} finding(s)")
            for f in findings:
                print(f"  {f}")
    return 1 if findings else 0


def _cmd_reindex(args: argparse.Namespace) -> int:
    from satellite_sim.bag.info import bag_info, format_info
    from satellite_sim.bag.reindex import format_recovery, reindex

    info = _on_bag(lambda bag: reindex(bag, force=args.force), args.bag)
    if info is None:
        return 2
    print(f"rewrote {args.bag}: {info['rosbag2_bagfile_information']['message_count']} messages")
    print(format_recovery(info["recovery"]))
    print(format_info(bag_info(args.bag)))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from satellite_sim.analysis.figures import TOPICS, draw_figures, load_run
    from satellite_sim.bag.info import bag_info
    from satellite_sim.bag.integrity import DamagedBagError, require_whole

    runs = []
    strategies: list[str | None] = []
    for bag in args.bags:
        if not Path(bag).exists():
            print(f"error: no such bag: {bag}", file=sys.stderr)
            return 2
        info = _on_bag(bag_info, bag)
        if info is None:
            return 2
        if not set(info["topics"]) & set(TOPICS.values()):
            print(f"error: {bag}: none of the figures' topics is in it ({', '.join(sorted(TOPICS.values()))}): not a "
                  "run of this project's nodes?", file=sys.stderr)
            return 2
        try:
            report = require_whole(bag, args.allow_damaged)
        except DamagedBagError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        if not info["complete"]:
            print(f"warning: {bag}: the writer did not finish; drawing what is readable", file=sys.stderr)
        if report.damage:
            print(f"warning: {report.message()}\n  (drawn from what is whole)", file=sys.stderr)
        strategies.append(info["custom_data"].get("run.strategy"))
        runs.append(load_run(bag, allow_damaged=args.allow_damaged))
    # the panel titles: the strategy each bag says it ran (its rosbag2 custom data), unless two bags ran the same
    # one (two gain sets, say): then the folders' names, as without custom data
    if None not in strategies and len(set(strategies)) == len(strategies):
        for run, strategy in zip(runs, strategies, strict=True):
            run.name = str(strategy)
    out = Path(args.out) if args.out else Path(args.bags[0]).resolve().parent
    for path in draw_figures(runs, out):
        print(path)
    return 0


def _default_scenario() -> str:
    from space_robot_control.config_files import find_config_file

    return str(find_config_file("scenarios/repeated_impulses.yaml"))


def _native_cores(mode: str) -> list[Any]:
    """The native cores a run of ``mode`` uses.

    Offline the simulator's (plant, loop, controller compiled in); over ROS the controller's (the controller node
    computes its step there, ``compute_backend`` ``auto``).
    """
    from satellite_sim.native import SIM_CORE
    from space_robot_control.native.cores import CONTROLLER_CORE

    return [SIM_CORE] if mode == "offline" else [CONTROLLER_CORE] if mode else [SIM_CORE, CONTROLLER_CORE]


def _prepare_native_core(mode: str) -> None:
    """Build the native cores of a run ahead of it (once per machine), saying so, or why they cannot be."""
    for core in _native_cores(mode):
        if os.environ.get("SPACE_ROBOT_NATIVE", "1") != "0" and not core.library_path().is_file():
            print(f"compiling the native core {core.name} (once; two to three minutes)...", flush=True)
        ok, why = core.available()
        if not ok:
            print(f"native core {core.name} unavailable ({why.splitlines()[0]}): the Python parts run", flush=True)


def _cmd_campaign(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from satellite_sim.campaign import load_campaign
    from satellite_sim.run.campaign import RESULTS, run_campaign
    from satellite_sim.run.param import controller_overrides
    from space_robot_control.config_files import config_candidates

    path = Path(args.campaign)
    if not path.is_file():  # a packaged campaign by its name (config/campaigns/)
        path = next((p for p in config_candidates(f"campaigns/{args.campaign}") if p.is_file()), path)
    try:  # before anything runs or is written
        campaign = load_campaign(path, strategy_names=STRATEGIES)
        controller = controller_overrides(args.param or [], "offline")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print(f"error: --workers {args.workers}: at least 1", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("bags") / f"campaign_{time.strftime('%Y%m%d-%H%M%S')}"
    where = args.scheduler or f"a local cluster of {args.workers or os.cpu_count() or 1} workers"
    print(f"campaign {campaign.source}: {campaign.runs} samples x {len(campaign.strategies)} strategies "
          f"({', '.join(campaign.strategies)}) on {where}; output {out}", flush=True)
    try:
        report = run_campaign(campaign, out, workers=args.workers, scheduler=args.scheduler, bags=args.bags,
                              controller=controller)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the finished runs are in {out / RESULTS}; run the same command to go on",
              file=sys.stderr)
        return 130
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(campaign_table(report))
    print(f"results:  {out / RESULTS}\nsummary:  {out / 'campaign.json'}\nfigure:   {out / 'campaign.png'}")
    return 0


def campaign_table(report: dict) -> str:
    """The campaign's per-strategy table: diverged rate, and the median / p95 / max of the key metrics."""
    keys = ("com_offset_final_mm", "ee_error_max_mm", "manipulability_min", "propellant_kg")
    lines = [f"{'strategy':>18s} {'runs':>5s} {'diverged':>9s}  " + "  ".join(f"{k + ' med/p95/max':>34s}"
                                                                           for k in keys)]
    for name, e in report["strategies"].items():
        cells = []
        for k in keys:
            v = e.get(k)
            cells.append(f"{v['median']:10.4g} {v['p95']:10.4g} {v['max']:10.4g}" if v else f"{'-':>32s}")
        lines.append(f"{name:>18s} {e['runs']:5d} {100 * e['diverged_rate']:8.1f}%  " + "  ".join(
            f"{c:>34s}" for c in cells))
    return "\n".join(lines)


def _cmd_build_native(args: argparse.Namespace) -> int:
    from concurrent.futures import ThreadPoolExecutor

    from space_robot_control.native.cores import NativeUnavailableError

    cores = _native_cores("")
    try:  # (the compiles side by side: each is one g++ process)
        with ThreadPoolExecutor(len(cores)) as pool:
            paths = list(pool.map(lambda core: core.build(verbose=args.verbose), cores))
        for core in cores:
            core.load()
    except (NativeUnavailableError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for path in paths:
        print(path)
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    import datetime
    from pathlib import Path

    from satellite_sim.analysis.comparison import comparison_table, draw_fuel
    from satellite_sim.analysis.figures import draw_figures, load_run
    from satellite_sim.analysis.summary import format_summary, summarize_bag
    from satellite_sim.scenario import load_scenario

    try:
        scenario = load_scenario(args.scenario or _default_scenario())
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        external = _external_controller(args)
        strategies = [EXTERNAL_STRATEGY] if external else strategy_set(args.strategy or "paper")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("bags") / datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    existing = [out / s for s in strategies if (out / s).exists()]
    if existing:
        print(f"error: {existing[0]} exists; choose another --out", file=sys.stderr)
        return 2
    from satellite_sim.bag.compression import ChunkCompression
    from satellite_sim.run.options import RunOptions
    from satellite_sim.run.parallel import check_jobs, default_jobs, run_strategies, sigterm_as_interrupt
    from satellite_sim.run.param import controller_overrides

    try:  # before anything is written
        options = RunOptions(ChunkCompression(args.compression, args.compression_level),
                             controller_overrides(args.param or [], args.mode), external)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    if args.rt_priority is not None:
        if not 0 <= args.rt_priority <= 99:
            print(f"error: --rt-priority {args.rt_priority}: the SCHED_FIFO priority must be in 0-99 (0: the "
                  "default policy)", file=sys.stderr)
            return 2
        from satellite_sim.run.suite import RT_PRIORITY_ENV

        os.environ[RT_PRIORITY_ENV] = str(args.rt_priority)  # read by each run's suite (its worker inherits it)
    if args.layout is not None:
        from satellite_sim.run.suite import LAYOUT_ENV

        os.environ[LAYOUT_ENV] = args.layout  # read by each run's suite, as the priority
    jobs = args.jobs if args.jobs is not None else default_jobs(args.mode, len(strategies))
    try:
        check_jobs(args.mode, jobs)
    except ValueError as exc:  # before anything is written
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if external is None and (args.mode == "offline" or args.controller_backend != "python"):
        _prepare_native_core(args.mode)
    made = [p for p in (out, *out.parents) if not p.exists()]  # removed again if a run leaves nothing in them
    out.mkdir(parents=True, exist_ok=True)
    print(f"scenario {scenario.source}: {scenario.duration:g} s, {len(scenario.contacts)} contacts, effects "
          f"{scenario.effects_name}; mode {args.mode}; output {out}", flush=True)
    if external is not None:
        print(f"controller external: ROS domain {external.domain_id}; waiting up to {external.wait:g} s for its "
              "publishers on /arm/effort_cmd and /satellite/wrench_cmd", flush=True)
    if len(strategies) > 1:
        print(f"{len(strategies)} runs, {min(jobs, len(strategies))} at a time", flush=True)
    with sigterm_as_interrupt():  # `kill` (SIGTERM) stops the runs as Ctrl-C does: the bags are finalised
        results = run_strategies(scenario, strategies, out, mode=args.mode, jobs=jobs, progress=True, analyse=True,
                                 controller_backend=args.controller_backend, options=options)
    bags = results.bags
    interrupted = results.interrupted
    if interrupted:
        print(f"\ninterrupted: finalised bags: {', '.join(str(b) for b in bags.values()) or 'none'}", file=sys.stderr)
    for strategy, error in results.errors.items():
        print(f"error: {strategy}: {error}", file=sys.stderr)
    if not bags:
        for p in made:  # (nothing was run: no folder is left behind)
            if p.is_dir() and not any(p.iterdir()):
                p.rmdir()
        return 130 if interrupted else 1
    # side by side, each worker read its own bag; the rest (one after the other, an interrupted run) is read here
    from satellite_sim.bag.integrity import DamagedBagError

    try:
        summaries = {s: results.summaries[s] if s in results.summaries else
                     summarize_bag(b, scenario, allow_damaged=args.allow_damaged) for s, b in bags.items()}
        runs = [results.runs[s] if s in results.runs else load_run(b, name=s, allow_damaged=args.allow_damaged)
                for s, b in bags.items()]
    except DamagedBagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for strategy, summary in summaries.items():
        for damage in summary.get("damage", []):
            print(f"warning: {strategy}: damaged bag, read what is whole: {damage['text']}", file=sys.stderr)
    (out / "summary.json").write_text(json.dumps({"scenario": scenario.to_dict(), "mode": args.mode, "jobs": jobs,
                                                  "strategies": summaries}, indent=2))
    figures = draw_figures(runs, out)
    figures.append(draw_fuel(summaries, out))
    print(format_summary(summaries))
    if len(summaries) > 1:
        print(comparison_table(summaries))
    print(f"bags:     {', '.join(str(b) for b in bags.values())}")
    print(f"figures:  {', '.join(str(f) for f in figures)}")
    print(f"summary:  {out / 'summary.json'}")
    return 130 if interrupted else (1 if results.errors else 0)


def _external_controller(args: argparse.Namespace) -> Any:
    """``--controller external``'s :class:`~satellite_sim.run.options.ExternalController`, else None.

    ``ValueError`` (why) for an option that does not go with the controller chosen, or a bad domain or wait.
    """
    from satellite_sim.run.options import ExternalController

    if args.controller != "external":
        if args.domain_id is not None:
            raise ValueError("--domain-id is for --controller external (our controller's runs each reserve a "
                             "domain of their own)")
        return None
    clash = [opt for opt, given in (("--strategy", args.strategy is not None), ("--param", bool(args.param)),
                                    ("--mode offline", args.mode == "offline")) if given]
    if clash:
        raise ValueError(f"--controller external: {', '.join(clash)} is for our controller (the facility runs a "
                         "user's controller over ROS, in lockstep or real time)")
    if args.domain_id is not None:
        domain = args.domain_id
    else:
        text = os.environ.get("ROS_DOMAIN_ID", "").strip() or "0"
        try:
            domain = int(text)
        except ValueError:
            raise ValueError(f"ROS_DOMAIN_ID={text!r} is not an integer: give --domain-id") from None
    try:
        return ExternalController(domain, args.wait)
    except ValueError as exc:
        raise ValueError(f"--controller external: {exc}") from None


def _cmd_param(args: argparse.Namespace) -> int:
    from satellite_sim.run.param import run_param

    extra = [a for a in (getattr(args, "name", None), getattr(args, "value", None)) if a is not None]
    return run_param(args.verb, args.node, *extra, timeout=args.timeout)


def _add_param_parser(sub: Any) -> None:
    """``space-robot param VERB NODE ...``, one sub-parser per verb (as ``ros2 param``)."""
    p = sub.add_parser("param", help="list, get, set, describe or dump a running node's parameters (as `ros2 param`)")
    verbs = p.add_subparsers(dest="verb", required=True)
    for verb, what, args in (
        ("list", "print the node's parameter names", ()),
        ("get", "print a parameter's type and value", ("name",)),
        ("set", "set a parameter (VALUE read as YAML, typed as `ros2 param set` does)", ("name", "value")),
        ("describe", "print a parameter's type, description and constraints", ("name",)),
        ("dump", "print the node's parameters as a params file (YAML)", ()),
    ):
        v = verbs.add_parser(verb, help=what, description=what)
        v.add_argument("node", help="node name: controller_node, /controller_node or /namespace/node")
        for a in args:
            v.add_argument(a, help={"name": "parameter name", "value": "new value, e.g. 650.0, true, '[1.0, 2.0]'"}[a])
        v.add_argument("--timeout", type=float, default=5.0,
                       help="seconds to wait for the node's parameter service, and for each answer (default 5)")
    p.set_defaults(func=_cmd_param)


def strategy_set(text: str) -> list[str]:
    """``--strategy``: ``paper`` (momentum dumping, then CoM control), ``all`` or a comma list (ValueError: why)."""
    if text == "paper":
        return ["momentum_dumping", "com_control"]
    if text == "all":
        return list(STRATEGIES)
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in STRATEGIES]
    if unknown or not names:
        raise ValueError(f"--strategy {text!r}: {', '.join(unknown) or 'no strategy'} is not one of paper, all, "
                         f"{', '.join(STRATEGIES)} (or a comma list of those)")
    return list(dict.fromkeys(names))


def _add_compression_options(p: argparse.ArgumentParser) -> None:
    from satellite_sim.bag.compression import COMPRESSIONS, DEFAULT_COMPRESSION, DEFAULT_LEVEL, LEVELS

    p.add_argument("--compression", default=DEFAULT_COMPRESSION, choices=COMPRESSIONS,
                   help=f"the bags' MCAP chunk compression (default {DEFAULT_COMPRESSION}, as rosbag2's MCAP storage "
                        "compresses chunks)")
    p.add_argument("--compression-level", default=DEFAULT_LEVEL, choices=LEVELS,
                   help=f"MCAP's compression level (default {DEFAULT_LEVEL}); rosbag2's zstd_fast preset is "
                        "fastest, zstd_small slowest")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``space-robot``."""
    parser = argparse.ArgumentParser(prog="space-robot", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("model", help="print the robot model's summary")
    p.add_argument("--urdf", help="URDF file (default: the packaged config/robot.urdf)")
    p.add_argument("--joints", nargs="+", type=float, help="joint positions (rad), default: the home pose")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_model)
    p = sub.add_parser("experiment", help="run the paper's experiments, record bags, draw the figures")
    p.add_argument("--scenario", help="scenario YAML (default: config/scenarios/repeated_impulses.yaml)")
    p.add_argument("--strategy", default=None, metavar="STRATEGIES",
                   help=f"controller strategies: 'paper' (momentum_dumping then com_control, the default), 'all' "
                        f"({', '.join(STRATEGIES)}) or a comma list of them")
    p.add_argument("--controller", default="ours", choices=["ours", "external"],
                   help="ours (the default: the project's controller node, one run per strategy) or external: a "
                        "controller you start yourself in the ROS domain of --domain-id (docs/protocol.md); the "
                        "runner starts the facility and the recorder, one run into OUT/external/")
    p.add_argument("--domain-id", type=int, default=None, metavar="N",
                   help="--controller external: the ROS domain of your controller (default: ROS_DOMAIN_ID, else 0)")
    p.add_argument("--wait", type=float, default=60.0, metavar="S",
                   help="--controller external: wall seconds to wait for your controller's publishers on "
                        "/arm/effort_cmd and /satellite/wrench_cmd (default 60)")
    p.add_argument("--out", help="output folder (default: bags/<date-time>/)")
    p.add_argument("--mode", default="lockstep", choices=["lockstep", "realtime", "offline"],
                   help="the node suite in lockstep (default) or real time, or offline without ROS")
    p.add_argument("--jobs", type=int, default=None,
                   help="strategies run side by side, each in its own process (default: one per core; real "
                        "time: 1)")
    p.add_argument("--controller-backend", default="auto", choices=["python", "native", "auto"],
                   help="over ROS: the controller node's compute_backend (auto, the default: its C++ step where "
                        "the native core can be built; python: the reference)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="real time: the nodes' SCHED_FIFO priority, 1-99 (default 50 where the OS permits it, "
                        "else the default policy, with a warning); 0: the default policy")
    p.add_argument("--layout", default=None, choices=["composed", "split", "single"],
                   help="over ROS: the facility's satellite, arm and contact nodes in one process (composed, real "
                        "time's default), each in its own (split), or with the controller node in theirs (single, "
                        "lockstep's default)")
    _add_compression_options(p)
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="a controller parameter for every run (repeatable), over config/controller.yaml, typed as "
                        "`ros2 param set` types it (e.g. d_c=2160.0); recorded in the bags' custom_data")
    _add_allow_damaged(p)
    p.set_defaults(func=_cmd_experiment)
    p = sub.add_parser("campaign", help="a Monte-Carlo campaign of offline runs on Dask (config/campaigns/)")
    p.add_argument("campaign", help="campaign YAML (satellite_sim/campaign.py has the schema)")
    p.add_argument("--out", help="output folder (default: bags/campaign_<date-time>/); run again to resume it")
    p.add_argument("--workers", type=int, default=None, help="a local Dask cluster of N worker processes "
                   "(default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="submit to this Dask scheduler (tcp://host:port) "
                   "instead of a local cluster; its workers need this package installed")
    p.add_argument("--bags", action="store_true", help="keep every run's bag (under OUT/bags/)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="a controller parameter for every run (repeatable), over config/controller.yaml")
    p.set_defaults(func=_cmd_campaign)
    p = sub.add_parser("info", help="summarise a bag like `ros2 bag info`")
    p.add_argument("bag", help="bag folder (with metadata.yaml) or .mcap file")
    p.add_argument("--check", action="store_true",
                   help="also report gaps, rate drops, topics on another clock and the nodes' recorded faults "
                        "(exit 1 if any)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_info)
    p = sub.add_parser("reindex", help="rewrite a bag whose writer did not finish (like `ros2 bag reindex`)")
    p.add_argument("bag", help="bag folder (a killed bag has no custom data left to keep)")
    p.add_argument("--force", action="store_true",
                   help="also a finished bag (with metadata.yaml) that `info --check` finds damaged: rebuilt from "
                        "its whole chunks, the originals kept as *.damaged")
    p.set_defaults(func=_cmd_reindex)
    p = sub.add_parser("plot", help="draw the paper's figures from bags")
    p.add_argument("bags", nargs="+", help="bag folders, one per strategy (drawn side by side)")
    p.add_argument("--out", help="output folder (default: the folder that holds the first bag)")
    _add_allow_damaged(p)
    p.set_defaults(func=_cmd_plot)
    p = sub.add_parser("build-native", help="compile the native core into its cache (else done on first use)")
    p.add_argument("--verbose", action="store_true", help="print the compile command")
    p.set_defaults(func=_cmd_build_native)
    _add_param_parser(sub)
    return parser


def _add_allow_damaged(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-damaged", action="store_true",
                   help="read what is whole of a damaged bag (else refused, exit 1), saying what was lost (also in "
                        "summary.json)")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``space-robot`` console script."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
