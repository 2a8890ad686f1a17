"""The coverage figure and the ``torchrl-duq dataset`` sub-commands."""
from __future__ import annotations

import json

import numpy as np
import torch
import pytest

from torchrl_duq.cli import main
from torchrl_duq.data import write_d4rl
from torchrl_duq.data.coverage import plot_coverage, project_2d


@pytest.fixture
def hopper_file(tmp_path):
    n = 300
    rng = np.random.default_rng(0)
    states = rng.normal(size=(n + 1, 11))  # one episode: each row starts where the last one led
    tr = dict(
        observations=states[:-1], actions=rng.uniform(-1, 1, (n, 3)), rewards=rng.normal(size=n),
        terminals=np.eye(n, dtype=bool)[-1], timeouts=np.zeros(n, bool), next_observations=states[1:],
    )
    return write_d4rl(tmp_path / "hopper-medium.hdf5", tr, {"env": "hopper", "name": "hopper-medium"})


def test_coverage_png(tmp_path, hopper_file, monkeypatch):
    # what the figure draws, call by call: the dataset's subsample and the random states, projected
    # as project_2d projects them, and coloured by the chosen dimension on one shared scale
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.axes import Axes

    from torchrl_duq.data.coverage import random_states
    from torchrl_duq.data.loaders import load_transitions

    calls, scatter = [], Axes.scatter

    def recording(ax, x, y, **kw):
        calls.append((ax.get_title(), np.asarray(x), np.asarray(y), kw))
        return scatter(ax, x, y, **kw)

    monkeypatch.setattr(Axes, "scatter", recording)
    out = plot_coverage(hopper_file, out=tmp_path / "cov.png", dim=2, samples=150, seed=3)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    obs = load_transitions(hopper_file)[0]["observations"].astype(np.float64)
    data = obs[np.random.default_rng(3).choice(len(obs), size=150, replace=False)]
    rand = random_states("hopper", 150, seed=3)
    xy_d, xy_r = project_2d(data, rand, seed=3)
    assert len(calls) == 4
    (_, rx, ry, rkw), (_, dx, dy, dkw), (_, x1, y1, kw1), (_, x2, y2, kw2) = calls
    np.testing.assert_allclose(np.stack([rx, ry], 1), xy_r)
    np.testing.assert_allclose(np.stack([dx, dy], 1), xy_d)
    assert (rkw["c"], dkw["c"]) == ("tab:orange", "tab:blue")
    assert rkw["label"] == "random exploration (150)" and dkw["label"] == "dataset (150)"
    np.testing.assert_allclose(np.stack([x1, y1], 1), xy_d)
    np.testing.assert_allclose(np.stack([x2, y2], 1), xy_r)
    np.testing.assert_allclose(kw1["c"], data[:, 2])
    np.testing.assert_allclose(kw2["c"], rand[:, 2])
    lo, hi = min(data[:, 2].min(), rand[:, 2].min()), max(data[:, 2].max(), rand[:, 2].max())
    assert (kw1["vmin"], kw1["vmax"]) == (kw2["vmin"], kw2["vmax"]) == (lo, hi)


def test_project_2d_pca_standardises_both_sets_with_the_datasets_statistics():
    # against a PCA by SVD here: both sets standardised with the dataset's mean and SD, so that a
    # set shifted away from the dataset shows as far (standardised with its own mean it would not)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 4)) * [3.0, 1.0, 0.5, 2.0] + [5.0, -1.0, 0.0, 2.0]
    other = x[:50] + [10.0, 0.0, 0.0, 0.0]
    a, b = project_2d(x, other)
    mean, sd = x.mean(0), x.std(0) + 1e-6
    z = (x - mean) / sd
    _, _, vt = np.linalg.svd(z - z.mean(0), full_matrices=False)
    expect_a = (z - z.mean(0)) @ vt[:2].T
    expect_b = ((other - mean) / sd - z.mean(0)) @ vt[:2].T
    signs = np.sign((a * expect_a).sum(0))  # a component's sign is arbitrary
    np.testing.assert_allclose(a, expect_a * signs, atol=1e-8)
    np.testing.assert_allclose(b, expect_b * signs, atol=1e-8)
    shift = b - a[:50]  # the same offset for every row: the projected 10 / sd_0 along dimension 0
    np.testing.assert_allclose(shift, np.broadcast_to(vt[:2, 0] * signs * 10.0 / sd[0], shift.shape), atol=1e-8)


def test_project_2d_tsne():
    # a joint embedding, split back in order: a set far from the dataset lands apart from it, and
    # rows that copy dataset rows land by them
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 5))
    far = rng.normal(size=(30, 5)) + 8.0
    a, b = project_2d(x, np.concatenate([far, x[:10] + 1e-3]), method="tsne")
    assert a.shape == (40, 2) and b.shape == (40, 2)
    spread = np.linalg.norm(a - a.mean(0), axis=1).mean()
    assert np.linalg.norm(b[:30].mean(0) - a.mean(0)) > 3 * spread
    nearest = np.linalg.norm(b[30:, None] - a[None], axis=2).argmin(1)
    assert (nearest == np.arange(10)).mean() >= 0.8


def test_coverage_bad_dim(hopper_file, tmp_path):
    with pytest.raises(ValueError, match="dim must be in"):
        plot_coverage(hopper_file, out=tmp_path / "x.png", dim=11, samples=10)


def test_cli_info_and_coverage(tmp_path, hopper_file, capsys):
    assert main(["dataset", "info", str(hopper_file)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["transitions"] == 300 and info["env"] == "hopper" and info["terminated"] == 1
    out = tmp_path / "c.png"
    assert main(["dataset", "coverage", str(hopper_file), "--out", str(out), "--samples", "100"]) == 0
    assert out.exists()
    with pytest.raises(FileExistsError, match="--overwrite"):  # a second run keeps the first figure
        main(["dataset", "coverage", str(hopper_file), "--out", str(out), "--samples", "100"])
    out.write_bytes(b"old")
    assert main(["dataset", "coverage", str(hopper_file), "--out", str(out), "--samples", "100", "--overwrite"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_reads_a_file_that_does_not_say_its_env_with_env(tmp_path, hopper_file, capsys, monkeypatch):
    # a renamed D4RL file: its name and metadata name no domain
    from torchrl_duq import DUQTransform
    from torchrl_duq.data import DatasetError, load_dataset
    from torchrl_duq.data.formats import read_d4rl

    tr, _ = read_d4rl(hopper_file)
    bare = write_d4rl(tmp_path / "data.hdf5", {k: v for k, v in tr.items() if k != "episode"})
    with pytest.raises(DatasetError, match="Cannot tell the environment of .*--env on the command line"):
        main(["dataset", "info", str(bare)])
    assert main(["dataset", "info", str(bare), "--env", "hopper"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["transitions"], info["env"], info["terminated"]) == (300, "hopper", 1)
    out = tmp_path / "c.png"
    assert main(["dataset", "coverage", str(bare), "--env", "hopper", "--out", str(out), "--samples", "50"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    # fit: --env for such a file, --root for a dataset name
    assert main(["fit", str(bare), "--env", "hopper", "--n-clusters", "4", "--seed", "0", "--out", str(tmp_path / "a.pt")]) == 0
    root = tmp_path / "root"
    write_d4rl(root / "hopper-medium.hdf5", tr, {"env": "hopper"})
    assert main(["fit", "hopper-medium", "--root", str(root), "--n-clusters", "4", "--seed", "0", "--out", str(tmp_path / "b.pt")]) == 0
    # --threads 0 leaves torch's own thread count, as train's does (it was refused)
    asked = []
    monkeypatch.setattr(torch, "set_num_threads", asked.append)
    assert main(["fit", str(bare), "--env", "hopper", "--n-clusters", "4", "--threads", "0", "--out", str(tmp_path / "c.pt")]) == 0
    assert main(["fit", str(bare), "--env", "hopper", "--n-clusters", "4", "--threads", "2", "--out", str(tmp_path / "d.pt")]) == 0
    assert asked == [2]
    direct = DUQTransform(n_clusters=4, seed=0).fit(load_dataset(hopper_file))
    for saved in ("a.pt", "b.pt"):
        loaded = DUQTransform(n_clusters=4)
        loaded.load_state_dict(torch.load(tmp_path / saved))
        assert torch.equal(loaded.counts_, direct.counts_)


def test_cli_make_refuses_overwrite(tmp_path, hopper_file):
    with pytest.raises(FileExistsError, match="--overwrite"):
        main(["dataset", "make", "hopper-medium", "--size", "10", "--root", str(tmp_path), "--format", "d4rl"])


def test_cli_numbers_are_checked_by_flag(capsys):
    from torchrl_duq.cli import main

    for argv, flag in ((["dataset", "make", "hopper-medium", "--seed", "-1"], "--seed"),
                       (["dataset", "coverage", "hopper-medium", "--samples", "0"], "--samples"),
                       (["fit", "hopper-medium", "--threads", "-1"], "--threads")):
        with pytest.raises(SystemExit):
            main(argv)
        assert f"argument {flag}: must be" in capsys.readouterr().err


def test_fit_out_folder_is_checked_before_fitting(tmp_path):
    from torchrl_duq.cli import main

    with pytest.raises(FileNotFoundError, match="--out .*does not exist; create it first"):
        main(["fit", "no-such-dataset-medium", "--out", str(tmp_path / "missing" / "duq.pt")])


def test_coverage_out_without_suffix_returns_the_file_written(tmp_path, hopper_file):
    path = plot_coverage(hopper_file, out=tmp_path / "fig", samples=50)
    assert path == tmp_path / "fig.png" and path.exists()  # printed tmp_path/fig, wrote fig.png
    with pytest.raises(ValueError, match="t-SNE's perplexity \\(30\\) needs more than 30 points; --samples 10"):
        plot_coverage(hopper_file, out=tmp_path / "t.png", samples=10, method="tsne")


def test_coverage_out_of_a_format_matplotlib_cannot_write_is_refused_before_loading(tmp_path, monkeypatch):
    # savefig refused out.txt after the data were read and projected (a minute for t-SNE)
    import torchrl_duq.data.loaders as loaders

    monkeypatch.setattr(loaders, "load_transitions", lambda *a, **k: pytest.fail("read the data first"))
    with pytest.raises(ValueError, match=r"cannot write a figure as '.txt' .*; give a .png path \(or one of .*\.pdf"):
        plot_coverage("hopper-medium", out=tmp_path / "out.txt")
    (tmp_path / "figs.png").mkdir()
    with pytest.raises(IsADirectoryError, match=r"--out .*figs.png is a folder; give a file path"):
        plot_coverage("hopper-medium", out=tmp_path / "figs.png")
    # a folder without a suffix (it became figs.png beside it) and an existing figure
    (tmp_path / "figs").mkdir()
    with pytest.raises(IsADirectoryError, match=r"--out .*figs is a folder; give a file path, e.g. .*figs/coverage.png"):
        plot_coverage("hopper-medium", out=tmp_path / "figs")
    (tmp_path / "kept.pdf").write_bytes(b"a report")
    with pytest.raises(FileExistsError, match=r"kept.pdf exists; pass overwrite=True \(--overwrite\) to replace it"):
        plot_coverage("hopper-medium", out=tmp_path / "kept.pdf")
    assert (tmp_path / "kept.pdf").read_bytes() == b"a report"


def test_coverage_writes_the_format_its_suffix_names(tmp_path, hopper_file):
    out = plot_coverage(hopper_file, out=tmp_path / "cov.pdf", samples=50)
    assert out == tmp_path / "cov.pdf" and out.read_bytes()[:5] == b"%PDF-"
