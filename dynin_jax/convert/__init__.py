"""Checkpoint conversion between our Orbax checkpoints and the Hugging Face LLaDA / Dynin-Omni layout.

    python -m dynin_jax.convert.to_torch runs/tiny/checkpoints hf/tiny --dtype fp32
    python -m dynin_jax.convert.from_torch hf/LLaDA-8B-Instruct ckpt/llada_import --preset 8b

Modules: `keymap` (LLaDA key names <-> our param paths, layouts), `rows` (token-row surgery),
`weights_io` (streaming sharded safetensors writer, safetensors / .bin readers), `orbax_io`
(leaf-by-leaf params reader, params+meta writer), `hf_config` (config.json), `to_torch`,
`from_torch` (CLIs), `torch_reference` (a self-contained PyTorch LLaDA; the only torch user
besides the `.bin` reader). Nothing is imported here, so `torch_reference` loads without JAX.
"""
