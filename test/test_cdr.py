"""The fast CDR encoders give the bytes of rclpy's serialize_message.

rmw_fastrtps leaves the alignment padding bytes uninitialised (they hold whatever was in its buffer), so the
comparison is: same length, and the bytes deserialise to a message equal to the original field by field. Our
encoders write zero padding, so their output is deterministic.
"""

from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import PointStamped, PoseStamped, Vector3Stamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from satellite_sim import cdr

NAMES = [f"lwr_joint_{i}" for i in range(1, 8)]


def same(data: bytes, msg) -> bool:
    reference = serialize_message(msg)
    return len(data) == len(reference) and deserialize_message(data, type(msg)) == msg


@pytest.mark.parametrize("frame", ["world", "base_link", "", "ee"])
def test_stamped_doubles(frame, rng):
    v = rng.normal(size=7).tolist()
    m = PointStamped()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = 12, 345000000, frame
    m.point.x, m.point.y, m.point.z = v[:3]
    assert same(cdr.stamped_doubles_encoder(frame, 3).encode(12, 345000000, *v[:3]), m)
    m = Vector3Stamped()
    m.header.frame_id = frame
    m.vector.x, m.vector.y, m.vector.z = v[:3]
    assert same(cdr.stamped_doubles_encoder(frame, 3).encode(0, 0, *v[:3]), m)
    m = WrenchStamped()
    m.header.stamp.sec, m.header.frame_id = 7, frame
    m.wrench.force.x, m.wrench.force.y, m.wrench.force.z = v[:3]
    m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z = v[3:6]
    assert same(cdr.stamped_doubles_encoder(frame, 6).encode(7, 0, *v[:6]), m)
    m = PoseStamped()
    m.header.stamp.nanosec, m.header.frame_id = 1000, frame
    p, o = m.pose.position, m.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = v
    assert same(cdr.stamped_doubles_encoder(frame, 7).encode(0, 1000, *v), m)


def test_float64_and_clock():
    assert same(cdr.float64_encoder().encode(0.25), Float64(data=0.25))
    c = Clock()
    c.clock.sec, c.clock.nanosec = 250, 999000000
    assert same(cdr.clock_encoder().encode(250, 999000000), c)


def test_odometry(rng):
    v = rng.normal(size=85).tolist()
    m = Odometry()
    m.header.stamp.sec, m.header.frame_id, m.child_frame_id = 3, "world", "base_link"
    p, o = m.pose.pose.position, m.pose.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = v[:7]
    m.pose.covariance = np.array(v[7:43])
    tw = m.twist.twist
    tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z = v[43:49]
    m.twist.covariance = np.array(v[49:85])
    assert same(cdr.odometry_encoder("world", "base_link").encode(3, 0, *v), m)


@pytest.mark.parametrize("lengths", [(7, 7, 7), (7, 0, 0), (1, 0, 0), (0, 0, 0), (7, 7, 0)])
def test_joint_state(lengths, rng):
    n_p, n_v, n_e = lengths
    pos, vel, eff = (rng.normal(size=n).tolist() for n in lengths)
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = 1, 2
    m.name = NAMES
    m.position, m.velocity, m.effort = pos, vel, eff
    enc = cdr.joint_state_encoder("", NAMES, n_p, n_v, n_e)
    assert same(enc.encode(1, 2, *pos, *vel, *eff), m)


def test_unverified_joint_state_layout_is_refused():
    with pytest.raises(ValueError, match="not supported"):
        cdr.joint_state_encoder("", NAMES, 0, 0, 7)


def test_wrong_number_of_values():
    with pytest.raises(ValueError, match="expected 5 values"):
        cdr.stamped_doubles_encoder("world", 3).encode(1.0)


def test_decoders_read_what_rclpy_wrote(rng):
    v = rng.normal(size=85).tolist()
    m = Odometry()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, m.child_frame_id = 3, 7, "world", "base_link"
    p, o = m.pose.pose.position, m.pose.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = v[:7]
    stamp, values = cdr.stamped_doubles_decoder(7, skip_strings=1)(serialize_message(m))
    assert stamp == 3_000_000_007 and values == tuple(v[:7])
    w = WrenchStamped()
    w.header.stamp.sec, w.header.frame_id = 2, "base_link"
    w.wrench.force.x, w.wrench.torque.z = 1.5, -2.5
    stamp, values = cdr.stamped_doubles_decoder(6)(serialize_message(w))
    assert stamp == 2_000_000_000 and values == (1.5, 0.0, 0.0, 0.0, 0.0, -2.5)
    assert cdr.float64_decoder(serialize_message(Float64(data=0.125))) == 0.125
    with pytest.raises(ValueError, match="too short"):
        cdr.stamped_doubles_decoder(3)(b"\x00\x01\x00\x00\x01\x00")
