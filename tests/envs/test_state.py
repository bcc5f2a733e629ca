import numpy as np
import pytest
from dm_control import suite

from metricrl.envs import make, make_vector


def _dmc_obs(seed):
    env = suite.load("cheetah", "run", task_kwargs={"random": np.random.RandomState(seed)})
    ts = env.reset()
    return np.concatenate([np.asarray(v, np.float64).ravel() for v in ts.observation.values()])


@pytest.fixture(scope="module")
def gauss_env():
    return make("cheetah/run", obs="state", distraction="gaussian", seed=3, noise_dim=16, noise_std=2.0,
                noise_mean=0.5)


def test_gaussian_shapes_and_clean_part(gauss_env):
    env = gauss_env
    obs, info = env.reset(seed=3)
    ref = _dmc_obs(3)
    assert obs.dtype == np.float32 and obs.shape == (17 + 16,)
    np.testing.assert_allclose(obs[:17], ref.astype(np.float32))
    np.testing.assert_allclose(info["clean_obs"], ref.astype(np.float32))
    assert env.observation_space.shape == (33,)


def test_gaussian_statistics(gauss_env):
    env = gauss_env
    env.reset(seed=5)
    xs = []
    for _ in range(250):
        obs, r, term, trunc, info = env.step(env.action_space.sample() * 0)
        np.testing.assert_array_equal(obs[:17], info["clean_obs"])
        assert term is False
        xs.append(obs[17:])
    assert trunc is True
    xs = np.array(xs, np.float64).ravel()   # 4000 draws
    n = xs.size
    assert abs(xs.mean() - 0.5) < 4 * 2.0 / np.sqrt(n)
    assert abs(xs.std() - 2.0) < 4 * 2.0 / np.sqrt(2 * n)


def test_random_projection_invertible_and_shared():
    kw = dict(obs="state", distraction="random_projection", noise_dim=8, noise_std=1.0)
    tr = make("cheetah/run", seed=1, split="train", **kw)
    ev = make("cheetah/run", seed=99, split="eval", projection_seed=1, **kw)
    a = tr.unwrapped.projection
    assert a.shape == (25, 25) and np.linalg.matrix_rank(a) == 25
    np.testing.assert_array_equal(a, ev.unwrapped.projection)
    other = make("cheetah/run", seed=2, **kw).unwrapped.projection
    assert not np.allclose(a, other)
    obs, info = tr.reset()
    z = np.linalg.solve(a, obs.astype(np.float64))
    np.testing.assert_allclose(z[:17], info["clean_obs"], atol=1e-3, rtol=1e-4)
    assert np.abs(z[17:]).max() > 1e-2          # the noise part is there
    # vector env: train and eval envs of one run share A via projection_seed (default = seed)
    v = make_vector("cheetah/run", seed=1, num_envs=2, **kw)
    np.testing.assert_array_equal(v.projection, a)


def test_state_emit(gauss_env):
    env = gauss_env
    clean = np.random.default_rng(0).normal(size=(50, 17)).astype(np.float32)
    out = env.unwrapped.emit(clean, 16, np.random.default_rng(1))
    assert out.shape == (50, 16, 33) and out.dtype == np.float32
    np.testing.assert_array_equal(out[:, :, :17], np.broadcast_to(clean[:, None], (50, 16, 17)))
    noise = out[:, :, 17:].astype(np.float64)
    assert np.all(np.abs(np.diff(noise, axis=1)).max(axis=-1) > 0)     # positives differ
    assert abs(noise.mean() - 0.5) < 0.1 and abs(noise.std() - 2.0) < 0.1


def test_projection_emit():
    env = make("cheetah/run", obs="state", distraction="random_projection", seed=0, noise_dim=4)
    clean = np.random.default_rng(0).normal(size=(10, 17))
    out = env.unwrapped.emit(clean, 5, np.random.default_rng(0)).astype(np.float64)
    z = np.linalg.solve(env.unwrapped.projection, out.reshape(-1, 21).T).T.reshape(10, 5, 21)
    np.testing.assert_allclose(z[..., :17], np.broadcast_to(clean[:, None], (10, 5, 17)), atol=1e-3)


def test_errors():
    with pytest.raises(ValueError, match="only to obs='pixels'"):
        make("cheetah/run", obs="state", distraction="gaussian", media_dir="/tmp")
    with pytest.raises(ValueError, match="only to obs='state'"):
        make("cheetah/run", obs="pixels", distraction="video", noise_dim=3)
    with pytest.raises(ValueError, match="Unknown state distraction"):
        make("cheetah/run", obs="state", distraction="video")
    with pytest.raises(ValueError, match="Did you mean"):
        make("cheetah/rn", obs="state")
    with pytest.raises(ValueError, match="Unknown env setting"):
        make("cheetah/run", obs="state", distraction="none", nosie_dim=3)


@pytest.mark.parametrize("obs, kw, match", [
    ("state", dict(distraction="gaussian", noise_std=float("nan")), "noise_std must be a finite number >= 0"),
    ("state", dict(distraction="gaussian", noise_std="8"), "noise_std must be a finite number >= 0, got '8'"),
    ("state", dict(distraction="gaussian", noise_mean=float("inf")), "noise_mean must be a finite number"),
    ("state", dict(distraction="random_projection", proj_std=0.0), "proj_std must be a finite number > 0"),
    ("pixels", dict(distraction="noise", pixel_noise_std=-1.0), "pixel_noise_std must be a finite number >= 0"),
    ("state", dict(distraction="none", action_repeat=0), "action_repeat must be an integer >= 1"),  # not "default"
    ("state", dict(distraction="none", action_repeat=2.5), "action_repeat must be an integer >= 1"),
    ("state", dict(distraction="none", seed=-1), "seed must be a non-negative integer, got -1"),
])
def test_bad_numeric_settings_fail_naming_the_setting(obs, kw, match):
    with pytest.raises(ValueError, match=match):
        make("cheetah/run", obs=obs, **kw)


def test_action_mapping_and_reward_sum():
    env = make("cartpole/swingup", obs="state", seed=0)
    assert env.action_repeat == 8 and env.max_steps == 125
    ref = suite.load("cartpole", "swingup", task_kwargs={"random": np.random.RandomState(0)})
    ref.reset()
    env.reset()
    a = np.array([0.3])
    _, r, _, _, info = env.step(a)
    lo, hi = ref.action_spec().minimum, ref.action_spec().maximum
    total = sum(ref.step(lo + (a + 1) / 2 * (hi - lo)).reward for _ in range(8))
    assert r == pytest.approx(total)
    assert 0.0 <= r <= 8.0
