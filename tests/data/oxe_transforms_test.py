"""Per-source standardization primitives on hand cases, the registry and the stand-in mixture."""

import json
import math
import os

import numpy as np
import pytest

from dynin_jax.data.rlds import RawEpisode
from dynin_jax.data.transforms import (REGISTRY_PATH, SourceSpec, TransformError, axis_angle_to_euler,
                                       binarize_gripper, euler_to_quat_xyzw, load_registry, quat_xyzw_to_euler,
                                       rel2abs_gripper, standardize)

MIXTURE = os.path.join(os.path.dirname(REGISTRY_PATH), "stage1_mixture.json")


def test_rel2abs_hand_cases():
    # close at t=2, hold, open at t=4: start state is the opposite of the first command (open)
    np.testing.assert_array_equal(rel2abs_gripper([0, 0, 1, 0, -1, 0]), [1, 1, 0, 0, 1, 1])
    # first command "open" -> the gripper started closed
    np.testing.assert_array_equal(rel2abs_gripper([0, -0.5, 0.05, 0]), [0, 1, 1, 1])
    # no command at all -> open throughout; |x| <= 0.1 is "hold"
    np.testing.assert_array_equal(rel2abs_gripper([0.05, -0.1, 0.0]), [1, 1, 1])


def test_binarize_hand_cases():
    # in-between values take the state reached after them; a trailing in-between run rounds the last value
    np.testing.assert_array_equal(binarize_gripper([1.0, 0.5, 0.02, 0.6, 0.97, 0.7, 0.8]),
                                  [1, 0, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(binarize_gripper([0.3, 0.2]), [0, 0])


def _euler_numpy(q):
    """The tensorflow_graphics port of the reference (R = Rz Ry Rx), away from gimbal lock."""
    x, y, z, w = q / np.linalg.norm(q)
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + w * z)
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    return np.array([math.atan2(r21, r22), -math.asin(r20), math.atan2(r10, r00)])


def test_rotation_conversions():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    got = quat_xyzw_to_euler(q)
    want = np.stack([_euler_numpy(x) for x in q])
    np.testing.assert_allclose(got, want, atol=1e-9)
    np.testing.assert_allclose(quat_xyzw_to_euler([0, 0, 0, 1]), [0, 0, 0], atol=1e-12)
    # 90 degrees about z
    np.testing.assert_allclose(quat_xyzw_to_euler([0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]),
                               [0, 0, math.pi / 2], atol=1e-12)
    e = rng.uniform(-1, 1, (20, 3))
    np.testing.assert_allclose(quat_xyzw_to_euler(euler_to_quat_xyzw(e)), e, atol=1e-9)
    np.testing.assert_allclose(axis_angle_to_euler([[0.3, 0, 0]]), [[0.3, 0, 0]], atol=1e-12)
    with pytest.raises(TransformError, match="zero-norm"):
        quat_xyzw_to_euler([[0, 0, 0, 0]])


def _raw(steps, T):
    return RawEpisode({**steps, "observation/image": [b"\xff\xd8\xff" + bytes(4)] * T}, {}, T, "f.tfrecord", 0, 3)


def test_standardize_recipes_by_hand():
    reg = load_registry()
    T = 4
    # furniture_bench: a[:3] + quat->euler(a[3:7]) + INV(CLIP(a[7]))
    e = np.array([[0.1, -0.2, 0.3]] * T)
    act = np.concatenate([np.arange(T * 3).reshape(T, 3) / 10, euler_to_quat_xyzw(e), [[1.5], [1], [0], [-1]]], 1)
    spec = reg["furniture_bench_dataset_converted_externally_to_rlds"]
    raw = _raw({"action": act.astype(np.float32), "language_instruction": ["", "insert the leg"] * 2,
                "observation/wrist_image": [b"\x89PNG\r\n\x1a\n"] * T}, T)
    ep = standardize(raw, spec)
    np.testing.assert_allclose(ep.actions[:, :3], act[:, :3], atol=1e-6)
    np.testing.assert_allclose(ep.actions[:, 3:6], e, atol=1e-6)
    np.testing.assert_array_equal(ep.actions[:, 6], [0, 0, 1, 1])
    assert ep.instruction == "insert the leg" and ep.formats == {"primary": "jpeg", "wrist": "png"}
    # language_table: 2-D action + zeros, gripper ONE, code-point instruction
    codes = np.zeros((T, 512), np.int32)
    codes[:, :4] = [ord(c) for c in "push"]
    lt = standardize(RawEpisode({"action": np.ones((T, 2), np.float32), "observation/instruction": codes,
                                 "observation/rgb": [b"\xff\xd8\xff"] * T}, {}, T), reg["language_table"])
    np.testing.assert_array_equal(lt.actions, [[1, 1, 0, 0, 0, 0, 1]] * T)
    assert lt.instruction == "push"
    # nyu_franka_play: a[-8:-2] of 15-D, CLIP(a[-2])
    a15 = np.arange(T * 15, dtype=np.float32).reshape(T, 15) / 100
    fp = standardize(_raw({"action": a15, "language_instruction": ["play"] * T,
                           "observation/image_additional_view": [b"\xff\xd8\xff"] * T}, T),
                     reg["nyu_franka_play_dataset_converted_externally_to_rlds"])
    np.testing.assert_allclose(fp.actions[:, :6], a15[:, 7:13])
    np.testing.assert_allclose(fp.actions[:, 6], np.clip(a15[:, 13], 0, 1))


def test_bridge_relabel_and_first_zero_step():
    reg = load_registry()
    T = 5
    state = np.cumsum(np.arange(T * 7, dtype=np.float32).reshape(T, 7), axis=0)
    act = np.ones((T, 7), np.float32)
    act[0, :6] = 0  # all-zero first step (openvla drops it)
    raw = RawEpisode({"action": act, "observation/state": state, "language_instruction": ["x"] * T,
                      "observation/image_0": [b"\xff\xd8\xff"] * T, "observation/image_1": [b"\xff\xd8\xff"] * T},
                     {}, T)
    ep = standardize(raw, reg["bridge_orig"])
    # the all-zero first step is dropped, then motion = state[t+1, :6] - state[t, :6] and the last step goes
    kept = state[1:]
    assert ep.num_steps == T - 2
    np.testing.assert_allclose(ep.actions[:, :6], kept[1:, :6] - kept[:-1, :6])
    np.testing.assert_array_equal(ep.actions[:, 6], 1.0)  # BIN(1.0) = open


def _openvla_bridge(state, gripper):
    """numpy re-implementation of openvla's bridge_*_dataset_transform + relabel_bridge_actions:
    drop step 0 (unconditionally), motion = state[t+1, :6] - state[t, :6], drop the last step."""
    state, gripper = state[1:], gripper[1:]
    return np.concatenate([state[1:, :6] - state[:-1, :6], gripper[:-1, None]], axis=1)


@pytest.mark.parametrize("source", ["bridge_orig", "bridge_oxe"])
def test_bridge_first_step_with_tiny_nonzero_motion_is_dropped(source):
    """Real Bridge shards: the 'zero' first-step motion is 2.1e-7..7.6e-7, never exactly 0; openvla
    drops step 0 anyway, so 10 RLDS steps give 8 training steps (the old exact-zero test kept 9)."""
    reg = load_registry()
    T = 10
    rng = np.random.default_rng(0)
    state = np.cumsum(rng.normal(0, 0.01, (T, 7)), axis=0).astype(np.float32)
    motion = rng.normal(0, 0.01, (T, 6)).astype(np.float32)
    motion[0] = np.linspace(2.1e-7, 7.6e-7, 6)
    grip = np.ones(T, np.float32)
    frames = [bytes([0xFF, 0xD8, 0xFF, t]) for t in range(T)]
    if source == "bridge_orig":
        steps = {"action": np.c_[motion, grip], "language_instruction": ["put the cup away"] * T,
                 "observation/image_0": frames, "observation/image_1": frames}
    else:
        steps = {"action/world_vector": motion[:, :3], "action/rotation_delta": motion[:, 3:],
                 "action/open_gripper": grip, "observation/natural_language_instruction": ["put the cup away"] * T,
                 "observation/image": frames, "observation/image_1": frames}
    ep = standardize(RawEpisode({**steps, "observation/state": state}, {}, T), reg[source])
    assert ep.num_steps == T - 2 == 8
    np.testing.assert_allclose(ep.actions, _openvla_bridge(state.astype(np.float64), grip), atol=1e-7)
    assert ep.frames["primary"] == frames[1:-1]  # observation t stays paired with action t


def test_unknown_filter_is_named():
    entry = {"cameras": {"primary": "observation/image"}, "language": {"key": "l"},
             "action": [{"key": "action", "slice": [0, 6]}], "gripper": {"const": 1},
             "filters": ["drop_frist"]}
    with pytest.raises(TransformError, match="registry source 'x': unknown filter 'drop_frist'.*did you mean "
                                             "'drop_first'"):
        SourceSpec.from_dict("x", entry)


def test_registry_covers_the_reference_table():
    reg = load_registry()
    assert len(reg) >= 55
    for name in ("fractal20220817_data", "kuka", "bridge_orig", "language_table", "droid", "bc_z",
                 "utokyo_xarm_bimanual_converted_externally_to_rlds", "berkeley_gnm_recon", "aloha_mobile"):
        assert name in reg, name
    assert reg["language_table"].language["encoding"] == "codepoints"
    assert reg["kuka"].language["key"] == "observation/natural_language_instruction"
    assert not reg["roboset"].trainable and reg["droid"].trainable
    assert "zero_action_after_norm" in reg["droid"].filters


def test_default_mixture_is_a_marked_48_source_stand_in():
    with open(MIXTURE) as f:
        doc = json.load(f)
    assert doc["stand_in"] is True and "STAND-IN" in doc["about"]
    names = [m["name"] for m in doc["sources"]]
    reg = load_registry()
    assert len(names) == len(set(names)) == 48
    assert all(reg[n].trainable for n in names)
    w = {m["name"]: m["weight"] for m in doc["sources"]}
    assert w["droid"] == 0.06 and w["fractal20220817_data"] == 0.5409 and w["nyu_franka_play_dataset_converted_externally_to_rlds"] == 3.0


def test_bad_registry_entries_are_named():
    with pytest.raises(TransformError, match="motion dims"):
        SourceSpec.from_dict("x", {"cameras": {"primary": "observation/image"}, "language": {"key": "l"},
                                   "action": [{"key": "action", "slice": [0, 5]}], "gripper": {"const": 1}})
    with pytest.raises(TransformError, match="unknown gripper op"):
        SourceSpec.from_dict("x", {"cameras": {"primary": "observation/image"}, "language": {"key": "l"},
                                   "action": [{"key": "action", "slice": [0, 6]}],
                                   "gripper": {"key": "action", "index": 6, "ops": ["flip"]}})
