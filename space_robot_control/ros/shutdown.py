"""Starting and stopping a node: :func:`run_node`, the ``main()`` wrapper of every node.

It builds a node, spins it and shuts down cleanly on SIGINT/SIGTERM, with everything it published delivered to its
reliable readers first.
"""

from __future__ import annotations

import gc
import itertools
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from space_robot_control import collector
from space_robot_control.ros.diagnostics import Diagnostics
from space_robot_control.ros.executor import LeanExecutor

# --------------------------------------------------------------------------------------------------------------
# main() wrapper
# --------------------------------------------------------------------------------------------------------------


class StopSignals:
    """SIGINT and SIGTERM handled by the process itself (start rclpy with ``SignalHandlerOptions.NO``).

    A context manager: inside, each signal is appended to :attr:`received` and ``action(count)`` is called with
    the number received so far (in the main thread, between two Python steps); on exit the previous handlers are
    restored. Used by :func:`run_node` (flush, then shut down) and the recorder (drain, then close the bag).
    """

    def __init__(self, action: Callable[[int], None] | None = None) -> None:
        self.received: list[int] = []
        self._action = action
        self._old: dict[int, Any] = {}

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.received.append(signum)
        if self._action is not None:
            self._action(len(self.received))

    def __enter__(self) -> StopSignals:
        self._old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


FLUSH_TIMEOUT = 5.0
"""On SIGINT/SIGTERM: longest wait (s, all publishers together) for the reliable readers to acknowledge.

A reader acknowledges in reply to the writer's heartbeats: every 100 ms with the project's Fast DDS profile
(``config/fastdds.xml``; the wait takes about 0.07 s), every 3 s with Fast DDS's default (2.4 s). A reader that
could not take a sample when it came (it was frozen, or its queue was full) gets it again after such a heartbeat
too: the wait covers the default as well."""


def flush_publishers(node: Node, timeout: float = FLUSH_TIMEOUT,
                     cancelled: Callable[[], bool] | None = None,
                     waiting: Callable[[str, float], None] | None = None, notice_after: float = 0.5) -> list[str]:
    """Wait until every reliable reader acknowledged what ``node`` published (at most ``timeout`` s in all).

    A reliable writer keeps each sample until its readers have it; a process that exits first takes the samples
    still in flight with it. The recorder, a few ms behind on a loaded machine, would miss the last messages of
    a run (seen: the last 40 joint states of a lockstep run). Waits in slices of at most 50 ms and gives up as
    soon as ``cancelled()`` is true (a second signal). ``waiting(topic, seconds_left)`` is called once, when the
    wait has lasted ``notice_after`` s (long enough to be noticed). Returns the topics not confirmed: the one
    whose wait timed out or was cancelled and those not waited for after it (empty: every reader acknowledged
    everything).
    """
    from rclpy.duration import Duration

    deadline = time.monotonic() + timeout
    pubs = list(node.publishers)
    for i, pub in enumerate(pubs):
        while True:
            if cancelled is not None and cancelled():
                return [p.topic_name for p in pubs[i:]]
            left = deadline - time.monotonic()
            try:
                if pub.wait_for_all_acked(Duration(nanoseconds=int(max(0.0, min(left, 0.05)) * 1e9))):
                    break
            except Exception:  # noqa: BLE001 - a publisher destroyed or a context gone: nothing left to wait for
                return [p.topic_name for p in pubs[i:]]
            if left <= 0.05:
                return [p.topic_name for p in pubs[i:]]
            if waiting is not None and timeout - left >= notice_after:
                waiting(pub.topic_name, left)
                waiting = None
    return []


class StepGuard:
    """A stop signal that comes while a step's messages go out is handled once they all have gone.

    ``with node.step_guard: pub_a.publish(...); pub_b.publish(...)``: :func:`run_node`'s stop handler, which runs
    between two Python steps of the main thread, anywhere, defers itself to the end of the block. Else a stop
    could fall between two messages of one step that other nodes wait for together (the arm's coupling sample
    and its joint state at a satellite tick: the satellite would make the odometry of a step whose joint state
    never came, and count the controller's missing answer as a miss). Only for blocks that do not wait.
    """

    def __init__(self) -> None:
        self.depth = 0  # nested blocks: the outermost one's end runs the deferred stop
        self.deferred: Callable[[], None] | None = None

    @property
    def active(self) -> bool:
        """Inside a block."""
        return self.depth > 0

    def __enter__(self) -> StepGuard:
        self.depth += 1
        return self

    def __exit__(self, *exc: object) -> None:
        self.depth -= 1  # first: at depth 0 a signal from here on is handled at once, not deferred
        if self.depth == 0:
            deferred, self.deferred = self.deferred, None
            if deferred is not None:
                deferred()


PARENT_ENV = "SPACE_ROBOT_DIE_WITH_PARENT"
"""Set by a runner (``satellite_sim.run.suite``) to its pid in its nodes' environment: see :func:`die_with_parent`."""


def die_with_parent(parent: int | None = None) -> None:
    """SIGTERM this process when its parent dies, if :data:`PARENT_ENV` (or ``parent``) names the parent (Linux).

    A runner killed outright (SIGKILL, the OOM killer) cannot stop its nodes; without this they went on forever
    (a lockstep arm has no end of its own: two orphaned suites were seen running 14 minutes later, at full CPU, and
    one's recorder took the traffic of a new suite that drew the same ROS domain). SIGTERM stops a node as Ctrl-C
    does: the recorder finalises its bag. ``prctl(PR_SET_PDEATHSIG)``, then a check that the parent is still the
    one named (it may have died before the call). Nodes started by hand do not have the variable.
    """
    want = str(parent) if parent is not None else os.environ.get(PARENT_ENV, "")
    if not want.isdigit() or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != int(want):
        os.kill(os.getpid(), signal.SIGTERM)


def init_ros(args: list[str], who: str) -> bool:
    """``rclpy.init`` for a node's process (rclpy's signal handlers off); False if it cannot start.

    Then it has said why on stderr, instead of a traceback: a ``--params-file`` that does not exist, or rcl's own
    reason (e.g. a params file it cannot parse).
    """
    from rclpy.signals import SignalHandlerOptions

    die_with_parent()
    for flag, value in itertools.pairwise(args):
        if flag == "--params-file" and not Path(value).is_file():
            print(f"{who}: cannot start: params file {value}: no such file", file=sys.stderr, flush=True)
            return False
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - rclpy raises RCLError and others; each means "cannot start"
        print(f"{who}: cannot start: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}",
              file=sys.stderr, flush=True)
        return False
    return True


def run_node(node_cls: Callable[..., Any], args: list[str] | None = None, name: str | None = None) -> int:
    """Build ``node_cls()``, spin it, and shut down cleanly on SIGINT/SIGTERM; return the exit code.

    ``node_cls()`` may also build several nodes of one process (a composition: an object with ``run()``, its
    nodes in ``nodes`` and ``close()``): each of them reports and flushes as a node alone does. ``name``: the
    process's name in messages (default ``node_cls.__name__``).

    The start-up objects are frozen out of the garbage collector (``gc.freeze``) before the node runs; a node
    whose ``realtime`` attribute is true runs with the automatic collection off (:mod:`space_robot_control.collector`).
    A node may define ``run()`` (its own loop, e.g. the lockstep loop; it must return when ``rclpy.ok()`` is
    false); otherwise it is spun with a :class:`LeanExecutor`. A ``ValueError`` from the constructor (refused
    parameters) is printed as ``<node>: refused: <reason>`` on stderr and gives exit code 2.

    SIGINT/SIGTERM: this function's own handlers (rclpy's are off; inside a node's :class:`StepGuard` block the
    first signal is handled at the block's end), which first publish what a node holds back for its next step
    (its ``publish_pending()``, if it has one) and the node's final ``/diagnostics`` status (its totals,
    ``final: true``; for a node with a :class:`Diagnostics` as ``diag``), then let the reliable readers
    acknowledge what the node published (:func:`flush_publishers`, at most :data:`FLUSH_TIMEOUT` s, logged once
    the wait is noticeable; a second signal cuts it short within 50 ms),
    then have a thread shut the context down, which ends the node's loop.
    The handler runs in the main thread between two of its Python steps, within a wait of the executor (at most
    its housekeeping period), so the node publishes nothing more while it waits.
    """
    from space_robot_control.ros.dds_profile import use_dds_profile

    use_dds_profile()  # config/fastdds.xml: a stop's wait for acknowledgements takes 0.07 s, not 2.4 s
    who = name or getattr(node_cls, "__name__", "node")
    if not init_ros(list(args if args is not None else sys.argv), who):
        return 2
    node: Any = None
    shutter: list[threading.Thread] = []

    def on_signal(count: int) -> None:
        guard = getattr(node, "step_guard", None)
        if isinstance(guard, StepGuard):
            if count == 1 and guard.active:
                guard.deferred = lambda: on_signal(count)  # after the step's last message (see StepGuard)
                return
            guard.deferred = None  # a second signal: stop at once (no final report and no wait, as documented)
        members = list(getattr(node, "nodes", [node])) if node is not None else []
        if count == 1:
            for member in members:
                pending = getattr(member, "publish_pending", None)  # messages a node holds back for its next step
                if callable(pending):
                    try:
                        pending()
                    except Exception as exc:  # noqa: BLE001 - stopping must not fail on a record
                        member.get_logger().warning(f"held-back messages not published: {exc!r}")
                diag = getattr(member, "diag", None)
                if isinstance(diag, Diagnostics):
                    try:  # the node's totals, before the flush (so the readers get them too)
                        diag.publish(final=True)
                    except Exception as exc:  # noqa: BLE001 - stopping must not fail on a report
                        member.get_logger().warning(f"final diagnostics not published: {exc!r}")
            for member in members:
                log = member.get_logger()

                def waiting(topic: str, seconds: float, log: Any = log) -> None:
                    log.info(f"stopping: waiting up to {seconds:.1f} s more for the reliable readers of {topic} (and "
                             "of the node's other topics) to acknowledge; a second Ctrl-C (SIGINT/SIGTERM) stops at "
                             "once")

                left = flush_publishers(member, cancelled=lambda: len(stops.received) > 1, waiting=waiting)
                if left:
                    log.warning(f"stopping with samples not acknowledged by every reliable reader of {left}")
        # Not rclpy.try_shutdown() here: this handler runs between two Python steps of the main thread, which may
        # be inside Context.ok() holding the context's lock that try_shutdown takes (seen: the node hung for
        # good). A thread takes the lock once the interrupted call has let it go, and shuts the context down.
        # Usually the lock is free and the thread is done at once: waiting for it (briefly, since it may need the
        # lock the interrupted call holds) keeps the loop from running another step after the flush.
        if not shutter:
            shutter.append(threading.Thread(target=rclpy.try_shutdown, name="stop_signal_shutdown", daemon=True))
            shutter[0].start()
            shutter[0].join(timeout=0.1)

    with StopSignals(on_signal) as stops:
        code = 0
        try:
            try:
                node = node_cls()
            except ValueError as exc:
                print(f"{who}: refused: {exc}", file=sys.stderr, flush=True)
                return 2
            # what start-up made (modules, models, message types: most of the heap) goes out of the collector's
            # reach: a full collection in a 1 kHz loop then scans the objects made since, not all of them
            gc.freeze()
            if getattr(node, "realtime", False):  # a real-time loop: no collection in it (collector.py)
                collector.pause()
            runner = getattr(node, "run", None)
            if callable(runner):
                runner()
            else:
                executor = LeanExecutor(context=node.context)
                executor.add_node(node)
                executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            if rclpy.ok():
                raise
            # SIGINT/SIGTERM shut the context down under a running loop (e.g. mid-publish): a clean stop
        finally:
            if shutter:
                shutter[0].join(timeout=FLUSH_TIMEOUT)
            if node is not None:
                try:
                    closer = getattr(node, "close", None)
                    if callable(closer):
                        closer()
                    destroy = getattr(node, "destroy_node", None)
                    if callable(destroy):
                        destroy()
                except Exception:  # noqa: BLE001 - best effort at shutdown
                    pass
            rclpy.try_shutdown()
    return code


def ignore_sigpipe() -> None:
    """Restore the default SIGPIPE action (so a closed stdout pipe ends a node quietly)."""
    if hasattr(signal, "SIGPIPE"):
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
