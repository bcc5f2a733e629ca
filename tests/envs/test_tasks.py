import pytest

from metricrl.envs import CASE_STUDY_TASKS, PIXEL_TASKS, STATE_TASKS, get_task


def test_counts_and_membership():
    assert len(STATE_TASKS) == 20 and len(set(STATE_TASKS)) == 20
    assert len(PIXEL_TASKS) == 14 and len(set(PIXEL_TASKS)) == 14
    assert len(CASE_STUDY_TASKS) == 6 and set(CASE_STUDY_TASKS) <= set(STATE_TASKS)
    assert "point_mass/easy" in PIXEL_TASKS and "point_mass/easy" not in STATE_TASKS


@pytest.mark.parametrize("name,ar", [("cartpole/swingup", 8), ("cartpole/swingup_sparse", 8), ("finger/spin", 2),
                                     ("walker/stand", 2), ("walker/walk", 2), ("walker/run", 2),
                                     ("cheetah/run", 4), ("cartpole/balance", 4), ("hopper/hop", 4)])
def test_action_repeat(name, ar):
    t = get_task(name)
    assert t.action_repeat == ar
    assert t.reward_range == (0.0, float(ar))
    assert t.episode_steps == 1000 // ar
    assert t.camera_id == 0


def test_unknown_task_lists_valid_and_suggests():
    with pytest.raises(ValueError) as e:
        get_task("cheetah/runn")
    msg = str(e.value)
    assert "Did you mean 'cheetah/run'" in msg and "hopper/hop" in msg


def test_dash_alias():
    assert get_task("cheetah-run").name == "cheetah/run"


def test_an_unknown_obs_type_is_refused():
    with pytest.raises(ValueError, match=r"obs='pix': choose 'state' or 'pixels'"):
        get_task("cheetah/run", obs="pix")
    assert get_task("cheetah/run", obs="pixels").name == "cheetah/run"
