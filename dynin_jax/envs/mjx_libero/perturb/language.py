"""Instruction rewrites of the `language` family: synonyms (1), polite request (2), the commonsense (3) and indirect
(4) instruction tracks, and the indirect track behind a distracting preamble (5)."""

from __future__ import annotations

import re

from ..tasks import instructions

LANGUAGE_LEVELS = (None, "synonyms", "polite request", "commonsense track", "indirect track",
                   "indirect track behind a distracting preamble")
_SYNONYMS = (
    (("pick up", "grab"), ("place", "set"), ("put", "place"), ("black", "dark"), ("turn on", "switch on"),
     ("open", "pull open"), ("push", "slide"), ("basket", "bin"), ("cabinet", "cupboard"), ("close", "shut")),
    (("pick up", "take"), ("place", "put"), ("put", "move"), ("black", "black-colored"), ("turn on", "start"),
     ("open", "slide open"), ("push", "shove"), ("basket", "hamper"), ("cabinet", "chest of drawers"),
     ("close", "push shut")),
)
_POLITE = ("please {}", "could you {}?", "would you kindly {}")
_PREAMBLES = ("Sorry to interrupt while you are busy.", "The room is a bit of a mess today.",
              "Here is the next thing I need.")


def synonym_rewrite(text: str, table) -> str:
    pattern = re.compile(r"\b(" + "|".join(re.escape(a) for a, _ in table) + r")\b")
    lookup = dict(table)
    return pattern.sub(lambda m: lookup[m.group(1)], text)


def language_variants(task, level: int) -> list:
    """Rewrites of the task instruction at a language level (variant 0 is the env's `instruction`)."""
    if level == 0:
        return [task.instruction]
    direct = task.instruction
    syn = [synonym_rewrite(direct, t) for t in _SYNONYMS]
    syn = [s if s != direct else f"go ahead and {direct}" for s in syn]
    if level == 1:
        return syn
    if level == 2:
        return [frame.format(s) for frame, s in zip(_POLITE, syn + syn[:1])]
    if level == 3:
        return [instructions.get(task, "commonsense")]
    ind = instructions.get(task, "indirect")
    if level == 4:
        return [ind]
    return [f"{pre} {ind}" for pre in _PREAMBLES]
