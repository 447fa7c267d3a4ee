"""The six inference compositions of paper §3.4 (Figure inference), over one shared backbone.

    (a) action_only            Policy:  actions | x^V_t, instruction
    (b) joint                  one composite query: actions and x^V_{t+1} denoised together
    (c) goal_guided (default)  Goal-State Prediction x^V_g | x^V_0, instruction; then Policy with the
                               goal visible (the PO layout with po_goal=True)
    (d) wm_filter              (a), then reranking against y = x^V_{t+1} predicted once from c0
    (e) goal_guided_joint      goal prediction, then (b) with the goal visible
    (f) goal_guided_wm_filter  (c), then reranking against y = the predicted goal

Each query is one jitted decode program (`decode.make_decoder`); the host only sequences the queries.

    composer = Composer(model_backbone(graphdef), space, layout_cfg, num_bins=32)
    out = composer(params, QueryInputs(image=ids, instruction=instr_ids), jax.random.key(0))

With the learned remasking schedule (DecodeSettings.preset('controller')) pass `controller=` (the
commitment rule, `decode.ActionController`) and `controller_params=`; the parameters reach the jitted
programs as arguments, so new ones (PPO updates) reuse the compiled decoders.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynin_jax.inference.backbone import Backbone
from dynin_jax.inference.decode import ActionController, Decoder, SpanOutput, make_decoder
from dynin_jax.inference.decode_settings import DecodeSettings
from dynin_jax.inference.layouts import DecodeLayout, build_query, joint_layout, single_layout
from dynin_jax.inference.rerank import RerankResult, RerankSettings, make_reranker
from dynin_jax.io.names import did_you_mean
from dynin_jax.objectives import LayoutConfig
from dynin_jax.tokens import Modality, TokenSpace


@dataclasses.dataclass(frozen=True)
class CompositionSpec:
    goal: bool      # predict (or take) a goal image and show it
    joint: bool     # decode actions and the next state together
    rerank: bool    # world-model candidate reranking


COMPOSITIONS: dict[str, CompositionSpec] = {
    "action_only": CompositionSpec(goal=False, joint=False, rerank=False),
    "joint": CompositionSpec(goal=False, joint=True, rerank=False),
    "goal_guided": CompositionSpec(goal=True, joint=False, rerank=False),
    "wm_filter": CompositionSpec(goal=False, joint=False, rerank=True),
    "goal_guided_joint": CompositionSpec(goal=True, joint=True, rerank=False),
    "goal_guided_wm_filter": CompositionSpec(goal=True, joint=False, rerank=True),
}
DEFAULT_COMPOSITION = "goal_guided"


def composition_spec(name: str) -> CompositionSpec:
    """The spec of a composition name; unknown names raise a ValueError naming the closest one."""
    if name not in COMPOSITIONS:
        hint = did_you_mean(name, COMPOSITIONS, cutoff=0.3)
        raise ValueError(f"unknown inference composition {name!r}; expected one of {list(COMPOSITIONS)}{hint}")
    return COMPOSITIONS[name]


@dataclasses.dataclass(frozen=True)
class QueryInputs:
    """One batched query, as global token ids.

    image: int[B, n] current observation x^V_t; instruction: int[B, instruction_len] (BOS + text +
    EOS-padding, `layouts.instruction_span`); metadata: int[B, metadata_len - 1] or None; sensors:
    {"sensor{m}": int[B, n_m]} or None; goal_image: int[B, n], a goal predicted earlier (skips goal
    prediction); initial_image: int[B, n], x^V_0 for goal prediction (default: image).
    """

    image: np.ndarray
    instruction: np.ndarray
    metadata: np.ndarray | None = None
    sensors: dict | None = None
    goal_image: np.ndarray | None = None
    initial_image: np.ndarray | None = None

    @property
    def batch(self) -> int:
        return int(np.asarray(self.image).shape[0])


class ComposeOutput(NamedTuple):
    """action_tokens int32[B, T_a] global ids of the executed chunk; action: SpanOutput of the Policy
    (or joint) decode; goal_image / next_image int32[B, n] or None; rerank: RerankResult or None;
    evals: {query name: int32[B]} backbone evaluations per query; ms: {query name: wall ms};
    trace: the controller's per-step records of the Policy query (`DecodeResult.trace`) or None."""

    action_tokens: np.ndarray
    action: SpanOutput
    goal_image: np.ndarray | None
    next_image: np.ndarray | None
    rerank: RerankResult | None
    evals: dict
    ms: dict
    trace: Any = None


class Composer:
    """Runs one composition; decoders are compiled lazily, once per layout."""

    def __init__(self, backbone: Backbone, space: TokenSpace, layout_cfg: LayoutConfig, *, num_bins: int,
                 composition: str = DEFAULT_COMPOSITION, decode: DecodeSettings | None = None,
                 rerank: RerankSettings | None = None, controller: ActionController | None = None,
                 controller_params: Any = None):
        self.spec = composition_spec(composition)
        self.composition = composition
        self.backbone, self.space, self.num_bins = backbone, space, num_bins
        self.layout_cfg = layout_cfg
        self.settings = decode or DecodeSettings()
        self.rerank_settings = rerank or RerankSettings()
        self.controller, self.controller_params = controller, controller_params
        if self.settings.action.kind == "controller" and controller is None:
            raise ValueError("DecodeSettings.action.kind='controller' needs Composer(..., controller=...) "
                             "(Policy.load(..., controller=CKPT_DIR))")
        self._decoders: dict[str, Decoder] = {}
        self._rerankers: dict[tuple, object] = {}

    def with_settings(self, *, composition: str | None = None, rerank: RerankSettings | None = None) -> "Composer":
        """Another composition / reranking setting over the same compiled decoders."""
        other = Composer(self.backbone, self.space, self.layout_cfg, num_bins=self.num_bins,
                         composition=composition or self.composition, decode=self.settings,
                         rerank=rerank or self.rerank_settings, controller=self.controller,
                         controller_params=self.controller_params)
        other._decoders = self._decoders
        other._rerankers = self._rerankers
        return other

    # ---- layouts and programs ------------------------------------------------------------------
    def layout(self, name: str) -> DecodeLayout:
        cfg = self.layout_cfg
        makers = {
            "po": lambda: single_layout("po", cfg, po_goal=False),
            "po_goal": lambda: single_layout("po", cfg, po_goal=True),
            "gp": lambda: single_layout("gp", cfg),
            "wm": lambda: single_layout("wm", cfg),
            "joint": lambda: joint_layout(cfg, goal=False),
            "joint_goal": lambda: joint_layout(cfg, goal=True),
        }
        return makers[name]()

    def decoder(self, name: str) -> Decoder:
        if name not in self._decoders:
            self._decoders[name] = make_decoder(self.backbone, self.layout(name), self.space, self.settings,
                                                num_bins=self.num_bins, controller=self.controller)
        return self._decoders[name]

    @property
    def policy_layout_name(self) -> str:
        base = "joint" if self.spec.joint else "po"
        return base + ("_goal" if self.spec.goal else "")

    def reranker(self):
        """The compiled scorer for this candidate-set shape (alpha_prior and delta are runtime arguments)."""
        s = self.rerank_settings
        shape = (s.num_positions, s.top_k, s.combined)
        if shape not in self._rerankers:
            self._rerankers[shape] = make_reranker(self.backbone, self.layout("wm"), self.space.action_start,
                                                   self.space.range(Modality.VISION), s)
        return self._rerankers[shape]

    # ---- queries -------------------------------------------------------------------------------
    def _parts(self, inputs: QueryInputs, layout: DecodeLayout, **extra) -> dict:
        parts = {"image": inputs.image, "instruction": inputs.instruction, **extra}
        if layout.has_span("metadata"):
            if inputs.metadata is None:
                raise ValueError(f"layout {layout.name} has a metadata span; pass QueryInputs.metadata")
            parts["metadata"] = inputs.metadata
        for s in layout.spans:
            if s.name.startswith("sensor") and s.role == "context":
                if not inputs.sensors or s.name not in inputs.sensors:
                    raise ValueError(f"layout {layout.name} has span {s.name!r}; pass QueryInputs.sensors[{s.name!r}]")
                parts[s.name] = inputs.sensors[s.name]
        return parts

    def _run(self, name: str, params, parts: dict, key, batch: int, evals: dict, ms: dict):
        dec = self.decoder(name)
        tokens = build_query(dec.layout, parts, self.space, batch)
        t0 = time.perf_counter()
        cparams = self.controller_params if dec.uses_controller else None
        result = jax.block_until_ready(dec(params, tokens, key, cparams))
        ms[name] = (time.perf_counter() - t0) * 1e3
        evals[name] = np.asarray(result.evals)
        return result

    def predict_goal(self, params, inputs: QueryInputs, key, evals=None, ms=None) -> np.ndarray:
        """Goal-State Prediction (eq. goal_prediction): int32[B, n] vision ids of x^V_g."""
        evals = {} if evals is None else evals
        ms = {} if ms is None else ms
        x0 = inputs.image if inputs.initial_image is None else inputs.initial_image
        r = self._run("gp", params, {"image": x0, "instruction": inputs.instruction}, key, inputs.batch, evals, ms)
        return np.asarray(r.spans["goal_image"].tokens)

    def __call__(self, params, inputs: QueryInputs, key) -> ComposeOutput:
        b = inputs.batch
        evals: dict = {}
        ms: dict = {}
        k_goal, k_policy, k_ref = jax.random.split(key, 3)
        goal = None
        if self.spec.goal:
            goal = inputs.goal_image
            if goal is None:
                goal = self.predict_goal(params, inputs, k_goal, evals, ms)
        name = self.policy_layout_name
        extra = {"goal_image": goal} if self.spec.goal else {}
        r = self._run(name, params, self._parts(inputs, self.decoder(name).layout, **extra), k_policy, b, evals, ms)
        action = r.spans["action"]
        next_image = np.asarray(r.spans["next_image"].tokens) if self.spec.joint else None
        action_tokens = np.asarray(action.tokens)
        rr = None
        if self.spec.rerank:
            rr, reference = self._rerank(params, inputs, action, goal, k_ref, evals, ms)
            action_tokens = np.asarray(rr.actions) + self.space.action_start
            if not self.spec.goal:
                next_image = reference
        return ComposeOutput(action_tokens, action, None if goal is None else np.asarray(goal), next_image,
                             rr, evals, ms, r.trace)

    def _rerank(self, params, inputs, action: SpanOutput, goal, key, evals, ms):
        """-> (RerankResult, the reference span y int32[B, n])."""
        wm = self.layout("wm")
        c0 = np.asarray(action.tokens)
        wm_parts = {"image": inputs.image, "instruction": inputs.instruction, "action": c0}
        if goal is not None:
            reference = np.asarray(goal)           # (f): y = the predicted goal
        else:                                      # (d): y = next state predicted once from c0
            r = self._run("wm", params, wm_parts, key, inputs.batch, evals, ms)
            reference = np.asarray(r.spans["next_image"].tokens)
        wm_tokens = build_query(wm, wm_parts, self.space, inputs.batch)
        t0 = time.perf_counter()
        rr = jax.block_until_ready(self.reranker()(params, jnp.asarray(c0 - self.space.action_start),
                                                   action.confidence, action.probs,
                                                   jnp.asarray(wm_tokens), jnp.asarray(reference),
                                                   self.rerank_settings.alpha_prior, self.rerank_settings.delta))
        ms["rerank"] = (time.perf_counter() - t0) * 1e3
        evals["rerank"] = np.full((inputs.batch,), 1, np.int32)  # one batched forward over all candidates
        return rr, reference
