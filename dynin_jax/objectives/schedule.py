"""Deterministic objective multiset schedule A_n from exposure ratios (SPEC §4, paper eq. stage1_loss).

Exposure ratios become small integer weights (each ratio -> Fraction.limit_denominator(1000), scaled by
the common denominator, divided by the gcd: 0.65:0.20:0.05:0.10 -> PO 13, WM 4, TU 1, GP 2). One period
of P = sum(weights) requests is laid out by smooth weighted round robin: every slot adds each weight to
its objective's running credit, the largest credit wins (ties in the order PO, WM, TU, GP) and pays P.
Each objective then appears exactly `weight` times per period, spread evenly. Request k of the endless
stream is period[k % P]; micro-step n takes requests n R .. n R + R - 1, so any step is O(1) to compute
(resume needs no replay). Exposure (multiplicity) is independent of the loss weights lambda_o.
"""

from __future__ import annotations

import fractions
import math
from typing import Mapping

from dynin_jax.objectives.layouts import Objective

TIE_ORDER = (Objective.PO, Objective.WM, Objective.TU, Objective.GP)


def integer_weights(exposure: Mapping["str | Objective", float]) -> dict[Objective, int]:
    """Smallest integers in the ratios of `exposure` (objectives absent or at 0 get 0)."""
    ratios: dict[Objective, fractions.Fraction] = {o: fractions.Fraction(0) for o in TIE_ORDER}
    seen: set[Objective] = set()
    for name, value in exposure.items():
        o = Objective.parse(name)
        if o in seen:
            raise ValueError(f"exposure names objective {o} twice")
        seen.add(o)
        v = float(value)
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"exposure[{o}]={value} must be a finite ratio >= 0")
        ratios[o] = fractions.Fraction(v).limit_denominator(1000)
    if all(r == 0 for r in ratios.values()):
        raise ValueError(f"exposure ratios are all zero: {dict(exposure)}")
    denom = math.lcm(*(r.denominator for r in ratios.values()))
    ints = {o: int(r * denom) for o, r in ratios.items()}
    g = math.gcd(*ints.values())
    return {o: w // g for o, w in ints.items()}


def smooth_round_robin(weights: Mapping[Objective, int]) -> tuple[Objective, ...]:
    """One period (length sum(weights)) of smooth weighted round robin, ties in TIE_ORDER."""
    total = sum(weights.values())
    credit = {o: 0 for o in TIE_ORDER}
    period = []
    for _ in range(total):
        for o in TIE_ORDER:
            credit[o] += weights.get(o, 0)
        best = max(TIE_ORDER, key=lambda o: (credit[o], -TIE_ORDER.index(o)))
        credit[best] -= total
        period.append(best)
    return tuple(period)


class ObjectiveSchedule:
    """A_n for micro-step n: `requests_per_step` objectives taken from a periodic request stream."""

    def __init__(self, exposure: Mapping["str | Objective", float], requests_per_step: int):
        if int(requests_per_step) != requests_per_step or requests_per_step < 1:
            raise ValueError(f"requests_per_step={requests_per_step} must be an integer >= 1")
        self.requests_per_step = int(requests_per_step)
        self.weights = integer_weights(exposure)
        self.period = smooth_round_robin(self.weights)
        # prefix[k][o]: occurrences of o among period[:k], for O(1) counts
        self._prefix = [dict.fromkeys(TIE_ORDER, 0)]
        for o in self.period:
            nxt = dict(self._prefix[-1])
            nxt[o] += 1
            self._prefix.append(nxt)

    @property
    def objectives(self) -> tuple[Objective, ...]:
        """Objectives with nonzero exposure, in TIE_ORDER."""
        return tuple(o for o in TIE_ORDER if self.weights[o] > 0)

    def request(self, k: int) -> Objective:
        return self.period[k % len(self.period)]

    def at(self, step: int) -> tuple[Objective, ...]:
        """The multiset A_step in stream order: tuple of length requests_per_step."""
        if step < 0:
            raise ValueError(f"step={step} must be >= 0")
        base = step * self.requests_per_step
        return tuple(self.request(base + r) for r in range(self.requests_per_step))

    def counts(self, num_steps: int) -> dict[Objective, int]:
        """How often each objective is requested over steps 0 .. num_steps - 1 (all four keys)."""
        if num_steps < 0:
            raise ValueError(f"num_steps={num_steps} must be >= 0")
        full, rest = divmod(num_steps * self.requests_per_step, len(self.period))
        return {o: full * self.weights[o] + self._prefix[rest][o] for o in TIE_ORDER}

    def __repr__(self) -> str:
        w = ":".join(f"{o.name}{self.weights[o]}" for o in TIE_ORDER)
        return f"ObjectiveSchedule({w}, requests_per_step={self.requests_per_step})"
