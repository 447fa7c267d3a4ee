r"""Input-pipeline throughput: Policy samples per second per CPU core with two 256x256 JPEG cameras.

Generates an RLDS source in a real OXE format (austin_sailor: image + wrist_image, 7-D action) with
noisy 256x256 JPEG frames, times RLDS reading (framing + CRC + Example parse + standardization), the
conversion to MCAP, and the Grain pipeline producing fixed-layout PO batches (two cameras decoded,
resized, tokenized with the colour-grid stand-in, actions tokenized, serialized and collated). A
tf.data RLDS reference runs in the same script when TensorFlow is importable (an optional,
benchmark-only dependency).

  python benchmarks/loader.py                                  # small CPU defaults (~1 min)
  python benchmarks/loader.py --episodes 64 --steps 100 --batches 50 --workers 4
  python benchmarks/loader.py --rss-seconds 1800 --workers 4   # RSS over a 30-minute run

Every line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

SOURCE = "austin_sailor_dataset_converted_externally_to_rlds"


def emit(**kw):
    print(json.dumps(kw), flush=True)


def make_frames(rng, n, size, noise):
    """Smooth scene + moving squares + sensor noise: JPEG q90 sizes like real 256 px camera frames."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    base = np.stack([80 + 60 * xx, 90 + 50 * yy, 100 + 40 * xx * yy], -1)
    out = np.empty((n, size, size, 3), np.uint8)
    pos = rng.uniform(0.2, 0.8, 2)
    for t in range(n):
        img = base.copy()
        pos = np.clip(pos + rng.normal(0, 0.02, 2), 0.1, 0.9)
        c = (pos * size).astype(int)
        h = size // 10
        img[c[1] - h:c[1] + h, c[0] - h:c[0] + h] = (220, 40, 40)
        img += rng.normal(0, noise, img.shape)
        out[t] = np.clip(img, 0, 255)
    return out


def generate(root, episodes, steps, size, noise, seed=0):
    from dynin_jax.data import images
    from dynin_jax.data.rlds_writer import episode_tree, image_leaf, tensor_leaf, text_leaf, write_rlds
    rng = np.random.default_rng(seed)
    eps = []
    for e in range(episodes):
        act = rng.normal(0, 0.1, (steps, 7)).astype(np.float32)
        act[:, 6] = rng.choice([-1.0, 1.0], steps)
        eps.append({"steps/observation/image": [images.encode_jpeg(f) for f in make_frames(rng, steps, size, noise)],
                    "steps/observation/wrist_image": [images.encode_jpeg(f)
                                                      for f in make_frames(rng, steps, size, noise)],
                    "steps/action": act, "steps/language_instruction": [f"put the red block in bowl {e % 7}"] * steps,
                    "steps/is_first": np.arange(steps) == 0, "steps/is_last": np.arange(steps) == steps - 1,
                    "steps/is_terminal": np.arange(steps) == steps - 1})
    tree = episode_tree({"observation": {"image": image_leaf(size, size, "jpeg"),
                                         "wrist_image": image_leaf(size, size, "jpeg")},
                         "action": tensor_leaf((7,)), "language_instruction": text_leaf(),
                         "is_first": tensor_leaf((), "bool"), "is_last": tensor_leaf((), "bool"),
                         "is_terminal": tensor_leaf((), "bool")})
    d = os.path.join(root, "rlds", SOURCE, "0.1.0")
    write_rlds(d, SOURCE, tree, eps, episodes_per_shard=max(1, episodes // 4))
    return d


def rss_mb(include_children=True):
    import psutil
    p = psutil.Process()
    procs = [p] + (p.children(recursive=True) if include_children else [])
    total = 0
    for q in procs:
        try:
            total += q.memory_info().rss
        except psutil.Error:
            pass
    return total / 2**20


class PixelStub:
    """Stands for a device-side tokenizer: returns n ids per image read from the decoded pixels (so
    decode and resize stay on the measured path) at near-zero host cost."""

    def __init__(self, space, n):
        self.start, self.n = space.vision_start, n

    def encode(self, images):
        flat = images.reshape(images.shape[0], -1)
        step = max(1, flat.shape[1] // self.n)
        return (flat[:, ::step][:, :self.n].astype(np.int32) + self.start)


def make_pipeline(shard_root, args, workers, tokenizer="color_grid"):
    from dynin_jax.data.pipeline import build_pipeline
    from dynin_jax.objectives import LayoutConfig, make_layouts
    from dynin_jax.tokenizers.text import ByteTokenizer
    from dynin_jax.tokenizers.vision import ColorGridTokenizer
    from dynin_jax.tokens import TokenSpace
    from dynin_jax.train.data_feed import _serialize_batch

    space = TokenSpace.dynin_omni()
    vis = ColorGridTokenizer(space, patch=16)
    cams = ("primary", "wrist")
    lc = LayoutConfig(image_tokens=vis.num_tokens(args.size, args.size) * len(cams), instruction_len=64,
                      action_len=35, tu_frames=4, po_goal=False)
    layouts = make_layouts(lc)
    encode = vis.encode if tokenizer == "color_grid" else PixelStub(space, vis.num_tokens(args.size, args.size)).encode
    return build_pipeline(shard_root, {SOURCE: 1.0}, encode_images=encode, encode_text=ByteTokenizer(space).encode,
                          space=space, num_bins=256, horizon=5, tu_frames=4,
                          image_size=args.size, ranks=[0], num_ranks=1, per_rank_batch=args.batch, seed=0,
                          request_fn=_po_request, finalize=functools.partial(_serialize_batch, layouts, space, 256),
                          cameras=cams, max_instruction_tokens=62, goal_for_po=False, workers=workers,
                          threads=0, prefetch=2)


def _po_request(k):
    return "po", k


def time_pipeline(pipe, batches, batch):
    it = pipe.iterator(0)
    next(it)  # warm-up (worker start, file opens)
    t0 = time.perf_counter()
    c0 = time.process_time()
    for _ in range(batches):
        b = next(it)
    dt = time.perf_counter() - t0
    cpu = time.process_time() - c0
    if hasattr(it, "close"):
        it.close()
    assert b["tokens"].shape[0] == batch
    return dt, cpu


def tfdata_reference(rlds_dir, args):
    try:
        import tensorflow as tf
    except ImportError:
        emit(bench="tfdata_rlds_reference", skipped="TensorFlow is not importable here (optional benchmark-only "
             "dependency); run where `pip install tensorflow` is available for the side-by-side rate")
        return
    import glob
    tf.config.set_visible_devices([], "GPU")
    files = sorted(glob.glob(os.path.join(rlds_dir, "*.tfrecord*")))
    feats = {"steps/observation/image": tf.io.VarLenFeature(tf.string),
             "steps/observation/wrist_image": tf.io.VarLenFeature(tf.string),
             "steps/action": tf.io.VarLenFeature(tf.float32)}

    def parse(rec):
        ex = tf.io.parse_single_example(rec, feats)
        imgs = tf.sparse.to_dense(ex["steps/observation/image"])
        wrist = tf.sparse.to_dense(ex["steps/observation/wrist_image"])
        act = tf.reshape(tf.sparse.to_dense(ex["steps/action"]), [-1, 7])
        return tf.data.Dataset.from_tensor_slices((imgs[:-5], wrist[:-5], act[:-5]))

    def frame(img, wrist, act):
        a = tf.image.resize(tf.io.decode_jpeg(img, channels=3), [args.size, args.size])
        b = tf.image.resize(tf.io.decode_jpeg(wrist, channels=3), [args.size, args.size])
        return tf.cast(a, tf.uint8), tf.cast(b, tf.uint8), act

    opts = tf.data.Options()
    opts.threading.private_threadpool_size = 1  # one core, like the per-core number above
    ds = (tf.data.TFRecordDataset(files).flat_map(parse).repeat().shuffle(1000).map(frame, num_parallel_calls=1)
          .batch(args.batch).with_options(opts))
    it = iter(ds)
    next(it)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(args.batches):
        next(it)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = args.batches * args.batch
    # process_time counts every thread TF runs (its inter-op pool too), so this is per CPU-second used
    emit(bench="tfdata_rlds_reference", samples_per_s=n / dt, samples_per_cpu_s=n / max(cpu, 1e-9), threads=1,
         work="parse + 2x JPEG decode + resize + batch (no tokenization or serialization)", tf=tf.__version__)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--noise", type=float, default=6.0, help="pixel noise sigma (sets the JPEG size)")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--workers", type=int, default=0, help="also time mp_prefetch with this many workers")
    p.add_argument("--rss-seconds", type=float, default=0, help="iterate this long and print RSS over time")
    p.add_argument("--rss-every", type=float, default=10.0)
    p.add_argument("--dir", default="", help="work directory (default: a temporary one, removed after)")
    args = p.parse_args()
    from absl import flags
    flags.FLAGS.mark_as_parsed()

    root = args.dir or tempfile.mkdtemp(prefix="loader_bench_")
    try:
        from dynin_jax.data import images
        from dynin_jax.data.convert import convert_source
        from dynin_jax.data.rlds import RLDSDataset
        from dynin_jax.data.transforms import load_registry, standardize

        t = time.perf_counter()
        rlds_dir = generate(root, args.episodes, args.steps, args.size, args.noise)
        rlds_bytes = sum(os.path.getsize(os.path.join(rlds_dir, f)) for f in os.listdir(rlds_dir))
        emit(bench="generate", episodes=args.episodes, steps=args.steps, mb=rlds_bytes / 2**20,
             jpeg_kb_per_frame=rlds_bytes / (2 * args.episodes * args.steps) / 1024, s=time.perf_counter() - t)

        spec = load_registry()[SOURCE]
        ds = RLDSDataset.open(rlds_dir)
        t = time.perf_counter()
        c = time.process_time()
        n = sum(standardize(raw, spec).num_steps > 0 for raw in ds.iter_episodes())
        dt, cpu = time.perf_counter() - t, time.process_time() - c
        emit(bench="rlds_read", what="framing + masked CRC32C + Example parse + standardize", episodes_per_s=n / dt,
             mb_per_s=rlds_bytes / 2**20 / dt, cpu_s=cpu)

        out = os.path.join(root, "mcap")
        t = time.perf_counter()
        convert_source(rlds_dir, SOURCE, out, progress=False)
        emit(bench="convert", mb_per_s=rlds_bytes / 2**20 / (time.perf_counter() - t))

        frame = images.encode_jpeg(make_frames(np.random.default_rng(1), 1, args.size, args.noise)[0])
        t = time.perf_counter()
        for _ in range(300):
            images.decode_image(frame)
        emit(bench="jpeg_decode", backend=images.backend(), size=args.size, frames_per_s=300 / (time.perf_counter() - t))

        for tok in ("color_grid", "pixel_stub"):
            pipe = make_pipeline(out, args, 0, tok)
            dt, cpu = time_pipeline(pipe, args.batches, args.batch)
            emit(bench="pipeline_po", tokenizer=tok, cameras=2, size=args.size, workers=0,
                 samples_per_s=args.batches * args.batch / dt,
                 samples_per_cpu_s=args.batches * args.batch / max(cpu, 1e-9), batch=args.batch,
                 note="one process = one core; serialized + collated PO examples; samples_per_cpu_s "
                      "discounts time the OS gave to other processes")
            if args.workers:
                pipe = make_pipeline(out, args, args.workers, tok)
                dt, _ = time_pipeline(pipe, args.batches * args.workers, args.batch)
                total = args.batches * args.workers * args.batch / dt
                emit(bench="pipeline_po", tokenizer=tok, cameras=2, size=args.size, workers=args.workers,
                     samples_per_s=total, samples_per_s_per_worker=total / args.workers, cpu_cores=os.cpu_count())
        tfdata_reference(rlds_dir, args)

        if args.rss_seconds > 0:
            pipe = make_pipeline(out, args, args.workers, "pixel_stub")
            it = pipe.iterator(0)
            t0 = time.perf_counter()
            nxt, samples, series = 0.0, 0, []
            while True:
                now = time.perf_counter() - t0
                if now >= nxt:
                    series.append(rss_mb())
                    emit(bench="rss", t_s=round(now, 1), rss_mb=round(series[-1], 1), samples=samples)
                    nxt += args.rss_every
                if now >= args.rss_seconds:
                    break
                next(it)
                samples += args.batch
            if hasattr(it, "close"):
                it.close()
            first = series[:max(1, len(series) // 10)]
            emit(bench="rss_summary", seconds=args.rss_seconds, max_mb=max(series), first_tenth_max_mb=max(first),
                 last_mb=series[-1], growth_mb=series[-1] - max(first), samples=samples)
    finally:
        if not args.dir:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
