"""Context reuse vs exact decoding on a trained tiny model (slow: trains one unless
DYNIN_INFERENCE_CKPT names a checkpoint directory). Also runs the benchmark's agreement path."""

import importlib.util
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynin_jax.inference import DecodeSettings, make_decoder
from dynin_jax.inference.fidelity import action_fidelity
from dynin_jax.inference.policy import Policy

pytestmark = pytest.mark.slow
ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def _module(path, name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, path))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    if os.environ.get("DYNIN_INFERENCE_CKPT"):
        return os.environ["DYNIN_INFERENCE_CKPT"]
    from dynin_jax.train import config as config_lib
    from dynin_jax.train import sharding as sh
    from dynin_jax.train.loop import Trainer
    d = _module("configs/stage1_oxe.py", "stage1_cfg_slow").get_config("tiny,data=synthetic").to_dict()
    d["optim"].update(warmup_steps=5, total_steps=60, accum_steps=1)
    d["mesh"] = {"data": 1, "fsdp": 1, "tensor": 1}
    cfg = config_lib.from_dict(d)
    workdir = str(tmp_path_factory.mktemp("tiny_infer"))
    # one device: the session's 8 fake CPU devices only slow a 1M-parameter model down
    trainer = Trainer(cfg, workdir, mesh=sh.make_mesh(cfg.mesh, jax.devices()[:1]))
    state = trainer.restore_or_init()
    for _ in range(60):
        state, _ = trainer.train_step(state)
    trainer.save(state)
    trainer.ckpt.close()
    return os.path.join(workdir, "checkpoints")


def test_cache_agrees_with_exact_decoding(checkpoint, capsys):
    bench = _module("benchmarks/decode_latency.py", "decode_latency_bench")
    policy = Policy.load(checkpoint, composition="action_only")
    layout, tokens, targets = bench.heldout_po(policy, 48, seed=777)
    a = layout.span("action")
    bb = policy.composer.backbone
    lines = []
    for preset in ("base", "bl7", "bl35"):
        out = {}
        for cache in ("none", "prefix"):
            dec = make_decoder(bb, layout, policy.space, DecodeSettings.preset(preset, cache=cache),
                               num_bins=policy.num_bins)
            r = dec(policy.params, jnp.asarray(tokens), jax.random.key(0))
            out[cache] = np.asarray(r.tokens)[:, a.slice], float(np.mean(np.asarray(r.evals)))
        agree = action_fidelity(out["prefix"][0], out["none"][0], action_start=policy.space.action_start,
                                num_bins=policy.num_bins)
        exact = action_fidelity(out["none"][0], targets, action_start=policy.space.action_start,
                                num_bins=policy.num_bins)
        lines.append(f"{preset}: cache/no-cache token agreement {agree['token_acc']:.4f}, action MAE "
                     f"{agree['action_mae']:.5f}; no-cache vs targets acc {exact['token_acc']:.3f} MAE "
                     f"{exact['action_mae']:.4f}; evals {out['none'][1]:.2f} / {out['prefix'][1]:.2f}")
        assert agree["token_acc"] >= 0.9, lines[-1]
        assert exact["token_acc"] > 3.0 / policy.num_bins, lines[-1]   # well above chance: the model learned
    with capsys.disabled():
        print("\n" + "\n".join(lines))
