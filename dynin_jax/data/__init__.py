"""Data: episodes, generated sets, the TensorFlow-free OXE path and the Grain pipeline.

    rlds.py, tfrecord.py, example_proto.py   RLDS / TFRecord / tf.train.Example without TensorFlow
    transforms.py (+ data/oxe_registry.json) per-source standardization to the 7-D EE interface
    mcap_shards.py, convert.py, stats.py     MCAP episode shards, the converter CLI, q01/q99 statistics
    demo_shards.py                           expert demos (mjx_libero Demo records) <-> MCAP shards
    shard_format/_writer/_reader/_verify.py  the shard format's checksums, writer, thread-safe reader, verify
    cli.py                                   one-line `prog: error: ...` exits of the data CLIs
    sources.py                               a mixture's sources and their episodes (SourceIndex)
    rotation.py, rank_stream.py              balanced distributed rotation (SPEC §6): the plan, per-rank streams
    pipeline.py, images.py                   Grain pipeline: rotation streams -> decoded, tokenized samples
    episodes.py, synthetic.py, samples.py    in-memory episodes and the generated tiny data
    rlds_writer.py, synthetic_oxe.py         RLDS writing and the generated multi-source OXE set
"""
