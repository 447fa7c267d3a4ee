"""Objective schedule: integer weights, smooth round robin period, O(1) random access, counts."""

import collections

import pytest

from dynin_jax.objectives import Objective, ObjectiveSchedule
from dynin_jax.objectives.schedule import integer_weights

PO, WM, TU, GP = Objective.PO, Objective.WM, Objective.TU, Objective.GP
STAGE1 = {"po": 0.65, "wm": 0.20, "tu": 0.05, "gp": 0.10}


def sequential_stream(weights, n):
    """Independent endless smooth weighted round robin (no period assumption)."""
    order = [PO, WM, TU, GP]
    total = sum(weights.values())
    credit = {o: 0 for o in order}
    out = []
    for _ in range(n):
        for o in order:
            credit[o] += weights.get(o, 0)
        best = order[0]
        for o in order[1:]:
            if credit[o] > credit[best]:
                best = o
        credit[best] -= total
        out.append(best)
    return out


def test_integer_weights():
    assert integer_weights(STAGE1) == {PO: 13, WM: 4, TU: 1, GP: 2}
    assert integer_weights({"PO": 0.5, "WM": 0.5}) == {PO: 1, WM: 1, TU: 0, GP: 0}
    assert integer_weights({PO: 2, GP: 6}) == {PO: 1, WM: 0, TU: 0, GP: 3}
    assert integer_weights({"po": 1 / 3, "wm": 2 / 3}) == {PO: 1, WM: 2, TU: 0, GP: 0}


def test_period_counts_and_hand_prefix():
    s = ObjectiveSchedule(STAGE1, requests_per_step=4)
    assert len(s.period) == 20
    assert collections.Counter(s.period) == {PO: 13, WM: 4, TU: 1, GP: 2}
    # hand-run smooth weighted round robin (credits +13,+4,+1,+2; winner pays 20; ties PO, WM, TU, GP)
    assert s.at(0) == (PO, WM, PO, PO)
    assert s.at(1) == (GP, PO, PO, WM)
    assert s.at(2) == (PO, PO, TU, PO)  # slot 10: PO and TU tie at 10, PO wins
    assert s.at(3) == (WM, PO, PO, GP)
    assert s.at(4) == (PO, PO, WM, PO)
    assert s.at(5) == s.at(0)
    assert s.counts(5) == {PO: 13, WM: 4, TU: 1, GP: 2}


def test_random_access_equals_sequential():
    s = ObjectiveSchedule(STAGE1, requests_per_step=4)
    stream = sequential_stream(s.weights, 4 * 1001)
    assert s.at(1000) == tuple(stream[4000:4004])
    assert [o for n in range(1001) for o in s.at(n)] == stream
    odd = ObjectiveSchedule(STAGE1, requests_per_step=3)  # steps straddle period boundaries
    assert odd.at(1000) == tuple(stream[3000:3003])


@pytest.mark.parametrize("steps", [0, 1, 3, 7, 50, 123])
def test_counts_match_enumeration(steps):
    s = ObjectiveSchedule(STAGE1, requests_per_step=3)
    got = collections.Counter(o for n in range(steps) for o in s.at(n))
    assert s.counts(steps) == {o: got.get(o, 0) for o in (PO, WM, TU, GP)}


def test_zero_ratio_never_appears():
    s = ObjectiveSchedule({"po": 0.8, "wm": 0.2, "tu": 0.0}, requests_per_step=2)
    assert s.objectives == (PO, WM)
    seen = {o for n in range(100) for o in s.at(n)}
    assert seen == {PO, WM}
    assert s.counts(10) == {PO: 16, WM: 4, TU: 0, GP: 0}


def test_po_only_schedule():
    s = ObjectiveSchedule({"po": 1.0}, requests_per_step=8)
    assert s.at(12345) == (PO,) * 8


@pytest.mark.parametrize("exposure,match", [
    ({"po": -0.1, "wm": 1.0}, r"exposure\[po\]=-0.1"),
    ({"po": 0.0, "wm": 0.0}, "all zero"),
    ({}, "all zero"),
    ({"policy": 1.0}, "unknown objective 'policy'"),
    ({"po": float("nan")}, "finite"),
    ({"po": 0.5, "PO": 0.5}, "twice"),
])
def test_bad_exposure(exposure, match):
    with pytest.raises(ValueError, match=match):
        ObjectiveSchedule(exposure, requests_per_step=4)


def test_bad_steps():
    with pytest.raises(ValueError, match="requests_per_step"):
        ObjectiveSchedule(STAGE1, requests_per_step=0)
    s = ObjectiveSchedule(STAGE1, requests_per_step=4)
    with pytest.raises(ValueError, match="step"):
        s.at(-1)
