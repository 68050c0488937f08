"""Maps that are not one continuous stretch: segments, and that nothing steps across them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.core.decide.posterior import Belief
from mpf_ros.core.decide.confidence import posterior_confidence, window_mode
from mpf_ros.core.errors import MapFormatError
from mpf_ros.core.map.segments import Segments, find_segments
from mpf_ros.core.map.store import TemplateStore
from mpf_ros.core.sequence.hmm import SpeedFilter, viterbi


def test_segments_bounds_and_crossings():
    s = Segments(12, [0, 5, 9], ['start', 'source', 'stamp gap'])
    assert s.bounds(0) == (0, 4) and s.bounds(5) == (5, 8) and s.bounds(11) == (9, 11)
    dest, off = s.crossings(2)
    assert dest.tolist() == [5, 6, 7, 9, 10, 11] and off.tolist() == [0, 1, 2, 0, 1, 2]
    assert '3 segments' in s.describe() and 'stamp gap' in s.describe()
    assert Segments.from_list(12, s.to_list()).starts.tolist() == [0, 5, 9]
    for bad in ([1], [0, 0], [0, 12], []):
        with pytest.raises(ValueError):
            Segments(12, bad)
    with pytest.raises(ValueError, match='reason'):
        Segments(12, [0, 5], ['start', 'whatever'])


def test_find_segments_from_sources_stamps_and_poses():
    from mpf_ros.core.map.segments import recording_gaps
    n = 30
    ts = np.arange(n) * 0.1
    ts[20:] += 5.0                     # a pause of 5 s in a 10 Hz recording
    assert recording_gaps(ts).tolist() == [20]
    assert recording_gaps(np.zeros(n)).size == 0 and recording_gaps(None).size == 0
    pos = np.stack([np.arange(n) * 1.0, np.zeros(n)], 1)
    pos[10:] += [40.0, 0.0]            # the poses jump 40 m
    s = find_segments(n, pos, 'xy', source_starts=[25], stamp_gaps=[20])
    # with positions, a stamp gap over which the robot did not move far is no boundary
    assert s.starts.tolist() == [0, 10, 25] and s.reasons == ['start', 'pose jump', 'source']
    s = find_segments(n, None, '', source_starts=[25], stamp_gaps=[20])
    assert s.starts.tolist() == [0, 20, 25] and s.reasons == ['start', 'stamp gap', 'source']
    assert find_segments(n).single


def test_subset_starts_a_segment_where_templates_were_left_out(demo_stores):
    ref, _ = demo_stores
    n = ref.n_templates
    keep = np.concatenate([np.arange(0, 20), np.arange(40, n)])
    part = ref.subset(keep, holes=True)
    assert part.segmentation.starts.tolist() == [0, 20]
    assert part.segmentation.reasons == ['start', 'removed templates']
    assert ref.segmentation.single and ref.subset(np.arange(10, 30)).segmentation.single
    # a map thinned evenly, or cut without holes, keeps its segments as they were
    assert ref.subset(keep).segmentation.single
    assert ref.subset(slice(None, None, 3)).segmentation.single
    pieces = dataclasses.replace(ref, segments=Segments(n, [0, 30], ['start', 'source']))
    thin = pieces.subset(np.arange(0, n, 4))
    assert thin.segmentation.starts.tolist() == [0, 8] and thin.segmentation.reasons[1] == \
        'source'


def test_segments_survive_save_and_load_and_old_maps_are_one(tmp_path, demo_stores):
    ref, _ = demo_stores
    n = ref.n_templates
    seg = Segments(n, [0, 30, 70], ['start', 'source', 'pose jump'])
    path = tmp_path / 'map.npz'
    dataclasses.replace(ref, segments=seg).save(path)
    back = TemplateStore.load(path)
    assert back.segments.starts.tolist() == [0, 30, 70]
    assert back.segments.reasons == ['start', 'source', 'pose jump']
    ref.save(tmp_path / 'one.npz')   # one stretch: no segments key, as maps before them
    from mpf_ros.core.map.store import header_of
    assert 'segments' not in header_of(tmp_path / 'one.npz')
    assert TemplateStore.load(tmp_path / 'one.npz').segmentation.single
    with pytest.raises(MapFormatError, match='segments'):
        dataclasses.replace(ref, segments=Segments(n - 1)).save(tmp_path / 'bad.npz')


def _reference_entries(f: SpeedFilter, prev: np.ndarray, first: np.ndarray) -> np.ndarray:
    """One transition of a ``SpeedFilter`` written out template by template: every state's
    best entry from its own segment (``entered`` first, then each allowed step)."""
    kept = f.entered(prev)
    out = np.full_like(prev, -np.inf)
    for i, entries in enumerate(f.entries):
        for k in range(f.n):
            for d, cost in entries:
                j = k - d
                if j >= first[k]:
                    out[i, k] = max(out[i, k], kept[i, j] + cost)
    return out


def test_speed_filter_never_steps_from_one_segment_into_the_next():
    rng = np.random.default_rng(3)
    n = 40
    seg = Segments(n, [0, 10, 13, 30])
    f = SpeedFilter(n, (0.0, 0.5, 1.0, 2.0, 3.0), 5, 1.0, 0.5, 0.95, 1e-3, 20, segments=seg)
    plain = SpeedFilter(n, (0.0, 0.5, 1.0, 2.0, 3.0), 5, 1.0, 0.5, 0.95, 1e-3, 20)
    for t in range(6):
        em = np.log(rng.uniform(1e-3, 1.0, n))
        prev = None if t == 0 else f.scores[f.t % f.history].copy()
        cur = f.step(em).copy()
        plain.step(em)
        if prev is None:
            continue
        want = _reference_entries(f, prev, seg.first)
        js, jk = f._jump[(f.t - 1) % f.history]
        want = np.maximum(want, prev[js, jk] + f.log_eps) * f.memory + em[None, :]
        assert np.allclose(cur, want)
    # the backtracked path crosses a boundary only by the jump, from the best template of
    # the frame before
    crossings = 0
    for k in range(n):
        path, _ = f.backtrack(k, 6)
        t0 = f.t - (len(path) - 1)
        for i in range(1, len(path)):
            a, b = int(path[i - 1]), int(path[i])
            if seg.first[a] != seg.first[b]:
                crossings += 1
                assert a == int(f._jump[(t0 + i - 1) % f.history][1])
    assert crossings < n
    # without segments the same emissions step across freely (the test can fail)
    assert not np.allclose(plain.scores[plain.t % plain.history],
                           f.scores[f.t % f.history])


def test_window_viterbi_never_steps_from_one_segment_into_the_next():
    rng = np.random.default_rng(5)
    n, tau = 30, 12
    seg = Segments(n, [0, 15])
    em = np.log(rng.uniform(1e-3, 1.0, (tau, n)))
    # a strong straight path from 8 to 19 across the boundary at 15
    for t in range(tau):
        em[t, 8 + t] = 0.0
    path, _ = viterbi(em, 5, 1e-3)
    assert path.tolist() == list(range(8, 20))
    path, scores = viterbi(em, 5, 1e-3, segments=seg)
    steps = [(int(a), int(b)) for a, b in zip(path[:-1], path[1:])]
    crossed = [(a, b) for a, b in steps if seg.first[a] != seg.first[b]]
    assert len(crossed) <= 1  # at most one jump across, never a run of steps
    # the scores at the new segment's first templates come from their own segment or a jump
    g = np.log(1e-3)
    assert scores[8, 15] <= max(scores[7, 15], scores[7].max() + g) + em[8, 15] + 1e-9


def test_confidence_and_interval_end_at_the_segment():
    n = 20
    seg = Segments(n, [0, 10])
    final = np.full(n, -50.0)
    final[[8, 9, 10, 11]] = 0.0        # mass on both sides of the boundary
    whole = posterior_confidence(final, 9, 2, 1.0)
    own = posterior_confidence(final, 9, 2, 1.0, segments=seg)
    assert whole == pytest.approx(1.0) and own == pytest.approx(0.5)
    b = Belief.from_scores(final, 1.0, segments=seg)
    assert b.mass(9, 2) == pytest.approx(0.5)
    lo, hi = b.interval(9, 0.95)
    assert lo >= 0 and hi == 9         # the interval stops at the segment's end
    # the window centred on 9 holds all four only when it reaches across the boundary;
    # within a segment every window holds two, and the first of the ties is 7's
    assert window_mode(final, 2, 1.0) == 9
    assert window_mode(final, 2, 1.0, segments=seg) == 7


def test_engines_on_a_map_in_pieces_match_and_agree(demo_stores):
    """The exact and the fast path honour the same segments: a map cut in three gives the
    same answers on both when the fast path covers the whole map."""
    from mpf_ros.tools.evaluate import run_on_descriptors
    ref, query = demo_stores
    n = ref.n_templates
    part = dataclasses.replace(ref, segments=Segments(n, [0, n // 3, (2 * n) // 3]))
    cfg = engine_config_from_preset('robust')
    exact = run_on_descriptors(part, query, cfg).results[:60]
    fast = run_on_descriptors(part, query, cfg, search='fast',
                              fast_options={'candidates': n, 'sample': n,
                                            'beam': n}).results[:60]
    same = np.mean([a.template == b.template for a, b in zip(exact, fast)])
    assert same >= 0.95
    for res in (exact, fast):
        for r in res:
            if r.localized:
                lo, hi = part.segmentation.bounds(r.template)
                assert lo <= r.interval_low <= r.template <= r.interval_high <= hi


def _folder(path, frames):
    import cv2
    path.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(path / f'{i:04d}.png'), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    return path


def test_build_map_reports_segments_of_sources_stamp_gaps_and_pose_jumps(tmp_path, demo_route,
                                                                           capsys):
    from mpf_ros.cli import main
    a = _folder(tmp_path / 'a', demo_route.reference[:12])
    b = _folder(tmp_path / 'b', demo_route.reference[20:30])
    out = tmp_path / 'two.npz'
    assert main(['build-map', str(a), str(b), '-o', str(out), '--methods', 'sad,cnn']) == 0
    printed = capsys.readouterr().out
    assert '2 segments: 0..11 (start), 12..21 (source)' in printed
    two = TemplateStore.load(out)
    assert two.n_templates == 22 and two.segments.starts.tolist() == [0, 12]
    assert two.verification is not None and two.verification.basis is not None
    # one folder with a metadata CSV: a pause in the stamps, then a jump in the positions
    meta = tmp_path / 'meta.csv'
    rows = ['name,timestamp']
    for i in range(12):
        rows.append(f'{i:04d}.png,{100 + 0.1 * i + (3.0 if i >= 7 else 0.0):.3f}')
    meta.write_text('\n'.join(rows) + '\n')
    assert main(['build-map', str(a), '-o', str(tmp_path / 'gap.npz'), '--methods', 'sad',
                 '--metadata', str(meta)]) == 0
    assert '2 segments: 0..6 (start), 7..11 (stamp gap)' in capsys.readouterr().out
    rows = ['name,timestamp,x,y']
    for i in range(12):
        rows.append(f'{i:04d}.png,{100 + 0.1 * i + (3.0 if i >= 7 else 0.0):.3f},'
                    f'{i + (50 if i >= 4 else 0)},0')
    meta.write_text('\n'.join(rows) + '\n')
    assert main(['build-map', str(a), '-o', str(tmp_path / 'jump.npz'), '--methods', 'sad',
                 '--metadata', str(meta)]) == 0
    # the positions say the robot moved on steadily over the pause: only the jump splits it
    assert '2 segments: 0..3 (start), 4..11 (pose jump)' in capsys.readouterr().out
    assert main(['build-map', str(a), '-o', str(tmp_path / 'one.npz'), '--methods', 'sad']) == 0
    assert '1 segment (12 templates)' in capsys.readouterr().out


def test_a_place_mapped_twice_counts_once_where_the_map_has_positions():
    """Two laps of one route: the posterior split between a place's two templates is one
    place's mass on a map with positions, and half of it on a map without."""
    n = 20
    seg = Segments(n, [0, 10])
    final = np.full(n, -50.0)
    final[[4, 14]] = 0.0               # template 4 of lap one and 14 of lap two
    pos = np.stack([np.r_[np.arange(10), np.arange(10)] * 2.0, np.zeros(n)], 1)
    placed = seg.with_positions(pos, 'xy')
    assert placed.twins(4, 1, 3, 5).tolist() == [13, 14, 15]
    assert posterior_confidence(final, 4, 1, 1.0, segments=seg) == pytest.approx(0.5)
    assert posterior_confidence(final, 4, 1, 1.0, segments=placed) == pytest.approx(1.0)
    assert Belief.from_scores(final, 1.0, segments=placed).mass(4, 1) == pytest.approx(1.0)
    assert Belief.from_scores(final, 1.0, segments=seg).mass(4, 1) == pytest.approx(0.5)
    assert not Segments(n).with_positions(pos, 'xy').trivial and Segments(n).trivial


def _filter_probabilities(level, emissions, n):
    from mpf_ros.core.sequence.offroute import off_probability
    f = SpeedFilter(n, (0.0, 0.5, 1.0, 2.0), 5, 2.0, 1.0, 0.95, 1e-3, 20, off_level=level)
    out = []
    for em in emissions:
        cur = f.step(em)
        out.append(off_probability(cur.max(axis=0), f.off.score, 1.0 / 0.3))
    return out


def test_a_path_that_drives_past_the_end_of_the_map_goes_off_the_route():
    """A robot tracked at one template a frame to the map's end, then seeing places the map
    does not hold: the mass that walked past the end is off the route at once (without the
    off-route state, all of it piles up on the last template), and comes back when the
    frames match the map again."""
    rng = np.random.default_rng(1)
    n = 40
    ems = []
    for t in range(60):
        em = np.log(rng.uniform(0.05, 0.4, n)) * 2     # nothing matches well ...
        if t < 30:
            em[10 + t] = 0.0                            # ... but the route: 10 .. 39
        elif t >= 45:
            em[t - 45] = 0.0                            # back on the route at its start
        ems.append(em)
    p = _filter_probabilities(-1.0, ems, n)
    assert max(p[5:29]) < 0.01                          # on the route
    assert min(p[31:45]) > 0.9                          # past its end
    assert max(p[52:]) < 0.01                           # back on it
    f = SpeedFilter(n, (0.0, 0.5, 1.0, 2.0), 5, 2.0, 1.0, 0.95, 1e-3, 20)
    for em in ems[:33]:
        cur = f.step(em)
    # without it, 3 frames past the end the last templates still hold the mass
    assert posterior_confidence(cur.max(axis=0), n - 2, 1, 0.3) > 0.99


def test_off_route_is_reported_and_never_accepted_in_a_hole(demo_route, demo_stores):
    """A map without a stretch of the route: the frames there are reported off the route,
    none is accepted, and the route is accepted again after it."""
    from mpf_ros.tools.evaluate import run_on_descriptors
    ref, query = demo_stores
    n = ref.n_templates
    gt = demo_route.ground_truth
    hole = range(60, 100)
    keep = np.array([k for k in range(n) if k not in hole])
    part = ref.subset(keep, holes=True)
    inside = [i for i in range(len(gt)) if gt[i] and all(r in hole for r in gt[i])]
    assert len(inside) >= 20
    res = {}
    for level in (None, -1.0):
        cfg = dataclasses.replace(engine_config_from_preset('robust'), off_route_level=level)
        res[level] = run_on_descriptors(part, query, cfg).results
    off = res[-1.0]
    assert not any(off[i].accepted for i in inside)
    assert sum(off[i].off_route for i in inside) >= len(inside) // 2
    after = [i for i in range(inside[-1] + 1, min(inside[-1] + 40, len(gt)))]
    right = [i for i in after if off[i].accepted and int(keep[off[i].template]) in gt[i]]
    assert right and right[0] - after[0] <= 15
    # the test can fail: without the off-route state many of the hole's frames are accepted
    assert sum(res[None][i].accepted for i in inside) >= 5
