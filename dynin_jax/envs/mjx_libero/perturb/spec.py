"""LIBERO-Plus perturbations: the switches (one level per family), their parsing, and the magnitude of each level
(reference/libero_tasks.md section 6).

    p = parse_perturb('camera=2,light=1')            # Perturbation(camera=2, light=1), other families off
    env = make('libero_spatial/0', num_envs=N, cameras=(...), perturb=p)
    describe(p)                                      # the magnitudes applied, for robustness tables

Seven families, one level each: 0 = off, 1..5 = LIBERO-Plus difficulty levels. A level fixes the magnitude;
the direction / sign / variant of each perturbation is drawn per env from the env's reset keys (so a reset
is a pure function of its keys). Where each family acts:

  camera      agentview only: elevation about a y-parallel axis through the pivot (0, 0, 0.8), orbit about
              the world z axis (azimuth), distance to the pivot scaled (position only), then camera-local
              roll (about the optical axis) and tilt (about the camera y axis). Applied to the model's
              cam_pos / cam_quat for that env just before rendering.
  robot       arm joints of the initial state replaced by q0 + r * u (q0 = robosuite init_qpos, u a random
              unit vector in 7-D joint space, r = 0.1 * level rad), as LIBERO-Plus replaces init_qpos.
  language    the instruction rewritten: synonyms (1), polite request (2), commonsense description (3),
              indirect paraphrase (4), indirect paraphrase behind a distracting preamble (5); tracks from
              `instructions.py`.
  light       intensity (scaled up or down), direction (light positions and spot directions rotated about the
              world z axis, spots tilted) and colour (tinted) of the scene lights and the headlight.
  background  table colour (1, 2), table texture (3), table texture + wall colour (4), table + wall textures
              (5). Textures are builtin procedural maps compiled into the model only when this family is on.
  noise       agentview image only, after rendering: one of motion blur, Gaussian blur, zoom blur, fog, glass
              blur per env (LIBERO-Plus's five kinds; level L = their sub-level 2L of 10). Pixel magnitudes are
              given at 256x256 and scaled with the image width.
  layout      every BDDL table/floor region an object is placed in is shifted by the LIBERO-Plus median shift of
              the level (0.9 / 1.9 / 2.8 / 3.7 / 4.6 cm) in a random direction; objects stacked on a shifted
              object move with it; objects on fixtures stay. Directions are redrawn (32 candidates) until no two
              objects overlap more than they did before. The extra distractor objects of LIBERO-Plus (`_add_N`)
              are not rebuilt.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .image_noise import NOISE_KINDS, NOISE_REF_SIZE, noise_params
from .language import LANGUAGE_LEVELS
from .textures import TABLE_TEXTURES

FAMILIES = ("camera", "robot", "language", "light", "background", "noise", "layout")
MAX_LEVEL = 5

# ---- magnitudes per level (index = level) ------------------------------------------------------------------
CAMERA_PIVOT = np.array([0.0, 0.0, 0.8])
CAMERA_AZIMUTH_DEG = (0, 15, 30, 45, 60, 75)         # LIBERO-Plus: +-1..75 deg
CAMERA_ELEVATION_DEG = (0, 3, 6, 9, 12, 15)          # LIBERO-Plus: 0 or 15 deg
CAMERA_DISTANCE_SCALE = (1.0, 1.2, 1.4, 1.6, 1.8, 2.0)  # LIBERO-Plus: 1.15..2.00
CAMERA_LOCAL_DEG = (0, 2, 4, 6, 8, 10)               # LIBERO-Plus rot/tilt: +-2..10 deg
ROBOT_RADIUS_RAD = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
LIGHT_INTENSITY_STEP = 0.15                          # factor 1 +- 0.15 * level
LIGHT_AZIMUTH_DEG = (0, 18, 36, 54, 72, 90)
LIGHT_TILT_DEG = (0, 3, 6, 9, 12, 15)
LIGHT_TINT = (0.0, 0.08, 0.16, 0.24, 0.32, 0.40)
LIGHT_HUES = ((1.0, 0.72, 0.42), (0.55, 0.70, 1.0), (0.62, 1.0, 0.62), (1.0, 0.58, 0.88))
BACKGROUND_TINT = (0.0, 0.3, 0.7, 0.0, 0.7, 0.0)    # colour mix toward a random colour (levels 1, 2; wall 4)
LAYOUT_SHIFT_M = (0.0, 0.009, 0.019, 0.028, 0.037, 0.046)
LAYOUT_CANDIDATES = 32


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """One level per family: 0 = off, 1..5 = LIBERO-Plus difficulty."""
    camera: int = 0
    robot: int = 0
    language: int = 0
    light: int = 0
    background: int = 0
    noise: int = 0
    layout: int = 0

    def __post_init__(self):
        for f in FAMILIES:
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= MAX_LEVEL:
                raise ValueError(f"perturbation level for {f!r} must be an int in 0..{MAX_LEVEL}, got {v!r}")

    @property
    def active(self) -> tuple:
        """Families with a level > 0, in FAMILIES order."""
        return tuple(f for f in FAMILIES if getattr(self, f))

    def __bool__(self) -> bool:
        return bool(self.active)

    def __str__(self) -> str:
        return ",".join(f"{f}={getattr(self, f)}" for f in self.active) or "none"


def parse_perturb(spec) -> Perturbation:
    """'camera=2,light=1' -> Perturbation(camera=2, light=1). '' / 'none' / None -> no perturbation."""
    if spec is None or isinstance(spec, Perturbation):
        return spec or Perturbation()
    if not isinstance(spec, str):
        raise ValueError(f"perturbation spec must be a string like 'camera=2,light=1', got {spec!r}")
    text = spec.strip()
    if text.lower() in ("", "none", "off"):
        return Perturbation()
    levels = {}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        name, sep, lv = item.partition("=")
        name, lv = name.strip().lower(), lv.strip()
        if name not in FAMILIES:
            raise ValueError(f"unknown perturbation family {name!r} in {spec!r}; families: {', '.join(FAMILIES)}")
        if not sep or not lv.isdigit() or not 0 <= int(lv) <= MAX_LEVEL:
            raise ValueError(f"perturbation {name!r} needs a level 0..{MAX_LEVEL} (e.g. '{name}=2'), got {item!r}")
        if name in levels:
            raise ValueError(f"perturbation family {name!r} given twice in {spec!r}")
        levels[name] = int(lv)
    return Perturbation(**levels)


# ---- magnitudes (for tables) --------------------------------------------------------------------------------

def describe(p: Perturbation, image_size: int = NOISE_REF_SIZE) -> dict:
    """{family: {level, magnitudes...}} for the active families (what a robustness table should show)."""
    p = parse_perturb(p)
    out = {}
    for f in p.active:
        L = getattr(p, f)
        d = {"level": L}
        if f == "camera":
            d.update(azimuth_deg=CAMERA_AZIMUTH_DEG[L], elevation_deg=CAMERA_ELEVATION_DEG[L],
                     distance_scale=CAMERA_DISTANCE_SCALE[L], roll_deg=CAMERA_LOCAL_DEG[L],
                     tilt_deg=CAMERA_LOCAL_DEG[L], pivot=CAMERA_PIVOT.tolist(),
                     signs="azimuth, roll, tilt signs random per env; elevation upward", camera="agentview")
        elif f == "robot":
            d.update(joint_offset_norm_rad=ROBOT_RADIUS_RAD[L], direction="random unit vector in 7-D per env",
                     base="robosuite init_qpos")
        elif f == "language":
            d.update(rewrite=LANGUAGE_LEVELS[L])
        elif f == "light":
            d.update(intensity_factor=(round(1 - LIGHT_INTENSITY_STEP * L, 4), round(1 + LIGHT_INTENSITY_STEP * L, 4)),
                     azimuth_deg=LIGHT_AZIMUTH_DEG[L], spot_tilt_deg=LIGHT_TILT_DEG[L], tint=LIGHT_TINT[L],
                     signs="darker or brighter, rotation sign, tilt direction and hue random per env")
        elif f == "background":
            d.update(table=("colour mix %.1f" % BACKGROUND_TINT[L]) if L <= 2 else "texture",
                     wall={1: "unchanged", 2: "unchanged", 3: "unchanged", 4: "colour mix %.1f" % BACKGROUND_TINT[4],
                           5: "texture"}[L],
                     textures=len(TABLE_TEXTURES) if L >= 3 else 0)
        elif f == "noise":
            d.update(camera="agentview", kinds={k: noise_params(k, L, image_size) for k in NOISE_KINDS},
                     kind="one of the five per env", image_size=image_size)
        elif f == "layout":
            d.update(region_shift_m=LAYOUT_SHIFT_M[L], direction="uniform per region per env",
                     distractors_added=0)
        out[f] = d
    return out
