"""End to end through ROS 2, in separate processes: the installed localizer executable, lifecycle
transitions from this process, a converted query bag played into it, /mpf/match recorded and
compared frame by frame with what the offline ``evaluate`` computes for the same bag and map."""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

try:  # a broken or missing ROS install fails these tests loudly, never skips them
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from mpf_ros_msgs.msg import Match
    from rclpy.executors import MultiThreadedExecutor
    from sensor_msgs.msg import Image
except ImportError as err:
    raise ImportError(f'ROS 2 or mpf_ros_msgs cannot be imported in this Python ({err}): '
                      f'scripts/setup_venv.sh installs and builds them') from err

from mpf_ros.ros.client import LifecycleClient  # noqa: E402
from mpf_ros.ros.params import INITIALPOSE_PERIOD  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
N_REF, N_QUERY = 90, 60


def _prefix() -> Path:
    os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    from ament_index_python.packages import get_package_prefix
    return Path(get_package_prefix('mpf_ros'))


@pytest.fixture(scope='module')
def ros_env():
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(random.randint(1, 100))
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    rclpy.init()
    node = rclpy.create_node('mpf_test_driver')
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield env, node
    executor.shutdown()
    thread.join(5.0)
    node.destroy_node()
    rclpy.try_shutdown()


@pytest.fixture(scope='module')
def data(tmp_path_factory, demo_route, extractor):
    import cv2
    from mpf_ros.core.map.build import build_store
    from mpf_ros.bags import make_bag
    tmp = tmp_path_factory.mktemp('ros')
    store = build_store(demo_route.reference[:N_REF], extractor,
                        [f'ref{i:03d}.png' for i in range(N_REF)])
    store.save(tmp / 'map.npz')
    from mpf_ros.core.config import ExtractorConfig
    from mpf_ros.core.describe.extractor import FeatureExtractor
    two = FeatureExtractor(ExtractorConfig(methods=('sad', 'hog')))  # no CNN: a quick node
    build_store(demo_route.reference[:N_REF], two,
                [f'ref{i:03d}.png' for i in range(N_REF)]).save(tmp / 'map_sad_hog.npz')
    (tmp / 'query').mkdir()
    for i, f in enumerate(demo_route.query[:N_QUERY]):
        cv2.imwrite(str(tmp / 'query' / f'{i:04d}.png'), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    make_bag(tmp / 'query', tmp / 'query_bag', topic='/test/image', rate=10.0)
    (tmp / 'corrupt.npz').write_bytes((tmp / 'map.npz').read_bytes()[:5000])
    return tmp


def _start_node(env, params: dict) -> subprocess.Popen:
    exe = _prefix() / 'lib' / 'mpf_ros' / 'localizer'
    args = [str(exe), '--ros-args'] + [x for k, v in params.items() for x in ('-p', f'{k}:={v}')]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _stop(proc: subprocess.Popen) -> str:
    proc.terminate()
    try:
        out, _ = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


def test_ament_layout_is_what_ros2_run_executes():
    prefix = _prefix()
    assert prefix == Path(sys.prefix)
    exe = prefix / 'lib' / 'mpf_ros' / 'localizer'
    assert exe.is_file() and os.access(exe, os.X_OK)
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'mpf_ros').is_file()
    assert (prefix / 'share' / 'mpf_ros' / 'package.xml').is_file()
    assert (prefix / 'share' / 'mpf_ros' / 'config' / 'localizer.yaml').is_file()
    # the shipped Fast DDS profile: installed, well formed, a segment that holds a full HD frame
    import xml.etree.ElementTree as ET
    from mpf_ros.ros.launch import shipped_dds_profile
    profile = shipped_dds_profile()
    assert profile == prefix / 'share' / 'mpf_ros' / 'config' / 'fastdds_localhost.xml'
    ns = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(profile).getroot()
    assert int(root.find('.//f:segment_size', ns).text) >= 2 * 1920 * 1080 * 3
    assert [a.text for a in root.findall('.//f:interfaceWhiteList/f:address', ns)] == \
        ['127.0.0.1']
    for tool in ('make_bag', 'play_bag'):
        assert os.access(prefix / 'lib' / 'mpf_ros' / tool, os.X_OK)


@pytest.mark.slow
@pytest.mark.parametrize('pipeline,preset', [(False, 'paper'), (True, 'paper'),
                                             (False, 'robust')])
def test_bag_replay_matches_offline_evaluate(ros_env, data, pipeline, preset):
    """Frame by frame what ``evaluate`` computes offline, with the node's one worker and with
    its two-stage pipeline (extraction of the next frame beside matching of this one), for
    the paper preset and the robust one (whose confidence, speed and hindsight's revision
    rate come from the velocity-state model)."""
    env, node = ros_env
    from mpf_ros.ros.play import play
    offline = data / f'offline_{preset}.json'
    subprocess.run([sys.executable, '-m', 'mpf_ros', 'evaluate', '--reference',
                    str(data / 'map.npz'), '--query', str(data / 'query_bag'), '--topic',
                    '/test/image', '--tolerance', '3', '--fusion', 'mpf', '--preset', preset,
                    '--json', str(offline)], check=True, cwd=ROOT, env=env, timeout=600)
    expected = json.loads(offline.read_text())['matches']
    assert len(expected) == N_QUERY

    received, diags = [], []
    sub = node.create_subscription(Match, '/mpf/match', received.append, 100)
    dsub = node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    # the reader's history (queue_size) as deep as the bag: with KEEP_LAST 10, a node whose
    # executor is starved for 10 frame periods (a loaded 2-core CI machine once lost a frame
    # this way, unreported: DDS overwrites the oldest unread sample) answers 59 of 60
    proc = _start_node(env, {'map_path': data / 'map.npz', 'image_topic': '/test/image',
                             'queue_size': 100, 'pipeline': pipeline, 'preset': preset})
    try:
        client = LifecycleClient(node)
        assert client.wait(60), 'localizer services did not appear'
        assert client.state() == 'unconfigured'
        assert client.change('configure') and client.state() == 'inactive'
        assert client.change('activate') and client.state() == 'active'
        n = play(data / 'query_bag', hz=8.0, wait_subscribers=1, node=node, guarantee=True)
        assert n == N_QUERY
        deadline = time.monotonic() + 60
        while len(received) < N_QUERY and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.2)  # one more diagnostics period
        assert client.change('deactivate') and client.change('cleanup')
    finally:
        client.close()
        out = _stop(proc)
        node.destroy_subscription(sub)
        node.destroy_subscription(dsub)
    stamps = [(m.header.stamp.sec, m.header.stamp.nanosec) for m in received]
    stats = {kv.key: kv.value for d in diags for s in d.status for kv in s.values}
    counts = {k: stats.get(k) for k in ('frames_received', 'frames_processed', 'frames_lost')}
    assert len(received) == N_QUERY, \
        f'{len(received)} of {N_QUERY} frames answered, node {counts} (stamps {stamps})\n{out}'
    for msg, exp in zip(received, expected):
        assert msg.frame_index == exp['frame']
        assert msg.localized == (exp['status'] == 'localized')
        assert msg.status == ('off_route' if exp['off_route'] else exp['status'])
        assert msg.template_index == exp['template']
        assert msg.sequence_length == exp['sequence_length']
        assert msg.accepted == exp['accepted']
        if msg.localized:
            assert msg.quality == pytest.approx(exp['quality'], rel=1e-6)
            assert msg.confidence == pytest.approx(exp['confidence'], rel=1e-5, abs=1e-6)
            assert msg.speed == pytest.approx(exp['speed'])
            if exp['revision_rate'] is None:  # no hindsight (the paper preset)
                assert np.isnan(msg.revision_rate)
            else:
                assert msg.revision_rate == pytest.approx(exp['revision_rate'], abs=1e-6)
            assert msg.template_name == f'ref{exp["template"]:03d}.png'
            assert list(msg.methods) == ['sad', 'hog', 'cnn', 'cnnd']
            assert abs(sum(msg.vote_weights) - 3.0) < 1e-5  # MPF keeps 3 of 4 per frame
        else:
            assert np.isnan(msg.quality) and np.isnan(msg.confidence)
            assert np.isnan(msg.revision_rate)
    # the robust preset's hindsight fills revision_rate once its first check is due
    rates = [m.revision_rate for m in received if m.localized]
    assert all(np.isnan(rates)) == (preset == 'paper')
    assert stats['frames_dropped'] == '0' and stats['frames_rejected'] == '0'
    assert stats['frames_accepted'] == str(sum(e['accepted'] for e in expected))
    last = [e['revision_rate'] for e in expected if e['status'] == 'localized'][-1]
    assert stats['revision_rate'] == ('nan' if last is None else f'{last:.3f}')
    # the installed rmw either reports lost messages (none were lost here) or says at
    # activation that it does not
    unreported = 'does not report lost messages' in out
    assert stats['frames_lost'] == ('not reported' if unreported else '0')
    assert '0 dropped, 0 rejected' in out


def test_reset_topic_starts_the_belief_again(ros_env, data):
    """std_msgs/Empty on /mpf/reset: the next frame starts a new sequence, as on activation
    (the same bag played twice answers the second time as the first; without the reset the
    second pass would continue the first's sequence)."""
    from std_msgs.msg import Empty
    from mpf_ros.ros.play import play
    env, node = ros_env
    received = []
    sub = node.create_subscription(Match, '/mpf/match', received.append, 200)
    pub = node.create_publisher(Empty, '/mpf/reset', 10)
    proc = _start_node(env, {'map_path': data / 'map_sad_hog.npz', 'image_topic': '/test/image',
                             'queue_size': 100})
    try:
        client = LifecycleClient(node)
        assert client.wait(60) and client.change('configure') and client.change('activate')
        passes = []
        for k in range(2):
            if k:
                deadline = time.monotonic() + 10
                while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
                    time.sleep(0.05)
                pub.publish(Empty())
                time.sleep(1.0)
            play(data / 'query_bag', hz=10.0, wait_subscribers=1, node=node, guarantee=True)
            deadline = time.monotonic() + 60
            while len(received) < N_QUERY * (k + 1) and time.monotonic() < deadline:
                time.sleep(0.05)
            passes.append([(m.frame_index, m.status, m.template_index, m.accepted)
                           for m in received[N_QUERY * k:N_QUERY * (k + 1)]])
        assert client.change('deactivate') and client.change('cleanup')
    finally:
        client.close()
        out = _stop(proc)
        node.destroy_subscription(sub)
        node.destroy_publisher(pub)
    assert len(received) == 2 * N_QUERY, out
    assert passes[1] == passes[0] and passes[1][0][:2] == (0, 'not_localized')
    assert 'belief reset on /mpf/reset' in out


def test_corrupt_map_fails_configure_and_node_stays_up(ros_env, data):
    env, node = ros_env
    proc = _start_node(env, {'map_path': data / 'corrupt.npz'})
    try:
        client = LifecycleClient(node)
        assert client.wait(60)
        assert client.change('configure') is False
        assert client.state() == 'unconfigured'
        assert proc.poll() is None
        # an invalid transition (activate while unconfigured) is refused, not fatal
        assert client.change('activate') is False
        assert client.change_label('no_such_transition') is False
        assert client.state() == 'unconfigured' and proc.poll() is None
    finally:
        client.close()
        out = _stop(proc)
    assert 'configure failed' in out
    assert 'truncated' in out or 'corrupt' in out


def test_parameters_out_of_range_are_refused_with_a_reason(ros_env, data):
    env, node = ros_env
    # a value of the wrong type in the parameter file: the node comes up, configure fails
    # naming it until it is set right
    proc = _start_node(env, {'map_path': data / 'map.npz', 'preset': 'paper',
                             'queue_size': 'many'})
    try:
        client = LifecycleClient(node)
        assert client.wait(60)
        assert client.change('configure') is False
        assert client.state() == 'unconfigured' and proc.poll() is None
        ok, reason = client.set_parameter('queue_size', 0)
        assert not ok and 'queue_size' in reason
        ok, reason = client.set_parameter('preset', 'fastest')
        assert not ok and 'preset: expected one of robust, paper' in reason
        assert client.set_parameter('queue_size', 20) == (True, '')
        assert client.change('configure') and client.state() == 'inactive'
        # the CNN on ONNX Runtime (cnn_backend auto; its export cached by the data fixture's
        # extractor): torch is never loaded into the node
        assert Path(f'/proc/{proc.pid}/maps').is_file()
        assert 'libtorch' not in Path(f'/proc/{proc.pid}/maps').read_text()
        # read on configure: refused while configured, with what to do instead
        ok, reason = client.set_parameter('pipeline', True)
        assert not ok and 'cleanup' in reason
        # a removed parameter is not declared: setting it is refused
        ok, _ = client.set_parameter('s_min', 3)
        assert not ok
        assert proc.poll() is None and client.state() == 'inactive'
    finally:
        client.close()
        out = _stop(proc)
    assert "configure failed: parameter 'queue_size': expected type integer" in out
    assert 'on onnxruntime (cnn_backend auto)' in out
    assert 'accepting matches with quality <= 0.1' in out  # the paper preset's rule


def test_a_removed_parameter_in_a_parameter_file_fails_configure_naming_its_replacement(
        ros_env, data):
    env, node = ros_env
    proc = _start_node(env, {'map_path': data / 'map.npz', 'compressed': True, 's_min': 5})
    try:
        client = LifecycleClient(node)
        assert client.wait(60)
        assert client.change('configure') is False
        assert client.state() == 'unconfigured' and proc.poll() is None
    finally:
        client.close()
        out = _stop(proc)
    assert "parameter 'compressed' was removed: image_topic: a topic whose name ends in " \
        "/compressed" in out
    assert "parameter 's_min' was removed: fixed by the preset" in out


def test_bad_frames_are_skipped_and_counted(ros_env, data):
    env, node = ros_env
    received, diags = [], []
    sub = node.create_subscription(Match, '/mpf/match', received.append, 100)
    dsub = node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    pub = node.create_publisher(Image, '/bad/image', 20)
    # a queue and a reader for all twelve frames: on a loaded machine the first ones would
    # otherwise be dropped (counted, by design) before they are checked, and this test is
    # about the checks
    proc = _start_node(env, {'map_path': data / 'map_sad_hog.npz', 'image_topic': '/bad/image',
                             'autostart': True, 'queue_size': 20})
    try:
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)  # let discovery finish on the node's side too
        good = Image(height=120, width=160, encoding='mono8', step=160,
                     data=np.full(160 * 120, 90, np.uint8).tobytes())
        yuv = [Image(height=120, width=160, encoding='yuv422', step=320,
                     data=bytes(320 * 120)) for _ in range(8)]
        msgs = [yuv[0],
                Image(height=120, width=160, encoding='rgb8', step=480, data=bytes(1000)),
                Image(height=0, width=0, encoding='rgb8', step=0, data=b''),
                # a valid image, but of another camera geometry than the map's 160x120
                Image(height=120, width=320, encoding='mono8', step=320,
                      data=np.full(320 * 120, 90, np.uint8).tobytes()),
                *yuv[1:], good]
        # stamps 0.1 s apart with two frames missing (after 7 intervals, so the period is
        # known): the node counts them from the stamps, rejected frames included
        tenths = [0, 1, 2, 3, 4, 5, 6, 9, 10, 11, 12, 13]
        for msg, k in zip(msgs, tenths):
            msg.header.stamp.sec, msg.header.stamp.nanosec = 50 + k // 10, (k % 10) * 10 ** 8
            pub.publish(msg)
            time.sleep(0.2)
        deadline = time.monotonic() + 20

        def stats():
            return {kv.key: kv.value for d in diags for s in d.status for kv in s.values}
        while time.monotonic() < deadline and not (
                received and stats().get('frames_processed') == '1'
                and stats().get('frames_rejected') == '11'):
            time.sleep(0.1)
    finally:
        out = _stop(proc)
        node.destroy_subscription(sub)
        node.destroy_subscription(dsub)
        node.destroy_publisher(pub)
    assert len(received) == 1 and received[0].localized is False, out
    assert stats()['frames_rejected'] == '11', (stats(), out)
    assert stats()['frames_missing_by_stamp'] == '2' and stats()['stamp_gaps'] == '1', stats()
    assert "unsupported encoding 'yuv422'" in out
    assert 'frame of 320x120 (aspect 2.667) does not match the map' in out


@pytest.mark.slow
def test_readme_main_command_runs_through_the_node_and_exits_cleanly(ros_env):
    env, _ = ros_env
    out = subprocess.run([sys.executable, '-m', 'mpf_ros', 'demo', '--places', '60', '--hz', '20'],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    summary = [line for line in out.stdout.splitlines() if line.startswith('summary:')]
    assert summary and 'frames answered by the node' in summary[0]
    n = int(summary[0].split()[1].split('/')[0])
    assert n == int(summary[0].split()[1].split('/')[1])  # every frame answered


@pytest.mark.slow
def test_fuzzed_messages_through_the_node(ros_env, tmp_path):
    """Malformed Image and CompressedImage messages published to the real node: it stays up,
    answers exactly the frames the offline decoder answers, counts the rest as rejected (none
    as failed) and names every kind of refusal in its log."""
    env, _ = ros_env
    out = subprocess.run([sys.executable, '-m', 'mpf_ros', 'fuzz', '--cases', '160',
                          '--map-cases', '0', '--methods', 'sad,hog', '--seed', '4', '--ros',
                          '--ros-cases', '160', '--json', str(tmp_path / 'fuzz.json')],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    ros = json.loads((tmp_path / 'fuzz.json').read_text())['ros']
    assert ros['violations'] == [] and ros['node_alive_at_end']
    for phase in ('raw', 'compressed'):
        p = ros['phases'][phase]
        assert p['sent'] > 30 and 0 < p['answered_by_node'] < p['sent']
        assert int(p['node_stats']['frames_rejected']) == p['sent'] - p['answered_offline']
    assert ros['refusal_kinds'] >= 10 and ros['refusal_kinds_not_logged'] == []


@pytest.mark.slow
@pytest.mark.parametrize('pipeline', [False, True])
def test_soak_with_lifecycle_cycling_and_map_swaps(ros_env, tmp_path, pipeline):
    """The 30-second soak: a 20 Hz stream while the node is deactivated/activated and swapped
    between two maps every 3 s; every processed frame answered, none from the old map (also
    with the two-stage pipeline, whose second thread must stop and restart with the node)."""
    env, _ = ros_env
    out = subprocess.run([sys.executable, '-m', 'mpf_ros', 'soak', '--minutes', '0.5',
                          '--cycle-seconds', '3', '--methods', 'sad,hog', '--json',
                          str(tmp_path / 'soak.json')] + (['--pipeline'] if pipeline else []),
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    rep = json.loads((tmp_path / 'soak.json').read_text())
    assert rep['violations'] == [] and rep['node_alive_at_end']
    assert rep['map_swaps'] >= 3 and rep['lifecycle_cycles'] >= 7
    t = rep['total']
    assert t['answered'] == t['processed'] and t['processed'] > 0.8 * 20 * 30 * 0.8
    assert t['failed'] == 0 and t['rejected'] == 0
    assert all(tr['count'] >= 3 for name, tr in rep['transitions'].items())
    lat = rep['per_minute'][0]['latency_ms']
    # recorded p50 44 ms with all four methods (a 10-minute soak on the 2-core VM; this
    # soak's sad + hog cost less); a node that queued frames instead of answering the newest
    # would be seconds behind at 20 Hz
    assert 0 < lat['p50'] <= lat['p95'] <= lat['p99'] and lat['p50'] < 500


@pytest.mark.slow
def test_bench_node_on_a_given_map_with_the_fast_path_reports_the_nodes_memory(ros_env,
                                                                               tmp_path):
    """``bench-node --map M --search fast``: the real node runs the fast path on a map written
    as ``bench`` writes one, answers the stream, and the report gives the node process's own
    RSS once the map is loaded and its peak, and it
    caches its fast-path index under its default ``fast_index_cache``."""
    env, _ = ros_env
    import numpy as np
    from mpf_ros.core.config import ExtractorConfig
    from mpf_ros.core.describe.extractor import FeatureExtractor
    from mpf_ros.tools.bench import write_synthetic_map
    ex = FeatureExtractor(ExtractorConfig())
    write_synthetic_map(tmp_path / 'map', 300, ex.config, ex, 'compact',
                        np.random.default_rng(0))
    env = dict(env, XDG_CACHE_HOME=str(tmp_path / 'xdg'))  # the node's fast_index_cache
    out = subprocess.run([sys.executable, '-m', 'mpf_ros', 'bench-node', '--map',
                          str(tmp_path / 'map'), '--search', 'fast', '--frames', '20', '--hz',
                          '10', '--json', str(tmp_path / 'bn.json')],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    rep = json.loads((tmp_path / 'bn.json').read_text())
    assert rep['n_templates'] == 300 and rep['search'] == 'fast'
    assert rep['frames_answered'] + rep['frames_dropped'] == 20 and rep['frames_answered'] > 0
    # recorded on the 2-core VM: 416 MB loaded, 446 MB peak (the node's Python, torch and the
    # network; a 300-template map is 6 MB of it): within half and twice of that
    assert 208 < rep['node_rss_mb_loaded'] <= rep['node_peak_rss_mb'] < 892
    assert 'peak' in out.stdout
    # the node cached its fast-path index where its default fast_index_cache points
    entries = list((tmp_path / 'xdg' / 'mpf_ros' / 'fast_index').glob('[0-9a-f]*'))
    assert len(entries) == 1 and (entries[0] / 'manifest.json').is_file()


@pytest.mark.slow
def test_map_from_a_robot_bag_gives_a_pose_for_the_navigation_stack(ros_env, tmp_path,
                                                                     demo_route):
    """The pose acceptance run: a bag with images and odometry written by another tool (rosbags
    directly) -> build-map --pose-topic /odom --min-spacing 0.5 -> the node with autostart:=true
    publishes /mpf/pose within two template spacings of the truth for its accepted matches, the
    debug image, and /initialpose at most once per period."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from test_poses import HZ, STEP, T0, arc, write_robot_bag
    env, node = ros_env
    n_ref = 140  # the demo route repeats places 36-48 at 148-160 (aliasing on purpose): not here
    write_robot_bag(tmp_path / 'drive', demo_route.reference[:n_ref])
    out = subprocess.run([sys.executable, '-m', 'mpf_ros', 'build-map', str(tmp_path / 'drive'),
                          '-o', str(tmp_path / 'map.npz'), '--methods', 'sad,hog',
                          '--pose-topic', '/odom', '--min-spacing', '0.5'],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f'kept {n_ref // 2} of {n_ref} frames' in out.stdout
    from mpf_ros.core.map.store import TemplateStore
    store = TemplateStore.load(tmp_path / 'map.npz')
    assert store.n_templates == n_ref // 2 and store.yaw is not None
    spacing = 2 * STEP

    poses, debug, initial = [], [], []
    subs = [node.create_subscription(PoseWithCovarianceStamped, '/mpf/pose', poses.append, 100),
            node.create_subscription(Image, '/mpf/debug_image', debug.append, 10),
            node.create_subscription(PoseWithCovarianceStamped, '/initialpose', initial.append,
                                     10)]
    pub = node.create_publisher(Image, '/camera/image_raw', 50)
    proc = _start_node(env, {'map_path': tmp_path / 'map.npz', 'preset': 'robust',
                             'autostart': True, 'queue_size': 50, 'publish_debug_image': True,
                             'initialpose_topic': '/initialpose'})
    query = [k for k, p in enumerate(demo_route.query_positions) if p <= n_ref - 6]
    try:
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        t_start = time.monotonic()
        for k in query:
            f = demo_route.query[k]
            msg = Image(height=f.shape[0], width=f.shape[1], encoding='rgb8', step=f.shape[1] * 3,
                        data=f.tobytes())
            msg.header.stamp.sec, msg.header.frame_id = k + 1, 'camera'
            pub.publish(msg)
            time.sleep(0.06)
        time.sleep(1.5)
        duration = time.monotonic() - t_start
    finally:
        text = _stop(proc)
        for s in subs:
            node.destroy_subscription(s)
        node.destroy_publisher(pub)
    assert len(poses) >= 20, text[-3000:]
    errors = []
    for p in poses:
        k = p.header.stamp.sec - 1
        x, y, yaw = arc(demo_route.query_positions[k] * STEP)
        errors.append(math.hypot(p.pose.pose.position.x - x, p.pose.pose.position.y - y))
        assert p.header.frame_id == 'map'
        cov = np.array(p.pose.covariance).reshape(6, 6)
        assert cov[0, 0] == cov[1, 1] >= spacing ** 2 * 0.9 and cov[2, 2] == 1e6
        q = p.pose.pose.orientation
        assert abs(math.hypot(q.z, q.w) - 1.0) < 1e-6
    errors = np.array(errors)
    bad = [(p.header.stamp.sec - 1, round(float(e), 1)) for p, e in zip(poses, errors) if e > 2 * spacing]
    assert not bad, (bad, len(poses))
    assert len(debug) >= 10 and debug[-1].encoding == 'rgb8'
    assert debug[-1].height > 240 and debug[-1].width > 2 * 160
    assert 1 <= len(initial) <= duration / INITIALPOSE_PERIOD + 1
    assert 'poses: 70 templates, median spacing 0.52 m' in text


def test_pose_outputs_on_a_map_without_poses_say_what_is_missing(ros_env, data):
    env, node = ros_env
    proc = _start_node(env, {'map_path': data / 'map_sad_hog.npz',
                             'initialpose_topic': '/initialpose'})
    try:
        client = LifecycleClient(node)
        assert client.wait(60)
        assert client.change('configure') is False and proc.poll() is None
        ok, reason = client.set_parameter('initialpose_topic', '/mpf/pose')
        assert not ok and 'initialpose_topic: expected a topic name other' in reason
        assert client.set_parameter('initialpose_topic', '') == (True, '')
        assert client.change('configure') and client.state() == 'inactive'
    finally:
        client.close()
        out = _stop(proc)
    assert "initialpose_topic '/initialpose' needs a map with x, y poses" in out
    assert 'has no positions' in out
    assert '/mpf/pose is not published: the map has no positions; expected x, y poses' in out
