"""python -m dynin_jax.versions: the resolved versions of the main packages and the processor."""

import importlib.metadata
import subprocess
import sys

import numpy as np

from dynin_jax import versions


def test_versions_are_the_installed_ones():
    got = versions.package_versions(("numpy", "no-such-package-xyz"))
    assert got == {"numpy": np.__version__, "no-such-package-xyz": "not installed"}
    report = versions.report()
    assert f"jax {importlib.metadata.version('jax')}" in report.splitlines()
    assert report.splitlines()[0].startswith(f"python {sys.version.split()[0]}")


def test_the_module_prints_one_line_per_item():
    out = subprocess.run([sys.executable, "-m", "dynin_jax.versions"], capture_output=True, text=True, check=True)
    lines = out.stdout.splitlines()
    assert len(lines) == 2 + len(versions.PACKAGES) and lines[1].startswith("cpu ")
