"""A batched robot policy over a trained checkpoint: images + instructions -> continuous action chunks.

    policy = Policy.load("runs/tiny/checkpoints")               # latest step; or a step directory
    chunk = policy.act(images, ["reach the red square"] * n)    # float32[N, H, 7]
    policy.last_metrics                                          # query ms, evals, TPF, effective TPS

Everything the checkpoint was trained with comes from its meta item: model config, token space,
action statistics, the proprio tokenizer and the policy spec (`objectives.policy_spec.PolicySpec`: layout sizes, B_A,
chunk, tokenizers). The vision tokenizer is looked up by the spec's `vision_tokenizer` name in
`VISION_TOKENIZERS` (register others with `register_vision_tokenizer`). Goal-guided compositions predict the goal once per episode from the
first observation (eq. goal_prediction conditions on x^V_0) unless `goal_refresh='query'`;
`reset(envs)` forgets it. `RecedingHorizon` executes `execute_steps` actions of each chunk before
replanning.

The learned remasking schedule (paper §4.3.3): `Policy.load(ckpt, controller=load_controller(DIR))` with a
controller trained by `configs/rl_remask.py` (`inference.controller`; decode defaults to
`DecodeSettings.preset('controller')`); greedy decisions at inference, evaluations per chunk in
`last_metrics` as for the other schedules.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable, Mapping, Protocol, Sequence

import jax
import numpy as np

from dynin_jax import model as model_lib
from dynin_jax.inference.backbone import Backbone, fused_decode_params, is_fused_params, model_backbone
from dynin_jax.inference.compose import DEFAULT_COMPOSITION, Composer, QueryInputs
from dynin_jax.inference.decode_settings import DecodeSettings
from dynin_jax.inference.layouts import instruction_span, metadata_span
from dynin_jax.inference.metrics import chunk_metrics
from dynin_jax.inference.rerank import RerankSettings
from dynin_jax.io.checkpoint import Checkpointer, resolve_weights_path
from dynin_jax.io.names import did_you_mean
from dynin_jax.objectives import rollout_metadata_text
from dynin_jax.objectives.policy_spec import PolicySpec
from dynin_jax.tokenizers.action import ActionStats, detokenize_with_stats
from dynin_jax.tokenizers.sensor import SensorSpec, tokenize_sensor
from dynin_jax.tokenizers.text import load_text_tokenizer
from dynin_jax.tokenizers.vision import ColorGridTokenizer
from dynin_jax.tokenizers.vision.checkpoint_io import CheckpointVisionTokenizer
from dynin_jax.tokens import TokenSpace


class VisionTokenizer(Protocol):
    def num_tokens(self, height: int, width: int) -> int: ...

    def encode(self, images: np.ndarray) -> np.ndarray: ...  # uint8[N, H, W, 3] -> int32[N, n] global ids


def _color_grid(spec: PolicySpec, space: TokenSpace) -> VisionTokenizer:
    return ColorGridTokenizer(space, patch=spec.patch)


VISION_TOKENIZERS: dict[str, Callable[[PolicySpec, TokenSpace], VisionTokenizer]] = {"color_grid": _color_grid}


def register_vision_tokenizer(name: str, factory: Callable[[PolicySpec, TokenSpace], VisionTokenizer]) -> None:
    """Make `data.vision_tokenizer=name` loadable: factory(policy spec, space) -> tokenizer."""
    VISION_TOKENIZERS[name] = factory


def make_vision_tokenizer(name: str, spec, space: TokenSpace) -> VisionTokenizer:
    """A registered name, or a trained tokenizer checkpoint directory (`data.vision_tokenizer=PATH`).
    spec: the PolicySpec (or a training config) the tokenizer was trained with."""
    if name not in VISION_TOKENIZERS and os.path.isdir(name):
        return CheckpointVisionTokenizer(name, space)
    if name not in VISION_TOKENIZERS:
        hint = did_you_mean(name, VISION_TOKENIZERS, cutoff=0.6)
        raise ValueError(f"data.vision_tokenizer={name!r} has no registered tokenizer (known: "
                         f"{sorted(VISION_TOKENIZERS)}){hint} and is not a tokenizer checkpoint directory; "
                         f"add one with register_vision_tokenizer")
    return VISION_TOKENIZERS[name](PolicySpec.of(spec), space)


@dataclasses.dataclass(frozen=True)
class ExecutionSettings:
    """execute_steps: actions of each chunk executed before replanning (0 = the whole chunk);
    goal_refresh: 'episode' (predict the goal once per episode) or 'query' (every query)."""

    execute_steps: int = 0
    goal_refresh: str = "episode"

    def __post_init__(self):
        if self.execute_steps < 0:
            raise ValueError(f"ExecutionSettings.execute_steps={self.execute_steps} must be >= 0")
        if self.goal_refresh not in ("episode", "query"):
            raise ValueError(f"ExecutionSettings.goal_refresh={self.goal_refresh!r} must be 'episode' or 'query'")


class Policy:
    """Composition + tokenizers + action statistics around one set of parameters (see module doc)."""

    # act() returns the common action interface of the training data (SPEC section 3: gripper absolute in
    # [0, 1], 1 = open); an environment with another convention converts at its boundary.
    action_convention = "standard"

    def __init__(self, params, graphdef, space: TokenSpace, spec, action_stats: ActionStats, *,
                 composition: str = DEFAULT_COMPOSITION, decode: DecodeSettings | None = None,
                 rerank: RerankSettings | None = None, execution: ExecutionSettings | None = None,
                 seed: int = 0, backbone: Backbone | None = None,
                 vision_tokenizer: VisionTokenizer | None = None, text_tokenizer=None, controller=None,
                 fused_projections: bool = True, sensor_specs: Mapping[str, SensorSpec] | None = None):
        if backbone is None:
            # decode with q/k/v and gate/up as one GEMM each: at a few rows per step fewer, wider GEMMs
            # read the weights faster; one copy of the weights is kept, in that layout. Already-fused
            # params (another Policy's) pass through.
            if fused_projections and not is_fused_params(params):
                params = jax.jit(fused_decode_params)(params)
            # cached steps attend with the Pallas cache kernel on a GPU and XLA's softmax elsewhere, whatever
            # the full forward's kernel (`backbone.cached_step_attention`)
            backbone = model_backbone(graphdef, fused_projections=is_fused_params(params))
        spec = PolicySpec.of(spec)
        self.params, self.graphdef, self.space, self.spec = params, graphdef, space, spec
        self.layout_cfg = spec.layout
        self.num_bins = int(spec.num_bins)
        self.horizon = int(spec.action_horizon)
        self.action_dim = int(spec.action_dim)
        self.stats = action_stats
        self.sensor_specs = dict(sensor_specs or {})
        wanted = [f"sensor{m}" for m in range(len(self.layout_cfg.sensor_lens))]
        if sorted(self.sensor_specs) != wanted:
            raise ValueError(f"the layout has sensor windows {wanted} (layout.sensor_lens="
                             f"{list(self.layout_cfg.sensor_lens)}) but sensor tokenizers for {sorted(self.sensor_specs)}")
        if action_stats.dim != self.action_dim:
            raise ValueError(f"action statistics have {action_stats.dim} channels, the policy's action_dim="
                             f"{self.action_dim}")
        self.execution = execution or ExecutionSettings()
        if self.execution.execute_steps > self.horizon:
            raise ValueError(f"ExecutionSettings.execute_steps={self.execution.execute_steps} > action horizon "
                             f"{self.horizon}")
        self.controller = controller = _check_controller(controller, decode, self.layout_cfg)
        if controller is not None and decode is None:
            decode = DecodeSettings.preset("controller")
        self.composer = Composer(backbone, space,
                                 self.layout_cfg,
                                 num_bins=self.num_bins, composition=composition, decode=decode, rerank=rerank,
                                 controller=None if controller is None else controller.schedule,
                                 controller_params=None if controller is None else controller.params)
        self.vision = vision_tokenizer or make_vision_tokenizer(spec.vision_tokenizer, spec, space)
        self.text = text_tokenizer or load_text_tokenizer(spec.text_tokenizer, space)
        self._key = jax.random.key(seed)
        self._calls = 0
        self._goals: np.ndarray | None = None
        self._has_goal: np.ndarray | None = None
        self.last_metrics: dict[str, float] = {}
        self.last_output = None
        self.meta: dict = {}

    # ---- loading -------------------------------------------------------------------------------
    @classmethod
    def load(cls, checkpoint_dir: str, *, source: str | None = None, **kw) -> "Policy":
        """Restore a training checkpoint (its directory, latest step, or one step directory).

        source: which entry of the checkpoint's per-source action statistics to use (needed when it
        holds several). Other keyword arguments go to `Policy(...)` (composition, decode, rerank,
        execution, seed, controller: an `inference.controller.Controller`, e.g. `load_controller(DIR)`).
        The layout, chunk and tokenizers come from the checkpoint's policy spec (`PolicySpec.from_meta`).
        """
        directory, step = resolve_weights_path(checkpoint_dir)
        ckpt = Checkpointer(directory, keep=10**6)
        try:
            meta = ckpt.read_meta(step)
            for field in ("model_config", "token_space", "action_stats"):
                if field not in meta:
                    raise ValueError(f"checkpoint {directory}/{step} meta has no {field!r} "
                                     f"(keys: {sorted(meta)})")
            model_cfg = model_lib.ModelConfig(**meta["model_config"])
            if model_cfg.attention_impl == "cudnn" and jax.default_backend() != "gpu":
                model_cfg = model_cfg.replace(attention_impl="xla")
            space = TokenSpace.from_dict(meta["token_space"])
            spec = PolicySpec.from_meta(meta)
            stats = _pick_stats(meta["action_stats"], source, f"{directory}/{step}")
            graphdef, abstract = model_lib.abstract_params(model_cfg)
            device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
            abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), abstract)
            params, _, _ = ckpt.restore(step, abstract)
        finally:
            ckpt.close()
        sensors = {k: SensorSpec.from_dict(v) for k, v in meta.get("sensor_specs", {}).items()}
        policy = cls(params, graphdef, space, spec, stats, sensor_specs=sensors, **kw)
        policy.meta = meta  # the checkpoint's whole meta item (step, training config, versions), for tools
        return policy

    def set_controller_params(self, params) -> None:
        """New controller parameters (e.g. after a PPO update); the compiled decoders are reused."""
        if self.controller is None:
            raise ValueError("this Policy has no remasking controller (Policy.load(..., controller=load_controller(DIR)))")
        self.controller = dataclasses.replace(self.controller, params=params)
        self.composer.controller_params = params

    # ---- observation tokenization --------------------------------------------------------------
    def encode_images(self, images) -> np.ndarray:
        """uint8[N, H, W, 3] -> int32[N, image_tokens] vision ids; checks the size against the layout."""
        images = np.asarray(images)
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8[N, H, W, 3], got {images.dtype}{list(images.shape)}")
        h, w = images.shape[1:3]
        try:
            n = self.vision.num_tokens(h, w)
        except ValueError as e:
            raise ValueError(f"images of size {h}x{w} do not fit the {self.spec.vision_tokenizer} "
                             f"tokenizer: {e}") from e
        if n != self.layout_cfg.image_tokens:
            raise ValueError(f"images of size {h}x{w} give {n} vision tokens, the checkpoint layout expects "
                             f"layout.image_tokens={self.layout_cfg.image_tokens} (trained on "
                             f"data.image_size={self.spec.image_size})")
        return np.asarray(self.vision.encode(images), np.int32)

    def encode_instructions(self, instructions, n: int) -> np.ndarray:
        if isinstance(instructions, str):
            instructions = [instructions] * n
        instructions = list(instructions)
        if len(instructions) != n:
            raise ValueError(f"got {len(instructions)} instructions for {n} images")
        return instruction_span([self.text.encode(t) for t in instructions], self.layout_cfg.instruction_len,
                                self.space)

    def encode_metadata(self, metadata, n: int) -> np.ndarray | None:
        """None -> the rollout placeholders (SPEC §4); a str (all envs), list[str] (per env) or a dict of
        field overrides for `rollout_metadata_text`."""
        if not self.layout_cfg.metadata_len:
            return None
        if metadata is None:
            metadata = rollout_metadata_text()
        elif isinstance(metadata, Mapping):
            metadata = rollout_metadata_text(**metadata)
        texts = [metadata] * n if isinstance(metadata, str) else list(metadata)
        if len(texts) != n:
            raise ValueError(f"got {len(texts)} metadata strings for {n} images")
        return metadata_span([self.text.encode(t) for t in texts], self.layout_cfg.metadata_len - 1, self.space)

    @property
    def needs_proprio(self) -> bool:
        """Whether `act` takes the robot state (`proprio`): the checkpoint was trained with a proprio window."""
        return bool(self.sensor_specs)

    def encode_proprio(self, proprio, n: int) -> dict[str, np.ndarray] | None:
        """float[N, p] robot state -> {"sensor0": int32[N, p]} sensor ids (None when the layout has no window)."""
        if not self.sensor_specs:
            return None
        if proprio is None:
            raise ValueError(f"this policy was trained with a proprio window ({self.sensor_specs['sensor0'].dim} "
                             "channels): pass act(..., proprio=float[N, p])")
        proprio = np.asarray(proprio, np.float64)
        spec = self.sensor_specs["sensor0"]
        if proprio.shape != (n, spec.dim):
            raise ValueError(f"proprio has shape {proprio.shape}, expected ({n}, {spec.dim})")
        return {"sensor0": np.asarray(tokenize_sensor(proprio[:, None, :], spec, self.space), np.int32)}

    # ---- acting --------------------------------------------------------------------------------
    def reset(self, envs: Sequence[int] | np.ndarray | None = None) -> None:
        """Forget the predicted goals of `envs` (all when None): their next query predicts a new one."""
        if self._has_goal is None:
            return
        if envs is None:
            self._has_goal[:] = False
        else:
            self._has_goal[np.asarray(envs)] = False

    def _next_key(self, key):
        if key is not None:
            return key
        self._calls += 1
        return jax.random.fold_in(self._key, self._calls)

    def act(self, images, instructions: str | Sequence[str], metadata=None, *, proprio=None, key=None) -> np.ndarray:
        """images uint8[N, H, W, 3], one instruction per env (or one for all), proprio float[N, p] (robot
        state; policies with `needs_proprio`) -> float32[N, H, d_a]."""
        image_ids = self.encode_images(images)
        n = image_ids.shape[0]
        inputs = QueryInputs(image=image_ids, instruction=self.encode_instructions(instructions, n),
                             metadata=self.encode_metadata(metadata, n), sensors=self.encode_proprio(proprio, n))
        key = self._next_key(key)
        evals: dict = {}
        ms: dict = {}
        t0 = time.perf_counter()
        if self.composer.spec.goal and self.execution.goal_refresh == "episode":
            inputs = dataclasses.replace(inputs, goal_image=self._episode_goals(inputs, key, evals, ms))
        out = self.composer(self.params, inputs, jax.random.fold_in(key, 1))
        total_ms = (time.perf_counter() - t0) * 1e3
        evals.update(out.evals)
        ms.update(out.ms)
        actions = detokenize_with_stats(np.asarray(out.action_tokens), self.stats, self.num_bins, self.space)
        self.last_output = out
        self.last_metrics = chunk_metrics(
            action_len=self.layout_cfg.action_len, policy_evals=evals[self.composer.policy_layout_name],
            query_ms=ms[self.composer.policy_layout_name], execute_steps=self.execution.execute_steps or self.horizon,
            total_ms=total_ms, extra_ms={k: v for k, v in ms.items() if k != self.composer.policy_layout_name})
        return actions.reshape(n, self.horizon, self.action_dim).astype(np.float32)

    def warmup(self, num_envs: int, instruction: str = "warm up") -> None:
        """Compile every program of the composition for `num_envs` environments (the first `act`
        otherwise pays for compilation in its metrics); goals predicted here are forgotten."""
        s = int(self.spec.image_size)
        proprio = None
        if self.sensor_specs:
            spec = self.sensor_specs["sensor0"]
            proprio = np.tile((np.asarray(spec.low) + np.asarray(spec.high)) / 2, (num_envs, 1))
        self.act(np.zeros((num_envs, s, s, 3), np.uint8), instruction, proprio=proprio)
        if self.composer.spec.goal and self.execution.goal_refresh == "episode":
            self.act(np.zeros((num_envs, s, s, 3), np.uint8), instruction, proprio=proprio)  # the goal-given path
        self.reset()

    def _episode_goals(self, inputs: QueryInputs, key, evals, ms) -> np.ndarray:
        n = inputs.batch
        if self._goals is None or self._goals.shape[0] != n:
            self._goals = np.zeros((n, self.layout_cfg.image_tokens), np.int32)
            self._has_goal = np.zeros((n,), bool)
        need = ~self._has_goal
        if need.any():
            goals = self.composer.predict_goal(self.params, inputs, key, evals, ms)
            self._goals[need] = goals[need]
            self._has_goal[need] = True
        return self._goals.copy()


class RecedingHorizon:
    """Executes the first `execute_steps` actions of each chunk, then replans (all envs together).

    step = RecedingHorizon(policy); a = step(images, instructions)  # float32[N, d_a] per env step
    """

    def __init__(self, policy: Policy, execute_steps: int | None = None):
        self.policy = policy
        self.execute_steps = int(execute_steps or policy.execution.execute_steps or policy.horizon)
        if not 1 <= self.execute_steps <= policy.horizon:
            raise ValueError(f"execute_steps={self.execute_steps} must be in [1, {policy.horizon}]")
        self._chunk: np.ndarray | None = None
        self._i = 0

    def reset(self, envs=None) -> None:
        self.policy.reset(envs)
        self._chunk = None

    def __call__(self, images, instructions, metadata=None, proprio=None) -> np.ndarray:
        if self._chunk is None or self._i >= self.execute_steps or self._chunk.shape[0] != len(images):
            self._chunk = self.policy.act(images, instructions, metadata, proprio=proprio)
            self._i = 0
        a = self._chunk[:, self._i]
        self._i += 1
        return a


def _check_controller(controller, decode: DecodeSettings | None, layout):
    """None or an `inference.controller.Controller`, checked against the decode settings and the layout."""
    if controller is None:
        if decode is not None and decode.action.kind == "controller":
            raise ValueError("DecodeSettings.action.kind='controller' needs Policy.load(..., controller=Controller) "
                             "(inference.controller.load_controller(DIR) reads one PPO wrote)")
        return None
    if isinstance(controller, (str, os.PathLike)):
        raise ValueError(f"Policy(controller={os.fspath(controller)!r}): pass the Controller itself, "
                         "e.g. controller=inference.controller.load_controller(DIR)")
    if decode is not None and decode.action.kind != "controller":
        raise ValueError(f"Policy(controller=...) needs DecodeSettings.action.kind='controller', got "
                         f"{decode.action.kind!r} (use DecodeSettings.preset('controller'))")
    if controller.config.action_len != int(layout.action_len):
        raise ValueError(f"controller was trained for action_len={controller.config.action_len}, the policy "
                         f"layout has layout.action_len={layout.action_len}")
    return controller


def _pick_stats(all_stats: Mapping[str, Any], source: str | None, where: str) -> ActionStats:
    if not all_stats:
        raise ValueError(f"checkpoint {where} has no action statistics")
    if source is None:
        if len(all_stats) > 1:
            raise ValueError(f"checkpoint {where} has action statistics for several sources "
                             f"{sorted(all_stats)}; pass Policy.load(..., source=NAME)")
        source = next(iter(all_stats))
    if source not in all_stats:
        hint = did_you_mean(source, all_stats, cutoff=0.6)
        raise ValueError(f"checkpoint {where} has no action statistics for source {source!r} "
                         f"(has {sorted(all_stats)}){hint}")
    return ActionStats.from_dict(all_stats[source])
