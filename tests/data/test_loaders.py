"""Loaders against the files' own values: D4RL HDF5, Minari, and TorchRL's readers' pitfalls."""
from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_duq.data import DatasetError, load_dataset, make_dataset, write_d4rl, write_minari
from torchrl_duq.data.formats import episodes_to_transitions, minari_data_file
from torchrl_duq.envs import env_info

OBS, ACT = 11, 3  # hopper


def _box(n, low=-np.inf, high=np.inf, dtype=np.float64):
    import gymnasium as gym

    return gym.spaces.Box(low, high, (n,), dtype)


@pytest.fixture
def episodes():
    """Three hopper-shaped episodes: terminated, time-limit truncated, cut by the data's end."""
    rng = np.random.default_rng(0)
    out = []
    for length, end in [(5, "term"), (7, "trunc"), (4, "cut")]:
        out.append(
            {
                "observations": rng.normal(size=(length + 1, OBS)) * 1e3,  # float64 with digits float32 drops
                "actions": rng.uniform(-1, 1, size=(length, ACT)).astype(np.float32),
                "rewards": rng.normal(size=length),
                "terminations": np.eye(length, dtype=bool)[-1] if end == "term" else np.zeros(length, bool),
                "truncations": np.zeros(length, bool) if end == "term" else np.eye(length, dtype=bool)[-1],
            }
        )
    return out


@pytest.fixture
def d4rl_file(tmp_path, episodes):
    return write_d4rl(tmp_path / "tiny.hdf5", episodes_to_transitions(episodes), {"env": "hopper"})


@pytest.fixture
def minari_dir(tmp_path, episodes):
    return write_minari(
        tmp_path / "minari" / "tiny-hopper-v0", episodes, dataset_id="tiny-hopper-v0",
        observation_space=_box(OBS), action_space=_box(ACT, -1.0, 1.0, np.float32),
        metadata={"env": "hopper"},
    )


def _storage(rb):
    return rb[:]


def test_d4rl_values_match_file(d4rl_file, episodes):
    rb = load_dataset(d4rl_file)
    td = _storage(rb)
    with h5py.File(d4rl_file, "r") as f:
        raw = {k: f[k][()] for k in f.keys()}
    assert len(rb) == len(raw["rewards"]) == 16
    torch.testing.assert_close(td["observation"], torch.from_numpy(raw["observations"]), rtol=0, atol=0)
    torch.testing.assert_close(td["next", "observation"], torch.from_numpy(raw["next_observations"]), rtol=0, atol=0)
    torch.testing.assert_close(td["action"], torch.from_numpy(raw["actions"]), rtol=0, atol=0)
    torch.testing.assert_close(td["next", "reward"][:, 0], torch.from_numpy(raw["rewards"]), rtol=0, atol=0)
    assert td["next", "terminated"][:, 0].tolist() == raw["terminals"].tolist()
    assert td["next", "truncated"][:, 0].tolist() == raw["timeouts"].tolist()
    assert td["next", "done"][:, 0].tolist() == (raw["terminals"] | raw["timeouts"]).tolist()
    # and the file holds the episodes it was written from, in their order (float32, as D4RL's)
    source = {
        "observation": np.concatenate([e["observations"][:-1] for e in episodes]),
        ("next", "observation"): np.concatenate([e["observations"][1:] for e in episodes]),
        "action": np.concatenate([e["actions"] for e in episodes]),
    }
    for key, value in source.items():
        torch.testing.assert_close(td[key], torch.from_numpy(value.astype(np.float32)), rtol=0, atol=0, msg=str(key))


def test_minari_values_match_file(minari_dir, episodes):
    rb = load_dataset(minari_dir)
    td = _storage(rb)
    with h5py.File(minari_dir / "data" / "main_data.hdf5", "r") as f:
        eps = [f[f"episode_{i}"] for i in range(3)]
        obs = np.concatenate([e["observations"][:-1] for e in eps])
        nxt = np.concatenate([e["observations"][1:] for e in eps])
        rew = np.concatenate([e["rewards"][()] for e in eps])
        term = np.concatenate([e["terminations"][()] for e in eps])
        trunc = np.concatenate([e["truncations"][()] for e in eps])
        assert eps[0]["observations"].dtype == np.float64  # Minari keeps Gymnasium's float64
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        assert td[key].dtype == torch.float32, key
    torch.testing.assert_close(td["observation"], torch.from_numpy(obs).float(), rtol=0, atol=0)
    torch.testing.assert_close(td["next", "observation"], torch.from_numpy(nxt).float(), rtol=0, atol=0)
    torch.testing.assert_close(td["next", "reward"][:, 0], torch.from_numpy(rew).float(), rtol=0, atol=0)
    assert td["next", "terminated"][:, 0].tolist() == term.tolist()
    assert td["next", "truncated"][:, 0].tolist() == trunc.tolist()
    assert td["episode"].tolist() == [0] * 5 + [1] * 7 + [2] * 4


def test_terminated_and_truncated_kept_apart(d4rl_file, episodes):
    td = _storage(load_dataset(d4rl_file))
    term, trunc = td["next", "terminated"][:, 0], td["next", "truncated"][:, 0]
    assert term.nonzero().squeeze(-1).tolist() == [4]
    assert trunc.nonzero().squeeze(-1).tolist() == [11, 15]
    assert not (term & trunc).any()
    # Root-level flags exist (as in TorchRL's dataset buffers) and are all False.
    for key in ("done", "terminated", "truncated"):
        assert td[key].shape == (16, 1) and not td[key].any()
    # A truncated step keeps its real next state (TorchRL's D4RL loader zeroes it): the episode's
    # last observation, as are the terminated row 4's and the cut row 15's (float32, as D4RL stores them)
    assert td["next", "observation"][11].abs().sum() > 0
    for row, episode in zip((4, 11, 15), episodes):
        last = torch.from_numpy(episode["observations"][-1].astype(np.float32))
        torch.testing.assert_close(td["next", "observation"][row], last, rtol=0, atol=0)


def test_a_minari_0_4_dataset_keeps_its_metadata_in_root_attributes(tmp_path, minari_dir):
    # Minari 0.4 wrote no metadata.json: its data file's root attributes hold the metadata, which
    # read_minari did not read (the env and the totals it checks went unread)
    import shutil

    from torchrl_duq.data.formats import read_minari

    import gymnasium as gym

    old = tmp_path / "tiny-legged-v0"  # a name that does not say the env
    shutil.copytree(minari_dir, old)
    (old / "data" / "metadata.json").unlink()
    spec = gym.spec("Hopper-v5").to_json()  # the env, which only the metadata names
    with h5py.File(old / "data" / "main_data.hdf5", "a") as f:
        f.attrs["dataset_id"] = "tiny-legged-v0"
        f.attrs["env_spec"] = spec
        f.attrs["total_episodes"] = np.int64(3)
        f.attrs["total_steps"] = np.int64(16)
        f.attrs["flatten_observation"] = np.bool_(False)
    _, found = read_minari(old)
    assert found == {"dataset_id": "tiny-legged-v0", "env_spec": spec, "total_episodes": 3,
                     "total_steps": 16, "flatten_observation": False}
    assert (_storage(load_dataset(old)) == _storage(load_dataset(minari_dir))).all()  # its env from env_spec
    with h5py.File(old / "data" / "main_data.hdf5", "a") as f:
        f.attrs["total_steps"] = np.int64(15)
    with pytest.raises(DatasetError, match="does not match its metadata"):
        read_minari(old)


def test_minari_id_found_under_root(tmp_path, minari_dir):
    rb = load_dataset("tiny-hopper-v0", root=tmp_path)
    assert len(rb) == 16
    # the dataset its directory gives, value for value
    assert (_storage(rb) == _storage(load_dataset(minari_dir))).all()


def test_write_minari_over_a_dataset_replaces_both_files(minari_dir, episodes):
    from torchrl_duq.data.formats import minari_data_file, read_minari

    # the same folder written again with two of the three episodes: data and metadata both new
    write_minari(
        minari_dir, episodes[1:], dataset_id="tiny-hopper-v0", observation_space=_box(OBS),
        action_space=_box(ACT, -1.0, 1.0, np.float32), metadata={"env": "hopper"},
    )
    arrays, meta = read_minari(minari_dir)
    assert len(arrays["rewards"]) == 7 + 4 and meta["total_steps"] == 11 and meta["total_episodes"] == 2
    np.testing.assert_array_equal(arrays["rewards"], np.concatenate([ep["rewards"] for ep in episodes[1:]]))
    assert meta["dataset_size"] == round(minari_data_file(minari_dir).stat().st_size / 1e6, 1)
    assert sorted(p.name for p in (minari_dir / "data").iterdir()) == ["main_data.hdf5", "metadata.json"]


def test_sampling_and_metadata(d4rl_file):
    rb = load_dataset(d4rl_file, batch_size=4)
    batch = rb.sample()
    assert batch["observation"].shape == (4, OBS) and batch["next", "reward"].shape == (4, 1)
    with h5py.File(d4rl_file, "r") as f:  # each sampled row is the file's row at its index
        rows = batch["index"].numpy()
        torch.testing.assert_close(batch["observation"], torch.from_numpy(f["observations"][()][rows]), rtol=0, atol=0)
        torch.testing.assert_close(batch["next", "reward"][:, 0], torch.from_numpy(f["rewards"][()][rows]), rtol=0, atol=0)
    assert rb.metadata["env"] == "hopper" and rb.metadata["format"] == "d4rl"


def test_torchrl_minari_reader_on_our_layout(tmp_path, minari_dir, monkeypatch):
    """TorchRL reads our Minari layout; in 0.15 its local conversion returns zeros (memmap_like after filling)."""
    pytest.importorskip("minari")
    from torchrl.data.datasets import MinariExperienceReplay

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    theirs = MinariExperienceReplay(
        "tiny-hopper-v0", batch_size=4, root=tmp_path / "torchrl", load_from_local_minari=True
    )[:]
    ours = _storage(load_dataset(minari_dir))
    assert theirs.shape == ours.shape
    assert theirs["observation"].dtype == torch.float64  # not cast: losses would need float32
    import torchrl

    assert ours["observation"].abs().sum() > 0
    if torchrl.__version__.startswith("0.15."):
        # the bug the README warns of, pinned: a TorchRL that fixes it fails here (compare the
        # values below then, and drop the README's warning)
        assert not theirs["observation"].any() and not theirs["next", "observation"].any()
        return
    torch.testing.assert_close(theirs["observation"].float(), ours["observation"])
    assert theirs["next", "truncated"].tolist() == ours["next", "truncated"].tolist()


def test_minari_library_reads_our_layout(tmp_path, minari_dir, monkeypatch, episodes):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ds = minari.load_dataset("tiny-hopper-v0")
    assert ds.total_steps == 16 and ds.total_episodes == 3
    ep = next(iter(ds.iterate_episodes([1])))
    np.testing.assert_array_equal(ep.observations, episodes[1]["observations"])
    np.testing.assert_array_equal(ep.truncations, episodes[1]["truncations"])


def test_torchrl_d4rl_reader_pitfalls(tmp_path, d4rl_file, monkeypatch):
    """TorchRL's D4RL buffer (direct download, here of our file) zeroes truncated next states and drops a step."""
    import torchrl.data.datasets.d4rl as d4rl_mod

    monkeypatch.setitem(d4rl_mod.D4RL_DATASETS, "tiny-hopper-v2", "file://unused")
    monkeypatch.setattr(d4rl_mod, "_download_dataset_from_url", lambda url, path: str(d4rl_file))
    theirs = d4rl_mod.D4RLExperienceReplay(
        "tiny-hopper-v2", batch_size=4, direct_download=True, terminate_on_end=True, root=tmp_path / "d4rl"
    )[:]
    ours = _storage(load_dataset(d4rl_file))
    assert len(theirs) == len(ours) - 1  # the last transition is dropped
    # every episode end, truncated (row 11) or terminated, has its next state zeroed; ours keeps them
    ends = theirs["next", "done"].squeeze(-1)
    assert bool(theirs["next", "truncated"][11]) and bool((theirs["next", "terminated"].squeeze(-1) & ends).any())
    assert (theirs["next", "observation"][ends].abs().sum(-1) == 0).all()
    assert (ours["next", "observation"][:-1][ends].abs().sum(-1) > 0).all()
    torch.testing.assert_close(theirs["observation"], ours["observation"][:-1])


# ---------------------------------------------------------------- bad input


def test_unknown_name():
    with pytest.raises(ValueError, match=r"Unknown dataset name 'pong-expert': expected '<domain>-<level>' .* 'pong-expert' "
                                         r"is not an .hdf5 file or the id of a Minari dataset under .* either"):
        load_dataset("pong-expert")
    # a known domain at a level not made here: the levels there are (it said only "not a dataset name
    # such as 'hopper-medium'")
    with pytest.raises(ValueError, match=r"Unknown dataset name 'walker2d-expert': .* and a level in \['medium'\]"):
        load_dataset("walker2d-expert")
    with pytest.raises(ValueError, match="Unknown dataset name"):
        make_dataset("hopper-expert", size=10)


def test_known_name_not_made(tmp_path, monkeypatch):
    # the fix makes it where it was looked for: under the root asked for (it said plain
    # `dataset make hopper-medium`, which wrote to the default root and the load failed again)
    with pytest.raises(FileNotFoundError, match=re.escape(
        f"Make it with `torchrl-duq dataset make hopper-medium --root {tmp_path}` or "
        f"torchrl_duq.data.make_dataset('hopper-medium', size=..., root={str(tmp_path)!r})."
    )):
        load_dataset("hopper-medium", root=tmp_path)
    monkeypatch.setenv("TORCHRL_DUQ_DATASETS", str(tmp_path))  # a root the environment names: no flag
    with pytest.raises(FileNotFoundError, match=re.escape(
        "Make it with `torchrl-duq dataset make hopper-medium` or torchrl_duq.data.make_dataset('hopper-medium', size=...)."
    )):
        load_dataset("hopper-medium")


def test_a_folder_named_like_a_dataset_does_not_hide_it(tmp_path, monkeypatch, episodes):
    # working in a folder that holds one named hopper-medium (runs/behaviour/, say)
    work, root = tmp_path / "work", tmp_path / "root"
    (work / "hopper-medium").mkdir(parents=True)
    monkeypatch.chdir(work)
    with pytest.raises(FileNotFoundError, match=r"hopper-medium is a directory but not a Minari dataset .*, "
                                                r"and no dataset of that name was found either"):
        load_dataset("hopper-medium", root=root)
    made = write_d4rl(root / "hopper-medium.hdf5", episodes_to_transitions(episodes), {"env": "hopper"})
    got, expected = _storage(load_dataset("hopper-medium", root=root)), _storage(load_dataset(made))
    assert (got == expected).all()


def test_an_arrow_minari_dataset_is_named_as_such(tmp_path):
    folder = tmp_path / "hopper-arrow-v0"
    (folder / "data").mkdir(parents=True)
    (folder / "data" / "metadata.json").write_text(json.dumps({"dataset_id": "hopper-arrow-v0", "data_format": "arrow"}))
    with pytest.raises(DatasetError, match=r"Minari dataset stored as 'arrow'; torchrl_duq reads Minari's HDF5 format only"):
        load_dataset(folder)


def test_an_arrow_minari_dataset_asked_for_by_id_is_named_as_such(tmp_path, monkeypatch, episodes):
    # by its id under Minari's root it was "Unknown dataset ...: no Minari dataset of that id"
    folder = tmp_path / "mujoco" / "hopper" / "medium-v0"
    (folder / "data").mkdir(parents=True)
    (folder / "data" / "metadata.json").write_text(json.dumps({"dataset_id": "mujoco/hopper/medium-v0", "data_format": "arrow"}))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with pytest.raises(DatasetError, match=rf"{folder} is a Minari dataset stored as 'arrow'"):
        load_dataset("mujoco/hopper/medium-v0", root=tmp_path / "ours")
    # an HDF5 copy under a later root is still found
    write_minari(tmp_path / "later" / "mujoco" / "hopper" / "medium-v0", episodes, dataset_id="mujoco/hopper/medium-v0",
                 observation_space=_box(OBS), action_space=_box(ACT, -1.0, 1.0, np.float32), metadata={"env": "hopper"})
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "later"))
    first = tmp_path / "ours" / "minari" / "mujoco" / "hopper" / "medium-v0"
    (first / "data").mkdir(parents=True)
    (first / "data" / "metadata.json").write_text(json.dumps({"dataset_id": "mujoco/hopper/medium-v0", "data_format": "arrow"}))
    rb = load_dataset("mujoco/hopper/medium-v0", root=tmp_path / "ours")
    assert len(rb) == sum(len(ep["rewards"]) for ep in episodes)


def test_validate_transitions_leaves_the_callers_arrays(tmp_path):
    from torchrl_duq.data.formats import validate_transitions

    n = 4
    given = {"observations": np.zeros((n, 111)), "next_observations": np.zeros((n, 111)),
             "actions": np.zeros((n, 3)), "rewards": np.zeros((n, 1))}  # Ant has 8-dim actions
    before = {k: v.shape for k, v in given.items()}
    with pytest.raises(DatasetError, match=r"actions has shape \(4, 3\), but ant"):
        validate_transitions(given, "ant", "x.hdf5")
    assert {k: v.shape for k, v in given.items()} == before
    given["actions"] = np.zeros((n, 8))
    out = validate_transitions(given, "ant", "x.hdf5")
    assert (out["observations"].shape, out["rewards"].shape) == ((n, 27), (n,))
    assert given["observations"].shape == (n, 111) and given["rewards"].shape == (n, 1)


def test_a_null_env_spec_leaves_the_env_to_the_name():
    from torchrl_duq.data.loaders import _env_of

    assert _env_of({"env_spec": None}, "minari/hopper-medium-v0", None) == "hopper-medium-v0"  # was a TypeError
    assert _env_of({"env_spec": '{"id": "Hopper-v5"}'}, "x", None) == "Hopper-v5"


def test_corrupt_file(tmp_path):
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(b"this is not hdf5" * 100)
    with pytest.raises(DatasetError, match="not a readable HDF5 file"):
        load_dataset(bad, env="hopper")


def test_truncated_file(tmp_path, d4rl_file):
    data = d4rl_file.read_bytes()
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        load_dataset(cut, env="hopper")


def test_shape_mismatch(tmp_path, episodes):
    anonymous = write_d4rl(tmp_path / "anonymous.hdf5", episodes_to_transitions(episodes))  # records no env
    with pytest.raises(DatasetError, match=r"observations has shape \(16, 11\), but walker2d"):
        load_dataset(anonymous, env="walker2d")


def test_env_given_against_the_one_the_file_records(tmp_path):
    # halfcheetah and walker2d both have 17-dim states and 6-dim actions: no shape check tells them
    # apart, so env= may name the domain of a file that records none, never overrule the file's
    n = 4
    arrays = dict(observations=np.zeros((n, 17), np.float32), actions=np.zeros((n, 6), np.float32),
                  rewards=np.ones(n, np.float32), terminals=np.zeros(n, bool), timeouts=np.eye(n, dtype=bool)[-1],
                  next_observations=np.zeros((n, 17), np.float32))
    path = write_d4rl(tmp_path / "cheetah.hdf5", arrays, {"env": "halfcheetah"})
    with pytest.raises(DatasetError, match=r"records its environment as 'halfcheetah', but env='walker2d' was given"):
        load_dataset(path, env="walker2d")
    for same in ("halfcheetah", "HalfCheetah-v5", None):
        assert load_dataset(path, env=same).metadata["env"] == "halfcheetah"
    assert load_dataset(write_d4rl(tmp_path / "anonymous.hdf5", arrays), env="walker2d").metadata["env"] == "walker2d"


def _raw_d4rl(path, **arrays):
    # a D4RL file as any tool may write it: h5py, none of write_d4rl's checks
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f[key] = value
    return path


@pytest.mark.parametrize("next_states", [False, True])
def test_files_the_reader_cannot_trust_are_refused_and_left_as_they_were(tmp_path, next_states):
    # row i holds state i; episodes: rows 0-2 (a timeout at 2) and 3-5
    n = 6
    obs = np.repeat(np.arange(n, dtype=np.float32)[:, None], OBS, 1)
    arrays = dict(observations=obs, actions=np.zeros((n, ACT), np.float32), rewards=np.zeros(n, np.float32),
                  terminals=np.zeros(n, bool), timeouts=np.eye(n, dtype=bool)[2])
    if next_states:
        arrays["next_observations"] = np.append(obs[1:], obs[-1:] + 1, axis=0)
    # an 'episode' column against the flags: trusted, it joined the timeout's row 2 to row 3's state
    # (without next_observations) and numbered both episodes 0
    path = _raw_d4rl(tmp_path / "episode.hdf5", **arrays, episode=np.zeros(n, np.int64))
    before = path.read_bytes()
    with pytest.raises(DatasetError, match=r"'episode' column does not number the episodes .*row 3: 0, where "
                       r"the flags give 1\).*It would join rows across an episode end: write the file again without the column"):
        load_dataset(path, env="hopper")
    assert path.read_bytes() == before
    # the same rows numbered by the flags load as D4RL's rule says
    td = load_dataset(_raw_d4rl(tmp_path / "ok.hdf5", **arrays, episode=np.repeat([0, 1], 3)), env="hopper")[:]
    kept = [0, 1, 2, 3, 4, 5] if next_states else [0, 1, 3, 4]  # no s' for a timeout's or the file's last row
    assert td["observation"][:, 0].tolist() == kept
    assert td["next", "observation"][:, 0].tolist() == [k + 1 for k in kept]
    assert td["episode"].tolist() == ([0, 0, 0, 1, 1, 1] if next_states else [0, 0, 1, 1])
    assert td["next", "truncated"].squeeze(-1).tolist() == ([False, False, True, False, False, False] if next_states
                                                            else [False, True, False, True])
    # next states of another shape than the states: a bare numpy broadcast error before
    wide = dict(arrays, next_observations=np.zeros((n, 17), np.float32))
    with pytest.raises(DatasetError, match=r"next_observations has rows of shape \(17,\) and observations of shape \(11,\)"):
        load_dataset(_raw_d4rl(tmp_path / "wide.hdf5", **wide), env="hopper")
    # no transitions: a tensordict error (with next_observations) or an empty buffer (without)
    with pytest.raises(DatasetError, match=r"holds no transitions \(its arrays are empty\)"):
        load_dataset(_raw_d4rl(tmp_path / "empty.hdf5", **{k: v[:0] for k, v in arrays.items()}), env="hopper")
    if not next_states:  # one row, cut by a timeout: its next state is not in the file
        one = {k: v[2:3] for k, v in arrays.items()}
        with pytest.raises(DatasetError, match=r"each of its rows is the last of an episode that did not terminate"):
            load_dataset(_raw_d4rl(tmp_path / "one.hdf5", **one), env="hopper")


def test_missing_keys(tmp_path):
    path = tmp_path / "partial.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = np.zeros((3, OBS))
    with pytest.raises(DatasetError, match="lacks the D4RL keys"):
        load_dataset(path, env="hopper")


def test_a_minari_file_given_as_d4rl_names_its_directory(tmp_path, minari_dir):
    from torchrl_duq.data.formats import minari_data_file, read_d4rl

    with pytest.raises(DatasetError, match=f"is a Minari data file.*pass its dataset directory, {minari_dir}"):
        read_d4rl(minari_data_file(minari_dir))
    # through load_dataset too (a file without timeouts is a v0 file only if it has D4RL's other keys)
    with pytest.raises(DatasetError, match=f"is a Minari data file.*pass its dataset directory, {minari_dir}"):
        load_dataset(minari_data_file(minari_dir))
    partial = tmp_path / "partial.hdf5"
    with h5py.File(partial, "w") as f:
        f["observations"] = np.zeros((3, OBS))
    with pytest.raises(DatasetError, match=r"lacks the D4RL keys \['actions', 'rewards', 'terminals', 'timeouts'\]"):
        load_dataset(partial)


def test_minari_dict_observations_are_refused(tmp_path):
    from torchrl_duq.data.formats import read_minari

    folder = tmp_path / "dicts-v0"
    (folder / "data").mkdir(parents=True)
    with h5py.File(folder / "data" / "main_data.hdf5", "w") as f:
        g = f.create_group("episode_0")
        g.create_group("observations")["position"] = np.zeros((3, 2))
        for name, value in (("actions", np.zeros((2, 1))), ("rewards", np.zeros(2)),
                            ("terminations", np.zeros(2, bool)), ("truncations", np.zeros(2, bool))):
            g[name] = value
    with pytest.raises(DatasetError, match="episode_0/observations is a group.*Box observations and actions only"):
        read_minari(folder)


@pytest.mark.parametrize("width", [111, 105])  # D4RL's Ant-v3 layout; Gymnasium's Ant-v5 (Minari's)
def test_ant_contact_forces_cut_to_27(tmp_path, width):
    n, info = 6, env_info("ant")
    states = np.random.randn(n + 1, width)  # one episode
    tr = dict(
        observations=states[:-1], actions=np.zeros((n, 8)), rewards=np.ones(n),
        terminals=np.zeros(n, bool), timeouts=np.eye(n, dtype=bool)[-1], next_observations=states[1:],
    )
    path = write_d4rl(tmp_path / "ant-medium-v2.hdf5", tr)  # no metadata: the env comes from the name
    td = _storage(load_dataset(path))
    assert td["observation"].shape == (n, info.obs_dim)
    torch.testing.assert_close(td["observation"], torch.from_numpy(tr["observations"][:, :27]).float())
    torch.testing.assert_close(td["next", "observation"], torch.from_numpy(tr["next_observations"][:, :27]).float())


def test_dataset_info_counts_the_episodes_a_file_keeps(tmp_path):
    from torchrl_duq.data import dataset_info

    # a file without next_observations: the one-step episode ending on a timeout (row 3) keeps no
    # row, and row 5 (the file's last) none either
    obs = np.arange(6, dtype=np.float32)[:, None].repeat(OBS, 1)
    path = tmp_path / "hopper-medium-v0.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["actions"] = np.zeros((6, ACT))
        f["rewards"] = np.array([-1.0, 1.0, 3.0, -7.0, 4.0, -5.0])
        f["terminals"] = np.array([0, 0, 1, 0, 0, 0], bool)
        f["timeouts"] = np.array([0, 0, 0, 1, 0, 0], bool)
    info = dataset_info(path, env="hopper")
    # episodes [0, 1, 2] (return 3) and [4] (return 4): not a third, empty one
    assert (info["transitions"], info["episodes"], info["file_return_mean_all_episodes"]) == (4, 2, 3.5)
    assert info["negative_reward_share"] == 0.25  # row 0's, of the rows kept (rows 3 and 5 are not)
    # episode [4] ends on the file's end, neither terminated nor at hopper's 1000-step limit
    assert (info["episodes_cut_short"], info["return_range"], info["return_range_complete_episodes"]) == (1, [3.0, 4.0], [3.0, 3.0])

    # a 1000-step episode of such a file keeps 999 rows (its last has no next state): complete
    path = tmp_path / "hopper-medium-v0-long.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = np.arange(1003, dtype=np.float32)[:, None].repeat(OBS, 1)
        f["actions"] = np.zeros((1003, ACT))
        f["rewards"] = np.ones(1003)
        f["terminals"] = np.arange(1003) == 1002
        f["timeouts"] = np.arange(1003) == 999
    info = dataset_info(path, env="hopper")
    assert (info["episodes"], info["episodes_cut_short"], info["return_range_complete_episodes"]) == (2, 0, [3.0, 999.0])


def test_d4rl_episode_ends_no_flag_marks_are_found_from_the_next_states(tmp_path):
    # D4RL's medium-replay files flag timeouts where 1000 steps were sampled, not at every episode's
    # end: a file with next_observations numbered two episodes as one where no flag marked the break
    from torchrl_duq.data import dataset_info
    from torchrl_duq.data.formats import read_d4rl

    obs = np.array([0, 1, 2, 10, 11, 12], dtype=np.float32)[:, None].repeat(OBS, 1)
    nxt = np.array([1, 2, 3, 11, 12, 13], dtype=np.float32)[:, None].repeat(OBS, 1)  # row 2 leads to 3, not to 10
    path = tmp_path / "hopper-medium-replay-v2.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"], f["next_observations"] = obs, nxt
        f["actions"] = np.zeros((6, ACT), np.float32)
        f["rewards"] = np.arange(6.0, dtype=np.float32)
        f["terminals"] = np.zeros(6, bool)
        f["timeouts"] = np.zeros(6, bool)
    with pytest.warns(RuntimeWarning, match="1 rows end an episode that no terminal or timeout marks.*marked truncated"):
        arrays, _ = read_d4rl(path)
    assert arrays["episode"].tolist() == [0, 0, 0, 1, 1, 1]
    assert arrays["timeouts"].tolist() == [False, False, True, False, False, False]
    assert arrays["next_observations"][:, 0].tolist() == nxt[:, 0].tolist()  # the rows as stored
    with pytest.warns(RuntimeWarning):
        info = dataset_info(path, env="hopper")
    assert (info["episodes"], info["return_range"]) == (2, [3.0, 12.0])
    # a file whose rows continue where no flag is set is read as before, silently
    with h5py.File(path, "a") as f:
        f["observations"][3] = nxt[2]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        arrays, _ = read_d4rl(path)
    assert arrays["episode"].tolist() == [0] * 6 and not arrays["timeouts"].any()
    # nor are next states stored in another precision (float64 states, float32 next states), or a NaN
    chained = np.random.default_rng(0).normal(size=(41, OBS)) * 1000.0
    for name, observations, next_observations in (("precision", chained[:-1], chained[1:].astype(np.float32)),
                                                  ("nan", chained[:-1], np.where(np.arange(40)[:, None] == 7, np.nan, chained[1:]))):
        with h5py.File(tmp_path / f"{name}.hdf5", "w") as f:
            f["observations"], f["next_observations"] = observations, next_observations
            f["actions"], f["rewards"] = np.zeros((40, ACT)), np.zeros(40)
            f["terminals"], f["timeouts"] = np.zeros(40, bool), np.eye(40, dtype=bool)[-1]
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            arrays, _ = read_d4rl(tmp_path / f"{name}.hdf5")
        assert arrays["episode"].tolist() == [0] * 40, name
    # next states that do not chain at all (every row) mark no episode ends: the flags are kept
    with h5py.File(tmp_path / "random.hdf5", "w") as f:
        f["observations"], f["next_observations"] = chained[:-1], chained[::-1][:-1]
        f["actions"], f["rewards"] = np.zeros((40, ACT)), np.zeros(40)
        f["terminals"], f["timeouts"] = np.zeros(40, bool), np.arange(40) % 20 == 19
    with pytest.warns(RuntimeWarning, match="in 38 of 40 rows that no terminal or timeout marks: the file's next_observations "
                                            "do not chain with its observations, so its episodes are taken from the flags alone"):
        arrays, _ = read_d4rl(tmp_path / "random.hdf5")
    assert arrays["episode"].tolist() == [0] * 20 + [1] * 20 and arrays["timeouts"].sum() == 2


def test_d4rl_without_next_observations(tmp_path):
    obs = np.arange(12, dtype=np.float32)[:, None].repeat(OBS, 1)
    path = tmp_path / "hopper-medium-v0.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = obs[:6]
        f["actions"] = np.zeros((6, ACT))
        f["rewards"] = np.arange(6.0)
        f["terminals"] = np.array([0, 1, 0, 0, 0, 0], bool)
        f["timeouts"] = np.array([0, 0, 0, 0, 1, 0], bool)
    rb = load_dataset(path)
    td = _storage(rb)
    # the rule that derived the next states is part of the data's identity: a run started on this
    # file before the rule changed refuses to resume on it
    from torchrl_duq.train.loop import _data_differences, _dataset_metadata

    assert rb.metadata["next_states_rule"] == 2
    before = {k: v for k, v in _dataset_metadata(rb).items() if k != "next_states_rule"}
    assert _data_differences({"dataset_metadata": before}, rb, len(td)) == {"next_states_rule": (None, 2)}
    # kept: 0 (next=1), 1 (terminal), 2, 3 ; dropped: 4 (timeout, next unknown), 5 (last row).
    # The terminal's next state is not in the file (row 2 is the next episode's first state): it
    # keeps its own, which DUQ weighs it by
    assert td["next", "reward"][:, 0].tolist() == [0, 1, 2, 3]
    assert td["next", "observation"][:, 0].tolist() == [1, 1, 3, 4]
    # row 3 now ends its episode (the timeout row after it is gone): cut there, so the episodes stay apart
    assert td["next", "terminated"][:, 0].tolist() == [False, True, False, False]
    assert td["next", "truncated"][:, 0].tolist() == [False, False, False, True]
    assert td["next", "done"][:, 0].tolist() == [False, True, False, True]


@pytest.mark.parametrize("column", [("terminals", "timeouts"), ("terminals",)])
def test_d4rl_flags_stored_as_a_column_read_as_one_per_row(tmp_path, column):
    # [N, 1] flags, both or one of them (the other [N]), read as the [N] ones do; they broke the
    # episode ids (an [N, N] broadcast) or the next-state indexing
    from torchrl_duq.data.formats import read_d4rl

    flags = {"terminals": np.array([0, 1, 0, 0, 0, 0], bool), "timeouts": np.array([0, 0, 0, 0, 1, 0], bool)}
    arrays = {}
    for name, shaped in [("flat", ()), ("column", column)]:
        path = tmp_path / f"{name}-hopper-medium-v0.hdf5"
        with h5py.File(path, "w") as f:
            f["observations"] = np.arange(6, dtype=np.float32)[:, None].repeat(OBS, 1)
            f["actions"] = np.zeros((6, ACT))
            f["rewards"] = np.arange(6.0)
            for flag, values in flags.items():
                f[flag] = values[:, None] if flag in shaped else values
        arrays[name], _ = read_d4rl(path)
    assert arrays["column"]["terminals"].shape == (4,)
    for key, values in arrays["flat"].items():
        np.testing.assert_array_equal(arrays["column"][key], values)
    bad = tmp_path / "bad-hopper-medium-v0.hdf5"
    with h5py.File(bad, "w") as f:
        f["observations"] = np.zeros((6, OBS), np.float32)
        f["actions"] = np.zeros((6, ACT))
        f["rewards"] = np.zeros(6)
        f["terminals"] = np.zeros((6, 2), bool)
        f["timeouts"] = flags["timeouts"]
    with pytest.raises(DatasetError, match=r"terminals has shape \(6, 2\); D4RL stores one flag per transition"):
        read_d4rl(bad)


def _v0_file(path, terminals):
    n = len(terminals)
    with h5py.File(path, "w") as f:  # D4RL v0: no timeouts, no next_observations
        f["observations"] = np.arange(n, dtype=np.float32)[:, None].repeat(OBS, 1)
        f["actions"] = np.zeros((n, ACT), np.float32)
        f["rewards"] = np.arange(n, dtype=np.float32)
        f["terminals"] = np.asarray(terminals, bool)
    return path


def test_count_timeouts_counts_each_episode_from_its_first_row():
    from torchrl_duq.data.formats import count_timeouts

    # rows 0-2 reach the limit of 3; rows 3-4 terminate (row 4: terminal, not a timeout, though
    # D4RL's qlearning_dataset, counting from 1 after a terminal, would cut row 6); 5-7 and 8-10 reach it
    term = np.zeros(12, bool)
    term[4] = True
    assert np.flatnonzero(count_timeouts(term, 3)).tolist() == [2, 7, 10]
    # a terminal on the limit's step is a termination only; the next episode counts from its row
    term = np.array([0, 0, 1, 0, 0, 0, 0], bool)
    assert np.flatnonzero(count_timeouts(term, 3)).tolist() == [5]
    assert count_timeouts(np.zeros(0, bool), 3).tolist() == []
    with pytest.raises(ValueError, match="max_episode_steps must be a positive int"):
        count_timeouts(term, 0)


def test_d4rl_v0_without_timeouts_is_cut_at_the_time_limit(tmp_path):
    from torchrl_duq.data.formats import read_d4rl

    term = np.zeros(9, bool)
    term[1] = True
    path = _v0_file(tmp_path / "hopper-medium-v0.hdf5", term)
    with pytest.raises(DatasetError, match=r"no 'timeouts'.*max_episode_steps=1000"):
        read_d4rl(path)
    # episodes: [0, 1] terminates; [2, 3, 4] and [5, 6, 7] are cut at 3 steps; [8] by the data's end.
    # The cut rows (4, 7) and the last (8) have no next state in the file and are dropped; the rows
    # before them end their episodes as timeouts
    arrays, _ = read_d4rl(path, max_episode_steps=3)
    assert arrays["rewards"].tolist() == [0, 1, 2, 3, 5, 6]
    assert arrays["next_observations"][:, 0].tolist() == [1, 1, 3, 4, 6, 7]
    assert arrays["terminals"].tolist() == [False, True, False, False, False, False]
    assert arrays["timeouts"].tolist() == [False, False, False, True, False, True]
    assert arrays["episode"].tolist() == [0, 0, 1, 1, 2, 2]


def test_a_file_whose_timeouts_miss_episode_ends_is_cut_at_the_time_limit(tmp_path):
    # some of D4RL's v1 files hold a timeouts key that is never set (D4RL issue #86) and no next
    # states: a 2,500-row run without terminal is three episodes, not one whose row 999 leads to
    # the next episode's first state (row 1000)
    n = 2500
    path = _v0_file(tmp_path / "hopper-medium-v1.hdf5", np.zeros(n, bool))
    with h5py.File(path, "a") as f:
        f["timeouts"] = np.zeros(n, bool)
    with pytest.warns(RuntimeWarning, match=r"2 runs of rows reach the time limit of 1000 steps"):
        td = _storage(load_dataset(path))
    # cut at rows 999 and 1999 (and the data's end, 2499): those rows have no next state in the
    # file and are dropped, and the rows before them end their episodes, truncated
    assert td["next", "truncated"][:, 0].nonzero().squeeze(-1).tolist() == [998, 1997, 2496]
    assert td["episode"].unique().tolist() == [0, 1, 2]
    obs, nxt = td["observation"][:, 0], td["next", "observation"][:, 0]
    assert torch.equal(nxt, obs + 1)  # every next state is its row's successor in the file
    assert 999 not in obs.tolist() and 1999 not in obs.tolist()
    # a file whose timeouts mark every end loads without a warning, as before
    with h5py.File(path, "a") as f:
        f["timeouts"][[999, 1999]] = True
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(_storage(load_dataset(path))) == n - 3


def test_load_dataset_takes_a_v0_file_s_time_limit_from_its_environment(tmp_path, monkeypatch):
    import gymnasium as gym

    from torchrl_duq.envs import ENVS

    # EnvInfo's limit is Gymnasium's, for every domain
    assert {n: e.max_episode_steps for n, e in ENVS.items()} == {
        n: gym.spec(e.gym_id).max_episode_steps for n, e in ENVS.items()
    }
    term = np.zeros(2003, bool)
    term[10] = True
    path = _v0_file(tmp_path / "hopper-medium-v0.hdf5", term)
    td = _storage(load_dataset(path))
    # cuts at rows 1010 (1000 steps from row 11) and 2002 (the data's end): both dropped
    ends = np.flatnonzero(td["next", "done"][:, 0].numpy()).tolist()
    assert ends == [10, 1009, 2000]
    assert td["next", "truncated"][:, 0].sum().item() == 2
    # a file whose environment its name does not tell needs env=, as any D4RL file does
    other = _v0_file(tmp_path / "data.hdf5", term)
    with pytest.raises(DatasetError, match="Cannot tell the environment"):
        load_dataset(other)
    assert len(_storage(load_dataset(other, env="hopper"))) == 2001


def test_d4rl_own_file_names_name_the_environment(tmp_path):
    # D4RL and TorchRL save hopper_medium-v2.hdf5, walker2d_medium_replay-v2.hdf5 (underscores)
    n = 6
    for name, obs_dim, act_dim, env in (("hopper_medium-v2.hdf5", OBS, ACT, "hopper"),
                                        ("walker2d_medium_replay-v2.hdf5", 17, 6, "walker2d")):
        states = np.random.randn(n + 1, obs_dim)  # one episode
        tr = dict(
            observations=states[:-1], actions=np.zeros((n, act_dim)), rewards=np.ones(n),
            terminals=np.zeros(n, bool), timeouts=np.eye(n, dtype=bool)[-1], next_observations=states[1:],
        )
        rb = load_dataset(write_d4rl(tmp_path / name, tr))
        assert rb.metadata["env"] == env and len(rb) == n
    # D4RL's own files keep their scalar metadata/* entries (collect_data.py writes the algorithm and
    # iteration beside the policy's weights); they were dropped
    with h5py.File(tmp_path / "hopper_medium-v2.hdf5", "a") as f:
        f["metadata/algorithm"] = np.bytes_("SAC")
        f["metadata/iteration"] = np.int64(100)
        f["metadata/policy/fc0/weight"] = np.zeros((4, 3), np.float32)
    assert load_dataset(tmp_path / "hopper_medium-v2.hdf5").metadata["d4rl_metadata"] == {"algorithm": "SAC", "iteration": 100}


def test_no_overwrite_without_flag(tmp_path, d4rl_file):
    target = tmp_path / "root" / "hopper-medium.hdf5"
    target.parent.mkdir()
    target.write_bytes(d4rl_file.read_bytes())
    before = target.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite"):
        make_dataset("hopper-medium", size=10, root=tmp_path / "root", format="d4rl")
    assert target.read_bytes() == before


def test_a_root_that_is_a_file_is_refused_before_the_rollout(tmp_path, monkeypatch):
    # it rolled out (minutes at 1M), then failed in mkdir with pathlib's bare NotADirectoryError
    import torchrl_duq.data.generate as generate

    monkeypatch.setattr(generate, "_rollout_worker", lambda *a: pytest.fail("rolled out first"))
    (tmp_path / "mydata.hdf5").write_bytes(b"kept")
    for fmt in ("d4rl", "minari"):
        with pytest.raises(NotADirectoryError, match=r"mydata.hdf5 is a file, not a folder; give a dataset root folder \(root=, --root\)"):
            make_dataset("hopper-medium", size=10, root=tmp_path / "mydata.hdf5", format=fmt)
    assert (tmp_path / "mydata.hdf5").read_bytes() == b"kept"


def test_make_dataset_small(tmp_path):
    path = make_dataset("hopper-medium", size=300, seed=1, root=tmp_path, num_envs=3, progress=False)
    rb = load_dataset("hopper-medium", root=tmp_path)
    assert path.exists() and len(rb) == 300
    meta = json.loads(h5py.File(path, "r").attrs["torchrl_duq"])
    for key in ("gym_id", "policy_sha256", "seed", "size", "return_mean", "return_sd", "normalized_score"):
        assert key in meta
    assert meta["seed"] == 1 and meta["size"] == 300 and meta["gym_id"] == "Hopper-v5"
    # Minari copy of the same rollout holds the same values.
    td_m = _storage(load_dataset(tmp_path / "minari" / "hopper-medium-v0"))
    torch.testing.assert_close(td_m["observation"], _storage(rb)["observation"])
    # Every env's share ends on a done, and the data's end is a truncation, not a termination.
    td = _storage(rb)
    assert td["next", "done"][-1].item()
    assert (td["episode"][1:] != td["episode"][:-1]).sum() == td["next", "done"][:-1].sum()
    with pytest.raises(FileExistsError):
        make_dataset("hopper-medium", size=300, root=tmp_path, num_envs=3, progress=False)
    make_dataset("hopper-medium", size=200, root=tmp_path, num_envs=2, progress=False, overwrite=True)
    assert len(load_dataset("hopper-medium", root=tmp_path)) == 200


def test_a_failed_overwrite_leaves_the_old_dataset_whole(tmp_path, monkeypatch):
    # make_dataset deleted the old pair before writing: an error in the D4RL write left a new Minari
    # folder and no D4RL file (and a training run reading the old file lost it)
    import torchrl_duq.data.generate as generate

    make_dataset("hopper-medium", size=120, root=tmp_path, num_envs=2, progress=False)
    paths = generate.dataset_paths("hopper-medium", tmp_path)
    before = {key: (path if key == "d4rl" else minari_data_file(path)).read_bytes() for key, path in paths.items()}

    def fails(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(generate, "write_d4rl", fails)
    with pytest.raises(OSError, match="disk full"):
        make_dataset("hopper-medium", size=80, root=tmp_path, num_envs=2, progress=False, overwrite=True)
    assert paths["d4rl"].read_bytes() == before["d4rl"]
    assert minari_data_file(paths["minari"]).read_bytes() == before["minari"]
    assert sorted(p.name for p in paths["minari"].parent.iterdir()) == ["hopper-medium-v0"]  # nothing staged left
    monkeypatch.undo()
    make_dataset("hopper-medium", size=80, root=tmp_path, num_envs=2, progress=False, overwrite=True)
    assert len(load_dataset("hopper-medium", root=tmp_path)) == 80
    assert len(load_dataset(paths["minari"])) == 80
    assert sorted(p.name for p in paths["minari"].parent.iterdir()) == ["hopper-medium-v0"]
    # stopped between the two renames (the old folder moved into the staging one, the new one not
    # yet out): the old folder is put back, not deleted with the staging one
    before = minari_data_file(paths["minari"]).read_bytes()
    rename, stops = Path.rename, []

    def stopped(self, target):
        if Path(target) == paths["minari"] and not stops:
            stops.append(self)
            raise KeyboardInterrupt
        return rename(self, target)

    monkeypatch.setattr(Path, "rename", stopped)
    with pytest.raises(KeyboardInterrupt):
        make_dataset("hopper-medium", size=40, root=tmp_path, num_envs=2, progress=False, overwrite=True)
    monkeypatch.undo()
    assert len(stops) == 1 and minari_data_file(paths["minari"]).read_bytes() == before
    assert len(load_dataset(paths["minari"])) == 80 and len(load_dataset("hopper-medium", root=tmp_path)) == 40
    assert sorted(p.name for p in paths["minari"].parent.iterdir()) == ["hopper-medium-v0"]


def test_make_dataset_records_whether_it_is_in_the_medium_band(tmp_path, monkeypatch):
    import torchrl_duq.data.generate as generate

    monkeypatch.setitem(generate.MEDIUM_BANDS, "hopper", (-1000.0, 1000.0))
    path = make_dataset("hopper-medium", size=1500, root=tmp_path / "a", format="d4rl", num_envs=2, progress=False)
    meta = json.loads(h5py.File(path, "r").attrs["torchrl_duq"])
    assert meta["band"] == [-1000.0, 1000.0] and meta["in_band"] is True and meta["policy_provisional"] is False
    monkeypatch.setitem(generate.MEDIUM_BANDS, "hopper", (1000.0, 2000.0))
    with pytest.warns(UserWarning, match=r"normalised score -?\d+\.\d is outside the medium band \[1000, 2000\]"):
        path = make_dataset("hopper-medium", size=1500, root=tmp_path / "b", format="d4rl", num_envs=2, progress=False)
    meta_b = json.loads(h5py.File(path, "r").attrs["torchrl_duq"])
    assert meta_b["in_band"] is False and meta_b["normalized_score"] == meta["normalized_score"]  # same seed, same data
    assert meta["complete_episodes"] > 0
    # the recorded score, recomputed from the file: the mean return of the episodes that ended on
    # their own (terminated, or at the 1000-step limit), normalised with D4RL's references
    with h5py.File(path, "r") as f:
        rewards, terminals, timeouts = (np.asarray(f[k]) for k in ("rewards", "terminals", "timeouts"))
    ends = np.flatnonzero(terminals | timeouts)
    starts = np.concatenate([[0], ends[:-1] + 1])
    complete = [rewards[a : b + 1].sum() for a, b in zip(starts, ends) if terminals[b] or b + 1 - a == 1000]
    assert ends[-1] == len(rewards) - 1 and len(complete) == meta["complete_episodes"]
    assert meta["return_mean"] == pytest.approx(float(np.mean(complete)), rel=1e-5)
    expected = 100 * (np.mean(complete) - meta["ref_min_score"]) / (meta["ref_max_score"] - meta["ref_min_score"])
    assert meta["normalized_score"] == pytest.approx(float(expected), rel=1e-5)
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (-20.272305, 3234.3)  # D4RL's hopper
    # Too few transitions to finish an episode: no band is judged, and nothing warns.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        path = make_dataset("hopper-medium", size=20, root=tmp_path / "c", format="d4rl", num_envs=2, progress=False)
    meta_c = json.loads(h5py.File(path, "r").attrs["torchrl_duq"])
    assert meta_c["complete_episodes"] == 0 and meta_c["in_band"] is None and meta_c["band"] == [1000.0, 2000.0]


def test_make_dataset_workers(tmp_path):
    make_dataset("hopper-medium", size=201, root=tmp_path, format="d4rl", num_envs=2, workers=2, progress=False)
    rb = load_dataset("hopper-medium", root=tmp_path)
    assert len(rb) == 201 and rb.metadata["workers"] == 2
    assert rb.metadata["num_envs"] == 2
    # each worker's envs, at most: shares of 2 and 1 steps ran 2 envs and 1 (1 was recorded)
    make_dataset("hopper-medium", size=3, root=tmp_path / "tiny", format="d4rl", num_envs=4, workers=2, progress=False)
    assert load_dataset("hopper-medium", root=tmp_path / "tiny").metadata["num_envs"] == 2
    # the two workers drew different actions
    td = _storage(rb)
    assert not torch.equal(td["action"][:50], td["action"][101:151])


@pytest.mark.filterwarnings("ignore:hopper-medium. the dataset's normalised score")  # 300 steps are no medium data
def test_small_dataset_cached(tmp_path):
    from torchrl_duq.data import small_dataset

    rb = small_dataset(size=300, root=tmp_path, num_envs=3, progress=False, batch_size=8)
    files = list((tmp_path / "small").rglob("*.hdf5"))
    assert len(rb) == 300 and len(files) == 1 and rb.sample()["observation"].shape == (8, OBS)
    stamp = files[0].stat().st_mtime_ns
    rb2 = small_dataset(size=300, root=tmp_path, num_envs=3, progress=False)
    assert files[0].stat().st_mtime_ns == stamp  # loaded, not made again
    torch.testing.assert_close(rb2[:]["observation"], rb[:]["observation"])
    small_dataset(size=300, seed=1, root=tmp_path, num_envs=3, progress=False)
    assert len(list((tmp_path / "small").rglob("*.hdf5"))) == 2
    # a file of an older generator is not reused: the new one makes its own
    import torchrl_duq.data.generate as generate

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(generate, "GENERATOR_VERSION", generate.GENERATOR_VERSION + 1)
        small_dataset(size=300, root=tmp_path, num_envs=3, progress=False)
    assert len(list((tmp_path / "small").rglob("*.hdf5"))) == 3 and files[0].stat().st_mtime_ns == stamp


def test_writers_refuse_what_their_readers_would_and_keep_the_old_file(tmp_path, d4rl_file, episodes):
    from torchrl_duq.data.formats import read_d4rl, read_minari

    tr = episodes_to_transitions(episodes)
    before = d4rl_file.read_bytes()
    short = dict(tr, actions=tr["actions"][:-1])
    with pytest.raises(DatasetError, match="different lengths .*'actions': 15.* Nothing was written"):
        write_d4rl(d4rl_file, short)
    with pytest.raises(DatasetError, match=r"lack \['timeouts'\]"):
        write_d4rl(d4rl_file, {k: v for k, v in tr.items() if k != "timeouts"})
    # two files' transitions joined, each numbered from 0: the reader trusts the column over the
    # flags, so it would merge episode 0 of each (episodes of 5, 7 and 4 rows: row 16 is the 4th)
    joined = {k: np.concatenate([v, v]) for k, v in tr.items()}
    with pytest.raises(DatasetError, match=r"'episode' column does not number .*row 16: 0, where the flags give 3"):
        write_d4rl(d4rl_file, joined)
    wider = dict(tr, next_observations=np.zeros((len(tr["observations"]), 17), np.float32))
    with pytest.raises(DatasetError, match=r"write_d4rl\(.*next_observations has rows of shape \(17,\) and "
                       r"observations of shape \(11,\).* Nothing was written"):
        write_d4rl(d4rl_file, wider)
    with pytest.raises(DatasetError, match=r"write_d4rl\(.*\): no transitions to write"):
        write_d4rl(d4rl_file, {k: v[:0] for k, v in tr.items()})
    renumbered = dict(joined, episode=np.concatenate([tr["episode"], tr["episode"] + 3]))
    assert read_d4rl(write_d4rl(tmp_path / "joined.hdf5", renumbered))[0]["episode"].tolist() == renumbered["episode"].tolist()
    assert d4rl_file.read_bytes() == before and not list(tmp_path.glob("*.tmp"))
    # float flags are stored as D4RL's bool
    flags = dict(tr, terminals=tr["terminals"].astype(np.float32))
    with h5py.File(write_d4rl(tmp_path / "flags.hdf5", flags), "r") as f:
        assert f["terminals"].dtype == bool and f["terminals"][()].tolist() == tr["terminals"].tolist()

    folder = tmp_path / "minari" / "bad-v0"
    bad = [dict(episodes[0], observations=episodes[0]["observations"][:-1])]
    with pytest.raises(DatasetError, match="episode 0 has 5 observations, 5 actions, 5 rewards, 5 terminations and 5 truncations; Minari stores T \\+ 1"):
        write_minari(folder, bad, dataset_id="bad-v0", observation_space=_box(OBS), action_space=_box(ACT))
    bad = [dict(episodes[1], truncations=episodes[1]["truncations"][:-1])]
    with pytest.raises(DatasetError, match="episode 0 has 8 observations, 7 actions, 7 rewards, 7 terminations and 6 truncations"):
        write_minari(folder, bad, dataset_id="bad-v0", observation_space=_box(OBS), action_space=_box(ACT))
    assert not folder.exists() or not list(folder.rglob("*.hdf5")) and not list(folder.rglob("*.tmp"))
    # an id Minari could not parse or find there
    with pytest.raises(DatasetError, match=r"dataset_id='bad' must be Minari's '\(NAMESPACE/\)NAME-vN'.*<root>/NAME-v0"):
        write_minari(tmp_path / "minari" / "bad", episodes, dataset_id="bad", observation_space=_box(OBS), action_space=_box(ACT))
    with pytest.raises(DatasetError, match=r"name the folders it is written to: write it to <root>/ns/good-v1"):
        write_minari(folder, episodes, dataset_id="ns/good-v1", observation_space=_box(OBS), action_space=_box(ACT))
    assert not (tmp_path / "minari" / "bad").exists() and not list(folder.rglob("*.hdf5"))
    with pytest.raises(FileNotFoundError):
        read_minari(folder)


def test_read_minari_names_what_is_wrong(tmp_path, d4rl_file, minari_dir):
    from torchrl_duq.data.formats import minari_data_file, read_minari

    def minari_with(edit):
        folder = tmp_path / f"case{len(list(tmp_path.glob('case*')))}"
        data = minari_data_file(folder)
        data.parent.mkdir(parents=True)
        data.write_bytes(minari_data_file(minari_dir).read_bytes())
        with h5py.File(data, "a") as f:
            edit(f)
        return folder

    d4rl_as_minari = tmp_path / "wrong"
    minari_data_file(d4rl_as_minari).parent.mkdir(parents=True)
    minari_data_file(d4rl_as_minari).write_bytes(d4rl_file.read_bytes())
    with pytest.raises(DatasetError, match="is a D4RL file .*read it with read_d4rl"):
        read_minari(d4rl_as_minari)  # was "invalid literal for int() with base 10: 'actions'"
    with pytest.raises(DatasetError, match=r"episode_<N> groups only; found \['extra'\]"):
        read_minari(minari_with(lambda f: f.create_group("extra")))

    def drop(name, what):
        def edit(f):
            del f[name][what]
        return edit

    def shorten(name, what):
        def edit(f):
            value = f[name][what][()]
            del f[name][what]
            f[name][what] = value[:-1]
        return edit

    with pytest.raises(DatasetError, match=r"episode_0 lacks \['truncations'\]"):
        read_minari(minari_with(drop("episode_0", "truncations")))
    with pytest.raises(DatasetError, match=r"episode_1 has 8 observations, 6 actions, 7 rewards, 7 terminations and 7 truncations"):
        read_minari(minari_with(shorten("episode_1", "actions")))
    with pytest.raises(DatasetError, match=r"episode_2 has 5 observations, 4 actions, 4 rewards, 3 terminations and 4 truncations"):
        read_minari(minari_with(shorten("episode_2", "terminations")))
    # a short rewards array was said as wrong observations ("8 observations for 6 steps")
    with pytest.raises(DatasetError, match=r"episode_1 has 8 observations, 7 actions, 6 rewards, 7 terminations and 7 truncations"):
        read_minari(minari_with(shorten("episode_1", "rewards")))


def test_flags_other_than_0_and_1_are_refused_by_readers_and_writers(tmp_path, d4rl_file, minari_dir, episodes):
    # as a bool a NaN or a 0.5 reads as true: an episode end that the data never had
    from torchrl_duq.data.formats import minari_data_file, read_d4rl, read_minari

    tr = episodes_to_transitions(episodes)
    n = len(tr["rewards"])
    ends = tr["terminals"].astype(np.float32)
    nan = ends.copy()
    nan[[3, 9]] = np.nan
    path = _raw_d4rl(tmp_path / "nan.hdf5", **dict(tr, terminals=nan))
    before = path.read_bytes()
    with pytest.raises(DatasetError, match=r"nan\.hdf5: terminals holds nan at row 3 \(2 rows hold values other than 0 "
                       r"and 1\); a flag is true or false, and as a bool this nan would read as True\. Repair the file's terminals\."):
        read_d4rl(path)
    assert path.read_bytes() == before
    half = np.zeros(n, np.float64)
    half[5] = 0.5
    with pytest.raises(DatasetError, match=r"timeouts holds 0\.5 at row 5 \(1 rows"):
        load_dataset(_raw_d4rl(tmp_path / "half.hdf5", **dict(tr, timeouts=half)), env="hopper")
    # integers 0 and 1 (and float ones, as some D4RL files keep them) are flags
    arrays, _ = read_d4rl(_raw_d4rl(tmp_path / "int.hdf5", **dict(tr, terminals=tr["terminals"].astype(np.int8))))
    assert arrays["terminals"].dtype == bool and arrays["terminals"].tolist() == tr["terminals"].tolist()
    # the writers refuse them before anything is written
    before = d4rl_file.read_bytes()
    with pytest.raises(DatasetError, match=r"write_d4rl\(.*\): terminals holds nan at row 3 .* Nothing was written\."):
        write_d4rl(d4rl_file, dict(tr, terminals=nan))
    assert d4rl_file.read_bytes() == before
    twos = [dict(ep, truncations=np.full(len(ep["rewards"]), 2)) for ep in episodes]
    with pytest.raises(DatasetError, match=r"write_minari\(.*\): episode 0: truncations holds 2 at row 0 \(5 rows .* "
                       r"Nothing was written\."):
        write_minari(tmp_path / "minari" / "two-v0", twos, dataset_id="two-v0", observation_space=_box(OBS),
                     action_space=_box(ACT))
    assert not (tmp_path / "minari" / "two-v0").exists()
    # and a Minari file's
    folder = tmp_path / "bad-minari"
    data = minari_data_file(folder)
    data.parent.mkdir(parents=True)
    data.write_bytes(minari_data_file(minari_dir).read_bytes())
    with h5py.File(data, "a") as f:
        values = f["episode_1"]["terminations"][()].astype(np.float32)
        values[2] = -1.0
        del f["episode_1"]["terminations"]
        f["episode_1"]["terminations"] = values
    with pytest.raises(DatasetError, match=r"main_data\.hdf5: episode_1: terminations holds -1\.0 at row 2 .* "
                       r"Repair the file's terminations\."):
        read_minari(folder)


def test_column_rewards_are_squeezed_as_d4rl_does(tmp_path, episodes):
    tr = episodes_to_transitions(episodes)
    rb = load_dataset(write_d4rl(tmp_path / "col.hdf5", dict(tr, rewards=tr["rewards"][:, None]), {"env": "hopper"}))
    torch.testing.assert_close(_storage(rb)["next", "reward"][:, 0], torch.from_numpy(tr["rewards"]).float())


def test_rollouts_and_policy_evaluations_sample_whatever_exploration_type_is_set():
    # the actor sampled through its default interaction type only: under a caller's
    # DETERMINISTIC context a dataset (its metadata saying "stochastic") held the mode's actions
    import gymnasium as gym
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_duq.data import make_actor, rollout
    from torchrl_duq.data.behaviour import _evaluate

    actor = make_actor(OBS, ACT)

    def both():
        torch.manual_seed(0)
        episodes = rollout(actor, "hopper", size=60, seed=0, num_envs=2, progress=False)
        torch.manual_seed(0)
        return np.concatenate([ep["actions"] for ep in episodes]), _evaluate(actor, gym.make("Hopper-v5"), 1, seed=0)

    actions, returns = both()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        np.testing.assert_array_equal(both()[0], actions)
        assert both()[1] == returns
        with torch.no_grad():  # the mode the context gives is not what was sampled
            td = actor(TensorDict(observation=torch.zeros(1, OBS)))
    torch.manual_seed(0)
    with torch.no_grad():
        assert not torch.equal(actor(TensorDict(observation=torch.zeros(1, OBS)))["action"], td["action"])


def test_rollout_episodes_start_from_their_reset_state():
    # generator v1 kept views of the stepped observation rows: each env's first episode
    # stored its second-to-last state as its first one
    import gymnasium as gym

    from torchrl_duq.data import make_actor, rollout

    episodes = rollout(make_actor(OBS, ACT), "hopper", size=300, seed=3, num_envs=3, progress=False)
    seeded = [ep for ep in episodes if ep["seed"] is not None]
    assert [ep["seed"] for ep in episodes[:3]] == [30_000, 30_001, 30_002] and len(seeded) == 3
    for ep in seeded:
        reset, _ = gym.make("Hopper-v5").reset(seed=ep["seed"])
        np.testing.assert_array_equal(ep["observations"][0], reset)


def test_make_dataset_records_its_generator_and_checks_the_policy_first(tmp_path, monkeypatch):
    from torchrl_duq.data.behaviour import policy_path
    from torchrl_duq.data.generate import GENERATOR_VERSION

    path = make_dataset("hopper-medium", size=30, root=tmp_path, format="d4rl", num_envs=16, progress=False)
    meta = json.loads(h5py.File(path, "r").attrs["torchrl_duq"])
    assert meta["generator_version"] == GENERATOR_VERSION == 3
    assert load_dataset(path).metadata["generator_version"] == 3
    # what made it: another CPU makes another file from the same policy and seed
    import mujoco
    import torch

    from torchrl_duq._machine import cpu_model

    assert (meta["cpu"], meta["torch_version"], meta["numpy_version"], meta["mujoco_version"]) == (
        cpu_model(), torch.__version__, np.__version__, mujoco.__version__)
    # a policy of another domain is refused before anything is rolled out or written
    with pytest.raises(ValueError, match="is a halfcheetah policy; pass one of walker2d"):
        make_dataset("walker2d-medium", size=30, root=tmp_path / "w", policy=policy_path("halfcheetah-medium"), progress=False)
    assert not (tmp_path / "w").exists()
    # a policy given by name, as load_policy takes it
    by_name = make_dataset("hopper-medium", size=30, root=tmp_path / "n", format="d4rl", policy="hopper-medium", progress=False)
    assert json.loads(h5py.File(by_name, "r").attrs["torchrl_duq"])["policy_file"] == "hopper-medium.pt"
    # a path without .pt is no name (it was looked up as an environment: "Unknown environment")
    for path in ("my/policy", "mypolicy.pth"):
        with pytest.raises(ValueError, match=rf"policy='{path}' is a path, and a policy file ends in \.pt"):
            make_dataset("hopper-medium", size=30, root=tmp_path / "p", policy=path, progress=False)
    assert not (tmp_path / "p").exists()
    # a bare name that is a file here and no domain is a path too; a domain's name stays a name
    # where a folder of that name is in the working directory (a runs/ folder holds hopper/)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mypolicy").write_bytes(b"")
    with pytest.raises(ValueError, match=r"policy='mypolicy' is a path, and a policy file ends in \.pt"):
        make_dataset("hopper-medium", size=30, root=tmp_path / "p", policy="mypolicy", progress=False)
    (tmp_path / "hopper").mkdir()
    here = make_dataset("hopper-medium", size=30, root=tmp_path / "h", format="d4rl", policy="hopper", progress=False)
    assert json.loads(h5py.File(here, "r").attrs["torchrl_duq"])["policy_file"] == "hopper-medium.pt"


@pytest.mark.filterwarnings("ignore::UserWarning")  # Minari's advice on authors and permalinks
def test_a_dataset_minari_itself_wrote_loads_value_for_value(tmp_path, monkeypatch):
    # not our writer's layout: Minari's own, with filled infos, a namespaced id in nested folders
    minari = pytest.importorskip("minari")
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    rng = np.random.default_rng(0)
    obs = [rng.standard_normal((T + 1, OBS)) for T in (5, 3)]
    actions = [rng.uniform(-1, 1, (T, ACT)).astype(np.float32) for T in (5, 3)]
    buffers = [
        EpisodeBuffer(id=0, observations=obs[0], actions=actions[0], rewards=[0.0, 1.0, 2.0, 3.0, 4.0],
                      terminations=[False] * 4 + [True], truncations=[False] * 5, infos={"x": np.zeros(6)}),
        EpisodeBuffer(id=1, observations=obs[1], actions=actions[1], rewards=[10.0, 11.0, 12.0],
                      terminations=[False] * 3, truncations=[False, False, True], infos={"x": np.zeros(4)}),
    ]
    minari.create_dataset_from_buffers("test/hopper-real-v0", buffers, env=gym.make("Hopper-v5"), algorithm_name="hand")
    rb = load_dataset("test/hopper-real-v0")
    td = _storage(rb)
    assert rb.metadata["env"] == "hopper" and len(rb) == 8
    torch.testing.assert_close(td["observation"], torch.from_numpy(np.concatenate([o[:-1] for o in obs])).float(), rtol=0, atol=0)
    torch.testing.assert_close(td["next", "observation"], torch.from_numpy(np.concatenate([o[1:] for o in obs])).float(), rtol=0, atol=0)
    torch.testing.assert_close(td["action"], torch.from_numpy(np.concatenate(actions)), rtol=0, atol=0)
    assert td["next", "reward"][:, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 10.0, 11.0, 12.0]
    assert td["next", "terminated"][:, 0].nonzero().squeeze(-1).tolist() == [4]
    assert td["next", "truncated"][:, 0].nonzero().squeeze(-1).tolist() == [7]
    assert td["episode"].tolist() == [0] * 5 + [1] * 3


def test_write_minari_takes_minari_s_id_grammar_namespace_and_all(tmp_path, episodes):
    from torchrl_duq.data.formats import read_minari

    spaces = dict(observation_space=_box(OBS), action_space=_box(ACT))
    # "." is not in Minari's DATASET_ID_RE: minari.load_dataset would raise "Malformed dataset ID"
    with pytest.raises(DatasetError, match=r"dataset_id='hop.per-v0' must be Minari's.*<root>/NAME-v0"):
        write_minari(tmp_path / "hop.per-v0", episodes, dataset_id="hop.per-v0", **spaces)
    # a namespaced id names every folder of its path, not only the last
    with pytest.raises(DatasetError, match=r"write it to <root>/mujoco/hopper/medium-v0"):
        write_minari(tmp_path / "other" / "hopper" / "medium-v0", episodes, dataset_id="mujoco/hopper/medium-v0", **spaces)
    assert not (tmp_path / "hop.per-v0").exists() and not (tmp_path / "other").exists()
    folder = write_minari(tmp_path / "mujoco" / "hopper" / "medium-v0", episodes, dataset_id="mujoco/hopper/medium-v0", **spaces)
    arrays, metadata = read_minari(folder)
    assert metadata["dataset_id"] == "mujoco/hopper/medium-v0" and len(arrays["rewards"]) == 16
    # Minari's author and algorithm_name are the caller's to give, not stamped on any episodes
    assert "author" not in metadata and "algorithm_name" not in metadata
    folder = write_minari(tmp_path / "credited-v0", episodes, dataset_id="credited-v0", author="me",
                          algorithm_name="hand-made", **spaces)
    _, metadata = read_minari(folder)
    assert (metadata["author"], metadata["algorithm_name"]) == (["me"], "hand-made")


def test_an_episode_without_an_end_flag_ends_with_a_timeout(tmp_path, episodes):
    from torchrl_duq.data.formats import read_d4rl, read_minari

    # episode 1 (7 steps, rows 5-11) stored with no flag at its last step, as Minari's
    # create_dataset_from_buffers allows: its collector would truncate it there
    unflagged = [episodes[0], dict(episodes[1], truncations=np.zeros(7, bool)), episodes[2]]
    tr = episodes_to_transitions(unflagged)
    assert np.flatnonzero(tr["timeouts"]).tolist() == [11, 15] and np.flatnonzero(tr["terminals"]).tolist() == [4]
    flagged = episodes_to_transitions(episodes)  # the same episodes with their end flagged
    assert all(np.array_equal(tr[k], flagged[k]) for k in flagged) and set(tr) == set(flagged)
    assert not unflagged[1]["truncations"].any()  # the caller's episode is left as it was
    folder = write_minari(tmp_path / "unflagged-v0", unflagged, dataset_id="unflagged-v0",
                          observation_space=_box(OBS), action_space=_box(ACT))
    with h5py.File(folder / "data" / "main_data.hdf5", "r") as f:  # written as given
        assert not f["episode_1"]["truncations"][()].any()
    arrays, _ = read_minari(folder)
    # and it converts to D4RL's layout, whose episode column must agree with the flags
    back, _ = read_d4rl(write_d4rl(tmp_path / "from-minari.hdf5", arrays))
    assert back["episode"].tolist() == [0] * 5 + [1] * 7 + [2] * 4
    assert np.flatnonzero(back["timeouts"]).tolist() == [11, 15]


def test_read_minari_refuses_a_data_file_its_metadata_does_not_describe(tmp_path, minari_dir):
    import shutil

    from torchrl_duq.data.formats import read_minari

    def copy_with(edit_meta=None, edit_data=None):
        folder = tmp_path / f"case{len(list(tmp_path.glob('case*')))}"
        shutil.copytree(minari_dir, folder)
        meta = folder / "data" / "metadata.json"
        if edit_meta:
            meta.write_text(json.dumps({**json.loads(meta.read_text()), **edit_meta}))
        if edit_data:
            with h5py.File(folder / "data" / "main_data.hdf5", "a") as f:
                edit_data(f)
        return folder

    assert len(read_minari(copy_with())[0]["rewards"]) == 16
    with pytest.raises(DatasetError, match=r"holds episodes 0-2 \(3 episodes, 16 steps\), the metadata records "
                                           r"\{'total_episodes': 5, 'total_steps': 16\}.*Write the dataset again"):
        read_minari(copy_with({"total_episodes": 5}))
    with pytest.raises(DatasetError, match=r"'total_steps': 99"):
        read_minari(copy_with({"total_steps": 99}))

    def renumber(f):
        f.move("episode_2", "episode_5")

    # episodes 0, 1 and 5: Minari reads ids 0 to total_episodes - 1 and would miss the last
    with pytest.raises(DatasetError, match=r"holds episodes 0-1, 5 \(3 episodes, 16 steps\)"):
        read_minari(copy_with(edit_data=renumber))


def test_a_caller_s_minari_metadata_without_env_leaves_the_env_to_the_caller(tmp_path, episodes):
    folder = write_minari(tmp_path / "no-env-v0", episodes, dataset_id="no-env-v0",
                          observation_space=_box(OBS), action_space=_box(ACT), metadata={"seed": 0})
    rb = load_dataset(folder, env="hopper")  # was KeyError: 'env'
    assert len(rb) == 16
    with pytest.raises(DatasetError, match="Cannot tell the environment of"):
        load_dataset(folder)  # the folder's name says nothing either
    # an unknown env= is named as such (it said the file's environment could not be told)
    with pytest.raises(DatasetError, match=r"env='foo' \(--env on the command line\) is no domain this project knows\. Unknown environment 'foo'"):
        load_dataset(folder, env="foo")


def test_a_big_endian_d4rl_file_loads_value_for_value(tmp_path, episodes):
    tr = episodes_to_transitions(episodes)
    path = tmp_path / "big-endian.hdf5"
    with h5py.File(path, "w") as f:
        for k in ("observations", "actions", "rewards", "next_observations"):
            f[k] = tr[k].astype(">f4")
        f["terminals"], f["timeouts"] = tr["terminals"], tr["timeouts"]
    rb = load_dataset(path, env="hopper")
    data = _storage(rb)
    torch.testing.assert_close(data["observation"], torch.from_numpy(tr["observations"].astype(np.float32)), rtol=0, atol=0)
    torch.testing.assert_close(data["next", "reward"][:, 0], torch.from_numpy(tr["rewards"].astype(np.float32)), rtol=0, atol=0)


def test_two_workers_never_reset_an_env_with_the_same_seed():
    # a share smaller than num_envs runs fewer envs: their seeds came from that smaller count, so
    # that worker 1's first env reset with worker 0's last seed, and the two started alike
    from torchrl_duq.data import make_actor
    from torchrl_duq.data.generate import rollout

    import gymnasium as gym

    seeds = []
    reset = gym.Env.reset

    def recording(self, *, seed=None, options=None):
        if seed is not None:
            seeds.append(seed)
        return reset(self, seed=seed, options=options)

    actor = make_actor(11, 3)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gym.Env, "reset", recording)
        for worker, share in ((0, 16), (1, 15)):
            rollout(actor, "hopper", size=share, num_envs=16, worker=worker, progress=False)
    assert seeds == list(range(31))


def test_a_rollout_cuts_only_its_last_episode():
    # generator v2 gave each env an equal share and cut the episode running when it ran out: one
    # cut episode per env (4 here; ~32 per 1M file), which biased the complete ones towards short
    # ones and set IQL's return range. v3 keeps the first episodes in start order, as D4RL's
    # one-env rollouts, and cuts only the last
    from torchrl_duq.data import make_actor
    from torchrl_duq.data.generate import rollout

    episodes = rollout(make_actor(OBS, ACT), "hopper", size=500, seed=0, num_envs=4, progress=False)
    assert sum(len(ep["actions"]) for ep in episodes) == 500
    assert [ep["complete"] for ep in episodes] == [True] * (len(episodes) - 1) + [False]
    last = episodes[-1]
    assert last["truncations"][-1] and not last["terminations"][-1]
    for ep in episodes[:-1]:  # each ended on its own: a fall, or the time limit
        assert ep["terminations"][-1] or (ep["truncations"][-1] and len(ep["actions"]) == 1000)
        assert not (ep["terminations"][:-1] | ep["truncations"][:-1]).any()
    # in start order: the four envs' first episodes first, from their reset seeds
    assert [ep["seed"] for ep in episodes[:4]] == [0, 1, 2, 3] and all(ep["seed"] is None for ep in episodes[4:])
    for ep in episodes:
        assert ep["return"] == pytest.approx(float(ep["rewards"].sum())) and len(ep["observations"]) == len(ep["actions"]) + 1


def test_a_rollout_idles_the_envs_whose_episodes_cannot_enter_the_data():
    # halfcheetah never ends early: 20 steps of 16 envs are env 0's first 20. An env idles once the
    # episodes started before its own hold 20 steps: 16 + 16 + 10 + 7 + 5 + 4 + 4 + 3 + 3 + 3 + 10 x 2
    # = 91 steps, where all 16 envs stepping 20 times took 320
    from torchrl_duq.data import make_actor
    from torchrl_duq.data.generate import rollout

    from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv

    steps = []
    step = HalfCheetahEnv.step
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(HalfCheetahEnv, "step", lambda self, a: steps.append(1) or step(self, a))
        episodes = rollout(make_actor(17, 6), "halfcheetah", size=20, num_envs=16, progress=False)
    assert len(steps) == 91
    assert [(ep["seed"], len(ep["actions"]), ep["complete"]) for ep in episodes] == [(0, 20, False)]
