"""Geometric verification (core/decide/verify.py): the inlier count, the stored cells and the
verifier's decision."""

import dataclasses

import numpy as np
import pytest

from mpf_ros.core.decide import verify
from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.core.localizer import Localizer
from mpf_ros.core.decide.verify import Verifier, inliers, inliers_many, translation_votes
from mpf_ros.core.describe.cells import Cells, quantise_rows


def test_translation_votes_counts_the_best_shift_by_brute_force():
    rng = np.random.default_rng(1)
    grid = (6, 9)
    for _ in range(50):
        i = rng.integers(0, 54, 30)
        j = rng.integers(0, 54, 30)
        for radius in (0, 1):
            dy, dx = j // 9 - i // 9, j % 9 - i % 9
            best = max(int(np.sum((abs(dy - sy) <= radius) & (abs(dx - sx) <= radius)))
                       for sy in range(-6, 7) for sx in range(-9, 10))
            assert translation_votes(i, j, grid, radius) == best


def _cells_of_shifted(rng, grid=(8, 10), dims=16, dy=1, dx=2):
    """Unit cells of a random 'image' and of the same scene moved by (dy, dx) cells (the cells
    that move out of view replaced by fresh ones)."""
    h, w = grid
    scene = rng.normal(size=(h + 8, w + 8, dims)).astype(np.float32)
    a = scene[4:4 + h, 4:4 + w].reshape(h * w, dims)
    b = scene[4 + dy:4 + dy + h, 4 + dx:4 + dx + w].reshape(h * w, dims)
    b = b + 0.3 * rng.normal(size=b.shape).astype(np.float32)
    unit = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)  # noqa: E731
    return unit(a), unit(b), unit(rng.normal(size=a.shape).astype(np.float32))


@pytest.mark.parametrize('model', ['similarity', 'homography', 'translation'])
def test_a_moved_view_has_many_more_inliers_than_another_place(model):
    """First principles: the same scene moved by a few cells shares every cell still in view
    (here 8 x 10 minus the strip that moved out: 48 of 80) under one shift; an unrelated
    image's mutual neighbours are scattered (a handful agree by chance)."""
    rng = np.random.default_rng(0)
    a, moved, other = _cells_of_shifted(rng)
    true = inliers(moved, a, (8, 10), 1.0, model)
    wrong = inliers(other, a, (8, 10), 1.0, model)
    assert true >= 40, true
    assert wrong <= 12, wrong
    assert inliers_many(moved, np.stack([a, a]), (8, 10), 1.0, model) == [true, true]


def test_a_known_pair_of_the_demo_route(demo_route, extractor):
    """Real cells of the bundled network: a query frame of the demo route against its own
    place and a far one (the route's ground truth)."""
    assert extractor.cells, 'the bundled network hands out the verification cells'
    q = 10
    true_ref = min(demo_route.ground_truth[q])
    far = (true_ref + len(demo_route.reference) // 2) % len(demo_route.reference)
    qc = extractor.extract(demo_route.query[q])['cells']
    tc = extractor.extract(demo_route.reference[true_ref])['cells']
    fc = extractor.extract(demo_route.reference[far])['cells']
    grid = extractor.cells_grid
    assert grid == (14, 14) and qc.shape == (196, 112)
    true, wrong = inliers(qc, tc, grid), inliers(qc, fc, grid)
    assert true >= 2 * wrong and true >= 20, (true, wrong)


def _map_cells(n=40, grid=(6, 6), dims=12, seed=0):
    """Random unit cells of ``n`` templates and the map's projected Cells of them (onto
    ``dims // 2`` directions)."""
    rng = np.random.default_rng(seed)
    rows = rng.normal(size=(n, grid[0] * grid[1], dims)).astype(np.float32)
    rows /= np.linalg.norm(rows, axis=2, keepdims=True)
    return rows, Cells(quantise_rows(rows), grid, 9).projected(dims // 2)


def test_projected_cells_keep_their_basis_and_refuse_bad_shapes():
    rows, cells = _map_cells()
    assert cells.basis.shape == (12, 6) and cells.codes.shape == (40, 36, 6)
    np.testing.assert_allclose(cells.basis.T @ cells.basis, np.eye(6), atol=1e-5)
    assert cells.projected() is cells
    assert cells.subset(slice(0, 10)).n == 10
    with pytest.raises(ValueError, match='cells per image'):
        Cells(cells.codes, (5, 5), 9, cells.basis)
    with pytest.raises(ValueError, match='int8'):
        Cells(cells.codes.astype(np.int16), cells.grid, 9, cells.basis)


def test_the_verifier_refuses_nothing_before_it_has_seen_decoys_and_on_a_tiny_map():
    """The stated fallback: no match is verified before MIN_DECOYS decoy sums (10 frames) or
    on a map too short to hold a decoy outside the shift window."""
    rows, cells = _map_cells(n=40)
    v = Verifier(cells)
    path = []
    for t in range(verify.MIN_DECOYS // len(verify.DECOYS) - 1):
        path.append(t)
        verdict = v.step(rows[t], path)
        assert not verdict.verified and verdict.decoy == float('inf') and verdict.ratio == 0
    _, tiny = _map_cells(n=2 * verify.SHIFT + 1)
    v = Verifier(tiny)
    for t in range(30):
        verdict = v.step(rows[t % 9], [t % 9])
        assert not verdict.verified
    assert v.step(None, [0]) is None  # a frame without cells restarts the window


def test_the_verifier_confirms_a_true_path_and_not_a_wrong_one():
    """A query that is the map itself with noise: its true path sums all cells at shift 0,
    far above the decoys (other places); a path through the wrong places does not."""
    rng = np.random.default_rng(7)  # not the cells' own seed: the noise must not be a map row
    rows, cells = _map_cells(n=60, grid=(14, 14), dims=64, seed=3)
    v = Verifier(cells)
    out = []
    for t in range(30):
        noisy = rows[t] + 0.05 * rng.normal(size=rows[t].shape).astype(np.float32)
        out.append(v.step(noisy, list(range(t + 1))))
    assert out[-1].verified and out[-1].shift == 0 and out[-1].ratio >= verify.MARGIN
    v.reset()
    for t in range(30):
        noisy = rows[t] + 0.05 * rng.normal(size=rows[t].shape).astype(np.float32)
        wrong = [(k + 30) % 60 for k in range(t + 1)]
        assert not v.step(noisy, wrong).verified


def test_a_path_that_lags_at_its_newest_frame_is_not_confirmed_there():
    """Where the robot sped up, the path's older frames are right and its newest is several
    templates behind: the window's sum still peaks at shift 0, but the newest frame's own
    inliers peak where the robot is, so the lagging report is not verified (AGREE_RADIUS).
    The same frames on the right path are."""
    rng = np.random.default_rng(11)
    rows, cells = _map_cells(n=60, grid=(14, 14), dims=64, seed=5)

    def noisy(k):
        return rows[k] + 0.05 * rng.normal(size=rows[k].shape).astype(np.float32)
    lag = verify.SHIFT  # templates the newest report is behind the robot
    for behind in (False, True):
        v = Verifier(cells)
        for t in range(20):
            v.step(noisy(t), list(range(t + 1)))
        true_place = 20 + lag  # the robot jumped ahead; the path says 20
        path = list(range(20)) + [20 if behind else true_place]
        verdict = v.step(noisy(true_place), path)
        # the window sum alone would confirm the lagging path at shift 0
        assert verdict.shift == 0 and verdict.ratio >= verify.MARGIN
        assert verdict.verified is (not behind)


def test_a_map_without_cells_runs_unverified_and_says_so(demo_stores, caplog):
    ref, query = demo_stores
    assert ref.verification is not None and ref.verification.basis is not None
    bare = dataclasses.replace(ref, verification=None)
    cfg = engine_config_from_preset('robust')
    with caplog.at_level('WARNING', logger='mpf_ros'):
        loc = Localizer(bare, cfg, load_extractor=False)
    assert loc.verifier is None and 'rebuild it with build-map' in loc.unverified_reason
    assert 'no verification cells' in caplog.text
    assert loc.verification().startswith('off (the map holds no verification cells')
    plain = Localizer(ref, cfg.replace(verify=False), load_extractor=False)
    for i in range(query.n_templates):
        desc = {m: query.descriptors[m][i] for m in cfg.methods}
        a, b = loc.process_descriptors(desc), plain.process_descriptors(desc)
        assert (a.template, a.accepted, a.verified) == (b.template, b.accepted, False)


def test_verification_on_the_demo_route_keeps_the_precision_promise(demo_stores, demo_route):
    """The demo route through the robust preset, verified and not (the same run). Recorded
    (2-core VM): 218 of 241 accepted unverified, none wrong; 227 with verification, 2 wrong
    (frames 121-122, 1-2 places beyond the +-2 tolerance: the path overshot where the robot
    slowed into a stop, and the geometry confirmed the overshoot). The promise checked is the
    preset's: precision of accepted >= .99, and verification only adds acceptances."""
    ref, query = demo_stores
    cfg = engine_config_from_preset('robust')
    loc = Localizer(ref, cfg, load_extractor=False)
    assert loc.verification().startswith('on (block 9 cells, 14 x 14, 64 dimensions')
    verified = accepted = wrong = plain_accepted = 0
    for i in range(query.n_templates):
        desc = {m: query.descriptors[m][i] for m in cfg.methods}
        desc['cells'] = query.verification.channel_rows(i)
        r = loc.process_descriptors(desc)
        u = loc.last_unverified
        assert not u.verified and (r.accepted or not u.accepted)
        if u.accepted:
            assert r.template == u.template  # an engine acceptance is never moved
        plain_accepted += u.accepted
        verified += r.verified
        if r.accepted:
            accepted += 1
            wrong += r.template not in demo_route.ground_truth[i]
    assert verified > 0 and accepted > plain_accepted
    assert (accepted - wrong) / accepted >= 0.99, (wrong, accepted)
