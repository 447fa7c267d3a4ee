"""Physics: the two backends that step a batch of worlds, and what they share.

    controller.py   robosuite OSC_POSE controller and Panda gripper (numpy or jax arrays); the action conventions
    readout.py      Readout: the per-step arrays predicates, observations and experts read
    c_backend.py    C MuJoCo: a batch of MjData stepped from host code (the CPU path)
    mjx_backend.py  MJX (impl='jax' anywhere, 'warp' on CUDA): jit/vmap-able control steps
"""
