"""rosbag2 tools without a ROS install (``rosbags``): make-bag, reading images and matches.

``python -m mpf_ros make-bag FOLDER -o BAG`` converts an image traverse into a rosbag2 of
sensor_msgs/Image (rgb8) that ``ros2 bag play`` on Jazzy accepts (mcap by default, sqlite3 with
``--storage sqlite3``). ``play-bag`` (needs rclpy) publishes it; ``build-map`` and ``evaluate``
read a bag wherever they read a folder.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path
from typing import Iterator

import numpy as np

from mpf_ros.core.errors import MPFError
from mpf_ros.core.describe.imageops import list_images, load_rgb

log = logging.getLogger('mpf_ros')

IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')
MATCH_TYPE = 'mpf_ros_msgs/msg/Match'


def match_msg_definition() -> str:
    """The text of Match.msg: from the installed mpf_ros_msgs share folder or the source tree."""
    candidates = [Path(__file__).resolve().parents[1] / 'msg_defs' / 'msg' / 'Match.msg']
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.insert(0, Path(get_package_share_directory('mpf_ros_msgs')) / 'msg' /
                          'Match.msg')
    except Exception:  # noqa: BLE001 - no ROS index: fall back to the source tree
        pass
    for c in candidates:
        if c.is_file():
            return c.read_text()
    raise MPFError('Match.msg not found (install mpf_ros_msgs or run from the source tree)')


#: fields appended to Match.msg after the first release, newest last; each
#: release of the message has a prefix of them (none, confidence + speed, all)
APPENDED_MATCH_FIELDS = ('float32 confidence', 'float32 speed', 'float32 revision_rate',
                         'bool verified', 'int32 interval_low', 'int32 interval_high',
                         'string status')
#: how many of APPENDED_MATCH_FIELDS each released Match definition has, newest first
MATCH_RELEASES = (7, 6, 4, 3, 2, 0)


def typestore(appended: int | None = None):
    """A rosbags typestore of ROS 2 Jazzy with mpf_ros_msgs/Match. ``appended``: keep only the
    first ``appended`` of ``APPENDED_MATCH_FIELDS`` (an older release of the message, to read
    bags recorded with it; 0: the first release); None: the current one."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    text = match_msg_definition()
    keep = len(APPENDED_MATCH_FIELDS) if appended is None else int(appended)
    drop = set(APPENDED_MATCH_FIELDS[keep:])
    if drop:
        text = '\n'.join(line for line in text.splitlines() if line.strip() not in drop)
    store.register(get_types_from_msg(text, MATCH_TYPE))
    return store


def _read_stamps(path: Path, n: int) -> np.ndarray:
    with open(path, newline='') as f:
        rows = list(csv.DictReader(f))
    if len(rows) != n:
        raise MPFError(f'{path}: {len(rows)} rows for {n} images')
    key = next((k for k in rows[0] if k.strip().lower() in ('timestamp', 'stamp', 'time')), None)
    if key is None:
        raise MPFError(f'{path}: expected a timestamp column, found {list(rows[0])}')
    return np.array([float(r[key]) for r in rows])


def make_bag(folder: Path, output: Path, topic: str = '/camera/image_raw', rate: float = 10.0,
             timestamps: Path | None = None, storage: str = 'mcap', frame_id: str = 'camera',
             start: float = 1_700_000_000.0) -> int:
    """Write every image of ``folder`` (sorted names) as sensor_msgs/Image rgb8. Returns count."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    files = list_images(folder)
    if rate <= 0:
        raise MPFError(f'--rate must be > 0, got {rate}')
    stamps = _read_stamps(timestamps, len(files)) if timestamps else \
        start + np.arange(len(files)) / rate
    if np.any(np.diff(stamps) < 0):
        raise MPFError('timestamps must not decrease')
    if output.exists():
        raise MPFError(f'{output} exists already; choose a new bag path')
    plugin = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}[storage]
    ts = typestore()
    Image = ts.types['sensor_msgs/msg/Image']
    Header = ts.types['std_msgs/msg/Header']
    Time = ts.types['builtin_interfaces/msg/Time']
    with Writer(output, version=9, storage_plugin=plugin) as writer:
        conn = writer.add_connection(topic, Image.__msgtype__, typestore=ts)
        for f, t in zip(files, stamps):
            rgb = load_rgb(f)
            sec, nsec = int(t), int(round((t - int(t)) * 1e9))
            if nsec >= 1_000_000_000:
                sec, nsec = sec + 1, nsec - 1_000_000_000
            msg = Image(header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id),
                        height=rgb.shape[0], width=rgb.shape[1], encoding='rgb8',
                        is_bigendian=0, step=rgb.shape[1] * 3,
                        data=np.ascontiguousarray(rgb).ravel())
            writer.write(conn, sec * 1_000_000_000 + nsec,
                         ts.serialize_cdr(msg, Image.__msgtype__))
    log.info('wrote %s: %d images on %s (%s)', output, len(files), topic, storage)
    return len(files)


def image_connections(reader, topic: str | None):
    conns = [c for c in reader.connections if c.msgtype in IMAGE_TYPES]
    if topic:
        conns = [c for c in conns if c.topic == topic]
    if not conns:
        found = sorted({(c.topic, c.msgtype) for c in reader.connections})
        raise MPFError(f'no image topic{" " + topic if topic else ""} in the bag; found {found}')
    topics = {c.topic for c in conns}
    if len(topics) > 1:
        raise MPFError(f'several image topics {sorted(topics)}: choose one with --topic')
    return conns


POSE_TYPES = ('nav_msgs/msg/Odometry', 'geometry_msgs/msg/PoseStamped',
              'geometry_msgs/msg/PoseWithCovarianceStamped', 'sensor_msgs/msg/NavSatFix')


def _yaw(q) -> float:
    """Heading (rotation about z) of a geometry_msgs/Quaternion, radians."""
    return float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))


def read_bag_poses(path: Path, topic: str, stamp_source: str = 'header'):
    """The pose stream on ``topic`` of a bag as a ``PoseTrack`` (nav_msgs/Odometry,
    geometry_msgs/PoseStamped or PoseWithCovarianceStamped: x, y, yaw in the header's frame;
    sensor_msgs/NavSatFix: lat, lon, samples without a fix dropped). ``stamp_source``:
    'header' (the message stamps) or 'bag' (the recording time)."""
    from rosbags.rosbag2 import Reader
    from mpf_ros.core.map.poses import PoseError, PoseTrack
    ts = typestore()
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            found = sorted({(c.topic, c.msgtype) for c in reader.connections})
            raise PoseError(f'--pose-topic {topic}: not in the bag; expected a topic of type '
                            f'{" / ".join(POSE_TYPES)}, found {found}')
        msgtype = conns[0].msgtype
        if msgtype not in POSE_TYPES:
            raise PoseError(f'--pose-topic {topic} is {msgtype}; expected one of '
                            f'{", ".join(POSE_TYPES)}')
        stamps, pos, yaw, frame_id, no_fix = [], [], [], '', 0
        for conn, t_ns, raw in reader.messages(connections=conns):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 \
                if stamp_source == 'header' else t_ns * 1e-9
            frame_id = frame_id or msg.header.frame_id
            if msgtype == 'sensor_msgs/msg/NavSatFix':
                if msg.status.status < 0:  # STATUS_NO_FIX
                    no_fix += 1
                    continue
                stamps.append(stamp)
                pos.append((msg.latitude, msg.longitude))
                continue
            pose = msg.pose if msgtype == 'geometry_msgs/msg/PoseStamped' else msg.pose.pose
            stamps.append(stamp)
            pos.append((pose.position.x, pose.position.y))
            yaw.append(_yaw(pose.orientation))
    if stamp_source == 'header' and stamps and max(stamps) <= 0:
        raise PoseError(f'--pose-topic {topic}: every message has a zero header stamp; expected '
                        'stamped poses, or pass --stamp-source bag to use the recording time')
    kind = 'latlon' if msgtype == 'sensor_msgs/msg/NavSatFix' else 'xy'
    track = PoseTrack.from_samples(stamps, pos if pos else np.zeros((0, 2)),
                                   None if kind == 'latlon' else yaw, kind, frame_id, msgtype)
    track.dropped += no_fix
    if track.dropped:
        log.warning('%s: %d of %d pose samples unusable (NaN, zero stamp, repeated stamp or no '
                    'fix) and dropped', topic, track.dropped, len(stamps) + no_fix)
    return track


def read_bag_images(path: Path, topic: str | None = None, stamp_source: str = 'header'
                    ) -> tuple[list[str], Iterator[np.ndarray], np.ndarray]:
    """``(names, frames, stamps)`` of a bag's image topic, in recording order. ``stamps`` are
    the header stamps, or with ``stamp_source='bag'`` the recording times."""
    from rosbags.rosbag2 import Reader
    from mpf_ros.ros.image_conversion import compressed_to_rgb, image_to_rgb
    ts = typestore()
    with Reader(path) as reader:
        conns = image_connections(reader, topic)
        meta = []
        for conn, t, raw in reader.messages(connections=conns):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 \
                if stamp_source == 'header' else t * 1e-9
            meta.append((conn.msgtype, stamp, t))
    names = [f'{i:06d}@{s:.6f}' for i, (_, s, _) in enumerate(meta)]
    stamps = np.array([s for _, s, _ in meta])

    def frames() -> Iterator[np.ndarray]:
        with Reader(path) as reader:
            for conn, _, raw in reader.messages(connections=image_connections(reader, topic)):
                msg = ts.deserialize_cdr(raw, conn.msgtype)
                yield image_to_rgb(msg) if conn.msgtype.endswith('/Image') else \
                    compressed_to_rgb(msg)
    return names, frames(), stamps


def read_match_messages(path: Path, topic: str = '/mpf/match') -> list:
    """Recorded mpf_ros_msgs/Match messages of a bag, in recording order."""
    from rosbags.rosbag2 import Reader
    stores = [typestore(appended=k) for k in MATCH_RELEASES]
    out = []
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise MPFError(f'no {topic} in {path}; found {[c.topic for c in reader.connections]}')
        for c, _, raw in reader.messages(connections=conns):
            for i, ts in enumerate(stores):
                try:
                    msg = ts.deserialize_cdr(raw, c.msgtype)
                    break
                except Exception as err:  # noqa: BLE001 - try the older definition next
                    if i == len(stores) - 1:
                        raise MPFError(f'{path}: a {topic} message fits none of the Match '
                                       f'definitions released (the current one and '
                                       f'{len(stores) - 1} older): {err}') from err
            out.append(msg)
    return out
