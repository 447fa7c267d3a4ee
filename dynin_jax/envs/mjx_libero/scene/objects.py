"""LIBERO objects and fixtures rebuilt from primitives (reference/libero_tasks.md section 3).

Every asset's body origin is its bottom centre (so z = height of its support). Collision uses
boxes only, as LIBERO's own objects do (and MJX-JAX has no box-cylinder collider); round objects
get extra visual-only cylinders (group 1) and hide their collision boxes (group 3).
"""

from __future__ import annotations

import dataclasses
import math

from .robot import ENV_BIT, OBJ_BIT, ROBOT_BIT

OBJ_COLLIDE = f'contype="{OBJ_BIT}" conaffinity="{ENV_BIT | OBJ_BIT | ROBOT_BIT}"'
ENV_COLLIDE = f'contype="{ENV_BIT}" conaffinity="{OBJ_BIT | ROBOT_BIT}"'
VISUAL = 'contype="0" conaffinity="0" group="1" mass="0"'


@dataclasses.dataclass(frozen=True)
class Site:
    """A named region inside an asset: local pos, half-size, quat (w x y z), body suffix it sits on."""
    pos: tuple
    half: tuple
    quat: tuple = (1.0, 0.0, 0.0, 0.0)
    body: str = ""          # "" = the asset's root body; else the child body's suffix (e.g. "top_drawer")


@dataclasses.dataclass(frozen=True)
class Asset:
    """One object type. `height`: top above origin; `radius`: horizontal bounding radius."""
    kind: str
    height: float
    radius: float
    mass: float
    movable: bool = True
    sites: dict = dataclasses.field(default_factory=dict)
    joints: tuple = ()      # fixture joint suffixes (qpos order within the asset)
    grasp: str = "top"      # expert grasp family: "rim" (bowls), "top" (boxes/bottles), "handle" (mugs)
    size: tuple = ()        # full collision extent (x, y, z) for boxes (top grasp: the part the pads pinch)
    handle: tuple = ()      # mugs: (local x, local y, grip z) of the handle bar; pads close along local x
    rim_radius: float = 0.0 # rim grasp: outer radius of the wall ring (0 = `radius`)


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _box(half, pos, rgba, collide=OBJ_COLLIDE, group=0, name=""):
    nm = f'name="{name}" ' if name else ""
    return f'<geom {nm}type="box" size="{_f(half)}" pos="{_f(pos)}" rgba="{rgba}" {collide} group="{group}"/>'


def _cyl(r, hh, z, rgba, x=0.0, y=0.0):
    return f'<geom type="cylinder" size="{r} {hh}" pos="{x} {y} {z}" rgba="{rgba}" {VISUAL}/>'


# ---- movable objects -------------------------------------------------------------------------

def bowl_geoms(outer_r=0.0535, height=0.05, wall=0.005, n_walls=8, rgba="0.08 0.08 0.08 1"):
    """Base plate + ring of wall boxes; walls start 6 mm up so only the base touches flat supports."""
    xml = _box((0.034, 0.034, 0.004), (0, 0, 0.004), rgba)
    apothem = outer_r * math.cos(math.pi / n_walls) - wall
    half_len = (apothem + wall) * math.tan(math.pi / n_walls) + 0.001
    hz = (height - 0.006) / 2
    for k in range(n_walls):
        a = 2 * math.pi * k / n_walls
        x, y = apothem * math.cos(a), apothem * math.sin(a)
        q = (math.cos(a / 2), 0, 0, math.sin(a / 2))
        xml += (f'<geom type="box" size="{wall} {half_len:.5f} {hz:.5f}" pos="{x:.5f} {y:.5f} {0.006 + hz:.5f}" '
                f'quat="{_f(q)}" rgba="{rgba}" {OBJ_COLLIDE}/>')
    return xml


def _box_object(size, rgba, visual_round=False, label_rgba=None):
    hx, hy, hz = size[0] / 2, size[1] / 2, size[2] / 2
    if visual_round:
        xml = _box((hx, hy, hz), (0, 0, hz), rgba, group=3)
        xml += _cyl(min(hx, hy) * 1.02, hz, hz, rgba)
        if label_rgba:
            xml += _cyl(min(hx, hy) * 1.04, hz * 0.45, hz, label_rgba)
    else:
        xml = _box((hx, hy, hz), (0, 0, hz), rgba)
        if label_rgba:
            xml += (f'<geom type="box" size="{hx * 1.01:.5f} {hy * 1.01:.5f} {hz * 0.35:.5f}" pos="0 0 {hz * 1.1:.5f}" '
                    f'rgba="{label_rgba}" {VISUAL}/>')
    return xml


# kind -> (asset, geometry xml builder)
def _grocery(size, rgba, label, round_=False, mass=0.2):
    return (Asset("grocery", size[2], math.hypot(size[0], size[1]) / 2, mass, size=size),
            lambda: _box_object(size, rgba, round_, label))


ASSETS: dict[str, tuple[Asset, callable]] = {
    "akita_black_bowl": (Asset("bowl", 0.05, 0.0535, 0.12, grasp="rim"), bowl_geoms),
    "plate": (Asset("plate", 0.016, 0.069, 0.3, size=(0.11, 0.11, 0.016)),
              lambda: _box((0.055, 0.055, 0.008), (0, 0, 0.008), "0.93 0.92 0.88 1", group=3)
              + _cyl(0.069, 0.005, 0.005, "0.93 0.92 0.88 1") + _cyl(0.052, 0.0046, 0.0138, "0.97 0.96 0.93 1")),
    "cookies": (Asset("box", 0.018, 0.051, 0.1, size=(0.082, 0.062, 0.018)),
                lambda: _box_object((0.082, 0.062, 0.018), "0.75 0.2 0.15 1", label_rgba="0.95 0.85 0.55 1")),
    "glazed_rim_porcelain_ramekin": (
        Asset("ramekin", 0.042, 0.045, 0.2, size=(0.084, 0.084, 0.042)),
        lambda: _box((0.042, 0.042, 0.021), (0, 0, 0.021), "0.95 0.95 0.95 1", group=3)
        + _cyl(0.045, 0.021, 0.021, "0.96 0.96 0.94 1") + _cyl(0.04, 0.0012, 0.0412, "0.55 0.35 0.2 1")),
    # HOPE groceries (cans/cartons/bottles stand; flat boxes lie).
    "alphabet_soup": _grocery((0.062, 0.062, 0.077), "0.8 0.15 0.1 1", "0.95 0.9 0.8 1", round_=True),
    "tomato_sauce": _grocery((0.062, 0.062, 0.077), "0.85 0.25 0.1 1", "0.2 0.5 0.2 1", round_=True),
    "cream_cheese": _grocery((0.082, 0.042, 0.018), "0.85 0.9 0.95 1", "0.15 0.3 0.7 1", mass=0.1),
    "butter": _grocery((0.076, 0.040, 0.018), "0.95 0.9 0.55 1", "0.9 0.2 0.1 1", mass=0.1),
    "chocolate_pudding": _grocery((0.081, 0.046, 0.027), "0.45 0.25 0.12 1", "0.95 0.8 0.2 1", mass=0.1),
    "milk": _grocery((0.053, 0.052, 0.131), "0.95 0.95 0.95 1", "0.2 0.4 0.85 1"),
    "orange_juice": _grocery((0.053, 0.052, 0.131), "0.98 0.6 0.1 1", "0.3 0.7 0.2 1"),
    "ketchup": _grocery((0.057, 0.037, 0.145), "0.8 0.05 0.05 1", "0.95 0.95 0.9 1"),
    "salad_dressing": _grocery((0.052, 0.036, 0.146), "0.9 0.85 0.6 1", "0.2 0.55 0.25 1"),
    "bbq_sauce": _grocery((0.046, 0.030, 0.107), "0.35 0.12 0.05 1", "0.9 0.6 0.2 1"),
}


def _basket():
    rgba, t = "0.62 0.45 0.25 1", 0.006
    hx, hy, h = 0.0845, 0.079, 0.142
    xml = _box((hx, hy, 0.005), (0, 0, 0.005), rgba)
    xml += _box((t, hy, h / 2), (hx - t, 0, h / 2), rgba) + _box((t, hy, h / 2), (-hx + t, 0, h / 2), rgba)
    xml += _box((hx, t, h / 2), (0, hy - t, h / 2), rgba) + _box((hx, t, h / 2), (0, -hy + t, h / 2), rgba)
    return xml


ASSETS["basket"] = (Asset("basket", 0.142, 0.116, 0.5, sites={"contain_region": Site((0, 0, 0.0719),
                                                                                       (0.0611, 0.0611, 0.0695))},
                          size=(0.169, 0.158, 0.142)), _basket)


# ---- fixtures ----------------------------------------------------------------------------------

_DRAWER_Z = {"top": 0.1856, "middle": 0.1169, "bottom": 0.0470}
DRAWER_Y = 0.0113                     # drawer origin in the cabinet frame (y)
HANDLE_HALF = (0.015, 0.008, 0.006)
HANDLE_Y = -0.0995 - 0.008          # drawer frame: front panel outer face at -0.0995
_REGION_QUAT = (0.707107, 0, 0.707107, 0)
_REGION_HALF = (0.0299, 0.0756, 0.1022)


def _cabinet(wood="0.55 0.36 0.2 1", dark="0.4 0.25 0.13 1"):
    """Cabinet: static frame, three drawers on slide joints along local +y (negative = open).

    Each drawer has a solid handle block (3 x 1.6 x 1.2 cm) protruding from its front panel, which the
    expert pinches vertically with the tool pointing at the cabinet (pull) or pushes (close)."""
    hx, hy = 0.127, 0.11
    xml = _box((hx, hy, 0.00575), (0.0035, 0.0157 - 0.0157, 0.21575), wood, ENV_COLLIDE)          # top (top_side)
    xml += _box((0.004, hy, 0.105), (hx - 0.004, 0, 0.105), wood, ENV_COLLIDE)
    xml += _box((0.004, hy, 0.105), (-hx + 0.004, 0, 0.105), wood, ENV_COLLIDE)
    xml += _box((hx, 0.004, 0.105), (0, hy - 0.004, 0.105), wood, ENV_COLLIDE)
    xml += _box((hx, hy, 0.004), (0, 0, 0.004), wood, ENV_COLLIDE)
    for level, z in _DRAWER_Z.items():
        xml += (f'<body name="@{level}_drawer" pos="0.0033 {DRAWER_Y} {z}">'
                '<inertial pos="0 0 -0.02" mass="0.5" diaginertia="0.002 0.002 0.002"/>'
                f'<joint name="@{level}_level" type="slide" axis="0 1 0" range="-0.16 0.01" damping="50"/>')
        xml += _box((0.112, 0.006, 0.032), (0, -0.0935, -0.002), wood, ENV_COLLIDE)              # front panel
        xml += _box(HANDLE_HALF, (0, HANDLE_Y, 0.0), dark, ENV_COLLIDE, name=f"@{level}_handle")
        xml += _box((0.105, 0.083, 0.004), (0, -0.004, -0.03), wood, ENV_COLLIDE)                 # bottom
        if level == "top":
            xml += _box((0.004, 0.083, 0.0125), (0.103, -0.004, -0.0135), wood, ENV_COLLIDE)
            xml += _box((0.004, 0.083, 0.0125), (-0.103, -0.004, -0.0135), wood, ENV_COLLIDE)
            xml += _box((0.105, 0.004, 0.0125), (0, 0.077, -0.0135), wood, ENV_COLLIDE)
        xml += "</body>"
    return xml


KNOB_POS = (-0.035, -0.07, 0.03)     # stove frame; hinge about z
KNOB_HALF = (0.006, 0.02, 0.015)


def _stove():
    """Flat stove: base slab, burner plate (cook_region on its top), knob hinge `button` (>= 0.5 = on)."""
    xml = _box((0.1485, 0.095, 0.015), (0.075, 0, 0.015), "0.15 0.15 0.15 1", ENV_COLLIDE)
    xml += _box((0.075, 0.075, 0.0025), (0.15, 0, 0.0325), "0.3 0.3 0.3 1", ENV_COLLIDE)
    xml += _cyl(0.055, 0.0008, 0.0351, "0.45 0.1 0.1 1", x=0.15)
    xml += (f'<body name="@knob" pos="{_f(KNOB_POS)}"><inertial pos="0 0 0.01" mass="0.02" '
            'diaginertia="1e-5 1e-5 1e-5"/><joint name="@button" type="hinge" axis="0 0 1" range="-0.005 2.1" '
            'damping="1"/>' + _box(KNOB_HALF, (0, 0, KNOB_HALF[2]), "0.8 0.8 0.8 1", ENV_COLLIDE) + "</body>")
    return xml


ASSETS["wooden_cabinet"] = (
    Asset("cabinet", 0.2215, 0.17, 0.0, movable=False,
          sites={"top_side": Site((0.0035, 0.0157, 0.2215), (0.1253, 0.0944, 0.0015)),
                 **{f"{lv}_region": Site((0, 0, 0), _REGION_HALF, _REGION_QUAT, f"{lv}_drawer")
                    for lv in _DRAWER_Z}},
          joints=("top_level", "middle_level", "bottom_level")), _cabinet)
ASSETS["flat_stove"] = (
    Asset("stove", 0.035, 0.18, 0.0, movable=False,
          sites={"cook_region": Site((0.15, 0, 0.035), (0.075, 0.075, 0.0025))}, joints=("button",)), _stove)


ASSETS["white_cabinet"] = (dataclasses.replace(ASSETS["wooden_cabinet"][0]),
                           lambda: _cabinet("0.92 0.92 0.9 1", "0.55 0.55 0.55 1"))


# ---- LIBERO-Goal / LIBERO-Long objects ----------------------------------------------------------------

def _wine_bottle():
    green = "0.12 0.3 0.15 1"
    xml = _box((0.022, 0.0215, 0.0785), (0, 0, 0.0785), green, group=3)
    xml += _cyl(0.0215, 0.05, 0.05, green) + _cyl(0.012, 0.025, 0.12, green) + _cyl(0.009, 0.012, 0.145, green)
    xml += _cyl(0.0218, 0.018, 0.05, "0.9 0.85 0.7 1")
    return xml


def _ring_walls(outer_r, height, z0, rgba, n=8, wall=0.005, skip=()):
    apothem = outer_r * math.cos(math.pi / n) - wall
    half_len = (apothem + wall) * math.tan(math.pi / n) + 0.001
    hz = (height - z0) / 2
    xml = ""
    for k in range(n):
        if k in skip:
            continue
        a = 2 * math.pi * k / n
        q = (math.cos(a / 2), 0, 0, math.sin(a / 2))
        xml += (f'<geom type="box" size="{wall} {half_len:.5f} {hz:.5f}" pos="{apothem * math.cos(a):.5f} '
                f'{apothem * math.sin(a):.5f} {z0 + hz:.5f}" quat="{_f(q)}" rgba="{rgba}" {OBJ_COLLIDE}/>')
    return xml


def _mug(radius, height, handle_out, rgba, inner_rgba=None):
    """Mug: base + 8 wall boxes + a handle bar on local -y (two connectors to the wall)."""
    xml = _box((0.7 * radius, 0.7 * radius, 0.004), (0, 0, 0.004), rgba)
    xml += _ring_walls(radius, height, 0.006, rgba)
    bar_y = -(radius + handle_out - 0.006)
    z0, z1 = 0.22 * height, 0.8 * height
    xml += _box((0.007, 0.005, (z1 - z0) / 2), (0, bar_y, (z0 + z1) / 2), rgba)
    for z in (z0, z1 - 0.005):
        xml += _box((0.007, (handle_out - 0.006) / 2, 0.005), (0, -(radius + (handle_out - 0.006) / 2 - 0.002), z),
                    rgba)
    if inner_rgba:
        xml += _cyl(radius * 0.9, 0.0015, height - 0.004, inner_rgba)
    return xml


def _mug_asset(radius, height, handle_out, rgba, inner=None):
    bar_y = -(radius + handle_out - 0.006)
    return (Asset("mug", height, radius + handle_out, 0.1, grasp="handle", rim_radius=radius,
                  size=(2 * radius, 2 * radius + handle_out, height), handle=(0.0, bar_y, 0.64 * height)),
            lambda: _mug(radius, height, handle_out, rgba, inner))


def _moka_pot():
    steel, dark = "0.7 0.7 0.72 1", "0.15 0.15 0.15 1"
    xml = _box((0.04, 0.041, 0.03), (0, 0, 0.03), steel)                       # boiler
    xml += _box((0.033, 0.033, 0.045), (0, 0, 0.105), steel)                   # collector (grasped)
    xml += _box((0.035, 0.035, 0.004), (0, 0, 0.062), dark)                    # waist
    xml += _box((0.02, 0.006, 0.025), (0.055, 0, 0.105), dark)                 # handle
    xml += _box((0.012, 0.004, 0.004), (0.038, 0, 0.128), dark)
    xml += (f'<geom type="box" size="0.012 0.008 0.006" pos="-0.04 0 0.135" rgba="{steel}" {VISUAL}/>')  # spout
    xml += _cyl(0.008, 0.004, 0.154, dark)
    return xml


def _book():
    return (_box((0.055, 0.0145, 0.0675), (0, 0, 0.0675), "0.08 0.08 0.08 1")
            + f'<geom type="box" size="0.0555 0.0148 0.012" pos="0 0 0.1" rgba="0.7 0.6 0.2 1" {VISUAL}/>')


def _frypan():
    rgba = "0.1 0.1 0.1 1"
    xml = _box((0.1, 0.1, 0.004), (0, 0, 0.004), rgba)
    for sx, sy, hx, hy in ((0.096, 0, 0.004, 0.1), (-0.096, 0, 0.004, 0.1), (0, 0.096, 0.1, 0.004),
                           (0, -0.096, 0.1, 0.004)):
        xml += _box((hx, hy, 0.02), (sx, sy, 0.02), rgba)
    xml += _box((0.075, 0.012, 0.008), (0.175, 0, 0.03), "0.2 0.12 0.08 1")
    return xml


ASSETS.update({
    "wine_bottle": (Asset("bottle", 0.157, 0.031, 0.3, size=(0.044, 0.043, 0.157)), _wine_bottle),
    "moka_pot": (Asset("moka_pot", 0.152, 0.075, 0.3, size=(0.066, 0.066, 0.152)), _moka_pot),
    "porcelain_mug": _mug_asset(0.048, 0.106, 0.029, "0.95 0.95 0.95 1"),
    "white_yellow_mug": _mug_asset(0.053, 0.103, 0.033, "0.95 0.95 0.9 1", "0.95 0.8 0.2 1"),
    "red_coffee_mug": _mug_asset(0.0465, 0.133, 0.03, "0.7 0.1 0.1 1"),
    "black_book": (Asset("book", 0.135, 0.057, 0.2, size=(0.11, 0.029, 0.135)), _book),
    "chefmate_8_frypan": (Asset("frypan", 0.04, 0.18, 0.5, size=(0.2, 0.2, 0.04)), _frypan),
})


# Wine rack: the BDDL site `top_region` is tilted (quat 0.855 -0.519 0 0). LIBERO's `On` rotates the offset by
# R_site, so with the rack's yaw pi a bottle origin satisfies the rule on the segment u = (0, 0.887, 0.462) * d
# from the site (rack frame): we put an upright holder cup there (bottle bottom at (0, -0.036, 0.24)).
RACK_CUP = (0.0, -0.036, 0.24)


def _wine_rack():
    wood = "0.45 0.28 0.15 1"
    cx, cy, cz = RACK_CUP
    xml = _box((0.134, 0.1265, 0.006), (0, 0, 0.006), wood, ENV_COLLIDE)
    for sx in (-0.11, 0.11):
        xml += _box((0.008, 0.008, 0.12), (sx, cy, 0.12), wood, ENV_COLLIDE)
        for z in (0.08, 0.16):
            xml += f'<geom type="box" size="0.006 0.1 0.006" pos="{sx} 0 {z}" rgba="{wood}" {VISUAL}/>'
    xml += _box((0.118, 0.045, 0.005), (0, cy, cz - 0.005), wood, ENV_COLLIDE)
    inner, t, h = 0.032, 0.004, 0.03
    for dx, dy, hx, hy in ((inner + t, 0, t, inner + 2 * t), (-inner - t, 0, t, inner + 2 * t),
                           (0, inner + t, inner, t), (0, -inner - t, inner, t)):
        xml += _box((hx, hy, h / 2), (cx + dx, cy + dy, cz + h / 2), wood, ENV_COLLIDE)
    return xml


def _caddy():
    """Desk caddy (15.2 x 43.4 cm): middle section split into front/back compartments, left/right sections."""
    rgba = "0.35 0.35 0.4 1"
    hx, hy, h, t = 0.076, 0.217, 0.10, 0.005
    xml = _box((hx, hy, 0.01), (0, 0, 0.01), rgba, ENV_COLLIDE)
    xml += _box((t, hy, h / 2), (hx - t, 0, h / 2), rgba, ENV_COLLIDE) + _box((t, hy, h / 2), (-hx + t, 0, h / 2),
                                                                             rgba, ENV_COLLIDE)
    xml += _box((hx, t, h / 2), (0, hy - t, h / 2), rgba, ENV_COLLIDE) + _box((hx, t, h / 2), (0, -hy + t, h / 2),
                                                                             rgba, ENV_COLLIDE)
    for y in (0.0665, -0.0665):
        xml += _box((hx, 0.004, h / 2), (0, y, h / 2), rgba, ENV_COLLIDE)
    xml += _box((0.003, 0.0625, 0.8 * h / 2), (0, 0, 0.8 * h / 2), rgba, ENV_COLLIDE)
    return xml


def _microwave():
    """Microwave: cavity opening toward local -y, door hinged at local (-0.13, -0.08) about z (negative = open)."""
    body, dark = "0.85 0.85 0.85 1", "0.15 0.15 0.15 1"
    xml = _box((0.14, 0.09, 0.006), (0, 0.01, 0.006), body, ENV_COLLIDE)                    # floor (top 0.012)
    xml += _box((0.14, 0.09, 0.005), (0, 0.01, 0.2), body, ENV_COLLIDE)                     # roof (top_side)
    xml += _box((0.01, 0.09, 0.097), (0.13, 0.01, 0.103), body, ENV_COLLIDE)
    xml += _box((0.01, 0.09, 0.097), (-0.13, 0.01, 0.103), body, ENV_COLLIDE)
    xml += _box((0.14, 0.005, 0.097), (0, 0.0985, 0.103), body, ENV_COLLIDE)                 # back
    xml += ('<body name="@door" pos="-0.13 -0.085 0"><inertial pos="0.13 0 0.1" mass="0.3" '
            'diaginertia="0.002 0.002 0.002"/>'
            '<joint name="@microjoint" type="hinge" axis="0 0 1" range="-2.094 0" damping="0.3" armature="0.01"/>'
            + _box((0.13, 0.005, 0.1), (0.13, -0.005, 0.102), dark, ENV_COLLIDE)
            + f'<geom type="box" size="0.01 0.008 0.05" pos="0.23 -0.018 0.1" rgba="{body}" {VISUAL}/>'
            + "</body>")
    return xml


ASSETS.update({
    "wine_rack": (Asset("rack", 0.27, 0.18, 0.0, movable=False,
                        sites={"top_region": Site((0, -0.08, 0.2175), (0.1009, 0.022, 0.0025), (0.855, -0.519, 0, 0))}),
                  _wine_rack),
    "desk_caddy": (Asset("caddy", 0.10, 0.23, 0.0, movable=False, sites={
        "back_contain_region": Site((0.0336, -0.0006, 0.0856), (0.0278, 0.0622, 0.0605), (0, 0, 1, 0)),
        "front_contain_region": Site((-0.0336, -0.0006, 0.0856), (0.0278, 0.0622, 0.0605), (0, 0, 1, 0)),
        "left_contain_region": Site((0.0, 0.142, 0.0856), (0.07, 0.07, 0.0605)),
        "right_contain_region": Site((0.0, -0.142, 0.0856), (0.07, 0.07, 0.0605))}), _caddy),
    "microwave": (Asset("microwave", 0.205, 0.17, 0.0, movable=False, sites={
        "heating_region": Site((0, 0.01, 0.096), (0.12, 0.0835, 0.08)),
        "top_side": Site((0, 0.01, 0.20), (0.12, 0.0835, 0.005))}, joints=("microjoint",)), _microwave),
})


def asset_body_xml(instance: str, type_name: str, pos, yaw: float) -> str:
    """Body xml for one instance; '@' in child names becomes '<instance>_'."""
    asset, geoms = ASSETS[type_name]
    quat = (math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
    inner = geoms().replace("@", f"{instance}_")
    head = f'<body name="{instance}" pos="{_f(pos)}" quat="{_f(quat)}">'
    if asset.movable:
        head += (f'<freejoint name="{instance}_joint"/>'
                 f'<inertial pos="0 0 {asset.height / 2:.4f}" mass="{asset.mass}" '
                 f'diaginertia="{_inertia(asset)}"/>')
    sites = ""
    for sname, s in asset.sites.items():
        if s.body:
            continue
        sites += _site_xml(f"{instance}_{sname}", s)
    xml = head + inner + sites + "</body>"
    for sname, s in asset.sites.items():       # sites on child bodies: insert before that body closes
        if s.body:
            tag = f'<body name="{instance}_{s.body}"'
            start = xml.index(tag)
            end = xml.index("</body>", start)
            xml = xml[:end] + _site_xml(f"{instance}_{sname}", s) + xml[end:]
    return xml


def _site_xml(name: str, s: Site) -> str:
    return (f'<site name="{name}" type="box" pos="{_f(s.pos)}" size="{_f(s.half)}" quat="{_f(s.quat)}" '
            'rgba="0 1 0 0" group="4"/>')


def _inertia(asset: Asset) -> str:
    m = asset.mass
    sx, sy, sz = asset.size if asset.size else (2 * asset.radius, 2 * asset.radius, asset.height)
    return _f((m * (sy * sy + sz * sz) / 12, m * (sx * sx + sz * sz) / 12, m * (sx * sx + sy * sy) / 12))
