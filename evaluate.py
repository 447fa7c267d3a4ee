"""Evaluate a policy in mjx_libero (LIBERO protocol): `python evaluate.py --env mjx_libero --checkpoint DIR --out DIR`.

See `python evaluate.py --help` and dynin_jax/eval/runner.py. Python API: `dynin_jax.eval.run_evaluation`.
"""

import sys

from dynin_jax.eval.cli import main

if __name__ == "__main__":
    sys.exit(main())
