"""python -m dynin_jax.envs.mjx_libero.experts --suite S [--episodes 50] [--tasks 0,3]: expert success per task."""

import sys

from .evaluate import main

sys.exit(main())
