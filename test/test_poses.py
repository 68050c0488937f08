"""Poses from a robot's bag (written here with rosbags directly, as another tool would), keyframes
by distance and by image change, and the covariance of a match's pose."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpf_ros.core.errors import MPFError
from mpf_ros.core.map.poses import (KeyframeByChange, PoseError, PoseTrack, interpolate,
                                keyframes_by_distance, pose_covariance, wrap_angle)


R, STEP = 15.0, 0.26   # the robot drives an arc of radius 15 m, 0.26 m per camera frame
HZ, ODOM_HZ, T0 = 10.0, 50.0, 1_700_000_000.0


def arc(s):
    s = np.asarray(s, float)
    return R * np.sin(s / R), R * (1 - np.cos(s / R)), wrap_angle(s / R)


# -- core -------------------------------------------------------------------------------------
def test_interpolation_is_linear_in_position_and_shortest_arc_in_yaw():
    tr = PoseTrack.from_samples([1.0, 2.0, 3.0], [[0, 0], [2, 4], [4, 4]], [3.0, -3.0, 0.0], 'xy')
    pos, yaw, ok, reasons = interpolate(tr, [1.25, 1.5, 2.0, 3.0], max_gap=2.0)
    assert ok.all() and not reasons
    assert np.allclose(pos, [[0.5, 1.0], [1.0, 2.0], [2, 4], [4, 4]])
    # 3.0 -> -3.0 rad is 0.283 rad through +-pi, not 6 rad through 0
    assert yaw[1] == pytest.approx(math.pi, abs=1e-9) or yaw[1] == pytest.approx(-math.pi)
    assert yaw[0] == pytest.approx(3.0 + 0.25 * (2 * math.pi - 6.0))


def test_images_outside_the_pose_span_or_in_a_gap_get_no_pose_and_are_counted():
    tr = PoseTrack.from_samples([10, 11, 12, 20, 21], np.zeros((5, 2)), np.zeros(5), 'xy')
    pos, yaw, ok, reasons = interpolate(tr, [9.9, 10.5, 15.0, 20.0, 21.0, 21.5, 0.0], 1.0)
    assert ok.tolist() == [False, True, False, True, True, False, False]
    assert reasons == {'before the pose stream': 1, 'in a pose gap': 1,
                       'after the pose stream': 1, 'no stamp': 1}
    assert np.isnan(pos[~ok]).all()


def test_unusable_pose_samples_are_dropped_and_an_empty_stream_refused():
    tr = PoseTrack.from_samples([1, 2, 2, 3, 4], [[0, 0], [1, 0], [1, 0], [np.nan, 0], [3, 0]],
                                [0, 0, 0, 0, np.inf], 'xy')
    assert tr.dropped == 3 and tr.stamps.tolist() == [1, 2]
    with pytest.raises(PoseError, match='1 usable sample.* of 2'):
        PoseTrack.from_samples([1, 2], [[0, 0], [np.nan, np.nan]], [0, 0], 'xy')


def test_keyframes_by_distance_and_by_change():
    x = np.cumsum(np.r_[0, [0.2] * 10, [0.0] * 20, [0.3] * 5])
    pos = np.stack([x, np.zeros_like(x)], 1)
    keep = keyframes_by_distance(pos, 'xy', 0.5)
    assert np.all(np.diff(x[keep]) >= 0.5 - 1e-9) and keep[0] == 0
    # by hand: 0.6, 1.2 and 1.8 m are the first frames 0.5 m past the last kept one; the 20
    # frames standing still at 2.0 m add nothing; then 2.3, 2.9 and 3.5 m
    assert keep.tolist() == [0, 3, 6, 9, 31, 33, 35]
    # lat/lon: 0.00001 deg of latitude is 1.11 m
    ll = np.stack([np.arange(10) * 1e-5, np.zeros(10)], 1)
    assert keyframes_by_distance(ll, 'latlon', 2.0).tolist() == [0, 2, 4, 6, 8]
    with pytest.raises(MPFError, match='min-spacing'):
        keyframes_by_distance(pos, 'xy', -1)
    k = KeyframeByChange(10.0)
    a = np.full(2048, 100, np.uint8)
    assert k.keep(a) and not k.keep(a + 5) and k.keep(a + 12)
    with pytest.raises(MPFError, match='min-change'):
        KeyframeByChange(300)


def test_pose_covariance_grows_with_spacing_and_doubt():
    c1 = pose_covariance(0.5, 1.0, 1, 0.1)
    c2 = pose_covariance(1.0, 1.0, 1, 0.1)
    c3 = pose_covariance(0.5, 0.5, 1, 0.1)
    assert c1[0, 0] == pytest.approx(0.25) and c2[0, 0] == pytest.approx(1.0)
    assert c3[0, 0] == pytest.approx(0.5) and c3[5, 5] == pytest.approx(0.02)
    assert c1[2, 2] == c1[3, 3] == 1e6
    assert pose_covariance(0.5, 1.0, 1, float('nan'))[5, 5] == 1e6
    assert np.allclose(c1, c1.T) and np.all(np.linalg.eigvalsh(c1) > 0)


# -- a bag written by another tool ----------------------------------------------------------
def write_robot_bag(path, frames, pose_type='odometry', gap=None, nan_at=(), stamps=True,
                    extra_topics=()):
    """Images at 10 Hz and poses at 50 Hz of a robot on the arc, as rosbags writes them."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Time, Header = T['builtin_interfaces/msg/Time'], T['std_msgs/msg/Header']

    def stamp(t):
        sec = int(t)
        return Time(sec=sec, nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)

    msgtypes = {'odometry': 'nav_msgs/msg/Odometry', 'pose': 'geometry_msgs/msg/PoseStamped',
                'posecov': 'geometry_msgs/msg/PoseWithCovarianceStamped',
                'navsat': 'sensor_msgs/msg/NavSatFix'}
    with Writer(path, version=9) as w:
        cam = w.add_connection('/camera/image_raw', 'sensor_msgs/msg/Image', typestore=ts)
        odo = w.add_connection('/odom', msgtypes[pose_type], typestore=ts)
        for topic, mt in extra_topics:
            w.add_connection(topic, mt, typestore=ts)
        events = []
        n = len(frames)
        t_end = T0 + (n - 1) / HZ
        for k in range(int((t_end - T0 + 0.4) * ODOM_HZ) + 1):
            t = T0 - 0.2 + k / ODOM_HZ
            if gap and gap[0] < t < gap[1]:
                continue
            events.append((t, 'pose', None))
        for i in range(n):
            events.append((T0 + i / HZ, 'image', i))
        for t, kind, i in sorted(events, key=lambda e: (e[0], e[1])):
            hdr = Header(stamp=stamp(t) if stamps else Time(sec=0, nanosec=0),
                         frame_id='odom' if kind == 'pose' else 'camera')
            t_ns = int(round(t * 1e9))
            if kind == 'image':
                f = frames[i]
                msg = T['sensor_msgs/msg/Image'](header=hdr, height=f.shape[0], width=f.shape[1],
                                                 encoding='rgb8', is_bigendian=0,
                                                 step=f.shape[1] * 3, data=f.ravel())
                w.write(cam, t_ns, ts.serialize_cdr(msg, 'sensor_msgs/msg/Image'))
                continue
            s = (t - T0) * HZ * STEP
            x, y, yaw = (float(v) for v in arc(s))
            if any(abs(t - tn) < 1e-6 for tn in nan_at):
                x = float('nan')
            if pose_type == 'navsat':
                msg = T['sensor_msgs/msg/NavSatFix'](
                    header=hdr, status=T['sensor_msgs/msg/NavSatStatus'](status=0, service=1),
                    latitude=48.0 + y / 111_195.0, longitude=11.0 + x / (111_195.0 *
                                                                       math.cos(math.radians(48))),
                    altitude=500.0, position_covariance=np.zeros(9),
                    position_covariance_type=0)
            else:
                pose = T['geometry_msgs/msg/Pose'](
                    position=T['geometry_msgs/msg/Point'](x=x, y=y, z=0.0),
                    orientation=T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                                  w=math.cos(yaw / 2)))
                pwc = T['geometry_msgs/msg/PoseWithCovariance'](pose=pose,
                                                                covariance=np.zeros(36))
                if pose_type == 'odometry':
                    tw = T['geometry_msgs/msg/TwistWithCovariance'](
                        twist=T['geometry_msgs/msg/Twist'](
                            linear=T['geometry_msgs/msg/Vector3'](x=2.6, y=0.0, z=0.0),
                            angular=T['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0)),
                        covariance=np.zeros(36))
                    msg = T['nav_msgs/msg/Odometry'](header=hdr, child_frame_id='base_link',
                                                     pose=pwc, twist=tw)
                elif pose_type == 'pose':
                    msg = T['geometry_msgs/msg/PoseStamped'](header=hdr, pose=pose)
                else:
                    msg = T['geometry_msgs/msg/PoseWithCovarianceStamped'](header=hdr, pose=pwc)
            w.write(odo, t_ns, ts.serialize_cdr(msg, msgtypes[pose_type]))


@pytest.fixture(scope='module')
def frames(demo_route):
    return demo_route.reference[:60]


def _build(bag, tmp, **kw):
    import dataclasses
    from mpf_ros.core.config import ExtractorConfig
    from mpf_ros.tools.traverse import build_from_source
    cfg = dataclasses.replace(ExtractorConfig(), methods=('sad',))
    return build_from_source(bag, cfg, **kw)


@pytest.mark.parametrize('pose_type', ['odometry', 'pose', 'posecov', 'navsat'])
def test_build_map_takes_each_pose_type_from_the_bag(tmp_path, frames, pose_type):
    bag = tmp_path / 'drive'
    write_robot_bag(bag, frames, pose_type)
    store = _build(bag, tmp_path, pose_topic='/odom', thumbnails=True)
    assert store.n_templates == len(frames)
    s = np.arange(len(frames)) * STEP
    x, y, yaw = arc(s)
    if pose_type == 'navsat':
        assert store.position_kind == 'latlon' and store.yaw is None
        assert np.allclose(store.positions[:, 0], 48.0 + y / 111_195.0, atol=1e-9)
    else:
        assert store.position_kind == 'xy' and store.frame_ids == ['odom'] * len(frames)
        assert np.allclose(store.positions, np.stack([x, y], 1), atol=2e-3)
        assert np.allclose(wrap_angle(store.yaw - yaw), 0, atol=2e-3)
    assert len(store.thumbnail_bytes(3)) > 200


def test_min_spacing_keeps_one_frame_per_half_metre_and_says_why(tmp_path, frames):
    bag = tmp_path / 'drive'
    write_robot_bag(bag, frames, gap=(T0 + 2.02, T0 + 2.58))
    store = _build(bag, tmp_path, pose_topic='/odom', min_spacing=0.5)
    kf = store.stats['keyframes']
    # the 0.56 s odometry gap is bridged (max gap 1 s); every second frame is 0.52 m on
    assert 'in a pose gap (> 1 s)' not in kf['dropped']
    steps = np.hypot(*np.diff(store.positions, axis=0).T)
    assert np.all(steps >= 0.5) and store.n_templates == kf['kept']
    assert store.n_templates == 30
    store2 = _build(bag, tmp_path, pose_topic='/odom', max_pose_gap=0.3)
    assert store2.stats['keyframes']['dropped'] == {'in a pose gap (> 0.3 s)': 5}
    assert store2.n_templates == len(frames) - 5


def test_min_change_skips_a_robot_standing_still(tmp_path, frames):
    rng = np.random.default_rng(0)
    still = [np.clip(frames[10].astype(int) + rng.integers(-2, 3, frames[10].shape), 0, 255)
             .astype(np.uint8) for _ in range(15)]
    seq = list(frames[:10]) + still + list(frames[11:30])
    bag = tmp_path / 'stop'
    write_robot_bag(bag, seq)
    store = _build(bag, tmp_path, min_change=8.0)
    dropped = store.stats['keyframes']['dropped']
    assert sum(dropped.values()) >= 14 and store.n_templates <= len(seq) - 14
    assert store.n_templates >= 25  # the moving frames stay


def test_bad_pose_input_is_refused_with_what_was_expected(tmp_path, frames):
    from mpf_ros.bags import read_bag_poses
    bag = tmp_path / 'drive'
    write_robot_bag(bag, frames[:20], extra_topics=[('/imu', 'sensor_msgs/msg/Imu')])
    with pytest.raises(PoseError, match=r'--pose-topic /gps: not in the bag; expected a topic '
                                        r'of type nav_msgs/msg/Odometry'):
        _build(bag, tmp_path, pose_topic='/gps')
    with pytest.raises(PoseError, match=r'--pose-topic /imu is sensor_msgs/msg/Imu; expected'):
        read_bag_poses(bag, '/imu')
    with pytest.raises(PoseError, match=r'--pose-topic /camera/image_raw is '
                                        r'sensor_msgs/msg/Image'):
        _build(bag, tmp_path, pose_topic='/camera/image_raw')
    with pytest.raises(MPFError, match='--min-spacing needs poses'):
        _build(bag, tmp_path, min_spacing=0.5)
    nostamp = tmp_path / 'nostamp'
    write_robot_bag(nostamp, frames[:20], stamps=False)
    with pytest.raises(PoseError, match='no header stamps.*--stamp-source bag'):
        _build(nostamp, tmp_path, pose_topic='/odom')
    store = _build(nostamp, tmp_path, pose_topic='/odom', stamp_source='bag')
    assert store.n_templates == 20
    nan = tmp_path / 'nan'
    # the first 0.82 s of odometry is NaN: dropped, so images 0-6 come before the stream
    write_robot_bag(nan, frames[:20], nan_at=[T0 - 0.2 + k / ODOM_HZ for k in range(41)])
    store = _build(nan, tmp_path, pose_topic='/odom')
    assert np.isfinite(store.positions).all() and store.n_templates == 13
    assert store.stats['keyframes']['dropped'] == {'before the pose stream': 7}


def test_build_map_cli_prints_what_it_kept_and_writes_nothing_on_error(tmp_path, frames, capsys):
    from mpf_ros.cli import main
    bag = tmp_path / 'drive'
    write_robot_bag(bag, frames)
    out = tmp_path / 'map.npz'
    assert main(['build-map', str(bag), '-o', str(out), '--methods', 'sad', '--pose-topic',
                 '/odom', '--min-spacing', '0.5']) == 0
    printed = capsys.readouterr().out
    assert f'kept 30 of {len(frames)} frames (30 closer than 0.5 m to the last kept frame)' \
        in printed
    bad = tmp_path / 'bad.npz'
    assert main(['build-map', str(bag), '-o', str(bad), '--methods', 'sad', '--pose-topic',
                 '/nope']) == 2
    assert not bad.exists() and not list(tmp_path.glob('.bad.npz*'))


def test_debug_view_shows_query_beside_template_with_the_verdict():
    from mpf_ros.core.describe.debug_view import compose, decode_thumbnail
    from mpf_ros.core.map.store import make_thumbnail
    q = np.full((120, 160, 3), 200, np.uint8)
    t = decode_thumbnail(make_thumbnail(np.full((120, 160, 3), 50, np.uint8)))
    assert t.shape == (96, 128, 3)
    img = compose(q, t, ['frame 3 -> template 7', 'ACCEPTED'], accepted=True)
    assert img.shape == (240 + 18 * 2 + 8, 320 + 4 + 320, 3) and img.dtype == np.uint8
    assert tuple(img[0, 0]) == (40, 200, 60)              # green frame: accepted
    assert abs(int(img[100, 100, 0]) - 200) < 3           # the query on the left
    assert abs(int(img[100, 500, 0]) - 50) < 6            # the template on the right
    assert tuple(compose(q, None, ['x'], accepted=False)[0, 0]) == (220, 50, 40)
    assert decode_thumbnail(b'') is None


def test_keyframe_ground_truth_follows_the_kept_frames():
    from mpf_ros.core.eval.metrics import GroundTruth
    from mpf_ros.core.eval.speeds import keyframe_ground_truth
    # frames 0..9; kept 0, 3, 4, 8: template 1 stands for frames 3 (and nothing else), 2 for
    # 4-7, 3 for 8-9
    gt = GroundTruth([frozenset({5, 6}), frozenset({0}), frozenset({2, 3}), frozenset()])
    out = keyframe_ground_truth(gt, [0, 3, 4, 8], 10)
    assert out.sets == [frozenset({2}), frozenset({0}), frozenset({0, 1}), frozenset()]


def test_evaluate_reference_min_change_refuses_bad_values():
    import argparse
    from mpf_ros.tools import speed_protocol
    args = argparse.Namespace(query_stride=1, reference_stride=2, speed_profile=None,
                              reference_min_change=4.0)
    with pytest.raises(MPFError, match='choose one'):
        speed_protocol.validate(args)
    args.reference_stride, args.reference_min_change = 1, -3.0
    with pytest.raises(MPFError, match='--min-change: expected grey levels 0..255'):
        speed_protocol.validate(args)


def test_template_spacing_and_heading_spread_use_the_known_neighbours():
    from mpf_ros.core.map.poses import heading_spread, template_spacing
    pos = np.array([[0, 0], [1, 0], [3, 0], [np.nan, np.nan], [6, 0]], float)
    assert np.allclose(template_spacing(pos, 'xy'), [1.0, 1.5, 2.0, np.nan, np.nan],
                       equal_nan=True)
    spread = heading_spread([3.1, -3.1, -3.0, 0.0])
    assert np.allclose(spread, [2 * math.pi - 6.2, 0.1, 3.0, 3.0])  # across +-pi, not 6.2


def test_interval_covariance_puts_the_interval_at_the_95_percent_bound():
    """Templates 1 m apart on a straight line: an interval of +-3 templates is 3 m at 1.96
    standard deviations; a narrow interval keeps one spacing (the confidence radius); yaw as
    before."""
    from mpf_ros.core.map.poses import Z_INTERVAL, interval_covariance
    pos = np.stack([np.arange(20.0), np.zeros(20)], axis=1)
    c = interval_covariance(pos, 10, 7, 13, 1.0, 0.9, 1, 0.1)
    assert c[0, 0] == pytest.approx((3.0 / Z_INTERVAL) ** 2) and c[1, 1] == c[0, 0]
    assert c[5, 5] == pytest.approx(pose_covariance(1.0, 0.9, 1, 0.1)[5, 5])
    assert interval_covariance(pos, 10, 10, 10, 1.0, 1.0)[0, 0] == pytest.approx(1.0)
    assert interval_covariance(pos, 10, 9, 11, 1.0, 1.0)[0, 0] == pytest.approx(1.0)
    # clipped to the map, and positions unknown inside the interval are skipped
    pos[0] = np.nan
    assert interval_covariance(pos, 5, -5, 9, 1.0, 1.0)[0, 0] == pytest.approx(
        (4.0 / Z_INTERVAL) ** 2)
