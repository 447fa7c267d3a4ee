"""Decoding cost metrics of SPEC §7 / paper §5.7 (Tables throughput and dinfer_control_tradeoff).

    effective TPS   action tokens of one chunk (35) / query latency in seconds
    TPF             finalized action tokens / backbone evaluations (summed over the batch)
    evals/chunk     mean backbone evaluations of the action query per chunk
    ms/action       query latency / actions executed per chunk (amortized; 5 when the whole chunk runs)
"""

from __future__ import annotations

from typing import Mapping

import numpy as np


def chunk_metrics(*, action_len: int, policy_evals, query_ms: float, execute_steps: int,
                  total_ms: float | None = None, extra_ms: Mapping[str, float] | None = None) -> dict[str, float]:
    """policy_evals: int[B] evaluations of the action query per env; query_ms: its wall time."""
    evals = np.asarray(policy_evals, np.float64).reshape(-1)
    if evals.size == 0 or np.any(evals < 1):
        raise ValueError(f"policy_evals must be >= 1 per env, got {evals.tolist()}")
    if query_ms <= 0 or execute_steps < 1:
        raise ValueError(f"need query_ms > 0 and execute_steps >= 1, got {query_ms}, {execute_steps}")
    out = {
        "query_ms": float(query_ms),
        "effective_tps": action_len / (query_ms / 1e3),
        "evals_per_chunk": float(evals.mean()),
        "tpf": float(action_len * evals.size / evals.sum()),
        "ms_per_action": float(query_ms) / execute_steps,
    }
    if total_ms is not None:
        out["total_ms"] = float(total_ms)
    for k, v in (extra_ms or {}).items():
        out[f"{k}_ms"] = float(v)
    return out
