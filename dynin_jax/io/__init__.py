"""What every part uses; imports nothing else of the package.

    checkpoint.py, checksums.py   Orbax checkpoints with integrity checks (save, verified restore, resume)
    metrics.py                    metrics.jsonl (+ TensorBoard) writer and the one-row-per-step reader
    files.py                      atomic writes: text/bytes, JSON, a temporary name to rename, a directory swap
    config.py                     config variants, typed sections, config files and overrides, CLI error lines
    names.py                      "did you mean" suggestions for unknown names

Nothing is imported here: `config.py` and `names.py` import no JAX (config files load before the GPU XLA flags
are set), `checkpoint.py` pulls in Orbax.
"""
