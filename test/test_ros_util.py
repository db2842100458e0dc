"""The nodes' hot-path helpers of ``space_robot_control.ros_util``, in-process against real rclpy and Fast DDS.

:func:`context_ok` and :func:`raw_publisher` stand in for rclpy's ``Context.ok`` and ``Publisher.publish`` in the
loops that call them every step, so they must answer and deliver exactly as those do; :class:`LeanExecutor` caches
its entities (and their pointers) between waits, so an entity created later must still be served.
"""

from __future__ import annotations

import time

import pytest
import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64, Float64MultiArray

from space_robot_control.ros.executor import LeanExecutor, context_ok, raw_publisher

pytestmark = pytest.mark.ros

QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)


@pytest.fixture()
def context(ros_domain: int):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def test_context_ok_answers_as_rclpy_through_a_context_life(ros_domain: int):
    ctx = rclpy.Context()
    assert not context_ok(ctx) and not ctx.ok()  # not initialized
    rclpy.init(context=ctx, domain_id=ros_domain)
    assert context_ok(ctx) and ctx.ok()
    ctx.shutdown()
    assert not context_ok(ctx) and not ctx.ok()
    ctx.destroy()  # its handle is gone: not ok, and no error
    assert not context_ok(ctx)


@pytest.fixture()
def node_ex(context, request):
    """A node (named after the test) served by a LeanExecutor, destroyed after the test."""
    node = Node("test_" + request.node.name.removeprefix("test_")[:40], context=context)
    ex = LeanExecutor(context=context)
    ex.add_node(node)
    yield node, ex
    ex.shutdown()
    node.destroy_node()


def _spin(ex: LeanExecutor, done, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while not done() and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    return done()


def test_raw_publisher_delivers_the_bytes_publish_would(node_ex):
    node, ex = node_ex
    got: list[bytes] = []
    node.create_subscription(Float64MultiArray, "/test_raw", got.append, QOS, raw=True)
    pub = node.create_publisher(Float64MultiArray, "/test_raw", QOS)
    send = raw_publisher(pub)
    assert _spin(ex, lambda: pub.get_subscription_count() == 1)
    sent = [serialize_message(Float64MultiArray(data=[float(k), -0.5 * k])) for k in range(20)]
    for k, data in enumerate(sent):
        (send if k % 2 else pub.publish)(data)  # the two in turn: one stream, in order
    with pytest.raises(TypeError):
        send(Float64MultiArray(data=[1.0]))  # bytes only, as publish refuses what is neither its type nor bytes
    assert _spin(ex, lambda: len(got) >= len(sent))
    time.sleep(0.1)
    ex.spin_once(timeout_sec=0.0)
    assert got == sent  # every message, once, in order, byte for byte; the refused one never went out


def test_lean_executor_serves_entities_created_after_its_first_wait_and_stops_at_shutdown(node_ex, context):
    node, ex = node_ex
    first: list[float] = []
    later: list[float] = []
    node.create_subscription(Float64, "/test_first", lambda m: first.append(m.data), QOS)
    p1 = node.create_publisher(Float64, "/test_first", QOS)
    assert _spin(ex, lambda: p1.get_subscription_count() == 1)
    p1.publish(Float64(data=1.0))
    assert _spin(ex, lambda: first == [1.0])
    # created after the wait set was built: the executor must rebuild it (and its cached pointers)
    ticks: list[int] = []
    node.create_subscription(Float64, "/test_later", lambda m: later.append(m.data), QOS)
    node.create_timer(0.01, lambda: ticks.append(1))
    p2 = node.create_publisher(Float64, "/test_later", QOS)
    assert _spin(ex, lambda: p2.get_subscription_count() == 1)
    p2.publish(Float64(data=2.0))
    p1.publish(Float64(data=3.0))
    assert _spin(ex, lambda: later == [2.0] and first == [1.0, 3.0] and len(ticks) >= 3)
    context.shutdown()
    t0 = time.monotonic()
    assert ex.spin_once(timeout_sec=5.0) == 0  # a shut-down context: no wait, nothing run
    assert time.monotonic() - t0 < 1.0


def test_stamped_inbox_newest_by_counts_what_had_arrived_by_a_deadline():
    from space_robot_control.ros.executor import StampedInbox

    inbox = StampedInbox(maxlen=4)
    assert inbox.newest_by(10.0) == (None, None, float("-inf"))
    inbox.put(1, "a", received=1.0)
    inbox.put(2, "b", received=2.0)
    inbox.put(3, "c", received=5.0)  # the newest by stamp, but it came after the deadline below
    assert inbox.newest_by(3.0) == (2, "b", 2.0)
    assert inbox.newest_by(5.0) == (3, "c", 5.0)
    assert inbox.newest_by(0.5) == (None, None, float("-inf"))
    for k in range(4, 8):  # the oldest go past maxlen, their reception times with them
        inbox.put(k, str(k), received=float(k + 10))
    assert inbox.newest_by(3.0) == (None, None, float("-inf"))
    assert inbox.newest_by(15.5) == (5, "5", 15.0)
    assert inbox.take(6) == "6"  # taken, and the older ones dropped (a late reply to a past step is useless)
    assert inbox.newest_by(16.5) == (None, None, float("-inf")) and inbox.newest_by(17.0) == (7, "7", 17.0)


def test_received_at_is_when_dds_received_a_message_not_when_the_loop_took_it(node_ex):
    from satellite_sim.node_common import received_at

    node, ex = node_ex
    got: list[float] = []
    node.create_subscription(Float64, "/recv_time", lambda msg, info: got.append(received_at(info)), QOS)
    pub = node.create_publisher(Float64, "/recv_time", QOS)
    deadline = time.monotonic() + 10.0
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    sent = time.monotonic()
    pub.publish(Float64(data=1.0))
    time.sleep(0.2)  # the loop busy elsewhere: the message waits in the reader
    ex.spin_once(timeout_sec=0.0)
    taken = time.monotonic()
    assert len(got) == 1
    # within a few ms of the publication (the monotonic and system clocks read apart: tens of us), long before
    # the loop took it
    assert sent - 0.005 <= got[0] <= sent + 0.05 < taken - 0.1, (sent, got[0], taken)
