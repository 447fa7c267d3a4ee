"""Background textures of the `background` family: procedural table/wall textures and materials compiled into the
model only when the family is on, and the geoms they go on."""

from __future__ import annotations

import mujoco
import numpy as np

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


def material_id(model, name):
    """The id of material `name`, which `augment_xml` adds to the scene."""
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
    if i < 0:
        raise ValueError(f"material {name!r} missing: the model was not built with augment_xml")
    return i


def geom_colour(model, g):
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
