"""LIBERO-Plus perturbations (seven families, levels 0..5; reference/libero_tasks.md section 6): the package's public
face. `spec.py` says what each family and level does.

    spec.py         Perturbation, parse_perturb, describe; the magnitudes per level
    perturber.py    Perturber: per-env draws from the reset keys, applied to qpos, renders, images, instructions
    rotations.py    rotation matrices / quaternions (w x y z) and the perturbed camera pose
    image_noise.py  motion / Gaussian / zoom / glass blur and fog on uint8 images
    textures.py     background textures and materials added to a scene's MJCF, the table and wall geoms
    language.py     instruction rewrites per language level
"""

from .image_noise import (NOISE_KINDS, NOISE_REF_SIZE, apply_noise, fog, gaussian_blur, glass_blur, motion_blur,
                          motion_kernel, noise_params, zoom_blur)
from .language import LANGUAGE_LEVELS, language_variants
from .perturber import Perturber, env_seeds
from .rotations import camera_pose
from .spec import (BACKGROUND_TINT, CAMERA_AZIMUTH_DEG, CAMERA_DISTANCE_SCALE, CAMERA_ELEVATION_DEG, CAMERA_LOCAL_DEG,
                   CAMERA_PIVOT, FAMILIES, LAYOUT_SHIFT_M, LIGHT_AZIMUTH_DEG, LIGHT_INTENSITY_STEP, LIGHT_TILT_DEG,
                   LIGHT_TINT, MAX_LEVEL, ROBOT_RADIUS_RAD, Perturbation, describe, parse_perturb)
from .textures import TABLE_TEXTURES, WALL_TEXTURES, augment_xml, background_geoms

__all__ = ["BACKGROUND_TINT", "CAMERA_AZIMUTH_DEG", "CAMERA_DISTANCE_SCALE", "CAMERA_ELEVATION_DEG", "CAMERA_LOCAL_DEG",
           "CAMERA_PIVOT", "FAMILIES", "LANGUAGE_LEVELS", "LAYOUT_SHIFT_M", "LIGHT_AZIMUTH_DEG", "LIGHT_INTENSITY_STEP",
           "LIGHT_TILT_DEG", "LIGHT_TINT", "MAX_LEVEL", "NOISE_KINDS", "NOISE_REF_SIZE", "ROBOT_RADIUS_RAD",
           "TABLE_TEXTURES", "WALL_TEXTURES", "Perturbation", "Perturber", "apply_noise", "augment_xml",
           "background_geoms", "camera_pose", "describe", "env_seeds", "fog", "gaussian_blur", "glass_blur",
           "language_variants", "motion_blur", "motion_kernel", "noise_params", "parse_perturb", "zoom_blur"]
