"""The 40 LIBERO tasks and what belongs to each: goal predicates, stored initial states, instruction tracks.

    spec.py          Pred, Region, TaskSpec, BDDL parsing; suite names, aliases and step limits
    suites.py        the 40 tasks; get_task / suite_tasks / canonical_suite / select_tasks
    predicates.py    On/In/Open/Close/Turnon/Turnoff compiled against a scene into array functions
    init_states.py   the 50 stored initial states per task (assets/init_states/<suite>.npz) and their seeds
    instructions.py  the direct / commonsense / indirect instruction tracks (assets/instructions.json)
"""

from .spec import MAX_STEPS, SUITE_ALIASES, SUITES, Pred, Region, TaskSpec, parse_preds
from .suites import TASKS, canonical_suite, get_task, select_tasks, suite_tasks

__all__ = ["MAX_STEPS", "SUITE_ALIASES", "SUITES", "TASKS", "Pred", "Region", "TaskSpec", "canonical_suite",
           "get_task", "parse_preds", "select_tasks", "suite_tasks"]
