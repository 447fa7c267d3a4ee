"""LIBERO-Plus perturbations as composable switches (reference/libero_tasks.md section 6).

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
import math

import numpy as np

FAMILIES = ("camera", "robot", "language", "light", "background", "noise", "layout")
MAX_LEVEL = 5
_TAG = 0x5E7B_0000          # folded into the reset keys so perturbation draws are independent of init draws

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
NOISE_KINDS = ("motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur")
NOISE_REF_SIZE = 256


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

def noise_params(kind: str, level: int, width: int = NOISE_REF_SIZE) -> dict:
    """Parameters of one noise kind at a level (LIBERO-Plus sub-level s = 2 * level of 1..10)."""
    s = 2 * level
    px = width / NOISE_REF_SIZE
    if kind == "motion_blur":
        return {"radius_px": (5 + 30 * (s - 1) / 9) * px, "sigma_px": (2 + 2 * (s - 1)) * px,
                "angle_deg": "uniform +-45 per env"}
    if kind == "gaussian_blur":
        return {"sigma_px": float(s) * px}
    if kind == "zoom_blur":
        return {"max_zoom": 1.10 + 0.44 * (s - 1) / 9}
    if kind == "fog":
        return {"strength": 0.5 + 0.5 * (s - 1)}
    if kind == "glass_blur":
        return {"sigma_px": (0.5 + 2.0 * (s - 1) / 9) * px, "shuffle_px": max(1, round((1 + 4 * (s - 1) / 9) * px)),
                "iterations": 2}
    raise ValueError(f"unknown noise kind {kind!r}; kinds: {NOISE_KINDS}")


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


# ---- geometry helpers ---------------------------------------------------------------------------------------

def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def quat_to_mat(q):
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def mat_to_quat(m):
    import mujoco
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(m, np.float64).reshape(-1))
    return q


def camera_pose(pos, quat, azimuth_deg, elevation_deg, scale, roll_deg, tilt_deg, pivot=CAMERA_PIVOT):
    """Perturbed world camera pose (pos float[3], quat w x y z float[4]).

    Elevation raises the camera about the y-parallel axis through the pivot (for a camera on the +x side),
    azimuth orbits it about the world z axis through the pivot, the pivot distance is scaled, then the camera
    is rolled about its optical axis (local z) and tilted about its local y axis.
    """
    g = rot_z(math.radians(azimuth_deg)) @ rot_y(-math.radians(elevation_deg))
    p = pivot + scale * (g @ (np.asarray(pos, np.float64) - pivot))
    r = g @ quat_to_mat(quat) @ rot_z(math.radians(roll_deg)) @ rot_y(math.radians(tilt_deg))
    return p, mat_to_quat(r)


# ---- image noise (numpy, uint8 [H, W, 3] -> uint8 [H, W, 3]) ---------------------------------------------------

def _to_float(img):
    return np.asarray(img, np.float32) / 255.0


def _to_uint8(x):
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def gaussian_blur(img, sigma):
    from scipy import ndimage
    return _to_uint8(ndimage.gaussian_filter(_to_float(img), sigma=(sigma, sigma, 0), mode="reflect"))


def motion_kernel(radius, sigma, angle_deg):
    """One-sided line kernel (ImageMagick-style motion blur): Gaussian weights along a ray of length radius."""
    half = max(1, int(math.ceil(radius)))
    k = np.zeros((2 * half + 1, 2 * half + 1))
    t = np.linspace(0.0, radius, 4 * half + 1)
    w = np.exp(-t ** 2 / (2 * max(sigma, 1e-3) ** 2))
    th = math.radians(angle_deg)
    xs, ys = half + t * math.cos(th), half - t * math.sin(th)
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = xs - x0, ys - y0
    for dx, dy, ww in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (np.clip(y0 + dy, 0, 2 * half), np.clip(x0 + dx, 0, 2 * half)), w * ww)
    return k / k.sum()


def motion_blur(img, radius, sigma, angle_deg):
    from scipy import ndimage
    k = motion_kernel(radius, sigma, angle_deg)
    return _to_uint8(ndimage.convolve(_to_float(img), k[:, :, None], mode="nearest"))


def _interp_matrix(n, coords):
    """float32 [len(coords), n]: linear interpolation weights at fractional pixel coords (edges clamped)."""
    c = np.clip(coords, 0, n - 1)
    i0 = np.minimum(np.floor(c).astype(int), n - 2) if n > 1 else np.zeros(len(c), int)
    f = c - i0
    a = np.zeros((len(c), n), np.float32)
    rows = np.arange(len(c))
    a[rows, i0] += 1 - f
    if n > 1:
        a[rows, i0 + 1] += f
    return a


def zoom_blur(img, max_zoom, n=8):
    """Mean of the image and n centre zooms up to max_zoom (separable linear resampling)."""
    x = _to_float(img)
    h, w = x.shape[:2]
    acc = x.copy()
    for z in np.linspace(1.0, max_zoom, n + 1)[1:]:
        ay = _interp_matrix(h, (h - 1) / 2 + (np.arange(h) - (h - 1) / 2) / z)
        ax = _interp_matrix(w, (w - 1) / 2 + (np.arange(w) - (w - 1) / 2) / z)
        t = (ay @ x.reshape(h, -1)).reshape(x.shape)                  # rows resampled
        acc += (t.transpose(0, 2, 1) @ ax.T).transpose(0, 2, 1)        # then columns
    return _to_uint8(acc / (n + 1))


def fractal_noise(h, w, rng, octaves=5, decay=2.0):
    """float32 [h, w] in [0, 1]: sum of bilinearly upsampled random grids (a plasma-like fog field)."""
    from scipy import ndimage
    f = np.zeros((h, w), np.float32)
    amp = 1.0
    for o in range(octaves):
        g = 2 ** (o + 1) + 1
        grid = rng.random((g, g)).astype(np.float32)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        f += amp * ndimage.map_coordinates(grid, [yy * (g - 1) / max(h - 1, 1), xx * (g - 1) / max(w - 1, 1)],
                                           order=1)
        amp /= decay
    return (f - f.min()) / max(float(f.max() - f.min()), 1e-6)


def fog(img, strength, rng):
    x = _to_float(img)
    top = float(x.max())
    x = x + strength * fractal_noise(x.shape[0], x.shape[1], rng)[..., None]
    return _to_uint8(x * top / (top + strength))


def glass_blur(img, sigma, shuffle_px, rng, iterations=2):
    """Blur, locally scramble pixels (each takes a pixel up to shuffle_px away), blur again."""
    from scipy import ndimage
    x = ndimage.gaussian_filter(_to_float(img), sigma=(sigma, sigma, 0), mode="reflect")
    h, w = x.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(iterations):
        dy, dx = rng.integers(-shuffle_px, shuffle_px + 1, (2, h, w))
        x = x[np.clip(yy + dy, 0, h - 1), np.clip(xx + dx, 0, w - 1)]
    return _to_uint8(ndimage.gaussian_filter(x, sigma=(sigma, sigma, 0), mode="reflect"))


def apply_noise(img, kind: str, level: int, angle_deg: float, rng):
    """One agentview frame uint8 [H, W, 3] under noise `kind` at `level`."""
    prm = noise_params(kind, level, img.shape[1])
    if kind == "motion_blur":
        return motion_blur(img, prm["radius_px"], prm["sigma_px"], angle_deg)
    if kind == "gaussian_blur":
        return gaussian_blur(img, prm["sigma_px"])
    if kind == "zoom_blur":
        return zoom_blur(img, prm["max_zoom"])
    if kind == "fog":
        return fog(img, prm["strength"], rng)
    return glass_blur(img, prm["sigma_px"], prm["shuffle_px"], rng, prm["iterations"])


# ---- background textures (compiled into the model only when the family is on) ---------------------------------

# (name, builtin, rgb1, rgb2, mark, markrgb, random, texrepeat)
TABLE_TEXTURES = (
    ("tiles_grey", "checker", "0.82 0.82 0.80", "0.55 0.55 0.55", "edge", "0.3 0.3 0.3", 0, "6 6"),
    ("tiles_blue", "checker", "0.80 0.86 0.95", "0.35 0.45 0.65", "none", "0 0 0", 0, "8 8"),
    ("cobblestone", "flat", "0.45 0.43 0.40", "0 0 0", "random", "0.25 0.24 0.22", 0.35, "3 3"),
    ("granite", "flat", "0.70 0.68 0.66", "0 0 0", "random", "0.2 0.2 0.22", 0.15, "2 2"),
    ("wood_fine", "gradient", "0.78 0.58 0.36", "0.52 0.34 0.18", "none", "0 0 0", 0, "10 1"),
    ("cardboard", "flat", "0.72 0.58 0.40", "0 0 0", "random", "0.6 0.46 0.30", 0.25, "4 4"),
    ("marble", "flat", "0.93 0.93 0.92", "0 0 0", "random", "0.55 0.55 0.6", 0.05, "2 2"),
    ("checker_red", "checker", "0.85 0.25 0.2", "0.95 0.9 0.85", "none", "0 0 0", 0, "5 5"),
    ("grid_green", "flat", "0.35 0.55 0.35", "0 0 0", "edge", "0.9 0.9 0.9", 0, "12 12"),
    ("cross_dark", "flat", "0.2 0.2 0.25", "0 0 0", "cross", "0.8 0.7 0.3", 0, "8 8"),
)
WALL_TEXTURES = (
    ("brick", "checker", "0.62 0.30 0.22", "0.55 0.26 0.18", "edge", "0.85 0.82 0.78", 0, "6 10"),
    ("plaster_stripes", "gradient", "0.95 0.93 0.85", "0.70 0.72 0.80", "none", "0 0 0", 0, "1 8"),
    ("concrete", "flat", "0.58 0.58 0.56", "0 0 0", "random", "0.4 0.4 0.4", 0.3, "3 3"),
    ("wallpaper", "flat", "0.75 0.82 0.72", "0 0 0", "cross", "0.5 0.35 0.5", 0, "10 10"),
    ("panels", "checker", "0.45 0.33 0.22", "0.40 0.29 0.19", "edge", "0.2 0.15 0.1", 0, "4 2"),
)
PLAIN_MATERIAL = "pert_plain"


def _texture_xml(prefix, spec):
    name, builtin, rgb1, rgb2, mark, markrgb, rnd, rep = spec
    tex = (f'<texture name="{prefix}{name}" type="2d" builtin="{builtin}" rgb1="{rgb1}" rgb2="{rgb2}" '
           f'mark="{mark}" markrgb="{markrgb}" random="{rnd}" width="128" height="128"/>')
    return tex + f'<material name="{prefix}{name}" texture="{prefix}{name}" texrepeat="{rep}" rgba="1 1 1 1"/>'


def augment_xml(xml: str) -> str:
    """Adds the background-family textures/materials to a scene's <asset> block (ids of existing assets kept)."""
    extra = f'<material name="{PLAIN_MATERIAL}" rgba="1 1 1 1"/>'
    extra += "".join(_texture_xml("pert_table_", t) for t in TABLE_TEXTURES)
    extra += "".join(_texture_xml("pert_wall_", t) for t in WALL_TEXTURES)
    if "</asset>" not in xml:
        raise ValueError("scene xml has no <asset> block to add background textures to")
    return xml.replace("</asset>", extra + "</asset>", 1)


# ---- language ---------------------------------------------------------------------------------------------------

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
    import re
    pattern = re.compile(r"\b(" + "|".join(re.escape(a) for a, _ in table) + r")\b")
    lookup = dict(table)
    return pattern.sub(lambda m: lookup[m.group(1)], text)


def language_variants(task, level: int) -> list:
    """Rewrites of the task instruction at a language level (variant 0 is the env's `instruction`)."""
    from . import instructions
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


# ---- per-env draws and their application -------------------------------------------------------------------------

def env_seeds(keys) -> np.ndarray:
    """uint32 [N, 2] per-env seeds from reset keys (typed or raw), independent of the keys' other uses."""
    import jax
    folded = jax.vmap(lambda k: jax.random.fold_in(k, _TAG))(keys)
    if jax.dtypes.issubdtype(folded.dtype, jax.dtypes.prng_key):
        folded = jax.random.key_data(folded)
    return np.asarray(folded, np.uint32).reshape(folded.shape[0], -1)


def _rng(seed_row, family: str, *extra):
    return np.random.default_rng([int(s) for s in seed_row] + [FAMILIES.index(family)] + [int(e) for e in extra])


class Perturber:
    """Applies a Perturbation to one env: draws per-env parameters at reset, edits initial qpos, gives the model
    overrides to use while rendering env i, adds image noise and rewrites the instruction."""

    def __init__(self, p: Perturbation, task, model, index):
        import mujoco
        self.p, self.task, self.m, self.idx = p, task, model, index
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
        if (p.camera or p.noise) and self.cam_id < 0:
            raise ValueError("camera/noise perturbations need the scene's 'agentview' camera")
        self.cam_pos0 = np.array(model.cam_pos[self.cam_id]) if self.cam_id >= 0 else None
        self.cam_quat0 = np.array(model.cam_quat[self.cam_id]) if self.cam_id >= 0 else None
        self.languages = language_variants(task, p.language)
        if p.background:
            self.table_geom, self.wall_geoms = background_geoms(model)
            self.table_mats = [_mat_id(model, "pert_table_" + t[0]) for t in TABLE_TEXTURES]
            self.wall_mats = [_mat_id(model, "pert_wall_" + t[0]) for t in WALL_TEXTURES]
            self.plain_mat = _mat_id(model, PLAIN_MATERIAL)
        if p.layout:
            self._layout_plan()

    # -- reset-time draws ---------------------------------------------------------------------------
    def draw(self, keys) -> dict:
        """Per-env parameters, numpy arrays with leading dim N (stored in EnvState.pert)."""
        seeds = env_seeds(keys)
        n = seeds.shape[0]
        p = self.p
        out = {"seed": seeds}
        if p.camera:
            L = p.camera
            prm = np.zeros((n, 5))
            pos, quat = np.zeros((n, 3)), np.zeros((n, 4))
            for i in range(n):
                sg = _rng(seeds[i], "camera").choice([-1.0, 1.0], size=3)
                prm[i] = (sg[0] * CAMERA_AZIMUTH_DEG[L], CAMERA_ELEVATION_DEG[L], CAMERA_DISTANCE_SCALE[L],
                          sg[1] * CAMERA_LOCAL_DEG[L], sg[2] * CAMERA_LOCAL_DEG[L])
                pos[i], quat[i] = camera_pose(self.cam_pos0, self.cam_quat0, *prm[i])
            out.update(camera_params=prm, cam_pos=pos, cam_quat=quat)
        if p.robot:
            u = np.zeros((n, 7))
            for i in range(n):
                g = _rng(seeds[i], "robot").standard_normal(7)
                u[i] = g / np.linalg.norm(g)
            out["robot_dir"] = u
        if p.language:
            out["language_variant"] = np.array([_rng(seeds[i], "language").integers(len(self.languages))
                                                for i in range(n)], np.int32)
        if p.light:
            out.update(self._draw_light(seeds))
        if p.background:
            out.update(self._draw_background(seeds))
        if p.noise:
            out["noise_kind"] = np.array([_rng(seeds[i], "noise").integers(len(NOISE_KINDS)) for i in range(n)],
                                         np.int32)
            out["noise_angle"] = np.array([_rng(seeds[i], "noise", 1).uniform(-45.0, 45.0) for i in range(n)])
        return out

    def _draw_light(self, seeds):
        L, m = self.p.light, self.m
        n, nl = seeds.shape[0], m.nlight
        res = {k: np.zeros((n, nl, 3)) for k in ("light_pos", "light_dir", "light_diffuse", "light_specular",
                                                  "light_ambient")}
        res.update(headlight_diffuse=np.zeros((n, 3)), headlight_ambient=np.zeros((n, 3)),
                   headlight_specular=np.zeros((n, 3)), light_factor=np.zeros(n), light_azimuth=np.zeros(n))
        for i in range(n):
            r = _rng(seeds[i], "light")
            f = 1.0 + r.choice([-1.0, 1.0]) * LIGHT_INTENSITY_STEP * L
            az = r.choice([-1.0, 1.0]) * LIGHT_AZIMUTH_DEG[L]
            hue = np.array(LIGHT_HUES[r.integers(len(LIGHT_HUES))])
            tint = (1 - LIGHT_TINT[L]) + LIGHT_TINT[L] * hue
            tilt_axis = r.uniform(0, 2 * math.pi, nl)
            rz = rot_z(math.radians(az))
            for j in range(nl):
                axis = np.array([math.cos(tilt_axis[j]), math.sin(tilt_axis[j]), 0.0])
                tilt = _axis_angle(axis, math.radians(LIGHT_TILT_DEG[L]))
                res["light_pos"][i, j] = rz @ m.light_pos[j]
                res["light_dir"][i, j] = tilt @ rz @ m.light_dir[j]
                res["light_diffuse"][i, j] = np.clip(f * tint * m.light_diffuse[j], 0, 1)
                res["light_specular"][i, j] = np.clip(f * tint * m.light_specular[j], 0, 1)
                res["light_ambient"][i, j] = np.clip(f * tint * m.light_ambient[j], 0, 1)
            hl = m.vis.headlight
            res["headlight_diffuse"][i] = np.clip(f * tint * np.asarray(hl.diffuse), 0, 1)
            res["headlight_ambient"][i] = np.clip(f * tint * np.asarray(hl.ambient), 0, 1)
            res["headlight_specular"][i] = np.clip(f * tint * np.asarray(hl.specular), 0, 1)
            res["light_factor"][i], res["light_azimuth"][i] = f, az
        return res

    def _draw_background(self, seeds):
        L, m = self.p.background, self.m
        n = seeds.shape[0]
        t_mat, t_rgba = np.zeros(n, np.int32), np.zeros((n, 4))
        nw = max(len(self.wall_geoms), 1)
        w_mat, w_rgba = np.zeros((n, nw), np.int32), np.zeros((n, nw, 4))
        for i in range(n):
            r = _rng(seeds[i], "background")
            colour = r.uniform(0.05, 0.95, 3)
            if L <= 2:
                base = _geom_colour(m, self.table_geom)
                t_mat[i] = self.plain_mat
                t_rgba[i] = np.append((1 - BACKGROUND_TINT[L]) * base + BACKGROUND_TINT[L] * colour, 1.0)
            else:
                t_mat[i] = self.table_mats[r.integers(len(self.table_mats))]
                t_rgba[i] = 1.0
            wall_tex = self.wall_mats[r.integers(len(self.wall_mats))]
            for j, g in enumerate(self.wall_geoms):
                w_mat[i, j], w_rgba[i, j] = m.geom_matid[g], m.geom_rgba[g]
                if L == 4:
                    w_mat[i, j] = self.plain_mat
                    w_rgba[i, j] = np.append((1 - BACKGROUND_TINT[4]) * _geom_colour(m, g)
                                             + BACKGROUND_TINT[4] * colour, 1.0)
                elif L == 5:
                    w_mat[i, j], w_rgba[i, j] = wall_tex, 1.0
        return {"table_mat": t_mat, "table_rgba": t_rgba, "wall_mat": w_mat, "wall_rgba": w_rgba}

    # -- initial state ------------------------------------------------------------------------------
    def apply_qpos(self, qpos: np.ndarray, pert: dict) -> np.ndarray:
        """float64 [N, nq] initial qpos with the robot / layout families applied."""
        from . import robot
        qpos = np.array(qpos, np.float64)
        if self.p.robot:
            qpos[:, self.idx.arm_qpos] = robot.INIT_QPOS[None] + ROBOT_RADIUS_RAD[self.p.robot] * pert["robot_dir"]
        if self.p.layout:
            shifts = np.zeros((qpos.shape[0], max(len(self._regions), 1), 2))
            for i in range(qpos.shape[0]):
                qpos[i], shifts[i] = self._shift_layout(qpos[i], pert["seed"][i])
            pert["layout_shift"] = shifts
        return qpos

    def _layout_plan(self):
        """Which region each movable object follows (directly or through its support); -1 = stays."""
        task, idx = self.task, self.idx
        ws = task.workspace
        pos = {n: k for k, n in enumerate(idx.object_names)}
        region_of, support = {}, {}
        self._regions = []
        for pr in task.init:
            if len(pr.args) != 2 or pr.args[0] not in pos:
                continue                      # unary (Open/Turnon) or a fixture placement
            a, b = pr.args
            if b.startswith(ws + "_") and b[len(ws) + 1:] in task.regions:
                r = b[len(ws) + 1:]
                if r not in self._regions:
                    self._regions.append(r)
                region_of[pos[a]] = self._regions.index(r)
            elif b in pos:
                support[pos[a]] = pos[b]
        follow = np.full(len(idx.object_names), -1, np.int32)
        for k in range(len(idx.object_names)):
            a, seen = k, set()
            while a in support and a not in seen:
                seen.add(a)
                a = support[a]
            follow[k] = region_of.get(a, -1)
        self._follow = follow
        self._base = np.array([k not in support for k in range(len(follow))])   # bodies resting on a surface
        from . import objects as obj_lib
        types = dict(task.objects)
        self._radius = np.array([obj_lib.ASSETS[types[n]][0].radius for n in idx.object_names])
        fx = [(f[0], f[1]) for f in task.fixtures]
        self._fix_xy = np.array([self.m.body_pos[idx.body_ids[n]][:2] for n, _ in fx]).reshape(-1, 2)
        self._fix_r = np.array([obj_lib.ASSETS[t][0].radius for _, t in fx]).reshape(-1)

    def _shift_layout(self, q, seed):
        L = self.p.layout
        idx, follow = self.idx, self._follow
        xy0 = np.stack([q[a:a + 2] for a in idx.object_qpos])
        movers = np.flatnonzero(self._base)
        r = _rng(seed, "layout")
        nreg = max(len(self._regions), 1)
        best, best_score = None, -np.inf
        for _ in range(LAYOUT_CANDIDATES):
            phi = r.uniform(0, 2 * math.pi, nreg)
            shift = LAYOUT_SHIFT_M[L] * np.stack([np.cos(phi), np.sin(phi)], -1)
            xy = xy0 + np.where(follow[:, None] >= 0, shift[np.maximum(follow, 0)], 0.0)
            score = self._clearance(xy0, xy, movers)
            if score > best_score:
                best, best_score = shift, score
            if score >= 0:
                break
        q = q.copy()
        for k, a in enumerate(idx.object_qpos):
            if follow[k] >= 0:
                q[a:a + 2] += best[follow[k]]
        return q, best

    def _clearance(self, xy0, xy, movers):
        """min over object pairs (and object-fixture pairs) of new gap - allowed gap (allowed = min(old gap, 0))."""
        pts0 = np.concatenate([xy0[movers], self._fix_xy])
        pts = np.concatenate([xy[movers], self._fix_xy])
        rad = np.concatenate([self._radius[movers], self._fix_r])
        nm = len(movers)
        score = np.inf
        for i in range(nm):
            for j in range(i + 1, len(pts)):
                gap0 = np.linalg.norm(pts0[i] - pts0[j]) - rad[i] - rad[j]
                gap = np.linalg.norm(pts[i] - pts[j]) - rad[i] - rad[j]
                score = min(score, gap - min(gap0, 0.0))
        return score

    @property
    def needs_settle(self) -> bool:
        return bool(self.p.layout)

    # -- rendering ----------------------------------------------------------------------------------
    def overrides(self, pert: dict, i: int) -> list:
        """[(model field, row or None, value)] to set on the MjModel while rendering env i."""
        p, ov = self.p, []
        g = lambda k: np.asarray(pert[k][i])  # noqa: E731
        if p.camera:
            ov += [("cam_pos", self.cam_id, g("cam_pos")), ("cam_quat", self.cam_id, g("cam_quat"))]
        if p.light:
            for k in ("light_pos", "light_dir", "light_diffuse", "light_specular", "light_ambient"):
                ov.append((k, slice(None), g(k)))
            for k in ("diffuse", "ambient", "specular"):
                ov.append((f"vis.headlight.{k}", None, g(f"headlight_{k}")))
        if p.background:
            tg = self.table_geom
            ov += [("geom_matid", tg, int(g("table_mat"))), ("geom_rgba", tg, g("table_rgba"))]
            for j, wg in enumerate(self.wall_geoms):
                ov += [("geom_matid", wg, int(g("wall_mat")[j])), ("geom_rgba", wg, g("wall_rgba")[j])]
        return ov

    def noise(self, images: np.ndarray, pert: dict, t) -> np.ndarray:
        """agentview images uint8 [N, H, W, 3] -> noisy copies (frame randomness from (seed, t))."""
        out = np.empty_like(images)
        kinds, angles, seeds = np.asarray(pert["noise_kind"]), np.asarray(pert["noise_angle"]), np.asarray(pert["seed"])
        t = np.asarray(t).reshape(-1)
        for i in range(images.shape[0]):
            rng = _rng(seeds[i], "noise", 2, int(t[i]))
            out[i] = apply_noise(images[i], NOISE_KINDS[int(kinds[i])], self.p.noise, float(angles[i]), rng)
        return out

    def instruction(self, pert, i: int) -> str:
        if not self.p.language or pert is None:
            return self.languages[0]
        return self.languages[int(np.asarray(pert["language_variant"])[i])]


def _axis_angle(axis, angle):
    import mujoco
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, np.float64), angle)
    return quat_to_mat(q)


def _mat_id(model, name):
    import mujoco
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
    if i < 0:
        raise ValueError(f"material {name!r} missing: the model was not built with perturb.augment_xml")
    return i


def _geom_colour(model, g):
    """Visible base colour of a geom: its rgba (or its material's when the geom rgba is the default) times the
    mean texel of the material's RGB texture, if any."""
    rgba = np.asarray(model.geom_rgba[g], np.float64)
    mat = model.geom_matid[g]
    if mat < 0:
        return rgba[:3]
    if np.allclose(rgba, (0.5, 0.5, 0.5, 1.0)):
        rgba = np.asarray(model.mat_rgba[mat], np.float64)
    texid = model.mat_texid[mat]
    tex = int(texid[1] if np.ndim(texid) else texid)      # mjTEXROLE_RGB
    if tex >= 0 and model.tex_nchannel[tex] >= 3:
        a, nc = model.tex_adr[tex], model.tex_nchannel[tex]
        texels = model.tex_data[a:a + model.tex_width[tex] * model.tex_height[tex] * nc].reshape(-1, nc)
        rgba = rgba.copy()
        rgba[:3] *= texels[:, :3].mean(0) / 255.0
    return rgba[:3]


def background_geoms(model):
    """(table geom id, wall geom ids). Table: geom 'table_top' (else 'table', else 'floor'); walls: geoms named
    'wall*' or, failing that, thin world-body boxes of at least 1 m (the scene's backdrop)."""
    import mujoco
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(model.ngeom)]
    table = next((names.index(n) for n in ("table_top", "table", "floor") if n in names), -1)
    if table < 0:
        raise ValueError("background perturbation: the scene has no 'table_top', 'table' or 'floor' geom")
    walls = [g for g, n in enumerate(names) if n.startswith("wall")]
    if not walls:
        walls = [g for g in range(model.ngeom)
                 if model.geom_bodyid[g] == 0 and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
                 and model.geom_size[g].min() <= 0.03 and model.geom_size[g].max() >= 1.0]
    return table, walls
