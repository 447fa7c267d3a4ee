"""Generated reach-to-target trajectories: the embedded default data of the tiny config.

A square gripper moves on a plane towards the coloured target named in the instruction, then closes.
Images are small renders (a few coloured squares), so every objective has real structure to learn:
Policy (where to move), World Modeling (where the gripper ends up), Goal-State Prediction (the final
image) and Task Understanding (which colour was named).
"""

from __future__ import annotations

import numpy as np

from dynin_jax.data.episodes import Episode

COLORS = {"red": (220, 40, 40), "green": (40, 200, 60), "blue": (40, 70, 230), "yellow": (230, 210, 40)}
VERBS = ("move the gripper to the {} target", "reach the {} square", "go to the {} block and grasp it")
BACKGROUND = (90, 90, 90)
GRIPPER_OPEN, GRIPPER_CLOSED = (250, 250, 250), (150, 60, 200)


def _render(size: int, targets: dict[str, np.ndarray], pos: np.ndarray, gripper: float) -> np.ndarray:
    img = np.empty((size, size, 3), np.uint8)
    img[:] = BACKGROUND
    half = max(size // 8, 1)

    def square(center, color, half_side):
        c = np.clip(np.round(center * (size - 1)).astype(int), 0, size - 1)
        img[max(c[1] - half_side, 0):c[1] + half_side, max(c[0] - half_side, 0):c[0] + half_side] = color

    for name, p in targets.items():
        square(p, COLORS[name], half)
    square(pos, GRIPPER_OPEN if gripper > 0.5 else GRIPPER_CLOSED, max(half - 1, 1))
    return img


def generate_episode(rng: np.random.Generator, *, image_size: int = 32, num_steps: int = 16,
                     num_targets: int = 2, max_speed: float = 0.12, source: str = "synthetic_reach") -> Episode:
    """One episode: `num_steps` actions, `num_steps + 1` images and proprio rows (gripper x, y, open)."""
    names = list(rng.choice(list(COLORS), size=num_targets, replace=False))
    cells = rng.choice(16, size=num_targets, replace=False)  # targets on a 4x4 grid of cell centres
    targets = {n: np.array([(c % 4 + 0.5) / 4, (c // 4 + 0.5) / 4]) for n, c in zip(names, cells)}
    goal_name = names[0]
    goal = targets[goal_name]
    pos = rng.uniform(0.05, 0.95, size=2)
    gripper = 1.0
    images, actions = [_render(image_size, targets, pos, gripper)], []
    proprio = [[pos[0], pos[1], gripper]]
    for _ in range(num_steps):
        delta = goal - pos
        dist = np.linalg.norm(delta)
        step = delta if dist <= max_speed else delta / dist * max_speed
        step = step + rng.normal(0, 0.005, size=2)
        gripper = 0.0 if dist < 0.06 else 1.0
        actions.append([step[0], step[1], 0.0, 0.0, 0.0, 0.0, gripper])
        pos = np.clip(pos + step, 0.0, 1.0)
        images.append(_render(image_size, targets, pos, gripper))
        proprio.append([pos[0], pos[1], gripper])
    verb = VERBS[int(rng.integers(len(VERBS)))]
    return Episode(images=np.stack(images), actions=np.asarray(actions, np.float32),
                   instruction=verb.format(goal_name), source=source, proprio=np.asarray(proprio, np.float32))


def generate_dataset(seed: int, num_episodes: int, **kw) -> list[Episode]:
    rng = np.random.default_rng(seed)
    return [generate_episode(rng, **kw) for _ in range(num_episodes)]
