"""Offline metrics of a trained checkpoint on held-out demos (paper Table world_policy_benchmark axes):

    action   per composition x decode: Acc@0.1 (fraction of normalized action channels within 0.1 of the
             demo), MAE (normalized), token accuracy, evaluations per chunk, query ms
    wm       World Modeling x^V_{t+H} | x^V_t, instruction, demo actions: PSNR / SSIM against the demo
             frame; references: copying x^V_t, and the tokenizer's own reconstruction (its ceiling)
    goal     Goal-State Prediction x^V_T | x^V_0, instruction: PSNR / SSIM against the terminal frame;
             reference: copying x^V_0

Samples: `samples_per_episode` start steps evenly spaced over each held-out episode's valid range.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from dynin_jax.data.mcap_shards import ShardReader
from dynin_jax.inference.compose import Composer, QueryInputs
from dynin_jax.inference.decode import make_decoder
from dynin_jax.inference.decode_settings import DecodeSettings
from dynin_jax.inference.fidelity import action_fidelity
from dynin_jax.inference.layouts import build_query, single_layout
from dynin_jax.recipes.demos import episodes_of, read_frames
from dynin_jax.tokenizers.action import bins_to_normalized, normalize_with_stats, tokenize_with_stats
from dynin_jax.tokenizers.vision.image_metrics import psnr, ssim


@dataclasses.dataclass
class Sample:
    image: np.ndarray      # uint8[S, S, 3] x^V_t
    first: np.ndarray      # x^V_0
    last: np.ndarray       # x^V_T (terminal)
    future: np.ndarray     # x^V_{t+H}
    actions: np.ndarray    # float32[H, 7] standardized demo actions a[t:t+H]
    instruction: str
    proprio: np.ndarray | None = None   # float32[p] robot state at t (shards that store it)


def heldout_samples(paths: list[str], *, per_episode: int, horizon: int, size: int) -> list[Sample]:
    out = []
    for p, i, e in episodes_of(paths):
        T = e.num_steps - 1  # transitions; frames 0..T
        if T < horizon:
            continue
        ts = np.unique(np.linspace(0, T - horizon, per_episode).round().astype(int))
        with ShardReader(p) as sh:
            acts, proprio = sh.actions(i), sh.proprio(i)
        for t in ts:
            f = read_frames(p, i, [int(t), int(t) + horizon, 0, T], size=size)
            out.append(Sample(f[0], f[2], f[3], f[1], acts[t:t + horizon].astype(np.float32), e.instruction,
                              None if proprio is None else proprio[t].astype(np.float32)))
    if not out:
        raise ValueError(f"no held-out samples with >= {horizon} transitions in {len(paths)} shards")
    return out


def _batches(items, n):
    for i in range(0, len(items), n):
        yield items[i:i + n]


def _image_scores(pred: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    return {"psnr": float(np.mean(psnr(pred, ref))), "ssim": float(np.mean(ssim(pred, ref)))}


def action_metrics(policy, samples: list[Sample], *, compositions, decodes, no_cache: bool, batch: int,
                   seed: int = 0) -> dict[str, dict[str, float]]:
    """{'<composition>__<decode>[__cachenone]': metrics} over the samples."""

    space, nb, stats = policy.space, policy.num_bins, policy.stats
    gt_tokens = np.stack([tokenize_with_stats(s.actions, stats, nb, space) for s in samples])
    gt_norm = np.stack([normalize_with_stats(s.actions, stats).reshape(-1) for s in samples])
    images = policy.encode_images(np.stack([s.image for s in samples]))
    firsts = policy.encode_images(np.stack([s.first for s in samples]))
    instr = policy.encode_instructions([s.instruction for s in samples], len(samples))
    sensors = policy.encode_proprio(np.stack([s.proprio for s in samples]) if policy.needs_proprio else None,
                                    len(samples))
    variants = [(c, d, "prefix") for c in compositions for d in decodes]
    if no_cache:
        variants += [(c, "bl7", "none") for c in compositions]
    out = {}
    for comp, dec, cache in variants:
        composer = Composer(policy.composer.backbone, space, policy.layout_cfg, num_bins=nb, composition=comp,
                            decode=DecodeSettings.preset(dec, cache=cache))
        toks, evals, ms = [], [], []
        key = jax.random.key(seed)
        for bi, idx in enumerate(_batches(list(range(len(samples))), batch)):
            inputs = QueryInputs(image=images[idx], instruction=instr[idx], initial_image=firsts[idx],
                                 sensors=None if sensors is None else {k: v[idx] for k, v in sensors.items()})
            if bi == 0:  # compile outside the timing
                composer(policy.params, inputs, key)
            r = composer(policy.params, inputs, jax.random.fold_in(key, bi))
            toks.append(np.asarray(r.action_tokens))
            evals.append(np.asarray(r.evals[composer.policy_layout_name]))
            ms.append(r.ms[composer.policy_layout_name])
        toks = np.concatenate(toks)
        fid = action_fidelity(toks, gt_tokens, action_start=space.action_start, num_bins=nb)
        pred_norm = bins_to_normalized(toks - space.action_start, nb)
        err = np.abs(pred_norm - gt_norm)
        name = f"{comp}__{dec}" + ("__cachenone" if cache == "none" else "")
        per_dim = err.reshape(len(samples), policy.horizon, -1).mean((0, 1))
        out[name] = {"acc_at_0.1": float(np.mean(err <= 0.1)), "mae": float(np.mean(err)),
                     "mae_per_dim": [round(float(x), 4) for x in per_dim],
                     "token_acc": fid["token_acc"], "bin_mae": fid["action_mae"],
                     "evals_per_chunk": float(np.mean(np.concatenate(evals))), "query_ms": float(np.mean(ms)),
                     "samples": len(samples), "composition": comp, "decode": dec, "cache": cache}
    return out


def image_metrics(policy, samples: list[Sample], decode_images, *, batch: int, seed: int = 0) -> dict:
    """World-model and goal predictions decoded to pixels, against the demo frames."""

    space, nb = policy.space, policy.num_bins
    settings = DecodeSettings.preset("bl7")
    decs = {n: make_decoder(policy.composer.backbone, single_layout(n, policy.layout_cfg), space, settings,
                            num_bins=nb) for n in ("wm", "gp")}
    preds = {"wm": [], "gp": []}
    key = jax.random.key(seed + 1)
    for bi, chunk in enumerate(_batches(samples, batch)):
        n = len(chunk)
        img = policy.encode_images(np.stack([s.image for s in chunk]))
        first = policy.encode_images(np.stack([s.first for s in chunk]))
        instr = policy.encode_instructions([s.instruction for s in chunk], n)
        acts = np.stack([tokenize_with_stats(s.actions, policy.stats, nb, space) for s in chunk])
        q = {"wm": {"image": img, "instruction": instr, "action": acts},
             "gp": {"image": first, "instruction": instr}}
        for name, dec in decs.items():
            r = dec(policy.params, build_query(dec.layout, q[name], space, n), jax.random.fold_in(key, bi))
            span = "next_image" if name == "wm" else "goal_image"
            preds[name].append(decode_images(np.asarray(r.spans[span].tokens)))
    wm_pred, gp_pred = np.concatenate(preds["wm"]), np.concatenate(preds["gp"])
    future = np.stack([s.future for s in samples])
    last = np.stack([s.last for s in samples])
    recon = decode_images(policy.encode_images(future))
    return {"wm": {**_image_scores(wm_pred, future), "copy_current": _image_scores(np.stack([s.image for s in samples]),
                                                                                   future),
                   "tokenizer_recon": _image_scores(recon, future)},
            "goal": {**_image_scores(gp_pred, last), "copy_initial": _image_scores(np.stack([s.first for s in samples]),
                                                                                  last),
                     "tokenizer_recon": _image_scores(decode_images(policy.encode_images(last)), last)},
            "samples": len(samples)}


def offline_metrics(policy, heldout_paths: list[str], decode_images, cfg: dict) -> dict:
    t0 = time.time()
    size = int(policy.spec.image_size)
    samples = heldout_samples(heldout_paths, per_episode=int(cfg["samples_per_episode"]), horizon=policy.horizon,
                              size=size)
    out = {"action": action_metrics(policy, samples, compositions=list(cfg["compositions"]),
                                    decodes=list(cfg["decodes"]), no_cache=bool(cfg["no_cache"]),
                                    batch=int(cfg["batch"]))}
    if cfg.get("image_metrics", True):
        out.update(image_metrics(policy, samples, decode_images, batch=int(cfg["batch"])))
    out["num_samples"] = len(samples)
    out["wall_s"] = round(time.time() - t0, 2)
    return out
