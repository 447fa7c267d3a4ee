"""The batched state arrays predicates, observations and experts read (same for both backends)."""

from __future__ import annotations

from typing import Any

import flax.struct


@flax.struct.dataclass
class Readout:
    """Position-level quantities after a control step (fresh kinematics and contacts).

    qpos: [N, nq]; qvel: [N, nv]; xpos: [N, nbody, 3]; xmat: [N, nbody, 3, 3];
    site_xpos: [N, nsite, 3]; site_xmat: [N, nsite, 3, 3];
    touching: bool[N, P] for the env's contact entity pairs (`Env.contact_pairs`).
    """
    qpos: Any
    qvel: Any
    xpos: Any
    xmat: Any
    site_xpos: Any
    site_xmat: Any
    touching: Any
