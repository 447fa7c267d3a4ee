"""Test session setup: 8 fake CPU devices (sharding tests) and JAX's persistent compilation cache.

Both must happen before JAX initialises its backend, hence at import time of this conftest.
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=8").strip()

import jax  # noqa: E402
import pytest  # noqa: E402

_cache = os.environ.get("DYNIN_JAX_TEST_CACHE", os.path.join(os.path.dirname(__file__), "..", ".cache", "jax"))
if _cache != "off":
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


class Faults:
    """Fault injection for the integrity tests: damage a copy's bytes the way a bad disk or a torn write would."""

    @staticmethod
    def largest_data_file(root: str) -> str:
        """The biggest file under `root`: an array data file, whatever Orbax's layout (Orbax's own metadata
        files are named with a leading underscore)."""
        files = [os.path.join(r, f) for r, _, fs in os.walk(root) for f in fs if not f.startswith("_")]
        return max(files, key=os.path.getsize)

    @staticmethod
    def flip(path: str, n: int = 8) -> None:
        """Invert `n` bytes in the middle of the file at `path`, in place."""
        b = bytearray(open(path, "rb").read())
        i = len(b) // 2
        b[i:i + n] = bytes(x ^ 0xFF for x in b[i:i + n])
        open(path, "wb").write(b)


@pytest.fixture(scope="session")
def faults() -> Faults:
    return Faults()
