"""The coverage figure and the ``torchrl-duq dataset`` sub-commands."""
from __future__ import annotations

import json

import numpy as np
import pytest

from torchrl_duq.cli import main
from torchrl_duq.data import write_d4rl
from torchrl_duq.data.coverage import plot_coverage, project_2d


@pytest.fixture
def hopper_file(tmp_path):
    n = 300
    rng = np.random.default_rng(0)
    tr = dict(
        observations=rng.normal(size=(n, 11)), actions=rng.uniform(-1, 1, (n, 3)), rewards=rng.normal(size=n),
        terminals=np.eye(n, dtype=bool)[-1], timeouts=np.zeros(n, bool), next_observations=rng.normal(size=(n, 11)),
    )
    return write_d4rl(tmp_path / "hopper-medium.hdf5", tr, {"env": "hopper", "name": "hopper-medium"})


def test_coverage_png(tmp_path, hopper_file):
    out = plot_coverage(hopper_file, out=tmp_path / "cov.png", dim=2, samples=150)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_project_2d_tsne():
    a, b = project_2d(np.random.randn(40, 5), np.random.randn(40, 5), method="tsne")
    assert a.shape == (40, 2) and b.shape == (40, 2)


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


def test_cli_make_refuses_overwrite(tmp_path, hopper_file):
    with pytest.raises(FileExistsError, match="--overwrite"):
        main(["dataset", "make", "hopper-medium", "--size", "10", "--root", str(tmp_path), "--format", "d4rl"])


def test_cli_numbers_are_checked_by_flag(capsys):
    from torchrl_duq.cli import main

    for argv, flag in ((["dataset", "make", "hopper-medium", "--seed", "-1"], "--seed"),
                       (["dataset", "coverage", "hopper-medium", "--samples", "0"], "--samples"),
                       (["fit", "hopper-medium", "--threads", "0"], "--threads")):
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
