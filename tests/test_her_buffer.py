"""The cached HER sampler gives SB3's minibatches bit for bit, through wrap-around, overwrites and buffer loads."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import HerReplayBuffer

from efold_lib.train import TrainConfig, build_model, make_vec_env
from efold_lib.training.checkpoints import load_replay_buffer, save_replay_buffer
from efold_lib.training.her import EfoldHerReplayBuffer

# a buffer of 260 transitions with 50-step episodes: it wraps mid-episode and overwrites old episodes while learning
TINY = dict(
    buffer_size=260,
    learning_starts=100,
    episode_steps=50,
    cycles_per_epoch=2,
    gradient_steps_per_cycle=8,
    val_trials=2,
    val_standard_episodes=2,
    compile=False,
)


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return th.equal(a, b)


def _check_every_sample_against_sb3(buf):
    """Wrap ``buf.sample``: each call first draws SB3's own ``HerReplayBuffer.sample`` on the same buffer and the same
    NumPy random state, then the fast one, and asserts the two minibatches and the generator states are equal."""
    fast = buf.sample
    seen = {"calls": 0, "sizes": set()}

    def checked(batch_size, env=None):
        state = np.random.get_state()
        ref = HerReplayBuffer.sample(buf, batch_size, env)
        after_ref = np.random.get_state()[1].copy()
        np.random.set_state(state)
        out = fast(batch_size, env)
        assert np.array_equal(np.random.get_state()[1], after_ref)  # the same draws from the global generator
        for field in ("observations", "next_observations", "actions", "rewards", "dones"):
            assert _same(getattr(ref, field), getattr(out, field)), field
        seen["calls"] += 1
        seen["sizes"].add(int(buf.valid_indices().size))
        return out

    buf.sample = checked
    return seen


@pytest.mark.parametrize("motion", [False, True])
def test_fast_sampler_gives_sb3s_minibatches_while_learning(motion):
    cfg = TrainConfig(**TINY, **({"goal_rate": True, "her_goal_motion": True} if motion else {}))
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    assert isinstance(model.replay_buffer, EfoldHerReplayBuffer)
    seen = _check_every_sample_against_sb3(model.replay_buffer)
    model.learn(total_timesteps=700, progress_bar=False)  # 14 episodes through a 260-transition buffer
    assert model.replay_buffer.full and seen["calls"] >= 8 * 5
    assert len(seen["sizes"]) > 1  # the sampleable set changed (overwritten episodes) and the cache followed it
    venv.close()


def test_a_loaded_buffer_is_sampled_from_its_own_contents(tmp_path):
    cfg = TrainConfig(**TINY)
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    model.learn(total_timesteps=400, progress_bar=False)
    save_replay_buffer(tmp_path, model, model.num_timesteps)
    other = build_model(cfg, venv)
    other.replay_buffer.valid_indices()  # an (empty) cached set from before the load
    assert load_replay_buffer(tmp_path, other, model.num_timesteps) > 0
    assert np.array_equal(other.replay_buffer.valid_indices(), model.replay_buffer.valid_indices())
    seen = _check_every_sample_against_sb3(other.replay_buffer)
    other.replay_buffer.sample(64, env=venv)
    assert seen["calls"] == 1
    venv.close()


def test_an_empty_buffer_refuses_to_sample_as_sb3_does():
    cfg = TrainConfig(**TINY)
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    with pytest.raises(RuntimeError, match="end of the first episode"):
        model.replay_buffer.sample(8, env=venv)
    venv.close()


def test_the_future_draw_is_sb3s_own_and_is_kept_for_the_relabelled_samples():
    """``_sample_goals`` draws SB3's ``future`` goals by SB3's call on NumPy's generator, and keeps the draw (the
    steps the goals were reached at) that the reward modes and the moving goals read."""
    cfg = TrainConfig(**TINY)
    venv = make_vec_env(cfg)
    model = build_model(cfg, venv)
    model.learn(total_timesteps=400, progress_bar=False)
    buf = model.replay_buffer
    rows = buf.valid_indices()[:64]
    env_idx = np.zeros_like(rows)
    np.random.seed(5)
    ref = HerReplayBuffer._sample_goals(buf, rows, env_idx)
    after_ref = np.random.get_state()[1].copy()
    np.random.seed(5)
    ours = buf._sample_goals(rows, env_idx)
    assert np.array_equal(ours, ref) and np.array_equal(np.random.get_state()[1], after_ref)
    draw = buf.last_draw
    assert np.array_equal(draw.goals, ours)
    achieved = buf.next_observations["achieved_goal"][:, 0]
    assert np.array_equal(achieved[(draw.start + draw.j) % buf.buffer_size], ours)
    assert np.all(draw.j >= (rows - draw.start) % buf.buffer_size) and np.all(draw.j < draw.length)
    venv.close()
