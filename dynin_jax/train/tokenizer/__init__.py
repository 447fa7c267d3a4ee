"""The MAGViT-v2 LFQ image tokenizer's trainer (`python train.py --config configs/tokenizer_mjx.py`): `config`
(the typed config), `trainer` (loss, step, held-out eval, `run` on the loop skeleton), `image_sources` (its image
streams: generated `scenes`, synthetic `reach` episodes, simulator `frames` from demo files)."""
