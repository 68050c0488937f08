"""The whole core pipeline on the built-in demo route, the CLI, and real data when present."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mpf_ros.core.config import EngineConfig
from mpf_ros.core.localizer import Localizer
from mpf_ros.core.eval.metrics import GroundTruth
from mpf_ros.tools.evaluate import report, run_on_descriptors

from conftest import DATA

ROOT = Path(__file__).resolve().parents[1]


def _score(demo_route, demo_stores, **cfg):
    ref, query = demo_stores
    out = run_on_descriptors(ref, query, EngineConfig(**cfg))
    return report(out.results, GroundTruth(demo_route.ground_truth), 'standard')


def _score_preset(demo_route, demo_stores, preset):
    from mpf_ros.core.config import engine_config_from_preset
    ref, query = demo_stores
    out = run_on_descriptors(ref, query, engine_config_from_preset(preset))
    return report(out.results, GroundTruth(demo_route.ground_truth), 'standard')


def test_core_imports_without_ros():
    code = ('import sys, mpf_ros.core, mpf_ros.core.localizer, mpf_ros.tools.evaluate; '
            'bad = [m for m in sys.modules if m.startswith("rclpy") or m.endswith("_msgs")]; '
            'print(bad); sys.exit(1 if bad else 0)')
    subprocess.run([sys.executable, '-c', code], check=True, cwd=ROOT, timeout=600)


def test_fusion_beats_every_single_method_on_demo_route(demo_route, demo_stores):
    singles = {m: _score(demo_route, demo_stores, methods=m, fusion='none')
               for m in ('sad', 'hog', 'cnn', 'cnnd')}
    best = {k: max(s[k] for s in singles.values()) for k in ('recall_at_1', 'auc', 'max_f1',
                                                            'recall_at_100p')}
    fused = _score(demo_route, demo_stores, fusion='none')
    mpf = _score(demo_route, demo_stores, fusion='mpf')
    # the acceptance decision: fusion is far more trustworthy than any single method
    assert fused['auc'] > best['auc']
    assert fused['recall_at_100p'] > 1.5 * best['recall_at_100p']
    assert mpf['recall_at_100p'] > 2 * best['recall_at_100p']
    assert mpf['recall_at_1'] >= 0.85 and fused['recall_at_1'] >= best['recall_at_1'] - 0.02
    assert singles['hog']['recall_at_1'] < 0.5  # each method has its weak stretches
    robust = _score_preset(demo_route, demo_stores, 'robust')
    for key, value in best.items():
        assert robust[key] > value + 0.02, key  # the robust preset: clearly, on every metric


@pytest.mark.slow
def test_streaming_images_equals_stored_descriptors(demo_route, demo_stores, extractor):
    ref, query = demo_stores
    cfg = EngineConfig(fusion='mpf')
    offline = run_on_descriptors(ref, query, cfg).results[:40]
    loc = Localizer(ref, cfg, extractor=extractor)
    live = [loc.process(img) for img in demo_route.query[:40]]
    assert [(r.template, r.quality) for r in live] == [(r.template, r.quality) for r in offline]
    assert live[3].status == 'not_localized' and live[4].localized


@pytest.mark.slow
def test_evaluate_cli_json_contract(tmp_path, demo_route):
    import cv2
    for name, frames in (('ref', demo_route.reference[:80]), ('query', demo_route.query[:80])):
        (tmp_path / name).mkdir()
        for i, f in enumerate(frames):
            cv2.imwrite(str(tmp_path / name / f'{i:04d}.png'), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    gt = tmp_path / 'gt.csv'
    gt.write_text('query_index,reference_indices\n' + ''.join(
        f'{i},{" ".join(map(str, sorted(s)))}\n' for i, s in enumerate(demo_route.ground_truth[:80])))
    run = [sys.executable, '-m', 'mpf_ros']
    subprocess.run(run + ['build-map', str(tmp_path / 'ref'), '-o', str(tmp_path / 'map.npz'),
                          '--methods', 'sad,hog'], check=True, cwd=ROOT, timeout=600)
    subprocess.run(run + ['evaluate', '--reference', str(tmp_path / 'map.npz'), '--query',
                          str(tmp_path / 'query'), '--gt', str(gt), '--methods', 'sad,hog',
                          '--fusion', 'none', '--preset', 'paper', '--json',
                          str(tmp_path / 'out.json'),
                          '--plot', str(tmp_path / 'pr.png')], check=True, cwd=ROOT, timeout=600)
    out = json.loads((tmp_path / 'out.json').read_text())
    for key in ('recall_at_100p', 'auc', 'max_f1', 'recall_at_1', 'n_queries', 'ms_per_frame',
                'pr_points'):
        assert key in out
    assert out['n_queries'] == 80 and out['recall_at_1'] > 0.5
    assert (tmp_path / 'pr.png').stat().st_size > 1000
    # every 2nd query frame: half the queries, each scored against its own ground truth
    shown = subprocess.run(run + ['evaluate', '--reference', str(tmp_path / 'map.npz'),
                          '--query',
                          str(tmp_path / 'query'), '--gt', str(gt), '--methods', 'sad,hog',
                          '--fusion', 'none', '--preset', 'paper', '--query-stride', '2',
                          '--breakdown', '--json',
                          str(tmp_path / 'fast.json')], check=True, cwd=ROOT,
                   capture_output=True, text=True, timeout=600)
    fast = json.loads((tmp_path / 'fast.json').read_text())
    assert fast['n_queries'] == 40 and fast['query_stride'] == 2
    strided_gt = demo_route.ground_truth[:80:2]
    hits = [m['template'] in strided_gt[m['frame']] for m in fast['matches'] if m['quality']]
    assert fast['recall_at_1'] == pytest.approx(sum(hits) / 40)
    # the breakdown: one speed (2x), no speed change, and the map's places split in two
    rows = {r['group']: r for r in fast['breakdown']}
    assert rows['speed 2x']['recall_at_1'] == pytest.approx(fast['recall_at_1'])
    assert not any('since a speed change' in g for g in rows)
    assert rows['featureless place']['n_correct'] + rows['textured place']['n_correct'] == \
        sum(hits)
    printed = [line for line in shown.stdout.splitlines() if line.startswith('speed 2x')]
    assert printed and f"{rows['speed 2x']['recall_at_1']:.3f}" in printed[0]
    # the robust preset's matches carry the share of matches hindsight revised
    subprocess.run(run + ['evaluate', '--reference', str(tmp_path / 'map.npz'), '--query',
                          str(tmp_path / 'query'), '--gt', str(gt), '--methods', 'sad,hog',
                          '--preset', 'robust', '--json', str(tmp_path / 'robust.json')],
                   check=True, cwd=ROOT, timeout=600)
    robust = json.loads((tmp_path / 'robust.json').read_text())
    rates = [m['revision_rate'] for m in robust['matches'] if m['status'] == 'localized']
    assert rates and all(0.0 <= r <= 1.0 for r in rates)
    assert all(m['revision_rate'] is None for m in fast['matches'])  # paper: no hindsight
    bad = subprocess.run(run + ['evaluate', '--reference', str(tmp_path / 'nope'), '--query',
                                str(tmp_path / 'query'), '--tolerance', '2'],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and 'does not exist' in bad.stderr


@pytest.mark.slow
@pytest.mark.skipif(not (DATA / 'corridor').is_dir(),
                    reason=f'real data not found at {DATA} (shared/data is not beside the repo)')
def test_corridor_real_data(extractor):
    from mpf_ros.tools.traverse import build_from_source
    ref = build_from_source(DATA / 'corridor' / 'ref', extractor.config, extractor)
    query = build_from_source(DATA / 'corridor' / 'query', extractor.config, extractor)
    gt = GroundTruth.from_csv(DATA / 'corridor' / 'ground_truth.csv', query.n_templates)
    s = report(run_on_descriptors(ref, query, EngineConfig(fusion='mpf')).results, gt,
               'standard')
    assert s['recall_at_1'] >= 0.65


@pytest.mark.slow
@pytest.mark.skipif(not (DATA / 'gardens_point').is_dir(),
                    reason=f'real data not found at {DATA} (shared/data is not beside the repo)')
def test_accepted_stays_right_under_a_viewpoint_shift(extractor):
    """Gardens Point day -> night with the night camera turned by ~15 % of its field of view
    (a stand-in for the other side of the path): the robust preset matches worse, and what it
    accepts keeps the preset's promise, precision >= .99, also with the robot at half the
    mapping speed. Recorded (2-core VM): unverified 105 and 104 accepted, 0 wrong (README,
    "Under a synthetic viewpoint change"); with verification 185 and 178 accepted, 0 and 1
    wrong (results/trust/protocol.json has the stride-1 run)."""
    import argparse
    from functools import partial

    from mpf_ros.tools import speed_protocol

    from mpf_ros.core.config import engine_config_from_preset
    from mpf_ros.core.describe.imageops import viewpoint_shift
    from mpf_ros.tools.traverse import build_from_source
    gp = DATA / 'gardens_point'
    ref = build_from_source(gp / 'day_right', extractor.config, extractor)
    query = build_from_source(gp / 'night_right', extractor.config, extractor,
                              transform=partial(viewpoint_shift, frac=0.15))
    gt = GroundTruth.from_csv(gp / 'ground_truth.csv', query.n_templates)
    s = report(run_on_descriptors(ref, query, engine_config_from_preset('robust')).results,
               gt, 'standard', 'confidence')
    assert s['recall_at_1'] >= 0.85
    assert s['n_accepted'] >= 150 and s['precision_at_threshold'] >= 0.99
    args = argparse.Namespace(query_stride=1, reference_stride=2, speed_profile=None)
    ref2, query2, gt2 = speed_protocol.apply(ref, query, gt, args)
    assert ref2.n_templates == (ref.n_templates + 1) // 2
    s2 = report(run_on_descriptors(ref2, query2, engine_config_from_preset('robust')).results,
                gt2, 'standard', 'confidence')
    assert s2['recall_at_1'] >= 0.85
    assert s2['n_accepted'] >= 150 and s2['precision_at_threshold'] >= 0.99


@pytest.mark.parametrize('appended', [7, 6, 4, 3, 2, 0])
def test_evaluate_scores_recorded_match_messages(tmp_path, appended):
    from mpf_ros.bags import MATCH_TYPE, typestore
    from rosbags.rosbag2 import StoragePlugin, Writer
    # every release of Match: the current one, the one before the status, the one before the
    # interval, the one before
    # verified, the one before
    # revision_rate (confidence and speed appended) and the first (none of them)
    legacy = appended == 0
    ts = typestore(appended=appended)
    Match = ts.types[MATCH_TYPE]
    Header = ts.types['std_msgs/msg/Header']
    Time = ts.types['builtin_interfaces/msg/Time']
    bag = tmp_path / 'matches'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection('/mpf/match', MATCH_TYPE, typestore=ts)
        for i in range(10):
            loc = i >= 4
            extra = {} if legacy else {'confidence': 1.0 - 0.05 * i if loc else float('nan'),
                                       'speed': 1.0 if loc else float('nan')}
            if appended >= 3:
                extra['revision_rate'] = 0.1 if loc else float('nan')
            if appended >= 4:
                extra['verified'] = False
            if appended >= 6:
                extra['interval_low'] = extra['interval_high'] = -1
            if appended >= 7:
                extra['status'] = 'localized' if loc else 'not_localized'
            m = Match(header=Header(stamp=Time(sec=i, nanosec=0), frame_id='camera'),
                      localized=loc, template_index=(i if i != 7 else 30) if loc else -1,
                      template_name='', template_stamp=Time(sec=0, nanosec=0),
                      quality=0.05 * i if loc else float('nan'), accepted=loc,
                      sequence_length=5 if loc else 0, methods=['sad'],
                      vote_weights=np.array([1.0], np.float32), frame_index=i, **extra)
            w.write(conn, i * 10 ** 9, ts.serialize_cdr(m, MATCH_TYPE))
    out = tmp_path / 'rec.json'
    subprocess.run([sys.executable, '-m', 'mpf_ros', 'evaluate', '--matches-bag', str(bag),
                    '--tolerance', '1', '--n-templates', '40', '--json', str(out)],
                   check=True, cwd=ROOT, timeout=600)
    s = json.loads(out.read_text())
    assert s['n_queries'] == 10 and s['recall_at_1'] == pytest.approx(0.5)  # frames 4-6, 8, 9
    assert s['recall_at_100p'] == pytest.approx(0.3)  # 4, 5, 6 correct, then 7 wrong
    # accepted: frames 4-9, of which 7 is wrong
    assert s['precision_at_threshold'] == pytest.approx(5 / 6)
    assert s['recall_at_threshold'] == pytest.approx(0.5)
    by_conf = subprocess.run(
        [sys.executable, '-m', 'mpf_ros', 'evaluate', '--matches-bag', str(bag), '--tolerance',
         '1', '--n-templates', '40', '--pr-score', 'confidence'], cwd=ROOT,
        capture_output=True, text=True, timeout=600)
    if legacy:
        assert by_conf.returncode != 0 and 'no confidence field' in by_conf.stderr
    else:
        assert by_conf.returncode == 0 and 'R@100P 0.300' in by_conf.stdout


def test_ablation_rows_give_what_evaluate_gives(demo_stores):
    """The ablation replays precomputed distances through an engine per row; each row must be
    exactly what ``evaluate`` (a Localizer on stored descriptors) computes with its flags,
    verification off (the rows are the engine's alone: distances hold no cells)."""
    from mpf_ros.core.config import engine_config_from_preset
    from experiments.ablation import query_distances, run_engine
    from mpf_ros.tools.evaluate import run_on_descriptors
    ref, query = demo_stores
    distances = query_distances(ref, query)
    for preset, overrides in (('paper', {}), ('robust', {}),
                              ('robust', {'stationary_discount': 0.0})):
        cfg = engine_config_from_preset(preset, **overrides, verify=False)
        replay, _ = run_engine(distances, cfg)
        direct = run_on_descriptors(ref, query, cfg).results
        assert [(r.template, r.quality, r.accepted, r.sequence_length) for r in replay] == \
            [(r.template, r.quality, r.accepted, r.sequence_length) for r in direct]
