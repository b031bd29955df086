"""Tests of efold_lib.policies: loading, the numpy/torch forwards, the safetensors format, safety."""

from __future__ import annotations

import pathlib
import pickle
import re
import shlex
import time
import zipfile

import numpy as np
import pytest
import torch

import efold_lib.policies as policies
from efold_lib.policies import (
    MLPActor,
    NormalizedMLPPolicy,
    Policy,
    PolicyLoadError,
    available_policies,
    load_policy,
    load_policy_dir,
    save_policy,
)

ENV_ID = "HandManipulateBlockRotateZ-v1"


def random_obs(
    rng: np.random.Generator, n: int | None = None, policy: NormalizedMLPPolicy | None = None
) -> dict[str, np.ndarray]:
    """Observation dicts near the authors' training distribution (or standard normal)."""
    shape = () if n is None else (n,)
    o_mean, o_std = (policy.o_mean, policy.o_std) if policy is not None else (0.0, 1.0)
    g_mean, g_std = (policy.g_mean, policy.g_std) if policy is not None else (0.0, 1.0)
    return {
        "observation": o_mean + o_std * rng.standard_normal((*shape, 61)),
        "achieved_goal": g_mean + g_std * rng.standard_normal((*shape, 7)),
        "desired_goal": g_mean + g_std * rng.standard_normal((*shape, 7)),
    }


@pytest.fixture(scope="module")
def authors() -> NormalizedMLPPolicy:
    policy = load_policy("efold-authors")
    assert isinstance(policy, NormalizedMLPPolicy)
    return policy


@pytest.fixture()
def small_policy() -> NormalizedMLPPolicy:
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    actor = MLPActor(68, 20, hidden=(32, 16))
    return NormalizedMLPPolicy(
        actor,
        rng.standard_normal(61),
        rng.uniform(0.5, 2, 61),
        rng.standard_normal(7),
        rng.uniform(0.5, 2, 7),
        name="small",
    )


# ------------------------------------------------------------------ the authors' actor


def test_authors_actor_loads_and_acts(authors: NormalizedMLPPolicy) -> None:
    assert isinstance(authors, Policy)
    assert authors.hidden == (256, 256, 256)
    assert authors.input_keys == ("observation", "desired_goal")
    assert (authors.clip_obs, authors.clip_range) == (200.0, 5.0)
    rng = np.random.default_rng(0)
    action = authors.act(random_obs(rng, policy=authors))
    assert action.shape == (20,) and action.dtype == np.float32
    assert np.all(np.abs(action) <= 1.0)


def test_batch_matches_single(authors: NormalizedMLPPolicy) -> None:
    rng = np.random.default_rng(1)
    batch = random_obs(rng, 16, policy=authors)
    actions = authors.act(batch)
    assert actions.shape == (16, 20) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1.0)
    single = np.stack([authors.act({k: v[i] for k, v in batch.items()}) for i in range(16)])
    np.testing.assert_allclose(single, actions, atol=1e-5, rtol=0)


def test_numpy_path_matches_torch(authors: NormalizedMLPPolicy) -> None:
    rng = np.random.default_rng(2)
    batch = random_obs(rng, 64, policy=authors)
    batch["observation"][:4] *= 1e3  # exercise both clips
    np.testing.assert_allclose(authors.act_numpy(batch), authors.act_torch(batch), atol=1e-5, rtol=0)
    for i in range(8):
        one = {k: v[i] for k, v in batch.items()}
        np.testing.assert_allclose(authors.act_numpy(one), authors.act_torch(one), atol=1e-5, rtol=0)
    numpy_policy = load_policy("efold-authors", backend="numpy")
    assert numpy_policy.backend == "numpy"
    np.testing.assert_allclose(numpy_policy.act(batch), authors.act(batch), atol=1e-5, rtol=0)


def test_backends_dispatch(authors: NormalizedMLPPolicy) -> None:
    assert authors.backend == "auto"
    batch = random_obs(np.random.default_rng(9), 4, policy=authors)
    one = {k: v[0] for k, v in batch.items()}
    np.testing.assert_array_equal(authors.act(one), authors.act_numpy(one))
    np.testing.assert_array_equal(authors.act(batch), authors.act_torch(batch))
    torch_policy = load_policy("efold-authors", backend="torch")
    np.testing.assert_array_equal(torch_policy.act(one), authors.act_torch(one))
    with pytest.raises(ValueError, match="backend"):
        load_policy("efold-authors", backend="jax")


def test_numpy_cache_follows_weight_updates(small_policy: NormalizedMLPPolicy) -> None:
    obs = random_obs(np.random.default_rng(3))
    before = small_policy.act_numpy(obs)
    with torch.no_grad():
        small_policy.actor.action_out.bias.add_(0.5)
    after = small_policy.act_numpy(obs)
    assert not np.allclose(before, after)
    np.testing.assert_allclose(after, small_policy.act_torch(obs), atol=1e-5, rtol=0)


def test_authors_input_processing_matches_reference(authors: NormalizedMLPPolicy) -> None:
    """The documented processing: clip 200, normalise, clip 5, concat [obs, goal]."""
    rng = np.random.default_rng(4)
    obs = random_obs(rng, policy=authors)
    obs["observation"][0] = 1e6
    o = (np.clip(obs["observation"], -200, 200) - authors.o_mean) / authors.o_std
    g = (np.clip(obs["desired_goal"], -200, 200) - authors.g_mean) / authors.g_std
    x = np.concatenate([np.clip(o, -5, 5), np.clip(g, -5, 5)]).astype(np.float32)
    with torch.no_grad():
        expected = authors.actor(torch.from_numpy(x)[None]).numpy()[0]
    np.testing.assert_allclose(authors.act(obs), expected, atol=1e-6, rtol=0)


def test_authors_pt_fallback_matches_safetensors(
    authors: NormalizedMLPPolicy, tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(policies, "AUTHORS_SAFETENSORS", tmp_path / "missing.safetensors")
    from_pt = load_policy("efold-authors")
    batch = random_obs(np.random.default_rng(5), 8, policy=authors)
    np.testing.assert_array_equal(from_pt.act(batch), authors.act(batch))


def test_authors_sidecar_records_provenance() -> None:
    import json

    sidecar = json.loads(policies.AUTHORS_SAFETENSORS.with_suffix(".json").read_text())
    assert sidecar["sha256"] == policies.file_sha256(policies.AUTHORS_SAFETENSORS)
    meta = sidecar["metadata"]
    assert meta["license"] == "Apache-2.0"
    assert meta["source"]["sha256"] == policies.file_sha256(policies.AUTHORS_PT)
    assert sidecar["architecture"]["hidden"] == [256, 256, 256]
    assert sidecar["normalizer"]["clip_obs"] == 200.0 and sidecar["normalizer"]["clip_range"] == 5.0


# ------------------------------------------------------------------ baselines and names


def test_zero_policy() -> None:
    policy = load_policy("zero")
    obs = random_obs(np.random.default_rng(0))
    assert isinstance(policy, Policy)
    a = policy.act(obs)
    assert a.shape == (20,) and a.dtype == np.float32 and not a.any()
    assert policy.act(random_obs(np.random.default_rng(0), 5)).shape == (5, 20)


def test_random_policy_is_seeded() -> None:
    obs = random_obs(np.random.default_rng(0), 3)
    a1, a2 = load_policy("random", seed=7).act(obs), load_policy("random", seed=7).act(obs)
    assert a1.shape == (3, 20) and a1.dtype == np.float32
    np.testing.assert_array_equal(a1, a2)
    assert np.all(np.abs(a1) <= 1.0)
    assert not np.array_equal(a1, load_policy("random", seed=8).act(obs))


def test_unknown_name_lists_available() -> None:
    with pytest.raises(PolicyLoadError, match="available") as info:
        load_policy("no-such-policy")
    assert "efold-authors" in str(info.value) and "zero" in str(info.value)
    assert isinstance(info.value, ValueError)
    assert {"efold-authors", "zero", "random"} <= set(available_policies())


def test_named_policy_under_policies_dir(
    small_policy: NormalizedMLPPolicy, tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(policies, "POLICIES_DIR", tmp_path)
    save_policy(small_policy, tmp_path / "dense", {"name": "dense", "reward": "dense"})
    assert "dense" in available_policies()
    obs = random_obs(np.random.default_rng(6), 4)
    np.testing.assert_allclose(load_policy("dense").act(obs), small_policy.act(obs), atol=1e-6, rtol=0)


# ------------------------------------------------------------------ safetensors format


def test_save_load_round_trip(authors: NormalizedMLPPolicy, tmp_path: pathlib.Path) -> None:
    out = save_policy(authors, tmp_path / "copy", {"note": "round trip", "seed": 3})
    assert sorted(p.name for p in out.iterdir()) == ["policy.json", "policy.safetensors"]  # no temp files left
    loaded = load_policy_dir(out)
    batch = random_obs(np.random.default_rng(7), 32, policy=authors)
    np.testing.assert_allclose(loaded.act(batch), authors.act(batch), atol=1e-5, rtol=0)
    for path in (out, out / "policy.safetensors", str(out)):
        np.testing.assert_allclose(load_policy(path).act(batch), authors.act(batch), atol=1e-5, rtol=0)
    sidecar = loaded.metadata
    assert sidecar["format_version"] == policies.FORMAT_VERSION
    assert sidecar["architecture"]["hidden"] == [256, 256, 256]
    assert sidecar["architecture"]["obs_dim"] == 61 and sidecar["architecture"]["goal_dim"] == 7
    assert sidecar["architecture"]["activation"] == "relu" and sidecar["architecture"]["output"] == "tanh"
    assert sidecar["normalizer"]["clip_obs"] == 200.0 and sidecar["normalizer"]["clip_range"] == 5.0
    assert sidecar["sha256"] == policies.file_sha256(out / "policy.safetensors")
    assert sidecar["metadata"] == {"note": "round trip", "seed": 3}
    from safetensors.torch import load_file

    names = set(load_file(out / "policy.safetensors"))
    assert {"o_mean", "o_std", "g_mean", "g_std", "actor.fc1.weight", "actor.action_out.bias"} <= names


def test_save_is_deterministic(small_policy: NormalizedMLPPolicy, tmp_path: pathlib.Path) -> None:
    save_policy(small_policy, tmp_path / "a", {})
    save_policy(small_policy, tmp_path / "b", {})
    assert (tmp_path / "a/policy.safetensors").read_bytes() == (tmp_path / "b/policy.safetensors").read_bytes()


def test_round_trip_custom_layout(tmp_path: pathlib.Path) -> None:
    torch.manual_seed(1)
    actor = MLPActor(75, 20, hidden=(64,))
    keys = ("achieved_goal", "desired_goal", "observation")
    policy = NormalizedMLPPolicy(
        actor,
        np.zeros(61),
        np.ones(61),
        np.zeros(7),
        np.ones(7),
        clip_obs=float("inf"),
        clip_range=10.0,
        input_keys=keys,
    )
    loaded = load_policy_dir(save_policy(policy, tmp_path / "p", {}))
    assert loaded.input_keys == keys and loaded.clip_obs == float("inf") and loaded.hidden == (64,)
    obs = random_obs(np.random.default_rng(8), 4)
    np.testing.assert_allclose(loaded.act(obs), policy.act(obs), atol=1e-6, rtol=0)


def test_tampered_safetensors_is_refused(small_policy: NormalizedMLPPolicy, tmp_path: pathlib.Path) -> None:
    out = save_policy(small_policy, tmp_path / "p", {})
    path = out / "policy.safetensors"
    data = bytearray(path.read_bytes())
    data[-5] ^= 0x01  # one bit of one weight
    path.write_bytes(bytes(data))
    with pytest.raises(PolicyLoadError, match="SHA-256") as info:
        load_policy(out)
    message = str(info.value)
    assert "policy.safetensors" in message and "expected" in message and "actual" in message
    assert policies.file_sha256(path) in message


def test_truncated_safetensors_is_refused(small_policy: NormalizedMLPPolicy, tmp_path: pathlib.Path) -> None:
    import json

    out = save_policy(small_policy, tmp_path / "p", {})
    path = out / "policy.safetensors"
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(PolicyLoadError, match="SHA-256"):
        load_policy_dir(out)
    # Even with a sidecar that matches the truncated bytes, parsing fails cleanly.
    sidecar = json.loads((out / "policy.json").read_text())
    sidecar["sha256"] = policies.file_sha256(path)
    (out / "policy.json").write_text(json.dumps(sidecar))
    with pytest.raises(PolicyLoadError, match="not a valid safetensors"):
        load_policy_dir(out)


def test_missing_or_bad_sidecar(small_policy: NormalizedMLPPolicy, tmp_path: pathlib.Path) -> None:
    out = save_policy(small_policy, tmp_path / "p", {})
    (out / "policy.json").write_text("{not json")
    with pytest.raises(PolicyLoadError, match="JSON"):
        load_policy_dir(out)
    (out / "policy.json").unlink()
    with pytest.raises(PolicyLoadError, match="not found"):
        load_policy_dir(out)


def test_truncated_legacy_pt_is_refused(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "truncated.pt"
    path.write_bytes(policies.AUTHORS_PT.read_bytes()[:5000])
    with pytest.raises(PolicyLoadError):
        load_policy(path)


def test_save_accepts_numpy_metadata(small_policy: NormalizedMLPPolicy, tmp_path: pathlib.Path) -> None:
    meta = {
        "steps": np.int64(5),
        "success": np.float32(0.5),
        "curve": np.arange(3),
        "nan": float("nan"),
        "path": tmp_path,
        "pair": (1, 2),
    }
    loaded = load_policy_dir(save_policy(small_policy, tmp_path / "p", meta))
    assert loaded.metadata["metadata"] == {
        "steps": 5,
        "success": 0.5,
        "curve": [0, 1, 2],
        "nan": None,
        "path": str(tmp_path),
        "pair": [1, 2],
    }


def test_save_rejects_non_json_metadata(small_policy: NormalizedMLPPolicy, tmp_path: pathlib.Path) -> None:
    with pytest.raises(TypeError):
        save_policy(small_policy, tmp_path / "p", {"bad": object()})
    assert not (tmp_path / "p" / "policy.safetensors").exists()


# ------------------------------------------------------------------ nothing from a file is executed


class _Evil:
    """Unpickling this calls ``Path.touch(sentinel)``."""

    def __init__(self, sentinel: pathlib.Path) -> None:
        self.sentinel = sentinel

    def __reduce__(self):
        return (pathlib.Path.touch, (self.sentinel,))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
@pytest.mark.parametrize("kind", ["torch-zip", "torch-legacy", "plain-pickle", "tuple-with-payload"])
def test_malicious_pickle_is_refused(tmp_path: pathlib.Path, kind: str) -> None:
    sentinel = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    evil = _Evil(sentinel)
    if kind == "torch-zip":
        torch.save(evil, path)
    elif kind == "torch-legacy":
        torch.save(evil, path, _use_new_zipfile_serialization=False)
    elif kind == "plain-pickle":
        path.write_bytes(pickle.dumps(evil))
    else:  # looks like the authors' tuple, with the payload inside the state dict
        torch.save(
            (
                np.zeros(61, np.float32),
                np.ones(61, np.float32),
                np.zeros(7, np.float32),
                np.ones(7, np.float32),
                {"fc1.weight": evil},
            ),
            path,
            _use_new_zipfile_serialization=False,
        )
    assert not sentinel.exists()  # saving did not run it
    with pytest.raises(PolicyLoadError, match="refused"):
        load_policy(path)
    with pytest.raises(PolicyLoadError):
        load_policy(str(path))
    assert not sentinel.exists()


def test_malicious_sb3_zip_is_refused(tmp_path: pathlib.Path) -> None:
    import io
    import json

    sentinel = tmp_path / "pwned"
    buf = io.BytesIO()
    torch.save({"actor.mu.0.weight": _Evil(sentinel)}, buf)
    path = tmp_path / "evil.zip"
    data = {
        "observation_space": {
            "spaces": "{'achieved_goal': Box(-inf, inf, (7,), float64), "
            "'desired_goal': Box(-inf, inf, (7,), float64), "
            "'observation': Box(-inf, inf, (61,), float64)}"
        },
        "action_space": {"low": "[-1. -1.]", "high": "[1. 1.]"},
    }
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("data", json.dumps(data))
        zf.writestr("policy.pth", buf.getvalue())
    with pytest.raises(PolicyLoadError, match="refused"):
        load_policy(path)
    assert not sentinel.exists()


def test_source_never_unpickles() -> None:
    """Static guard: no pickle.load, and every torch.load passes weights_only=True."""
    here = pathlib.Path(policies.__file__)  # policies.py and the policy_*.py modules it re-exports
    source = "\n".join(p.read_text() for p in [here, *sorted(here.parent.glob("policy_*.py"))])
    assert not re.search(r"pickle\.loads?\(", source)
    assert ".load(path" not in source.replace("torch.load(path", "")  # e.g. no DDPG.load(path)
    calls = re.findall(r"torch\.load\(([^\n]*)\)", source)
    assert calls, "expected torch.load calls"
    assert all("weights_only=True" in c for c in calls), calls


# ------------------------------------------------------------------ SB3 zips (weights only)


def test_sb3_zip_actor_matches_predict(tmp_path: pathlib.Path) -> None:
    gym = pytest.importorskip("gymnasium")
    gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
    sb3 = pytest.importorskip("stable_baselines3")
    gym.register_envs(gymnasium_robotics)
    env = gym.make(ENV_ID)
    model = sb3.DDPG("MultiInputPolicy", env, policy_kwargs={"net_arch": [32, 32]}, buffer_size=100, seed=0)
    path = tmp_path / "ddpg.zip"
    model.save(path)
    policy = load_policy(path)
    assert policy.input_keys == ("achieved_goal", "desired_goal", "observation")
    obs, _ = env.reset(seed=0)
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy.act(obs), expected, atol=1e-5, rtol=0)
    env.close()


def test_sb3_zip_with_other_layout_is_refused(tmp_path: pathlib.Path) -> None:
    gym = pytest.importorskip("gymnasium")
    gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
    sb3 = pytest.importorskip("stable_baselines3")
    gym.register_envs(gymnasium_robotics)
    env = gym.make(ENV_ID)
    model = sb3.SAC("MultiInputPolicy", env, policy_kwargs={"net_arch": [16]}, buffer_size=100, seed=0)
    path = tmp_path / "sac.zip"
    model.save(path)
    with pytest.raises(PolicyLoadError, match="exporter"):
        load_policy(path)
    env.close()


# ------------------------------------------------------------------ functional


@pytest.mark.functional
def test_authors_actor_solves_rotate_z(authors: NormalizedMLPPolicy) -> None:
    """20 seeded standard episodes of 100 steps; success = info['is_success'] at the last step."""
    gym = pytest.importorskip("gymnasium")
    gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
    gym.register_envs(gymnasium_robotics)
    env = gym.make(ENV_ID)
    start = time.perf_counter()
    successes = []
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        info: dict = {}
        for _ in range(100):
            obs, _, _, _, info = env.step(authors.act(obs))
        successes.append(float(info["is_success"]))
    env.close()
    rate = float(np.mean(successes))
    print(f"\nefold-authors success on 20 seeded {ENV_ID} episodes: {rate:.2f} ({time.perf_counter() - start:.1f} s)")
    assert rate >= 0.7


# ------------------------------------------------------------------ weight averaging (SWA)


def _renormalised(policy: NormalizedMLPPolicy, o_mean: np.ndarray, o_std: np.ndarray) -> NormalizedMLPPolicy:
    """The same function of the raw input as ``policy``, behind other observation statistics."""
    import copy

    actor = copy.deepcopy(policy.actor)
    new = NormalizedMLPPolicy(actor, o_mean, o_std, policy.g_mean, policy.g_std, clip_obs=np.inf, clip_range=np.inf)
    with torch.no_grad():
        w, b = policy.actor.fc1.weight.double(), policy.actor.fc1.bias.double()
        raw_w = w / torch.from_numpy(policy._in_std)
        raw_b = b - raw_w @ torch.from_numpy(policy._in_mean)
        actor.fc1.weight.copy_(raw_w * torch.from_numpy(new._in_std))
        actor.fc1.bias.copy_(raw_b + raw_w @ torch.from_numpy(new._in_mean))
    return new


def test_average_of_one_policy_is_that_policy(small_policy: NormalizedMLPPolicy) -> None:
    from efold_lib.policies import average_policies

    avg = average_policies([small_policy, small_policy])
    obs = random_obs(np.random.default_rng(3), 32, policy=small_policy)
    np.testing.assert_allclose(avg.act(obs), small_policy.act(obs), atol=1e-5, rtol=0)
    np.testing.assert_array_equal(avg.o_mean, small_policy.o_mean)


def test_average_takes_the_mean_of_the_weights(small_policy: NormalizedMLPPolicy) -> None:
    import copy

    from efold_lib.policies import average_policies

    other = copy.deepcopy(small_policy)
    with torch.no_grad():
        for p in other.actor.parameters():
            p.add_(1.0)
    avg = average_policies([small_policy, other])
    for key, value in avg.actor.state_dict().items():
        expected = (small_policy.actor.state_dict()[key] + other.actor.state_dict()[key]) / 2
        torch.testing.assert_close(value, expected, atol=1e-5, rtol=1e-5)
    assert not np.allclose(
        avg.act(random_obs(np.random.default_rng(4), 8)), small_policy.act(random_obs(np.random.default_rng(4), 8))
    )


def test_average_handles_each_policys_own_normaliser(small_policy: NormalizedMLPPolicy) -> None:
    from efold_lib.policies import average_policies

    base = _renormalised(small_policy, small_policy.o_mean, small_policy.o_std)  # no clips, same statistics
    rng = np.random.default_rng(5)
    shifted = _renormalised(base, base.o_mean + rng.normal(0, 1, 61), base.o_std * rng.uniform(0.5, 2, 61))
    obs = random_obs(np.random.default_rng(6), 32, policy=base)
    np.testing.assert_allclose(shifted.act(obs), base.act(obs), atol=1e-4, rtol=0)  # one function, two normalisers
    avg = average_policies([base, shifted])  # naive averaging of fc1 would give another function
    np.testing.assert_allclose(avg.act(obs), base.act(obs), atol=1e-4, rtol=0)
    np.testing.assert_array_equal(avg.o_std, shifted.o_std)  # the last policy's normaliser


def test_average_refuses_mismatched_policies(small_policy: NormalizedMLPPolicy) -> None:
    from efold_lib.policies import ZeroPolicy, average_policies

    wider = NormalizedMLPPolicy(
        MLPActor(68, 20, hidden=(32, 32)),
        small_policy.o_mean,
        small_policy.o_std,
        small_policy.g_mean,
        small_policy.g_std,
    )
    with pytest.raises(ValueError, match="architectures or clips differ"):
        average_policies([small_policy, wider])
    with pytest.raises(ValueError, match="at least one"):
        average_policies([])
    with pytest.raises(ValueError, match="only MLP policies"):
        average_policies([small_policy, ZeroPolicy()])


def test_cli_average_writes_a_verified_policy(
    small_policy: NormalizedMLPPolicy, tmp_path: pathlib.Path, capsys
) -> None:

    from efold_lib.cli import main

    save_policy(small_policy, tmp_path / "a", {"epoch": 3, "validation": {"success_01": 0.5}})
    save_policy(small_policy, tmp_path / "b", {"epoch": 5, "validation": {"success_01": 0.6}})
    assert main(["average", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "avg")]) == 0
    avg = load_policy(tmp_path / "avg")  # the SHA-256 is checked on load
    meta = avg.metadata["metadata"]
    assert [s["epoch"] for s in meta["averaged_from"]] == [3, 5] and "validation" not in meta and meta["epoch"] == 5
    # the sidecar carries the one command that writes this average again, and names no training checkpoint
    assert shlex.split(meta["average_command"])[3:] == [
        "average",
        "--out",
        str(tmp_path / "avg"),
        str(tmp_path / "a"),
        str(tmp_path / "b"),
    ]
    assert meta["checkpoint"].startswith("none")
    obs = random_obs(np.random.default_rng(7), 4, policy=small_policy)
    np.testing.assert_allclose(avg.act(obs), small_policy.act(obs), atol=1e-5, rtol=0)
    capsys.readouterr()
    assert main(["average", str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not" in err and not (tmp_path / "x").exists()
