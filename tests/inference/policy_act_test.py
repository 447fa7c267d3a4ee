"""Policy.load from an Orbax checkpoint (random tiny weights written here), batched act(), receding
horizon, per-episode goals, metadata placeholders, metrics, and clear errors for bad inputs."""

import importlib.util
import os

import jax
import numpy as np
import pytest

from dynin_jax import model as model_lib
from dynin_jax.data.synthetic import generate_dataset
from dynin_jax.data.samples import compute_action_stats
from dynin_jax.inference import DecodeSettings
from dynin_jax.inference.metrics import chunk_metrics
from dynin_jax.inference.policy import ExecutionSettings, Policy, RecedingHorizon, make_vision_tokenizer
from dynin_jax.io.checkpoint import save_weights
from dynin_jax.objectives import rollout_metadata_text
from dynin_jax.tokenizers.text import ByteTokenizer
from dynin_jax.train import config as config_lib

from inference_fakes import RecordingBackbone

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def tiny_config(**layout):
    spec = importlib.util.spec_from_file_location("stage1_cfg", os.path.join(ROOT, "configs", "stage1_oxe.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    d = mod.get_config("tiny,data=synthetic").to_dict()
    d["layout"].update(layout)
    return config_lib.from_dict(d)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    cfg = tiny_config()
    mcfg = cfg.model_config()
    _, params = model_lib.init(mcfg, jax.random.key(0))
    stats = compute_action_stats(generate_dataset(0, 8, image_size=32, num_steps=8))
    path = save_weights(str(tmp_path_factory.mktemp("ckpt") / "checkpoints"), cfg, params, stats, step=3,
                        micro_step=6)
    return path, stats["synthetic_reach"]


def images(n, size=32):
    return np.stack([e.images[0] for e in generate_dataset(1, n, image_size=size, num_steps=4)])


@pytest.fixture(scope="module")
def policy(checkpoint):
    return Policy.load(checkpoint[0], composition="action_only", decode=DecodeSettings.preset("bl35"))


def test_act_returns_detokenized_chunks(policy, checkpoint):
    _, stats = checkpoint
    a = policy.act(images(3), ["reach the red square", "go to the blue block and grasp it", "reach the green square"])
    assert a.shape == (3, 5, 7) and a.dtype == np.float32
    lo, hi = np.asarray(stats.low), np.asarray(stats.high)
    assert np.all(a >= lo - 1e-6) and np.all(a <= hi + 1e-6)
    half_bin = (hi - lo) / policy.num_bins / 2
    # bin centres: every value sits half a bin above a bin edge
    frac = ((a - lo) - half_bin) / np.where(hi > lo, 2 * half_bin, 1)
    np.testing.assert_allclose(frac[..., hi > lo], np.round(frac[..., hi > lo]), atol=1e-3)
    m = policy.last_metrics
    assert m["effective_tps"] == pytest.approx(35 / (m["query_ms"] / 1e3))
    assert 1 <= m["evals_per_chunk"] <= 35 and m["tpf"] == pytest.approx(35 / m["evals_per_chunk"])
    assert m["ms_per_action"] == pytest.approx(m["query_ms"] / 5)
    # one instruction for every env
    assert policy.act(images(2), "reach the red square").shape == (2, 5, 7)


def test_policy_decodes_with_fused_weights_and_acts_as_the_training_layout(policy, checkpoint):
    from dynin_jax.inference import is_fused_params
    assert is_fused_params(policy.params) and set(policy.params["layers"]) >= {"qkv_proj", "gate_up_proj"}
    plain = Policy.load(checkpoint[0], composition="action_only", decode=DecodeSettings.preset("bl35"),
                        fused_projections=False)
    assert not is_fused_params(plain.params)
    text = ["reach the red square", "go to the blue block and grasp it"]
    np.testing.assert_array_equal(policy.act(images(2), text), plain.act(images(2), text))
    # a Policy built from another's (fused) params uses them as they are
    again = Policy(policy.params, policy.graphdef, policy.space, policy.spec, policy.stats, composition="action_only",
                   decode=DecodeSettings.preset("bl35"))
    assert again.params is policy.params


def test_bad_inputs_give_clear_errors(policy, checkpoint):
    with pytest.raises(ValueError, match=r"64x64 give 64 vision tokens.*layout.image_tokens=16"):
        policy.act(images(1, size=64), ["reach the red square"])
    with pytest.raises(ValueError, match="30x30 do not fit the color_grid tokenizer"):
        policy.act(np.zeros((1, 30, 30, 3), np.uint8), ["x"])
    with pytest.raises(ValueError, match=r"uint8\[N, H, W, 3\]"):
        policy.act(np.zeros((1, 32, 32, 3), np.float32), ["x"])
    with pytest.raises(ValueError, match="2 instructions for 1 images"):
        policy.act(images(1), ["a", "b"])
    with pytest.raises(ValueError, match="did you mean 'color_grid'"):
        make_vision_tokenizer("colour_grid", tiny_config(), None)
    with pytest.raises(ValueError, match="did you mean 'goal_guided'"):
        Policy.load(checkpoint[0], composition="goal_guide")
    with pytest.raises(ValueError, match="no action statistics for source 'libero'"):
        Policy.load(checkpoint[0], source="libero")


def test_goal_is_predicted_once_per_episode(checkpoint):
    p = Policy.load(checkpoint[0], composition="goal_guided", decode=DecodeSettings.preset("bl35"))
    x = images(2)
    p.warmup(2)
    p.act(x, "reach the red square")
    assert "gp_ms" in p.last_metrics
    goal = p.last_output.goal_image.copy()
    p.act(x[::-1].copy(), "reach the red square")
    assert "gp_ms" not in p.last_metrics
    np.testing.assert_array_equal(p.last_output.goal_image, goal)   # kept across queries
    p.reset([1])
    p.act(x[::-1].copy(), "reach the red square")
    assert "gp_ms" in p.last_metrics
    np.testing.assert_array_equal(p.last_output.goal_image[0], goal[0])


def test_receding_horizon_replans_every_execute_steps(policy):
    calls = []
    original = policy.act

    def counting(*a, **k):
        calls.append(1)
        return original(*a, **k)
    policy.act = counting
    try:
        step = RecedingHorizon(policy, execute_steps=2)
        x = images(2)
        out = [step(x, "reach the red square") for _ in range(5)]
        assert len(calls) == 3 and out[0].shape == (2, 7)
        chunk = original(x, "reach the red square", key=None)
        assert chunk.shape == (2, 5, 7)
    finally:
        del policy.act
    with pytest.raises(ValueError, match="execute_steps=9"):
        RecedingHorizon(policy, execute_steps=9)


def test_metadata_placeholders_reach_the_policy_query():
    cfg = tiny_config(metadata_len=72)
    fake = RecordingBackbone()
    stats = compute_action_stats(generate_dataset(0, 4, image_size=32, num_steps=8))["synthetic_reach"]
    p = Policy(None, None, cfg.token_space(), cfg, stats, composition="action_only", backbone=fake.backbone,
               decode=DecodeSettings.preset("bl35", cache="none"), execution=ExecutionSettings(execute_steps=1))
    p.act(images(1), "reach the red square")
    tok = ByteTokenizer(cfg.token_space())
    layout = p.composer.decoder("po").layout
    seen = fake.calls[0][0, layout.span("metadata").slice]
    text = rollout_metadata_text()
    np.testing.assert_array_equal(seen[:len(text)], tok.encode(text))
    assert (seen[len(text):] == cfg.token_space().eos_id).all()
    assert p.last_metrics["ms_per_action"] == pytest.approx(p.last_metrics["query_ms"])
    p.act(images(1), "reach the red square", metadata={"success": False})
    seen = fake.calls[-1][0, layout.span("metadata").slice]
    assert tok.decode(seen[seen != cfg.token_space().eos_id]) == rollout_metadata_text(success=False)


def test_chunk_metrics_formulas():
    m = chunk_metrics(action_len=35, policy_evals=[5, 2], query_ms=70.0, execute_steps=5)
    assert m["effective_tps"] == pytest.approx(500.0)
    assert m["tpf"] == pytest.approx(70 / 7) and m["evals_per_chunk"] == 3.5 and m["ms_per_action"] == 14.0
    with pytest.raises(ValueError):
        chunk_metrics(action_len=35, policy_evals=[0], query_ms=1.0, execute_steps=5)
