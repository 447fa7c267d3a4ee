"""Instruction tracks: 40 tasks x 3 tracks, consistent with the task registry, ID/OOD split of the paper."""

import json
import re

import pytest

from dynin_jax.envs.mjx_libero import tasks
from dynin_jax.envs.mjx_libero.tasks import instructions

# Eval prompts of the four suites (reference/libero_tasks.md section 2), spot checks incl. Goal and Long.
EXPECTED_DIRECT = {
    ("libero_spatial", 0): "pick up the black bowl between the plate and the ramekin and place it on the plate",
    ("libero_object", 3): "pick up the bbq sauce and place it in the basket",
    ("libero_goal", 0): "open the middle drawer of the cabinet",
    ("libero_goal", 9): "put the wine bottle on the rack",
    ("libero_10", 4): "put the white mug on the left plate and put the yellow and white mug on the right plate",
    ("libero_10", 9): "put the yellow and white mug in the microwave and close it",
}


def test_tracks_and_split():
    assert instructions.TRACKS == ("direct", "commonsense", "indirect")
    assert instructions.ID_TRACKS == ("direct",) and instructions.OOD_TRACKS == ("commonsense", "indirect")
    assert [instructions.TRACK_NUMBERS[t] for t in instructions.TRACKS] == [1, 3, 4]


def test_forty_tasks_three_distinct_nonempty_tracks():
    keys = instructions.all_tasks()
    assert len(keys) == 40 and len(set(keys)) == 40
    assert {s for s, _ in keys} == set(instructions.SUITES)
    per_track = {t: [] for t in instructions.TRACKS}
    for suite, i in keys:
        texts = [instructions.get(f"{suite}/{i}", t) for t in instructions.TRACKS]
        assert all(isinstance(x, str) and x.strip() == x and len(x) > 10 for x in texts), (suite, i)
        assert len({x.lower().rstrip(".?!") for x in texts}) == 3, (suite, i)
        for t, x in zip(instructions.TRACKS, texts):
            per_track[t].append(x)
    for t, xs in per_track.items():
        assert len(set(xs)) == 40, t                       # no two tasks share a string on a track
    for (suite, i), text in EXPECTED_DIRECT.items():
        assert instructions.get(f"{suite}/{i}", "direct") == text


def test_direct_track_matches_every_registered_task():
    """Whatever suites tasks.py registers, the direct track is its eval prompt, in the same task order."""
    assert tasks.TASKS
    for t in tasks.TASKS.values():
        assert instructions.get(t, "direct") == t.instruction, t.full_name
        assert instructions.get(t.full_name, "indirect") == instructions.get(f"{t.suite}/{t.index}", "indirect")


def test_paraphrases_do_not_repeat_the_prompt():
    """OOD tracks must not contain the direct prompt verbatim (else they would test nothing)."""
    for suite, i in instructions.all_tasks():
        d = instructions.get(f"{suite}/{i}", "direct")
        for t in instructions.OOD_TRACKS:
            assert d not in instructions.get(f"{suite}/{i}", t).lower(), (suite, i, t)


def test_lookup_forms_and_errors():
    a = instructions.get("libero_goal/7", "indirect")
    assert instructions.get("goal/7", "indirect") == a
    assert instructions.get("libero_goal/turn_on_the_stove", "indirect") == a
    assert instructions.get("long/2", "direct") == "turn on the stove and put the moka pot on it"
    long_name = "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"     # libero_10 file names
    assert instructions.get(f"libero_10/{long_name}", "commonsense") == instructions.get("long/2", "commonsense")
    with pytest.raises(ValueError, match="unknown instruction track 'track4'"):
        instructions.get("goal/7", "track4")
    with pytest.raises(ValueError, match="unknown suite 'libero_90'"):
        instructions.get("libero_90/0", "direct")
    with pytest.raises(ValueError, match="out of range"):
        instructions.get("spatial/10", "direct")
    with pytest.raises(ValueError, match="no task"):
        instructions.get("spatial/pick_up_the_red_bowl", "direct")


def test_id_ood_gap():
    g = instructions.id_ood_gap({"direct": 0.9, "commonsense": 0.6, "indirect": 0.4})
    assert g == pytest.approx({"id": 0.9, "ood": 0.5, "gap": 0.4})
    g = instructions.id_ood_gap({"direct": [1.0, 0.5], "commonsense": [0.5, 0.5], "indirect": [0.0, 1.0]})
    assert g == pytest.approx({"id": 0.75, "ood": 0.5, "gap": 0.25})
    with pytest.raises(ValueError, match=r"needs success for tracks \['indirect'\]"):
        instructions.id_ood_gap({"direct": 1.0, "commonsense": 1.0})


def test_json_asset_is_well_formed():
    with open(instructions.PATH, encoding="utf-8") as f:
        raw = json.load(f)
    assert raw["tracks"] == list(instructions.TRACKS)
    for s in instructions.SUITES:
        assert [r["index"] for r in raw[s]] == list(range(10))
        for r in raw[s]:
            assert re.fullmatch(r"[a-z0-9 \-]+", r["direct"]), r["direct"]   # prompts: lower case, no punctuation
