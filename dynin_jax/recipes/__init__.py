"""End-to-end recipes: `python -m dynin_jax.recipes.libero` (mjx_libero demos -> tokenizer -> policy ->
evaluation -> report). Import submodules directly; nothing heavy is imported here."""
