"""``python -m mpf_ros play-bag BAG``: publish a bag's images in real time or at a rate factor.

There is no ``ros2 bag play`` in a PyPI-wheel ROS; this does the part the localizer needs: the
recorded CDR bytes of one image topic go out unchanged (or restamped with ``--restamp``), paced
by the bag's receive times divided by ``--rate``, or at a fixed ``--hz``.
"""

from __future__ import annotations

import logging
import time

log = logging.getLogger('mpf_ros')


def wait_for_subscribers(pub, count: int, timeout: float = 30.0, settle: float = 1.0) -> bool:
    """Wait until ``pub`` has matched ``count`` readers, then ``settle`` seconds more: DDS
    matches the two sides one at a time, and a volatile reader that has not yet matched this
    writer silently misses what the writer already sent. False on timeout."""
    if count <= 0:
        return True
    deadline = time.monotonic() + timeout
    while pub.get_subscription_count() < count:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    time.sleep(settle)
    return True


def play(bag, topic=None, remap=None, rate=1.0, hz=None, wait_subscribers=0,
         reliability='reliable', restamp=False, node=None, settle=1.0, guarantee=False,
         ack_timeout=30.0) -> int:
    """Publish every image message of ``bag``; returns the number published.

    ``guarantee``: every message reaches every matched reader, in order. A reliable writer
    with a KEEP_LAST history (the default, depth 10) may overwrite a sample that a reader has
    not acknowledged yet, and the reader is then told it is gone (a GAP): with large images in
    UDP fragments, one dropped fragment under CPU load waits for the writer's next heartbeat
    (seconds) while newer frames fill the history. With ``guarantee`` the writer keeps ALL
    samples until acknowledged (publishing waits when its resources are full) and ``play``
    returns only once every reader has acknowledged everything (``ack_timeout`` seconds at
    most, else ``TimeoutError``).

    With ``wait_subscribers`` the first message goes out ``settle`` seconds after the publisher
    has matched that many readers: DDS matches the two sides one at a time, and a volatile reader
    that has not yet matched this writer silently misses what the writer already sent.
    """
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message, serialize_message
    from rosbags.rosbag2 import Reader
    from sensor_msgs.msg import CompressedImage, Image

    from mpf_ros.bags import image_connections

    if rate <= 0 or (hz is not None and hz <= 0):
        raise ValueError('--rate and --hz must be > 0')
    if settle < 0:
        raise ValueError(f'--settle must be >= 0 seconds, got {settle}')
    own = node is None
    if own:
        rclpy.init()
        node = rclpy.create_node('mpf_play_bag')
    try:
        with Reader(bag) as reader:
            conns = image_connections(reader, topic)
            msg_type = Image if conns[0].msgtype.endswith('/Image') else CompressedImage
            out_topic = remap or conns[0].topic
            if guarantee:
                if reliability != 'reliable':
                    raise ValueError('guaranteed delivery needs --reliability reliable')
                qos = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                                 reliability=ReliabilityPolicy.RELIABLE)
            else:
                qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE
                                 if reliability == 'reliable' else ReliabilityPolicy.BEST_EFFORT)
            pub = node.create_publisher(msg_type, out_topic, qos)
            if not wait_for_subscribers(pub, wait_subscribers, 30.0, settle):
                raise TimeoutError(f'no {wait_subscribers} subscriber(s) on {out_topic} '
                                   'within 30 s')
            count, t_bag0, t_wall0 = 0, None, time.monotonic()
            for conn, t_ns, raw in reader.messages(connections=conns):
                if hz is not None:
                    due = t_wall0 + count / hz
                else:
                    t_bag0 = t_ns if t_bag0 is None else t_bag0
                    due = t_wall0 + (t_ns - t_bag0) * 1e-9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if restamp:
                    msg = deserialize_message(bytes(raw), msg_type)
                    msg.header.stamp = node.get_clock().now().to_msg()
                    pub.publish(serialize_message(msg))
                else:
                    pub.publish(bytes(raw))
                count += 1
            log.info('published %d images on %s', count, out_topic)
            if guarantee:
                if not pub.wait_for_all_acked(Duration(seconds=ack_timeout)):
                    raise TimeoutError(f'{count} images published on {out_topic}, but not all '
                                       f'acknowledged by the readers within {ack_timeout} s')
                log.info('all %d images acknowledged by %d reader(s)', count,
                         pub.get_subscription_count())
            time.sleep(0.2)  # let the last message leave before the publisher goes
            return count
    finally:
        if own:
            node.destroy_node()
            rclpy.try_shutdown()


def main(args) -> int:
    play(args.bag, args.topic, args.remap, args.rate, args.hz, args.wait_subscribers,
         args.reliability, getattr(args, 'restamp', False), settle=args.settle,
         guarantee=getattr(args, 'guarantee', False))
    return 0
