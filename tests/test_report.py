import pytest
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_duq.cli import main
from torchrl_duq.envs import make_env
from torchrl_duq.report import collect_runs, moving_average, table1, write_report
from torchrl_duq.train import RunFiles, TrainConfig, train


def fake_run(root, env, algo, duq, seed, scores, finished=True):
    cfg = TrainConfig(algo=algo, dataset=f"{env}-medium", duq=duq, seed=seed, out_dir=str(root)).validate()
    files = RunFiles(cfg.run_dir())
    files.write_json(files.config, {**cfg.to_dict(), "dataset_size": 1000})
    files.write_evals([{"step": 10 * (i + 1), "epoch": float(i + 1), "score_mean": s} for i, s in enumerate(scores)])
    if finished:
        files.write_json(files.result, {"final_score": scores[-1], "steps": 10 * len(scores)})


def test_table_and_curves_from_run_files(tmp_path):
    fake_run(tmp_path, "hopper", "cql", False, 0, [1, 2, 10.0])
    fake_run(tmp_path, "hopper", "cql", False, 1, [1, 2, 20.0])
    fake_run(tmp_path, "hopper", "cql", True, 0, [1, 2, 30.0])
    fake_run(tmp_path, "walker2d", "bcq", True, 0, [5, 6, 7.0])
    fake_run(tmp_path, "walker2d", "bcq", True, 1, [5, 6], finished=False)
    runs = collect_runs(tmp_path)
    assert len(runs) == 5
    table = table1(runs)
    lines = table.splitlines()
    assert lines[0] == "| Algorithm | Reward | hopper-medium | walker2d-medium |"
    assert "| CQL | original | 15.00 ± 5.00 (n=2) | – |" in lines
    assert "| CQL | DUQ | **30.00 ± 0.00 (n=1)** | – |" in lines
    # The unfinished seed is left out of the table.
    assert "| BCQ | DUQ | – | 7.00 ± 0.00 (n=1) |" in lines
    report = write_report(tmp_path, tmp_path / "out", window=2)
    assert [p.name for p in report["plots"]] == ["curves_hopper.png", "curves_walker2d.png"]
    assert all(p.stat().st_size > 10_000 for p in report["plots"])
    assert (tmp_path / "out" / "table1.md").read_text() == table


def test_moving_average_window_one_is_identity():
    assert moving_average([3.0, 1.0], 1).tolist() == [3.0, 1.0]


def test_empty_runs_dir(tmp_path):
    with pytest.raises(FileNotFoundError, match="No run directories"):
        write_report(tmp_path, tmp_path / "out")


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_report_command_on_real_runs(tmp_path, capsys):
    data = make_env("hopper", seed=0).rollout(200, break_when_any_done=False)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200))
    rb.extend(data)
    for algo in ("td3bc", "bcq"):
        for seed in (0, 1):
            cfg = TrainConfig(
                algo=algo, dataset="hopper-random", seed=seed, steps=20, batch_size=16, hidden=(16,),
                vae_hidden=(16,), eval_interval=10, eval_episodes=1, eval_max_steps=10,
                out_dir=str(tmp_path / "runs"), progress=False,
            )
            train(cfg, rb)
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "report")]) == 0
    out = capsys.readouterr().out
    assert "| TD3+BC | original |" in out and "(n=2)" in out
    assert (tmp_path / "report" / "curves_hopper.png").exists()
