"""Instruction tracks for the 40 LIBERO tasks (a fixed set written for this project: assets/instructions.json).

    instructions.get('libero_goal/7', 'indirect')   # "I'm about to start cooking, so the stove needs to be on."
    instructions.get(env.task, 'commonsense')

Tracks follow the paper's VLABench protocol: 'direct' = the eval prompt (Track 1, in-distribution),
'commonsense' = objects named by what they are for or look like (Track 3), 'indirect' = an indirect request or
a statement of need (Track 4). ID success = direct; OOD success = mean(commonsense, indirect); gap = ID - OOD.
"""

from __future__ import annotations

import functools
import json
import os

from .spec import SUITE_ALIASES, SUITES

TRACKS = ("direct", "commonsense", "indirect")
TRACK_NUMBERS = {"direct": 1, "commonsense": 3, "indirect": 4}
ID_TRACKS = ("direct",)
OOD_TRACKS = ("commonsense", "indirect")
PATH = os.path.join(os.path.dirname(__file__), "assets", "instructions.json")


@functools.lru_cache(maxsize=1)
def load() -> dict:
    """{suite: [ {index, direct, commonsense, indirect}, ... 10 ]} from assets/instructions.json."""
    with open(PATH, encoding="utf-8") as f:
        raw = json.load(f)
    out = {}
    for s in SUITES:
        rows = raw.get(s)
        if not isinstance(rows, list) or [r.get("index") for r in rows] != list(range(len(rows))):
            raise ValueError(f"{PATH}: suite {s!r} must be a list of entries with index 0..n-1")
        for r in rows:
            for t in TRACKS:
                if not isinstance(r.get(t), str) or not r[t].strip():
                    raise ValueError(f"{PATH}: {s}/{r['index']} has no {t!r} instruction")
        out[s] = rows
    return out


def _check_track(track):
    if track not in TRACKS:
        raise ValueError(f"unknown instruction track {track!r}; tracks: {', '.join(TRACKS)}")


def _suite(s):
    s = SUITE_ALIASES.get(s, s)
    if s not in SUITES:
        raise ValueError(f"unknown suite {s!r}; suites: {', '.join(SUITES)} (or {', '.join(SUITE_ALIASES)})")
    return s


def _entry(task) -> dict:
    rows = load()
    if hasattr(task, "suite") and hasattr(task, "index"):
        suite = _suite(task.suite)
        if not 0 <= task.index < len(rows[suite]):
            raise ValueError(f"{suite} has no task index {task.index} in {PATH}")
        e = rows[suite][task.index]
        instr = getattr(task, "instruction", None)
        if instr is not None and instr != e["direct"]:
            raise ValueError(f"task {suite}/{task.index} instruction {instr!r} differs from the direct track "
                             f"{e['direct']!r} in {PATH} (task order or spelling out of sync)")
        return e
    if not isinstance(task, str) or "/" not in task:
        raise ValueError(f"task must be a TaskSpec or '<suite>/<index or file name>', got {task!r}")
    suite, name = task.split("/", 1)
    suite = _suite(suite)
    if name.isdigit():
        if int(name) >= len(rows[suite]):
            raise ValueError(f"task index {name} out of range for {suite} (0..{len(rows[suite]) - 1})")
        return rows[suite][int(name)]
    spoken = name.strip().replace("_", " ")
    for e in rows[suite]:
        # libero_10 file names carry a scene prefix ('LIVING_ROOM_SCENE2_put both ...'): match the ending.
        if spoken == e["direct"] or spoken.endswith(" " + e["direct"]):
            return e
    raise ValueError(f"no task {task!r} in {suite} (use '{suite}/<index>' or the task's file name)")


def get(task, track: str) -> str:
    """The instruction of `task` (TaskSpec, '<suite>/<index>' or '<suite>/<file name>') on `track`."""
    _check_track(track)
    return _entry(task)[track]


def all_tasks() -> list:
    """[(suite, index)] for the 40 tasks, suites in LIBERO order."""
    return [(s, r["index"]) for s in SUITES for r in load()[s]]


def _mean(v, track):
    if isinstance(v, (int, float)):
        return float(v)
    try:
        vals = [float(x) for x in v]
    except TypeError:
        raise ValueError(f"success for track {track!r} must be a number or a list of numbers, got {v!r}") from None
    if not vals:
        raise ValueError(f"success for track {track!r} is an empty list")
    return sum(vals) / len(vals)


def id_ood_gap(success_by_track: dict) -> dict:
    """{'direct': s1, 'commonsense': s3, 'indirect': s4} (numbers, or per-task lists averaged) ->
    {'id': s1, 'ood': mean(s3, s4), 'gap': id - ood}, the paper's ID/OOD split."""
    missing = [t for t in ID_TRACKS + OOD_TRACKS if t not in success_by_track]
    if missing:
        raise ValueError(f"id_ood_gap needs success for tracks {missing} (got {sorted(success_by_track)})")
    s = {t: _mean(success_by_track[t], t) for t in ID_TRACKS + OOD_TRACKS}
    id_ = sum(s[t] for t in ID_TRACKS) / len(ID_TRACKS)
    ood = sum(s[t] for t in OOD_TRACKS) / len(OOD_TRACKS)
    return {"id": id_, "ood": ood, "gap": id_ - ood}
