"""The fuzz cases through the localizer node (``fuzz --ros``): the image cases published to a
node started on the fuzz map, raw then compressed, its answers and its log compared with the
offline outcomes of the same cases (``fuzz.Case`` objects: ``mpf_ros/tools/fuzz.py``)."""

from __future__ import annotations

import re
import time
from pathlib import Path

from mpf_ros.ros.image_conversion import refusal_kind

def run_ros(cases: list, offline: list[dict], map_path: Path, methods: str,
            hz: float = 20.0) -> dict:
    """Publish ``cases`` to the localizer node (raw ones, then compressed ones after a
    cleanup/configure on ``/mpf_fuzz/image/compressed``) and compare with the offline outcomes."""
    import os
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    import subprocess
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from mpf_ros_msgs.msg import Match
    from rclpy.duration import Duration
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CompressedImage, Image

    from mpf_ros.ros.client import LifecycleClient
    from mpf_ros.ros.launch import spinning_node, start_localizer, stop_localizer
    from mpf_ros.ros.play import wait_for_subscribers

    matches: list = []
    diags: list = []
    report = {'phases': {}}
    proc = start_localizer({'map_path': map_path, 'image_topic': '/mpf_fuzz/image',
                            'queue_size': 100},
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with spinning_node('mpf_fuzz') as node:
            node.create_subscription(Match, '/mpf/match', matches.append, 1000)
            node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 100)
            client = LifecycleClient(node)
            if not client.wait(60):
                raise TimeoutError('the localizer node did not come up within 60 s')
            qos = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                             reliability=ReliabilityPolicy.RELIABLE)
            for compressed in (False, True):
                phase = 'compressed' if compressed else 'raw'
                topic = '/mpf_fuzz/image' + ('/compressed' if compressed else '')
                if compressed:
                    client.change('deactivate')
                    client.change('cleanup')
                    ok, reason = client.set_parameter('image_topic', topic)
                    if not ok:
                        raise RuntimeError(f'image_topic:={topic} refused: {reason}')
                if not (client.change('configure') and client.change('activate')):
                    raise RuntimeError(f'the node did not configure/activate ({phase})')
                msg_type = CompressedImage if compressed else Image
                pub = node.create_publisher(msg_type, topic, qos)
                if not wait_for_subscribers(pub, 1, 30.0, 1.0):
                    raise TimeoutError('the node did not subscribe within 30 s')
                diags.clear()
                mine = [i for i, c in enumerate(cases) if c.compressed == compressed]
                first = len(matches)
                t0 = time.monotonic()
                for k, i in enumerate(mine):
                    msg = msg_type()
                    for key, value in cases[i].fields.items():
                        if key == 'data':
                            value = bytes(value)
                        setattr(msg, key, value)
                    msg.header.stamp = Time(sec=i + 1, nanosec=0)
                    delay = t0 + k / hz - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    pub.publish(msg)
                pub.wait_for_all_acked(Duration(seconds=30))
                answered_offline = {i for i in mine if offline[i]['outcome'] == 'answered'}
                deadline = time.monotonic() + 60
                stats: dict = {}
                while time.monotonic() < deadline:
                    stats = {kv.key: kv.value for d in list(diags) for s in d.status
                             for kv in s.values}
                    done = sum(int(stats.get(k, 0)) for k in ('frames_processed',
                                                              'frames_rejected',
                                                              'frames_failed'))
                    if done >= len(mine) and len(matches) - first >= len(answered_offline):
                        break
                    time.sleep(0.2)
                got = {m.header.stamp.sec - 1 for m in matches[first:]}
                report['phases'][phase] = {
                    'sent': len(mine), 'answered_offline': len(answered_offline),
                    'answered_by_node': len(got), 'node_stats': stats,
                    'answered_but_refused_offline': sorted(got - answered_offline),
                    'refused_but_answered_offline': sorted(answered_offline - got)}
                node.destroy_publisher(pub)
            client.change('deactivate')
            client.change('cleanup')
            client.close()
    finally:
        alive = proc.poll() is None
        stop_localizer(proc)
        out = proc.stdout.read() if proc.stdout else ''
    report['node_alive_at_end'] = alive
    logged = {refusal_kind(m.group(1)) for m in
              re.finditer(r'skipped frame: (.*) \(\d+ of this kind', out)}
    kinds = {refusal_kind(o['reason']) for o in offline if o['outcome'] == 'refused'}
    report['refusal_kinds'] = len(kinds)
    report['refusal_kinds_not_logged'] = sorted(kinds - logged)
    report['log_lines_skipped_frame'] = out.count('skipped frame:')
    violations = []
    if not alive:
        violations.append('the node died')
    for phase, r in report['phases'].items():
        if r['answered_but_refused_offline'] or r['refused_but_answered_offline']:
            violations.append(f'{phase}: node and offline disagree')
        if r['node_stats'].get('frames_failed', '0') != '0':
            violations.append(f'{phase}: frames_failed {r["node_stats"].get("frames_failed")}')
        if int(r['node_stats'].get('frames_rejected', -1)) != r['sent'] - r['answered_offline']:
            violations.append(f'{phase}: frames_rejected {r["node_stats"].get("frames_rejected")}'
                              f' != {r["sent"] - r["answered_offline"]} refused offline')
    if report['refusal_kinds_not_logged']:
        violations.append(f'{len(report["refusal_kinds_not_logged"])} kinds of refusal not '
                          'in the log')
    report['violations'] = violations
    report['log_tail'] = out[-3000:]
    return report
