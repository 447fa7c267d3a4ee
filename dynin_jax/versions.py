"""What a run's numbers depend on: Python, the main packages' resolved versions and the processor.

    python -m dynin_jax.versions        # one line per item; `.ci/run` prints it before the tests

Training results on CPU depend on rounding, which depends on the jax/jaxlib build and on the vector
instructions XLA compiles for (AVX2 vs AVX-512), so a report of a failure carries all three.
"""

from __future__ import annotations

import importlib.metadata
import platform
import sys

PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy", "ml-dtypes", "scipy", "grain", "mcap",
            "mujoco", "mujoco-mjx", "tokenizers", "safetensors", "protobuf", "pillow", "simplejpeg", "torch",
            "pytest")


def package_versions(names=PACKAGES) -> dict[str, str]:
    """{distribution name: installed version, or 'not installed'}."""
    out = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def cpu_description() -> str:
    """Processor model and its widest vector extensions (Linux: /proc/cpuinfo), else platform.processor()."""
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
    except OSError:
        return platform.processor() or platform.machine()
    fields = dict(line.split(":", 1) for line in info.splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    flags = set(fields.get("flags", "").split())
    vector = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    model = fields.get("model name", platform.machine())
    return f"{model} ({', '.join(vector) or 'no avx2'})"


def report() -> str:
    lines = [f"python {sys.version.split()[0]} on {platform.system()} {platform.machine()}",
             f"cpu {cpu_description()}"]
    lines += [f"{k} {v}" for k, v in package_versions().items()]
    return "\n".join(lines)


if __name__ == "__main__":
    print(report())
