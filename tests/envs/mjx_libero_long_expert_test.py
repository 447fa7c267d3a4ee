"""Goal/Long scripted experts: fast smoke tests on a drawer, a knob, a two-stage Long task; full sweeps are slow."""

import json
import os

import jax
import numpy as np
import pytest

from dynin_jax.envs import mjx_libero
from dynin_jax.envs.mjx_libero import experts, render
from dynin_jax.recipes import collect_demos as collect
from dynin_jax.recipes.collect_demos import read_demos


def _run(name, ids):
    env = mjx_libero.make(name, num_envs=len(ids), backend="c")
    expert = experts.Expert(env)
    state = env.reset(jax.random.key(0), init_ids=ids)
    final, _ = experts.rollout(env, state, expert)
    return env, expert, final


def test_skill_plans_follow_the_goals():
    kinds = {}
    for name in ("libero_goal/0", "libero_goal/3", "libero_goal/5", "libero_goal/7", "libero_10/2", "libero_10/3",
                 "libero_10/8", "libero_10/9"):
        env = mjx_libero.make(name, num_envs=1)
        kinds[name] = [type(s).__name__ for s in experts.plan_skills(env)]
    assert kinds["libero_goal/0"] == ["DrawerSkill"]
    assert kinds["libero_goal/3"] == ["PickPlace", "DrawerSkill", "PickPlace"]      # bowl aside, open, put inside
    assert kinds["libero_goal/5"] == ["PushSkill"]
    assert kinds["libero_goal/7"] == ["KnobSkill"]
    assert kinds["libero_10/2"] == ["KnobSkill", "PickPlace"]                       # Turnon first
    assert kinds["libero_10/3"] == ["PickPlace", "DrawerSkill"]                     # Close last
    assert kinds["libero_10/8"] == ["PickPlace", "PickPlace"]                       # stove starts on: no knob
    assert kinds["libero_10/9"] == ["PickPlace", "DoorSkill"]


def test_drawer_expert_opens_the_middle_drawer():
    env, _, final = _run("libero_goal/0", [0, 1])
    assert np.all(final.success)
    q = final.ro.qpos[:, env.index.joint_qpos["wooden_cabinet_1_middle_level"]]
    assert np.all(q < -0.14) and np.all(final.t < 100)


def test_two_stage_long_expert_turns_the_knob_then_places_the_pot():
    env, expert, final = _run("libero_10/2", [3])
    assert bool(final.success[0]) and final.t[0] < env.max_steps
    assert final.ro.qpos[0, env.index.joint_qpos["flat_stove_1_button"]] >= 0.5
    es = expert.reset(env.reset(jax.random.key(0), init_ids=[3]))
    assert int(es.stage[0]) == 0 and len(es.skills) == 2


@pytest.mark.skipif(not render.gl_available(), reason="no offscreen OpenGL")
def test_collect_cli_accepts_the_goal_alias(tmp_path, capsys):
    rc = collect.main(["--suite", "goal", "--tasks", "0", "--episodes", "1", "--num-envs", "1",
                       "--image-size", "32", "--out", str(tmp_path)])
    assert rc == 0
    summary = json.load(open(os.path.join(tmp_path, "libero_goal", "summary.json")))
    assert summary["suite"] == "libero_goal" and list(summary["tasks"].values()) == [
        {"index": 0, "episodes": 1, "success": 1}]
    paths = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["paths"]
    (demo,) = read_demos(paths[0])
    assert demo.success and demo.instruction == "open the middle drawer of the cabinet"
    assert demo.agentview.shape[0] == demo.actions.shape[0] + 1


@pytest.mark.slow
@pytest.mark.parametrize("name", mjx_libero.list_tasks("libero_goal") + mjx_libero.list_tasks("libero_10"))
def test_expert_success_at_least_90_percent(name):
    r = experts.evaluate(name, episodes=50, num_envs=25)
    assert r["success"] >= 45, r
