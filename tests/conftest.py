"""Test session setup: 8 fake CPU devices (sharding tests) and JAX's persistent compilation cache.

Both must happen before JAX initialises its backend, hence at import time of this conftest.
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=8").strip()

import jax  # noqa: E402

_cache = os.environ.get("DYNIN_JAX_TEST_CACHE", os.path.join(os.path.dirname(__file__), "..", ".cache", "jax"))
if _cache != "off":
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
