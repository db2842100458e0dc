"""Spinning a node with few wake-ups, and publishing pre-serialized bytes, on the nodes' hot paths.

:class:`LeanExecutor` is an executor without rclpy's per-wait Python (it keeps its entities' handles and pointers);
:func:`raw_publisher` and :func:`context_ok` are the C calls that ``Publisher.publish`` and ``Context.ok`` wrap,
without their Python guard (half of a publish, ``bench/dds.py --wrappers``): for nodes that publish and destroy
their publishers on one thread. :class:`StampedInbox` holds stamped commands until the step they are for.
:func:`drain`, :func:`take_queued` and :func:`drain_until_quiet` take what is queued without waiting for more.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from typing import Any

from rclpy.exceptions import InvalidHandle
from rclpy.node import Node

# --------------------------------------------------------------------------------------------------------------
# A lean single-threaded executor
# --------------------------------------------------------------------------------------------------------------


class LeanExecutor:
    """A single-threaded executor for the project's nodes: one wait, then EVERY ready callback, no Tasks.

    Why: rclpy's ``SingleThreadedExecutor.spin_once`` rebuilds its wait set from every entity of the node (each
    subscription, timer, parameter service and QoS event handler, each entered as a context manager) for every
    callback it runs, wraps the callback in a Task/coroutine, and triggers its own guard condition twice per
    callback, which makes the next wait return at once and rebuild again. With ~30 entities per node that is
    about 0.1-0.3 ms of Python per message, the dominant cost of a lockstep step (bench/lockstep.py). rclpy 7.1.6's
    ``EventsExecutor`` is no way out: its ``spin_once`` raises ``SystemError``.

    This executor caches the entity lists (rebuilt only after ``wake()``, which rclpy's Node calls whenever an
    entity is created or destroyed), waits once on a reused ``rcl`` wait set, then takes and runs everything that
    is ready: a message of each ready subscription, timers, guard conditions, and, at least every
    ``housekeeping_period`` s, the services (the parameter services keep working) and waitables (QoS event
    handlers). Callbacks are called directly; a callback that returns a coroutine is run to completion (it may
    not await anything pending).

    Supported: subscriptions, timers, services, guard conditions, waitables (not service clients: the project's
    nodes have none; a node with one is refused). Single-threaded only: entities must be created and destroyed
    from the thread that spins. Callback groups are ignored (everything runs in this one thread, in turn).
    The interface used by the nodes matches rclpy's executors: ``add_node``, ``remove_node``, ``spin_once``,
    ``spin``, ``wake``, ``shutdown``, ``context``.
    """

    def __init__(self, context: Any = None, housekeeping_period: float = 0.05) -> None:
        from rclpy.guard_condition import GuardCondition
        from rclpy.impl.implementation_singleton import rclpy_implementation
        from rclpy.signals import SignalHandlerGuardCondition
        from rclpy.utilities import get_default_context

        self._rclpy = rclpy_implementation
        self._context = context if context is not None else get_default_context()
        self._nodes: list[Node] = []
        self._guard = GuardCondition(None, None, context=self._context)
        self._sigint_gc = SignalHandlerGuardCondition(self._context)
        self._context.on_shutdown(self.wake)
        self.housekeeping_period = housekeeping_period
        self._next_house = -math.inf
        self._dirty = True
        self._is_shutdown = False
        self._wait_set: Any = None
        self._subs: list[Any] = []
        self._timers: list[Any] = []
        self._services: list[Any] = []
        self._guards: list[Any] = []
        self._waitables: list[Any] = []

    @property
    def context(self) -> Any:
        """The rclpy Context of this executor."""
        return self._context

    def add_node(self, node: Node) -> bool:
        """Serve ``node``'s callbacks from this executor (``True`` if it was not served yet)."""
        if node in self._nodes:
            return False
        self._nodes.append(node)
        node.executor = self  # rclpy's Node calls wake() when its entities change
        self.wake()
        return True

    def remove_node(self, node: Node) -> None:
        """Stop serving ``node``."""
        if node in self._nodes:
            self._nodes.remove(node)
            self.wake()

    def get_nodes(self) -> list[Node]:
        """The nodes served."""
        return list(self._nodes)

    def wake(self) -> None:
        """Entities changed (or shutdown): rebuild the wait set before the next wait, and end the current one."""
        self._dirty = True
        guard = self._guard
        if guard is not None:
            try:
                guard.trigger()
            except Exception:  # noqa: BLE001 - destroyed at shutdown
                pass

    def _rebuild(self) -> None:
        subs, timers, services, guards, waitables = [], [], [], [], []
        for node in self._nodes:
            if next(iter(node.clients), None) is not None:
                raise RuntimeError(f"LeanExecutor does not serve service clients (node {node.get_name()})")
            # (handle, entity, pointer): the pointers are what a wait reports ready (each .pointer is a C call)
            subs += [(s.handle, s, s.handle.pointer) for s in node.subscriptions]
            timers += [(t.handle, t, t.handle.pointer) for t in node.timers]
            services += [(s.handle, s, s.handle.pointer) for s in node.services]
            guards += [(g.handle, g, g.handle.pointer) for g in node.guards]
            waitables += list(node.waitables)
        n_events = 0
        n_subs, n_guards, n_timers, n_services = len(subs), len(guards) + 2, len(timers), len(services)
        for w in waitables:
            k = w.get_num_entities()
            n_subs += k.num_subscriptions
            n_guards += k.num_guard_conditions
            n_timers += k.num_timers
            n_services += k.num_services
            n_events += k.num_events
        self._subs, self._timers, self._services, self._guards, self._waitables = (
            subs, timers, services, guards, waitables)
        self._own_guards = (self._guard.handle, self._sigint_gc.handle)
        self._wait_set = self._rclpy.WaitSet(n_subs, n_guards, n_timers, 0, n_services, n_events,
                                             self._context.handle)
        self._dirty = False

    def spin_once(self, timeout_sec: float | None = None) -> int:
        """Wait up to ``timeout_sec`` (``None``: forever; 0: do not block), run all ready callbacks; return how many.

        Subscriptions, timers and guard conditions are in every wait. The housekeeping entities (parameter
        services, QoS event handlers) are in a wait at least every ``housekeeping_period`` s (the wait is cut
        short to that): a parameter request or an incompatible-QoS warning is served within that period, and a
        1 kHz loop does not pay for ~20 rarely ready entities in every wait.
        """
        if self._is_shutdown or not context_ok(self._context):
            return 0
        if self._dirty:
            self._rebuild()
        ws = self._wait_set
        ws.clear_entities()
        for h, _, _ in self._subs:
            ws.add_subscription(h)
        for h in self._own_guards:
            ws.add_guard_condition(h)
        for h, _, _ in self._guards:
            ws.add_guard_condition(h)
        for h, _, _ in self._timers:
            ws.add_timer(h)
        now = time.monotonic()
        house = now >= self._next_house
        if house:
            self._next_house = now + self.housekeeping_period
            for h, _, _ in self._services:
                ws.add_service(h)
            for w in self._waitables:
                w.add_to_wait_set(ws)
            timeout_ns = -1 if timeout_sec is None else max(0, int(timeout_sec * 1e9))
        else:
            left = self._next_house - now
            timeout_ns = int(1e9 * (left if timeout_sec is None or timeout_sec > left else max(0.0, timeout_sec)))
        ws.wait(timeout_ns)
        if not context_ok(self._context):
            return 0
        ran = 0
        subs_ready = ws.get_ready_entities("subscription")
        if subs_ready:
            for h, sub, ptr in self._subs:
                if ptr in subs_ready:
                    # one message per ready subscription and wait (as rclpy): a queue that holds more keeps the
                    # subscription ready, so the next wait returns at once
                    taken = h.take_message(sub.msg_type, sub.raw)
                    if taken is None:
                        continue
                    cb = sub.callback
                    _finish(cb(taken[0]) if sub._callback_type is sub.CallbackType.MessageOnly else cb(*taken))
                    ran += 1
                    if self._dirty:  # a callback created or destroyed entities: stop, rebuild next time
                        return ran
        if self._timers:
            timers_ready = ws.get_ready_entities("timer")
            for h, tmr, ptr in self._timers:
                if ptr in timers_ready and h.is_timer_ready():
                    h.call_timer()
                    _finish(tmr.callback())
                    ran += 1
                    if self._dirty:
                        return ran
        if self._guards:
            guards_ready = ws.get_ready_entities("guard_condition")
            for _, gc, ptr in self._guards:
                if ptr in guards_ready and gc.callback is not None:
                    _finish(gc.callback())
                    ran += 1
                    if self._dirty:
                        return ran
        if house:
            services_ready = ws.get_ready_entities("service") if self._services else ()
            for h, srv, ptr in self._services:
                if ptr in services_ready:
                    request, header = h.service_take_request(srv.srv_type.Request)
                    if header is None:
                        continue
                    response = _finish(srv.callback(request, srv.srv_type.Response()))
                    srv.send_response(response, header)
                    ran += 1
                    if self._dirty:
                        return ran
            for w in self._waitables:
                if w.is_ready(ws):
                    _finish(w.execute(w.take_data()))
                    ran += 1
                    if self._dirty:
                        return ran
        return ran

    def spin(self) -> None:
        """Spin until the context is shut down (or :meth:`shutdown`)."""
        while not self._is_shutdown and context_ok(self._context):
            self.spin_once(0.5)

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        """Stop serving and release the guard conditions."""
        self._is_shutdown = True
        for node in list(self._nodes):
            self.remove_node(node)
        for attr in ("_guard", "_sigint_gc"):
            gc = getattr(self, attr)
            if gc is not None:
                try:
                    gc.destroy()
                except Exception:  # noqa: BLE001 - already gone at shutdown
                    pass
                setattr(self, attr, None)
        return True


def _finish(result: Any) -> Any:
    """The value of a callback: a coroutine is run to completion (it must not wait for anything)."""
    send = getattr(result, "send", None)
    if send is None or not hasattr(result, "__await__"):
        return result
    try:
        send(None)
    except StopIteration as stop:
        return stop.value
    result.close()
    raise RuntimeError("LeanExecutor: a coroutine callback awaited something pending (not supported)")


# --------------------------------------------------------------------------------------------------------------
# Lockstep helpers
# --------------------------------------------------------------------------------------------------------------


def context_ok(context: Any) -> bool:
    """``context.ok()`` (not shut down) from the C context itself, for loops that ask it every step.

    rclpy's ``Context.ok`` takes a Python lock and enters the handle as a context manager around the same C call,
    about four times the cost of the call alone. A context that was never initialized, or whose handle is
    destroyed, is not ok.
    """
    handle = context.handle
    if handle is None:
        return False
    try:
        return handle.ok()
    except InvalidHandle:
        return False


def raw_publisher(publisher: Any) -> Callable[[bytes], None]:
    """The C-level publish of ``publisher`` for pre-serialized CDR ``bytes`` (a node's hot path).

    It is what rclpy's ``Publisher.publish`` calls for bytes, without that method's Python around it: a
    ``with`` on the publisher's handle (which keeps another thread from destroying it mid-publish) and two type
    checks. The ``with`` alone is about half of a publish with nobody matched. The nodes that use this publish
    from one thread and destroy their publishers on that thread only.
    Anything but ``bytes`` raises ``TypeError``, as ``publish`` does.
    """
    return publisher.handle.publish_raw


class StampedInbox:
    """Messages keyed by their stamp (integer ns), for the lockstep protocol (match a reply to a state).

    ``put`` stores a value under its stamp (keeping at most ``maxlen``, dropping the oldest); ``take(t)``
    returns and removes the value stamped exactly ``t`` and discards every older one (a late reply to a past
    step is useless); ``latest`` is the newest value by stamp (real-time mode: latest-value input).
    """

    def __init__(self, maxlen: int = 256) -> None:
        self._items: dict[int, tuple[Any, float]] = {}  # stamp -> (value, when it was received: time.monotonic())
        self._maxlen = maxlen
        self.latest_ns: int | None = None
        self.latest_value: Any = None
        self.latest_wall: float = -math.inf

    def put(self, stamp_ns: int, value: Any, received: float | None = None) -> None:
        """Store ``value`` under ``stamp_ns`` (a duplicate stamp replaces the older value).

        ``received``: when it arrived (``time.monotonic()``; default now), for :meth:`newest_by`.
        """
        wall = time.monotonic() if received is None else received
        self._items[stamp_ns] = (value, wall)
        if len(self._items) > self._maxlen:
            del self._items[min(self._items)]
        if self.latest_ns is None or stamp_ns >= self.latest_ns:
            self.latest_ns, self.latest_value, self.latest_wall = stamp_ns, value, wall

    def newest_by(self, wall: float) -> tuple[int | None, Any, float]:
        """``(stamp, value, received)`` of the newest value (by stamp) that had arrived by ``wall`` (monotonic s).

        ``(None, None, -inf)`` if none had. The values are kept (real time reads the newest without taking it).
        """
        if self.latest_ns is not None and self.latest_wall <= wall and self.latest_ns in self._items:
            return self.latest_ns, self.latest_value, self.latest_wall
        for stamp in sorted(self._items, reverse=True):
            value, received = self._items[stamp]
            if received <= wall:
                return stamp, value, received
        return None, None, -math.inf

    def has(self, stamp_ns: int) -> bool:
        """Whether a value stamped ``stamp_ns`` is waiting."""
        return stamp_ns in self._items

    def take(self, stamp_ns: int) -> Any:
        """Remove and return the value stamped ``stamp_ns`` (``None`` if absent); drop all older values."""
        item = self._items.pop(stamp_ns, None)
        for k in [k for k in self._items if k < stamp_ns]:
            del self._items[k]
        return None if item is None else item[0]

    def pop_until(self, stamp_ns: int) -> list[tuple[int, Any]]:
        """Remove and return every ``(stamp, value)`` stamped ``<= stamp_ns``, oldest first."""
        keys = sorted(k for k in self._items if k <= stamp_ns)
        return [(k, self._items.pop(k)[0]) for k in keys]

    def clear(self) -> None:
        """Forget everything."""
        self._items.clear()
        self.latest_ns, self.latest_value, self.latest_wall = None, None, -math.inf


def drain(executor: Any, progress: Callable[[], int] | None = None, max_callbacks: int = 1000) -> int:
    """Run the callbacks that are ready now, without blocking; return how many made ``progress``.

    ``progress()`` is a counter the node's callbacks increment (e.g. messages received); None: every callback
    counts (a :class:`LeanExecutor`'s ``spin_once`` returns how many ran). rclpy's ``spin_once`` runs at most one
    callback, so this loops until a non-blocking ``spin_once`` ran nothing that counted. A loop that is behind its
    schedule must still take its messages (a zero ``spin_until`` timeout would not).
    """
    if progress is None:
        ran = 0
        for _ in range(max_callbacks):
            n = executor.spin_once(timeout_sec=0.0)
            if not n:
                break
            ran += n
        return ran
    start = progress()
    for _ in range(max_callbacks):
        before = progress()
        executor.spin_once(timeout_sec=0.0)
        if progress() == before:
            break
    return progress() - start


def take_queued(subscriptions: Iterable[Any], limit: int) -> int:
    """Take every message queued now in raw subscriptions, without a wait, and run their callbacks; return how many.

    Each subscription (``raw=True``, callback ``(data, info)``) is emptied in turn by plain takes (``limit`` at
    most), so a batch costs one take per message and one empty take per subscription. :func:`drain` costs a whole
    executor wait per round, and a round takes one message per ready subscription.
    """
    n = 0
    for sub in subscriptions:
        handle, cls, callback = sub.handle, sub.msg_type, sub.callback
        with handle:
            for _ in range(limit):
                taken = handle.take_message(cls, True)
                if taken is None:
                    break
                callback(*taken)
                n += 1
    return n


def drain_until_quiet(executor: Any, context: Any, progress: Callable[[], int], quiet: float, longest: float,
                      stop_now: Callable[[], bool] | None = None) -> None:
    """Spin until ``progress()`` (a count of messages taken) did not change for ``quiet`` s, at most ``longest`` s.

    For a node that stops: it takes what is still queued in the middleware. ``stop_now()`` true, or ``context``
    shut down, ends it at once.
    """
    start = last_change = time.monotonic()
    last_n = progress()
    while context_ok(context) and not (stop_now and stop_now()):
        executor.spin_once(timeout_sec=min(0.05, max(quiet, 0.001)))
        now = time.monotonic()
        if progress() != last_n:
            last_n, last_change = progress(), now
        elif now - last_change >= quiet or now - start >= longest:
            break


def spin_until(executor: Any, done: Callable[[], bool], timeout: float) -> bool:
    """Spin ``executor`` until ``done()`` is true or ``timeout`` wall seconds passed; return ``done()``.

    ``done`` is checked before the first wait, so a reply that already arrived costs nothing.
    """
    if done():
        return True
    deadline = time.monotonic() + timeout
    while context_ok(executor.context):
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return done()
        executor.spin_once(timeout_sec=remaining)
        if done():
            return True
    return done()
