"""Name suggestions: the closest option by difflib's ratio, only above the cutoff, names compared as text."""

import difflib

from dynin_jax.io.names import closest_name, did_you_mean


def test_the_closest_option_is_suggested():
    assert did_you_mean("goal_guidd", ["goal_guided", "action_only"]) == "; did you mean 'goal_guided'?"
    assert closest_name("latest_vaild", ("latest", "latest_valid")) == "latest_valid"


def test_nothing_is_suggested_below_the_cutoff():
    options = ["fractal20220817_data", "bridge"]
    assert difflib.SequenceMatcher(None, "zzz", "bridge").ratio() < 0.5
    assert did_you_mean("zzz", options) == "" and closest_name("zzz", options) is None
    # 'brdg' vs 'bridge': ratio 0.8; vs a cutoff above it, no hint
    assert closest_name("brdg", options, cutoff=0.6) == "bridge" and closest_name("brdg", options, cutoff=0.9) is None


def test_names_and_options_compare_as_text():
    assert did_you_mean(12, {10: "a", 120: "b"}) == "; did you mean '120'?"  # dict keys are the options
