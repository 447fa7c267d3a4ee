"""Balanced distributed rotation (SPEC §6): group balance, Latin-square coverage, disjoint ranks, resume."""

import os

import numpy as np
import pytest

from dynin_jax.data.rotation import RankStream, RotationPlan, SourceIndex, balance_groups, registry_sources
from dynin_jax.data.rotation import main as rotation_main
from dynin_jax.data.transforms import REGISTRY_PATH

MIXTURE = os.path.join(os.path.dirname(REGISTRY_PATH), "stage1_mixture.json")


def _sources(seed=0, n_sources=12):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_sources):
        n = int(rng.integers(3, 400)) if i % 4 else int(rng.integers(1500, 3000))  # a few large sources
        steps = rng.integers(2, 60, n)
        out.append(SourceIndex(f"s{i}", float(rng.choice([0.1, 0.5, 1.0, 2.0, 3.0])), steps,
                               np.zeros(n, np.int32), np.arange(n, dtype=np.int32)))
    return out


@pytest.mark.parametrize("kind", ["transitions", "trajectories"])
def test_group_masses_within_5_percent(kind):
    plan = RotationPlan.build(_sources(), kind, num_groups=8, horizon=3)
    m = plan.group_masses()
    assert plan.imbalance() < 0.05, m
    # masses are w_i * N_i, and records cover every usable episode exactly once
    for si, s in enumerate(plan.sources):
        recs = sorted((r.start, r.stop) for r in plan.records if r.source == si)
        assert recs[0][0] == 0 and recs[-1][1] == s.num_episodes
        assert all(a[1] == b[0] for a, b in zip(recs, recs[1:]))
    want = sum(s.weight * s.usable(kind, 3).sum() for s in plan.sources)
    assert m.sum() == pytest.approx(want)


def test_paper_scale_plan_has_99_records_balanced():
    plan = RotationPlan.build(registry_sources(MIXTURE, REGISTRY_PATH, "transitions"), "transitions",
                              num_records=99, horizon=5)
    assert len(plan.records) == 99 and len({r.source for r in plan.records}) == 48
    assert plan.imbalance() < 0.05


def test_balance_groups_by_hand():
    groups = balance_groups([5, 4, 3, 3, 3], 2)  # LPT gives 5+3+3 / 4+3 = 11/7; a swap reaches 9/9
    loads = sorted(sum([5, 4, 3, 3, 3][i] for i in g) for g in groups)
    assert loads == [9, 9]


def test_latin_square_coverage():
    plan = RotationPlan.build(_sources(), "transitions", num_groups=8, horizon=3, seed=7)
    G = plan.num_groups
    for e in range(2 * G):  # every epoch covers every group exactly once across the lanes
        assert sorted(plan.lane_group(l, e) for l in range(G)) == list(range(G))
    for l in range(G):  # every lane covers all groups in G epochs (any G consecutive epochs)
        assert sorted(plan.lane_group(l, e) for e in range(3, 3 + G)) == list(range(G))


def test_ranks_of_a_lane_are_disjoint_and_cover_the_group():
    plan = RotationPlan.build(_sources(), "trajectories", num_groups=8, horizon=1)
    num_ranks = 32
    for e in (0, 5):
        for lane in range(8):
            ranks = range(lane, num_ranks, 8)
            eps = [set(zip(ep.source.tolist(), ep.episode.tolist()))
                   for ep in (plan.rank_epoch(e, r, num_ranks, block=2) for r in ranks)]
            for i in range(len(eps)):
                for j in range(i + 1, len(eps)):
                    assert not eps[i] & eps[j]
            group = plan.lane_group(lane, e)
            blocks = plan.group_blocks(group, 2)
            all_eps = {(s, x) for s, a, b in blocks for x in range(a, b)}
            assert set().union(*eps) <= all_eps  # only this lane's group is read
            assert all(plan.rank_epoch(e, r, num_ranks).group == group for r in ranks)


def test_sample_counts_follow_the_weights():
    src = [SourceIndex("a", 0.25, np.full(400, 11), np.zeros(400, np.int32), np.arange(400, dtype=np.int32)),
           SourceIndex("b", 2.0, np.full(50, 11), np.zeros(50, np.int32), np.arange(50, dtype=np.int32))]
    plan = RotationPlan.build(src, "transitions", num_groups=1, horizon=2)
    ep = plan.rank_epoch(0, 0, 1)
    per = {s: ep.counts[ep.source == s].sum() for s in (0, 1)}
    assert per[0] == pytest.approx(0.25 * 400 * 10, rel=0.05) and per[1] == 2 * 50 * 10
    refs = [ep[p] for p in range(len(ep))]
    assert all(0 <= r.t <= 10 - 2 for r in refs)  # T_a = 10 transitions, chunk of 2
    assert len({(r.source, r.episode, r.t) for r in refs if r.source == 1}) > 0.5 * 50 * 9


def test_resume_equals_uninterrupted():
    src = [SourceIndex(f"s{i}", 1.0 + i, np.full(30, 12), np.zeros(30, np.int32), np.arange(30, dtype=np.int32))
           for i in range(5)]
    plan = RotationPlan.build(src, "transitions", num_groups=4, horizon=2)
    full = RankStream(plan, 3, 8, stream="po", window=64)
    seq = [full[p] for p in range(3000)]
    assert full.state(2999)["epoch"] >= 3  # crosses several virtual epochs
    for cut in (0, 17, 1234, 2999):
        state = full.state(cut)
        fresh = RankStream(plan, 3, 8, stream="po", window=64)
        start = fresh.position_of({"epoch": state["epoch"], "offset": state["offset"]})
        assert start == cut
        assert [fresh[p] for p in range(start, min(start + 200, 3000))] == seq[cut:cut + 200]
    other = RankStream(plan, 3, 8, stream="wm", window=64)
    assert [other[p] for p in range(50)] != seq[:50]  # objectives get their own permutations


@pytest.mark.parametrize("args, says", [
    (["--shards", "{tmp}/none"], "--shards {tmp}/none is not a directory"),
    (["--registry-counts", "--mixture", "{tmp}/none.json"], "--mixture {tmp}/none.json does not exist"),
    (["--registry-counts", "--ranks", "0"], "--ranks must be >= 1, got 0"),
    (["--registry-counts", "--groups", "0"], "--groups must be >= 1, got 0"),
    (["--registry-counts", "--mixture", "{tmp}/layout.json"], "mixture {tmp}/layout.json: expected {'sources'"),
    (["--registry-counts", "--mixture", "{tmp}/typo.json"], "'bridge_orgi' is not in the registry"),
    (["--shards", "{tmp}", "--mixture", "{tmp}/typo.json"], "none of the 1 mixture sources has shards under"),
])
def test_report_cli_bad_input_is_one_line(tmp_path, capsys, args, says):
    (tmp_path / "layout.json").write_text('{"mixture": {"kuka": 1.0}}')
    (tmp_path / "typo.json").write_text('{"sources": [{"name": "bridge_orgi", "weight": 1}]}')
    with pytest.raises(SystemExit) as e:
        rotation_main(["report"] + [a.replace("{tmp}", str(tmp_path)) for a in args])
    err = capsys.readouterr().err.splitlines()
    assert e.value.code == 2 and len(err) == 1, err
    assert err[0].startswith("python -m dynin_jax.data.rotation: error: ")
    assert says.replace("{tmp}", str(tmp_path)) in err[0]
    if "typo" in args[-1] and "--registry-counts" in args:
        assert "did you mean 'bridge_orig'?" in err[0]
