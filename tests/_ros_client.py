"""A rospy client for tests/test_ros.py, run in its own process (so the test process never
imports rospy): sends malformed messages to a running planner node, then prints the node's
status (its ~get_status service) as one JSON line.

Usage: python tests/_ros_client.py malformed NODE | status NODE
"""

from __future__ import annotations

import json
import sys
import time

from offripp.deploy import ros  # noqa: F401  (makes Debian's rospy importable)

import rospy  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from sensor_msgs.msg import Illuminance  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402


def status(node: str) -> dict:
    rospy.wait_for_service(f"{node}/get_status", timeout=60)
    return json.loads(rospy.ServiceProxy(f"{node}/get_status", Trigger)().message)


def odometry(x: float, y: float, age: float = 0.0, stamp: rospy.Time | None = None) -> Odometry:
    message = Odometry()
    message.header.stamp = stamp if stamp is not None else rospy.Time.from_sec(rospy.get_time() - age)
    message.pose.pose.position.x, message.pose.pose.position.y = x, y
    return message


def reading(value: float, variance: float = 0.0, age: float = 0.0, stamp: rospy.Time | None = None) -> Illuminance:
    message = Illuminance()
    message.header.stamp = stamp if stamp is not None else rospy.Time.from_sec(rospy.get_time() - age)
    message.illuminance, message.variance = value, variance
    return message


def malformed(node: str) -> None:
    """Bad odometry before the mission, a good one (autostart), then bad readings."""
    status(node)
    odom = rospy.Publisher("/state_estimation", Odometry, queue_size=100)
    light = rospy.Publisher("/illuminance", Illuminance, queue_size=100)
    deadline = time.monotonic() + 30
    while (odom.get_num_connections() < 1 or light.get_num_connections() < 1) and time.monotonic() < deadline:
        time.sleep(0.05)
    for message in (odometry(float("nan"), 0.5), odometry(5.0, 5.0), odometry(0.5, 0.5, age=60.0)):
        odom.publish(message)
    start = odometry(0.0, 0.0)
    odom.publish(start)  # starts the mission
    deadline = time.monotonic() + 60
    while status(node)["state"] != "open" and time.monotonic() < deadline:
        time.sleep(0.1)
    moved = odometry(0.01, 0.0)
    odom.publish(moved)
    # stamped just before the one before, however late either is handled
    odom.publish(odometry(0.02, 0.0, stamp=moved.header.stamp - rospy.Duration.from_sec(0.001)))
    for message in (reading(float("nan")), reading(500.0, variance=float("inf")), reading(500.0, age=60.0),
                    reading(500.0, stamp=start.header.stamp)):  # from before the mission's first decision
        light.publish(message)
    deadline = time.monotonic() + 60  # until the node has counted all eight bad messages
    answer = status(node)
    while sum(answer["dropped"].values()) < 8 and time.monotonic() < deadline:
        time.sleep(0.1)
        answer = status(node)
    print(json.dumps(answer))


def main() -> None:
    action, node = sys.argv[1], sys.argv[2]
    rospy.init_node("offripp_test_client", anonymous=True, disable_signals=True)
    if action == "malformed":
        malformed(node)
    else:
        print(json.dumps(status(node)))


if __name__ == "__main__":
    main()
