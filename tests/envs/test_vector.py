import pickle

import mujoco
import numpy as np
import pytest

from metricrl.envs import make, make_vector


def _rollout(venv, episodes=2, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(episodes):
        obs, info = venv.reset()
        out.append(obs.copy())
        out.append(info["clean_obs"].copy())
        while True:
            obs, r, term, trunc, info = venv.step(rng.uniform(-1, 1, (venv.num_envs, venv.action_dim)))
            out += [obs.copy(), r.copy()]
            assert not term.any()
            if trunc.any():
                assert trunc.all()
                break
    return out


def _same(a, b):
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("obs,dist", [("state", "gaussian"), ("pixels", "video"), ("pixels", "noise")])
def test_determinism_and_state_roundtrip(obs, dist):
    kw = dict(obs=obs, distraction=dist, num_envs=3, time_limit=24)
    if obs == "pixels":
        kw["num_frames"] = 20
    a = _rollout(make_vector("cheetah/run", seed=7, **kw))
    b = _rollout(make_vector("cheetah/run", seed=7, **kw))
    c = _rollout(make_vector("cheetah/run", seed=8, **kw))
    assert _same(a, b)
    assert not _same(a, c)
    # envs of one vector env differ from each other (seed + i)
    assert not np.array_equal(a[0][0], a[0][1])
    # checkpoint at an episode boundary reproduces the future stream
    v = make_vector("cheetah/run", seed=7, **kw)
    _rollout(v, episodes=1, seed=1)
    st = pickle.loads(pickle.dumps(v.get_state()))
    first = _rollout(v, episodes=2, seed=2)
    v2 = make_vector("cheetah/run", seed=7, **kw)     # a restarted run: same config, RNGs elsewhere
    _rollout(v2, episodes=3, seed=3)
    assert not _same(first, _rollout(v2, episodes=2, seed=2))
    v2.set_state(st)
    assert _same(first, _rollout(v2, episodes=2, seed=2))


def test_vector_env_i_equals_single_env_seed_plus_i():
    v = make_vector("walker/walk", obs="state", distraction="gaussian", seed=4, num_envs=3, time_limit=8)
    e = make("walker/walk", obs="state", distraction="gaussian", seed=6, time_limit=8)
    vo, _ = v.reset()
    eo, _ = e.reset()
    np.testing.assert_array_equal(vo[2], eo)
    a = np.full((3, v.action_dim), 0.2)
    vo, vr, *_ = v.step(a)
    eo, er, *_ = e.step(a[2])
    np.testing.assert_array_equal(vo[2], eo)
    assert vr[2] == er


def test_attributes_shared_bank_and_eval_banks():
    v = make_vector("cheetah/run", obs="pixels", distraction="video", seed=0, num_envs=3, num_frames=30)
    assert v.num_envs == 3 and v.obs_shape == (9, 84, 84) and v.action_dim == 6 and v.has_ood
    assert v.task.name == "cheetah/run"
    banks = [e.background.bank for e in v.envs]
    assert all(b is banks[0] for b in banks)           # decoded once, shared in memory
    obs, info = v.reset()
    assert obs.shape == (3, 9, 84, 84) and info["clean_obs"].shape == (3, 9, 84, 84)
    ev = make_vector("cheetah/run", obs="pixels", distraction="video", seed=0, num_envs=3, num_frames=30,
                     split="eval", media_eval_dir=None)
    eb = [e.background.bank for e in ev.envs]
    assert not (np.array_equal(eb[0], eb[1]) and np.array_equal(eb[1], eb[2]))
    out = ev.emit(info["clean_obs"], 4, np.random.default_rng(0))
    assert out.shape == (3, 4, 9, 84, 84)
    assert not make_vector("cheetah/run", obs="pixels", distraction="noise", num_envs=1).has_ood
    s = make_vector("cheetah/run", obs="state", distraction="gaussian", num_envs=2)
    assert s.obs_shape == (49,) and not s.has_ood
    assert s.emit(np.zeros((5, 17)), 3, np.random.default_rng(0)).shape == (5, 3, 49)


def test_physics_error_truncates_with_warning():
    v = make_vector("cheetah/run", obs="state", distraction="none", seed=0, num_envs=2, time_limit=40)
    v.reset()
    v.envs[1]._physics.data.qvel[0] = np.inf  # a real instability: MuJoCo warns (and resets) in the next step
    with pytest.warns(RuntimeWarning, match="physics error.*Warning\\(s\\) raised: mjWARN_BADQ(POS|VEL)"):
        obs, r, term, trunc, info = v.step(np.zeros((2, 6)))
    assert trunc.all() and not term.any() and info["physics_error"].tolist() == [False, True]
    v.reset()
    _, _, _, trunc, _ = v.step(np.zeros((2, 6)))
    assert not trunc.any()


def test_physics_error_stops_the_action_repeat_where_dm_control_raises():
    """The reward of the substep that went invalid (and of later ones) is not summed, as with Physics.step."""
    e = make("cheetah/run", obs="state", distraction="none", seed=0, action_repeat=4)
    e.reset()
    calls = []
    orig = e._mj_step

    def step(m, d):
        orig(m, d)
        calls.append(1)
        if len(calls) == 2:
            e._physics.data.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)].number += 1

    e._mj_step = step
    with pytest.warns(RuntimeWarning, match="mjWARN_BADQACC"):
        _, reward, _, trunc, info = e.step(np.zeros(6))
    assert len(calls) == 2 and trunc and "mjWARN_BADQACC" in info["physics_error"]
    one = make("cheetah/run", obs="state", distraction="none", seed=0, action_repeat=1)
    one.reset()
    assert reward == one.step(np.zeros(6))[1]  # the first substep's reward only


@pytest.mark.parametrize("task", ["reacher/easy", "walker/walk"])
def test_shared_renderer_frames_match_single_envs(task):
    v = make_vector(task, obs="pixels", distraction="none", seed=2, num_envs=3, time_limit=8)
    e = make(task, obs="pixels", distraction="none", seed=4, time_limit=8)
    vo, _ = v.reset()
    eo, _ = e.reset()
    np.testing.assert_array_equal(vo[2], eo)
    a = np.full((3, v.action_dim), 0.5)
    vo, *_ = v.step(a)
    eo, *_ = e.step(a[2])
    np.testing.assert_array_equal(vo[2], eo)
    assert not np.array_equal(vo[0], vo[2])


def test_direct_mujoco_step_equals_dm_control_physics_step():
    """The env's own substep (mj_step2 / mj_step / mj_step1 calls) gives bit-identical trajectories to dm_control's
    Physics.step, for every task: RK4 ones (cartpole, acrobot), n_sub_steps > 1 (walker 10, quadruped 4)."""
    from metricrl.envs.tasks import TASKS

    for name in TASKS:
        envs = [make(name, obs="state", distraction="none", seed=3) for _ in range(2)]
        ref = envs[1]
        ref._mj_step = lambda m, d, ref=ref: ref._physics.step(ref._nsub)
        out = []
        for e in envs:
            rng = np.random.default_rng(0)
            traj = [e.reset()[0]]
            for _ in range(15):
                obs, r, _, _, _ = e.step(rng.uniform(-1, 1, e.action_dim))
                traj += [obs, np.array([r])]
            out.append(np.concatenate([t.ravel() for t in traj]))
        np.testing.assert_array_equal(out[0], out[1], err_msg=name)
