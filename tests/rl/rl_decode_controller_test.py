"""The controller as decode schedule 'controller': commit-everything reproduces one-step decoding,
traces agree with the evaluations, parameters are runtime arguments, no gradient reaches the frozen
backbone, and Policy.load(..., controller=load_controller(CKPT)) decodes greedily with evals per chunk in
last_metrics."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from dynin_jax import model as model_lib
from dynin_jax.inference import Backbone, DecodeSettings, SpanSchedule, build_query, make_decoder, model_backbone
from dynin_jax.inference import single_layout
from dynin_jax.inference.layouts import instruction_span
from dynin_jax.inference.policy import Policy
from dynin_jax.io.checkpoint import CheckpointError
from dynin_jax.objectives import LayoutConfig
from dynin_jax.inference import controller as ctl
from dynin_jax.rl import ppo
from dynin_jax.tokens import Modality, TokenSpace

from rl_helpers import commit_all_params, write_controller_checkpoint, write_policy_checkpoint

SPACE = TokenSpace.tiny()
NUM_BINS = 32
PO = single_layout("po", LayoutConfig(image_tokens=16, instruction_len=12, action_len=35))
A = PO.span("action")
RNG = np.random.default_rng(0)
ONE_STEP = DecodeSettings(action=SpanSchedule("base", tokens_per_step=35, block_len=0), cache="none")


def po_tokens(b):
    parts = {"image": RNG.integers(*SPACE.range(Modality.VISION), (b, 16)),
             "instruction": instruction_span([[65, 66, 67]] * b, 12, SPACE)}
    return build_query(PO, parts, SPACE, b)


def table_backbone():
    """hidden = a fixed random table that depends on how many action tokens are committed."""
    w = jnp.asarray(RNG.normal(0, 2.0, (PO.length, 40)), jnp.float32)
    head_w = jnp.asarray(RNG.normal(0, 1.0, (40, SPACE.total)), jnp.float32)

    def forward(params, tokens):
        n = jnp.sum(tokens[:, A.slice] != SPACE.mask_id, axis=1).astype(jnp.float32)
        return jnp.tanh(w[None] * (1.0 + 0.1 * n[:, None, None]))

    return Backbone(forward=forward, head=lambda p, h, lo, hi: (h @ head_w)[..., lo:hi])


@pytest.fixture(scope="module")
def tiny_model():
    mcfg = model_lib.ModelConfig.preset("tiny", SPACE.total)
    graphdef, params = model_lib.init(mcfg, jax.random.key(0))
    return graphdef, params, mcfg


def test_commit_all_controller_is_one_step_decoding_fake_backbone():
    bb = table_backbone()
    cfg = ctl.ControllerConfig(hidden_dim=40, action_len=35)
    tokens = po_tokens(4)
    want = make_decoder(bb, PO, SPACE, ONE_STEP, num_bins=NUM_BINS)(None, tokens, jax.random.key(0))
    for greedy in (True, False):
        dec = make_decoder(bb, PO, SPACE, DecodeSettings.preset("controller", cache="none"), num_bins=NUM_BINS,
                           controller=ctl.ControllerSchedule(cfg, greedy=greedy))
        got = dec(None, tokens, jax.random.key(1), commit_all_params(cfg))
        np.testing.assert_array_equal(np.asarray(got.tokens), np.asarray(want.tokens))
        np.testing.assert_array_equal(np.asarray(got.evals), [1] * 4)


def test_commit_all_controller_is_one_step_decoding_tiny_model(tiny_model):
    graphdef, params, mcfg = tiny_model
    cfg = ctl.ControllerConfig(hidden_dim=mcfg.d_model, action_len=35)
    tokens = po_tokens(2)
    bb = model_backbone(graphdef)
    want = make_decoder(bb, PO, SPACE, ONE_STEP.replace(cache="prefix"), num_bins=NUM_BINS)(
        params, tokens, jax.random.key(0))
    dec = make_decoder(bb, PO, SPACE, DecodeSettings.preset("controller"), num_bins=NUM_BINS,
                       controller=ctl.ControllerSchedule(cfg))
    got = dec(params, tokens, jax.random.key(0), commit_all_params(cfg))
    np.testing.assert_array_equal(np.asarray(got.tokens), np.asarray(want.tokens))
    assert np.asarray(got.evals).tolist() == [1, 1]


def test_trace_agrees_with_evals_and_params_are_runtime_arguments():
    bb = table_backbone()
    cfg = ctl.ControllerConfig(hidden_dim=40, action_len=35)
    traced = []

    class Counting(ctl.ControllerSchedule):
        def __call__(self, *args):
            traced.append(1)
            return super().__call__(*args)

    dec = make_decoder(bb, PO, SPACE, DecodeSettings.preset("controller", cache="none"), num_bins=NUM_BINS,
                       controller=Counting(cfg, greedy=False, trace=True))
    tokens = po_tokens(5)
    r = dec(None, tokens, jax.random.key(2), ctl.init_params(cfg, jax.random.key(0)))
    n_traced = len(traced)
    tr = jax.device_get(r.trace)
    valid = np.asarray(tr["valid"])
    np.testing.assert_array_equal(valid.sum(0), np.asarray(r.evals))
    assert np.asarray(r.evals).max() > 1                  # the random controller takes several steps
    masked = np.asarray(tr["masked"])
    count = np.asarray(tr["count"])
    for b in range(5):
        k = int(r.evals[b])
        assert masked[0, b].all() and tr["features"].shape == (35, 5, 35, cfg.feature_dim)
        for s in range(k):
            m = masked[s, b]
            assert 0 <= count[s, b] <= m.sum() - 1
            nxt = masked[s + 1, b] if s + 1 < k else np.zeros_like(m)
            assert nxt.sum() == count[s, b] and not (nxt & ~m).any()   # exactly the c remasked stay masked
            np.testing.assert_allclose(tr["features"][s, b, 0, -1], (35 - s) / 35, rtol=1e-6)   # k/K
    # recorded decisions re-score to finite log-probabilities under the same parameters
    s_idx, b_idx = np.nonzero(valid)
    lp, _, _ = jax.jit(ctl.evaluate)(ctl.init_params(cfg, jax.random.key(0)), tr["features"][s_idx, b_idx],
                                     masked[s_idx, b_idx], count[s_idx, b_idx], tr["order"][s_idx, b_idx])
    assert np.all(np.isfinite(np.asarray(lp)))
    # new parameters: same compiled program (no retrace), different decisions
    r2 = dec(None, tokens, jax.random.key(2), commit_all_params(cfg))
    assert len(traced) == n_traced
    assert np.asarray(r2.evals).tolist() == [1] * 5
    with pytest.raises(ValueError, match="needs controller_params"):
        dec(None, tokens, jax.random.key(2))
    with pytest.raises(ValueError, match="needs make_decoder"):
        make_decoder(bb, PO, SPACE, DecodeSettings.preset("controller", cache="none"), num_bins=NUM_BINS)


def test_no_gradient_reaches_the_frozen_backbone(tiny_model):
    graphdef, params, mcfg = tiny_model
    cfg = ctl.ControllerConfig(hidden_dim=mcfg.d_model, action_len=35, width=16)
    cparams = ctl.init_params(cfg, jax.random.key(1))
    tokens = jnp.asarray(po_tokens(3))
    idx = np.arange(A.start, A.stop)
    lo, hi = SPACE.action_range(NUM_BINS)
    masked = jnp.asarray(RNG.uniform(size=(3, 35)) < 0.7).at[:, 0].set(True)
    count = jnp.asarray([0, 1, 2], jnp.int32)
    order = jnp.argsort(~masked, axis=-1, stable=True).astype(jnp.int32)

    def batch_from(backbone_params):
        hidden = model_lib.final_hidden(graphdef, backbone_params, tokens)[:, idx]
        probs = jax.nn.softmax(model_lib.project_logits(backbone_params, hidden, lo, hi), axis=-1)
        feats = ctl.features(hidden, probs, jnp.int32(1), 35)
        return {"features": feats, "masked": masked, "count": count, "order": order,
                "old_log_prob": jnp.zeros(3), "advantages": jnp.asarray([1.0, -0.5, 2.0]),
                "returns": jnp.asarray([0.3, 0.1, -0.2]), "old_value": jnp.zeros(3), "weight": jnp.ones(3)}

    def loss(backbone_params, controller_params):
        return ppo.ppo_loss(controller_params, batch_from(backbone_params), ppo.PPOConfig(entropy_coef=0.1))[0]

    g_backbone, g_ctrl = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, cparams)
    leaves = jax.tree.leaves(g_backbone)
    assert leaves and all(np.all(np.asarray(x) == 0.0) for x in leaves)
    for head in ("embed", "pos", "count", "value"):
        assert any(np.abs(np.asarray(x)).sum() > 0 for x in jax.tree.leaves(g_ctrl[head])), head


def test_policy_load_with_controller_checkpoint(tmp_path, tiny_model):
    ckpt = write_policy_checkpoint(str(tmp_path / "policy"))
    mcfg = tiny_model[2]
    cfg = ctl.ControllerConfig(hidden_dim=mcfg.d_model, action_len=35)
    cdir = write_controller_checkpoint(str(tmp_path / "ctrl"), cfg, commit_all_params(cfg))
    images = RNG.integers(0, 255, (2, 32, 32, 3)).astype(np.uint8)
    text = "pick up the black bowl between the plate and the ramekin and place it on the plate"
    p = Policy.load(ckpt, composition="action_only", decode=DecodeSettings.preset("controller"),
                    controller=ctl.load_controller(cdir))
    a = p.act(images, text, key=jax.random.key(0))
    assert p.last_metrics["evals_per_chunk"] == 1.0 and p.last_metrics["tpf"] == 35.0
    ref = Policy.load(ckpt, composition="action_only", decode=ONE_STEP.replace(cache="prefix"))
    np.testing.assert_array_equal(a, ref.act(images, text, key=jax.random.key(0)))
    # the greedy default controller (random init) takes several evaluations per chunk
    p.set_controller_params(ctl.init_params(cfg, jax.random.key(3)))
    p.act(images, text, key=jax.random.key(0))
    assert 1.0 < p.last_metrics["evals_per_chunk"] <= 35
    # decode defaults to the controller schedule when a controller is given
    p2 = Policy.load(ckpt, composition="action_only", controller=ctl.load_controller(cdir))
    assert p2.composer.settings.action.kind == "controller"
    with pytest.raises(ValueError, match="needs Policy.load"):
        Policy.load(ckpt, composition="action_only", decode=DecodeSettings.preset("controller"))
    with pytest.raises(ValueError, match="needs DecodeSettings.action.kind='controller'"):
        Policy.load(ckpt, composition="action_only", decode=DecodeSettings.preset("bl7"),
                    controller=ctl.load_controller(cdir))
    with pytest.raises(ValueError, match="pass the Controller itself"):  # the policy loads no checkpoints itself
        Policy.load(ckpt, composition="action_only", controller=cdir)
    with pytest.raises(CheckpointError, match="not a remasking-controller checkpoint"):
        ctl.load_controller(ckpt)
    bad = write_controller_checkpoint(str(tmp_path / "bad"), ctl.ControllerConfig(hidden_dim=7, action_len=35),
                                      ctl.init_params(ctl.ControllerConfig(hidden_dim=7, action_len=35),
                                                      jax.random.key(0)))
    with pytest.raises(ValueError, match="hidden_dim"):
        Policy.load(ckpt, composition="action_only", controller=ctl.load_controller(bad)).act(images, text)
