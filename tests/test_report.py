import json
from pathlib import Path

import pytest
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_duq.cli import main
from torchrl_duq.envs import make_env
from torchrl_duq.report import PAPER_TABLE1, TABLE1_CAPTION, collect_runs, grid_status, moving_average, paper_table1, table1, write_report
from torchrl_duq.train import RunFiles, TrainConfig, train


def fake_run(root, env, algo, duq, seed, scores, finished=True, speeds=None, kept=None, n_iter=None, solver=None, **fields):
    fields.setdefault("steps", 10 * len(scores))  # a finished run's budget, as the loop records it
    cfg = TrainConfig(algo=algo, dataset=f"{env}-medium", duq=duq, seed=seed, out_dir=str(root), **fields).validate()
    files = RunFiles(cfg.run_dir())
    files.write_json(files.config, {**cfg.to_dict(), "dataset_size": 1000,
                                    "dataset_metadata": {"normalized_score": {"hopper": 40.0, "walker2d": 60.0}[env]}})
    rows = [{"step": 10 * (i + 1), "epoch": float(i + 1), "score_mean": s} for i, s in enumerate(scores)]
    for row, speed in zip(rows, speeds or ()):
        row["updates_per_s"] = speed
    files.write_evals(rows)
    if finished:
        duq_fit = {k: v for k, v in (("state_weight_mean", kept), ("n_iter", n_iter), ("solver", solver)) if v is not None} or None
        files.write_json(files.result, {"final_score": scores[-1], "steps": 10 * len(scores), "duq_fit": duq_fit})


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
    assert "| CQL | DUQ | **30.00 (n=1)** | – |" in lines
    # The unfinished seed is left out of the table.
    assert "| BCQ | DUQ | – | 7.00 (n=1) |" in lines
    report = write_report(tmp_path, tmp_path / "out", window=2)
    assert [p.name for p in report["plots"]] == ["curves_hopper.png", "curves_walker2d.png"]
    assert all(p.stat().st_size > 10_000 for p in report["plots"])
    written = (tmp_path / "out" / "table1.md").read_text()
    assert written == TABLE1_CAPTION + table and "ddof = 0" in written


def test_a_grid_file_that_cannot_be_read_fails_the_report_before_any_file_is_replaced(tmp_path):
    # the table and curves were written, then the page failed on the grid: a published table
    # beside the old page
    fake_run(tmp_path / "runs", "hopper", "cql", False, 0, [1, 2, 10.0])
    out = tmp_path / "out"
    write_report(tmp_path / "runs", out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    fake_run(tmp_path / "runs", "hopper", "cql", False, 1, [1, 2, 30.0])
    (tmp_path / "bad.yaml").write_text("grid: [1, 2\n")
    for grid in (tmp_path / "missing.yaml", tmp_path / "bad.yaml"):
        with pytest.raises((FileNotFoundError, ValueError)):
            write_report(tmp_path / "runs", out, grids=[grid])
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    with pytest.raises(FileNotFoundError):
        write_report(tmp_path / "runs", tmp_path / "fresh", grids=[tmp_path / "missing.yaml"])
    assert not (tmp_path / "fresh").exists()



def test_a_report_stopped_while_it_writes_leaves_each_file_whole(tmp_path, monkeypatch):
    # the page was written in place: a report killed midway left half a README.md
    fake_run(tmp_path / "runs", "hopper", "cql", False, 0, [1, 2, 10.0])
    out = tmp_path / "out"
    write_report(tmp_path / "runs", out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    fake_run(tmp_path / "runs", "hopper", "cql", False, 1, [1, 2, 30.0])
    write_text = Path.write_text

    def cut(self, text, *args, **kwargs):
        if "README.md" in self.name:  # the page, written in place or aside
            write_text(self, text[: len(text) // 2])
            raise KeyboardInterrupt
        return write_text(self, text, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", cut)
    with pytest.raises(KeyboardInterrupt):
        write_report(tmp_path / "runs", out)
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    # the table and curves before it are the new ones, whole; the page is the old one; no part file
    assert sorted(after) == sorted(before) and after["README.md"] == before["README.md"]
    assert after["table1.md"] != before["table1.md"] and "(n=2)" in after["table1.md"].decode()


def test_only_a_runs_last_result_at_the_grids_budget_counts(tmp_path):
    from torchrl_duq.report import collect_grid_runs

    fake_run(tmp_path, "hopper", "cql", False, 0, [1.0, 2.0], steps=20)
    # extended to 40 steps and stopped at 30: its old result at 20 is not its final score
    fake_run(tmp_path, "hopper", "cql", False, 1, [1.0, 2.0], steps=20)
    RunFiles(tmp_path / "hopper" / "cql-original" / "seed1").write_evals(
        [{"step": 10 * (i + 1), "epoch": float(i + 1), "score_mean": 1.0 + i} for i in range(3)]
    )
    runs = {run["dir"].name: run["result"] for run in collect_runs(tmp_path)}
    assert runs["seed0"]["final_score"] == 2.0 and runs["seed1"] is None
    # a grid of 40 steps: a result at 20 is progress, not a finished run
    grid = tmp_path / "grid.yaml"
    grid.write_text(f"out_dir: {tmp_path}\nbase: {{steps: 40}}\ngrid:\n  algo: [cql]\n  seed: [0, 1]\n")
    assert [run["result"] for run in collect_grid_runs(grid)] == [None, None]


def test_a_cell_of_mixed_settings_is_flagged(tmp_path):
    fake_run(tmp_path / "a", "hopper", "cql", True, 0, [1.0, 2.0], steps=20, n_clusters=256)
    fake_run(tmp_path / "b", "hopper", "cql", True, 1, [1.0, 4.0], steps=20, n_clusters=1024)
    fake_run(tmp_path / "a", "hopper", "cql", False, 0, [1.0, 2.0], steps=20, n_clusters=256)
    fake_run(tmp_path / "b", "hopper", "cql", False, 1, [3.0], steps=10, n_clusters=1024)
    table = table1(collect_runs(tmp_path))
    assert "| CQL | DUQ | **3.00 ± 1.00 (n=2)** |" in table.splitlines()
    # the original reward's n_clusters is not a setting of its runs; their steps are
    assert table.endswith(
        "\nWarning: the seeds of CQL DUQ on hopper differ in n_clusters 1024 / 256.\n"
        "\nWarning: the seeds of CQL original on hopper differ in steps 10 / 20.\n"
        # and DUQ - original compares those budgets
        "\nWarning: CQL on hopper compares rewards trained for different budgets (original 10 steps of 256 / "
        "20 steps of 256; DUQ 20 steps of 256).\n"
    )


def test_duq_weighing_the_current_state_gets_its_own_rows(tmp_path):
    from torchrl_duq.report import kept_share_table

    fake_run(tmp_path / "a", "hopper", "td3bc", False, 0, [10.0], steps=10)
    fake_run(tmp_path / "a", "hopper", "td3bc", True, 0, [20.0], steps=10, kept=0.5)
    fake_run(tmp_path / "b", "hopper", "td3bc", True, 0, [30.0], steps=10, kept=0.25, weight_on="current")
    fake_run(tmp_path / "b", "hopper", "td3bc", True, 1, [34.0], steps=10, kept=0.75, weight_on="current")
    fake_run(tmp_path / "a", "walker2d", "cql", True, 0, [5.0], steps=10)
    runs = collect_runs(tmp_path)
    table = table1(runs)
    lines = table.splitlines()
    # W(s) runs are not pooled into the DUQ cell (which warned of mixed weight_on before): a row of
    # their own, for the algorithm that has them, and the best of the three rewards in bold
    assert "| TD3+BC | original | 10.00 (n=1) | – |" in lines
    assert "| TD3+BC | DUQ | 20.00 (n=1) | – |" in lines
    assert "| TD3+BC | DUQ W(s) | **32.00 ± 2.00 (n=2)** | – |" in lines
    assert [line for line in lines if line.startswith("| CQL")] == ["| CQL | original | – | – |", "| CQL | DUQ | – | 5.00 (n=1) |"]
    assert "Warning" not in table and "DUQ W(s): DUQ weighing each transition by its state s" in table
    assert kept_share_table(runs).splitlines()[2:] == ["| TD3+BC | 0.500 (n=1) |", "| TD3+BC W(s) | 0.500 (n=2) |"]


def test_duq_at_the_original_rewards_scale_gets_its_own_rows(tmp_path):
    from torchrl_duq.report import kept_share_table

    for seed, score in enumerate([10.0, 14.0]):
        fake_run(tmp_path, "hopper", "iql", False, seed, [score], steps=10)
        fake_run(tmp_path, "hopper", "iql", True, seed, [score + 20.0], steps=10, kept=0.5)
        fake_run(tmp_path, "hopper", "iql", True, seed, [score + 2.0], steps=10, kept=0.5, reward_scale_on="original")
    assert {p.name for p in (tmp_path / "hopper").iterdir()} == {"iql-original", "iql-duq", "iql-duq-scale-original"}
    page = write_report(tmp_path, tmp_path / "out")["readme_path"].read_text()
    lines = page.splitlines()
    # not pooled into the DUQ cell: a row of its own, named and explained under the table
    assert "| IQL | DUQ | **32.00 ± 2.00 (n=2)** |" in lines
    assert "| IQL | DUQ, original's scale | 14.00 ± 2.00 (n=2) |" in lines
    assert any(line.startswith("DUQ, original's scale: DUQ with the reward scale fitted on the original reward") for line in lines)
    assert "| IQL (original's scale) | +2.00 (within seed SDs, 5.66) / – |" in lines
    # a variant of DUQ is read against DUQ too: 14 against 32
    assert ("- DUQ, original's scale − original: IQL on hopper +2.00 (n=2 / 2, within the seeds' spread); -18.00 "
            "from DUQ's own row (DUQ − original +20.00, n=2 / 2, beyond the seeds' spread).") in lines
    assert kept_share_table(collect_runs(tmp_path)).splitlines()[2:] == ["| IQL | 0.500 (n=2) |", "| IQL (original's scale) | 0.500 (n=2) |"]


def test_a_cell_whose_seeds_recorded_other_algorithm_settings_is_flagged(tmp_path):
    import json

    for seed, samples in ((0, 100), (1, 10), (2, None)):  # seed 2: a run from before the record
        fake_run(tmp_path, "hopper", "bcq", False, seed, [1.0], steps=10)
        path = tmp_path / "hopper" / "bcq-original" / f"seed{seed}" / "config.json"
        cfg = json.loads(path.read_text())
        if samples is not None:
            cfg["loss_settings"] = {"num_samples": samples}
        path.write_text(json.dumps(cfg))
    assert table1(collect_runs(tmp_path)).endswith(
        '\nWarning: the seeds of BCQ original on hopper differ in loss_settings {"num_samples": 100} / {"num_samples": 10}.\n'
    )


def test_runs_finished_under_other_algorithm_settings_are_left_out(tmp_path, monkeypatch):
    import json

    from torchrl_duq.train.factories import settings_for

    monkeypatch.chdir(tmp_path)
    now = settings_for(TrainConfig(algo="td3bc"))
    for seed, score, settings in ((0, 10.0, now), (1, 30.0, {**now, "alpha": 5.0}), (2, 20.0, None)):
        fake_run("runs", "hopper", "td3bc", False, seed, [1.0, score], steps=20)
        path = Path("runs/hopper/td3bc-original") / f"seed{seed}" / "config.json"
        cfg = json.loads(path.read_text())
        if settings is not None:  # seed 2: a run from before settings were recorded, kept
            cfg["loss_settings"] = settings
        path.write_text(json.dumps(cfg))
    grid = Path("grid.yaml")
    grid.write_text("out_dir: runs\nbase: {steps: 20, dataset: hopper-medium, algo: td3bc}\ngrid:\n  seed: [0, 1, 2]\n")
    status = grid_status(grid)
    assert (status["finished"], status["not_started"], status["steps_left"]) == (2, 1, {"td3bc": 20})
    assert status["stale"] == [("runs/hopper/td3bc-original/seed1", "alpha 5.0 (now 2.5)")]
    report = write_report("runs", "out", grids=[grid])
    assert "| TD3+BC | original | 15.00 ± 5.00 (n=2) |" in report["table"]  # seeds 0 and 2, not seed 1's 30
    page = Path("out/README.md").read_text()
    assert "Left out of every table" in page and "- `runs/hopper/td3bc-original/seed1`: alpha 5.0 (now 2.5)" in page
    assert "| `grid.yaml` | 3 | 2 | 0 | 1 |" in page
    # an archive of runs made under older defaults: every run counts
    archive = write_report("runs", "archive", any_settings=True)
    assert "| TD3+BC | original | 20.00 ± 8.16 (n=3) |" in archive["table"]
    assert "Left out" not in Path("archive/README.md").read_text()


def test_moving_average_window_one_is_identity():
    assert moving_average([3.0, 1.0], 1).tolist() == [3.0, 1.0]


def test_empty_runs_dir(tmp_path):
    with pytest.raises(FileNotFoundError, match=rf"No run directories \(config.json \+ evals.jsonl\) under {tmp_path};"):
        write_report(tmp_path, tmp_path / "out")
    with pytest.raises(FileNotFoundError, match=r"No run directories .* at .*typo: there is no such folder \(check the path\)"):
        write_report(tmp_path / "typo", tmp_path / "out")
    assert not (tmp_path / "out").exists()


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
    # both seeds in each algorithm's hopper cell: the mean and SD (ddof=0) of their result.json scores
    for algo, name in (("td3bc", "TD3+BC"), ("bcq", "BCQ")):
        scores = [
            json.loads((tmp_path / "runs" / "hopper" / f"{algo}-original" / f"seed{seed}" / "result.json").read_text())["final_score"]
            for seed in (0, 1)
        ]
        mean, sd = sum(scores) / 2, abs(scores[0] - scores[1]) / 2
        assert f"| {name} | original | {mean:.2f} ± {sd:.2f} (n=2) |" in out, out
    assert (tmp_path / "report" / "curves_hopper.png").exists()


def test_results_page_from_hand_built_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for seed, (orig, duq) in enumerate([(10.0, 40.0), (20.0, 44.0)]):
        fake_run("runs", "hopper", "cql", False, seed, [1.0, orig], steps=20, speeds=[1.0, 2.0])
        fake_run("runs", "hopper", "cql", True, seed, [1.0, duq], steps=20, speeds=[3.0, 4.0], kept=0.5 + seed / 10)
    for seed, (orig, duq) in enumerate([(50.0, 49.0), (50.0, 51.0)]):
        fake_run("runs", "walker2d", "bcq", False, seed, [orig], steps=10)
        fake_run("runs", "walker2d", "bcq", True, seed, [duq], steps=10)
    fake_run("runs", "hopper", "cql", True, 2, [3.0], finished=False, steps=20)
    # seed 2 of the original reward trains again without its checkpoint, not yet at its first evaluation
    fake_run("runs", "hopper", "cql", False, 2, [2.0, 5.0], finished=False, steps=20)
    restart = RunFiles("runs/hopper/cql-original/seed2")
    restart.write_evals(restart.read_evals(), restart.previous)
    restart.write_evals([])
    for k, value, kept in ((256, 30.0, 0.75), (1024, 35.0, None)):
        fake_run(f"sweep/k{k}", "hopper", "cql", True, 0, [value], steps=10, n_clusters=k, kept=kept)
    grid = tmp_path / "grid.yaml"
    grid.write_text("out_dir: runs\nbase: {steps: 20}\ngrid:\n  dataset: [hopper-medium]\n  algo: [cql]\n"
                    "  duq: [false, true]\n  seed: [0, 1, 2]\n")
    status = grid_status(grid)
    assert (status["runs"], status["finished"], status["not_started"]) == (6, 4, 0)
    assert status["in_progress"] == [("runs/hopper/cql-original/seed2", 0, 20), ("runs/hopper/cql-duq/seed2", 10, 20)]
    assert status["restarted"] == {"runs/hopper/cql-original/seed2": (2, 20)}
    # seed 2 of DUQ is at step 10 of 20, seed 2 of the original reward starts again from 0.
    assert status["steps_left"] == {"cql": 10 + 20}

    report = write_report("runs", "out", sweep_dir="sweep", grids=[grid], command="torchrl-duq report runs")
    page = report["readme_path"].read_text()
    lines = page.splitlines()
    assert lines[2] == ("Generated by `torchrl-duq report runs` from the run files (11 runs, 10 finished). "
                        "Do not edit by hand: rerun the command.")
    assert f"| `{grid}` | 6 | 4 | 2 | 0 |" in lines
    assert "- `runs/hopper/cql-duq/seed2`: 10 / 20" in lines
    assert ("- `runs/hopper/cql-original/seed2`: 0 / 20 (training again from step 0 without its checkpoint: "
            "the earlier training's 2 evaluations, to step 20, wait in `evals.previous.jsonl`)") in lines
    # Budget: epochs = steps * batch / dataset size = 20 * 256 / 1000
    # updates/s: the median of 1, 2, 3, 4 (twice each) = 2.5; the sweep's CQL runs recorded none.
    assert "| CQL | 7 | 10, 20 | 256 | 2.56, 5.12 | 400 | every 10000 steps, 10 episodes | 2.5 |" in lines
    assert "| BCQ | 4 | 10 | 256 | 2.56 | 400 | every 10000 steps, 10 episodes | – |" in lines
    # 30 steps at 2.5 updates/s = 12 s = 0.0 CPU-hours.
    assert any(line.startswith(f"- `{grid}` plans: 6 CQL runs of 20 steps") and line.endswith(
        "Left to run: CQL 30 steps ≈ 0.0 CPU-hours of updates at 2.50 updates/s.") for line in lines)
    assert "| CQL | DUQ | **42.00 ± 2.00 (n=2)** | – |" in lines
    assert "| BCQ | original | – | 50.00 ± 0.00 (n=2) |" in lines
    # DUQ - original next to the paper's: 42 - 15 = +27 beyond 2.83 + 7.07 (ddof = 1); 0 within 1.41 + 0.
    paper_hopper = PAPER_TABLE1["cql", "DUQ"]["hopper"][0] - PAPER_TABLE1["cql", "original"]["hopper"][0]
    assert f"| CQL | +27.00 (beyond seed SDs, 9.90) / {paper_hopper:+.2f} | – / +5.62 |" in lines
    assert "| BCQ | – / -44.23 | +0.00 (within seed SDs, 1.41) / +2.62 |" in lines
    # The settings sweep: one row per cluster count.
    assert "| 256 | 30.00 (n=1) |" in lines and "| 1024 | 35.00 (n=1) |" in lines
    # The reward DUQ keeps: CQL on hopper, seeds at 0.5 and 0.6 (BCQ's runs recorded no fit);
    # in the sweep, only the 256-cluster run recorded one.
    kept = page[page.index("## How much reward DUQ keeps"):page.index("## DUQ settings")].splitlines()
    assert "| Algorithm | hopper |" in kept and "| CQL | 0.550 (n=2) |" in kept
    assert "| 256 | 0.750 (n=1) |" in lines and "| 1024 | – |" in lines
    reading = page[page.index("## Reading"):]
    assert f"`{grid}` is not complete: 4 of 6 runs finished, 2 in progress, 0 not started." in reading
    assert "DUQ scores higher than the original reward in 1 of 2 cells" in reading
    assert ("exceeds the sum of the two cells' sample SDs (ddof = 1, cells of 2 or more seeds each) in 1 of those "
            "and, the other way, DUQ is clearly lower in 0. With 2-3 seeds this is a screen, not a significance "
            "test.") in reading
    assert "DUQ helps beyond the seeds' spread: CQL on hopper (+27.0)." in reading
    # CQL on hopper is beyond the spread (+27 against the paper's -0.18); BCQ on walker2d within it
    # (+0.00, not the paper's sign +2.62)
    assert ("- Against the paper: where our difference is beyond the seeds' spread, its sign agrees with the "
            "paper's in 0 of 1 comparable cells; in the other 1 (one seed, or within the spread) the signs "
            "agree in 0, which the seeds cannot yet tell from chance.") in reading
    assert "The paper reports DUQ higher in 9 of its 12 cells" in reading
    assert "our runs train for 1/156 to 1/78 of the paper's epochs" in reading  # 400 / 2.56, 400 / 5.12
    # 3 + 2 DUQ runs of Table 1 and the sweep's 2, all weighed by s' (the default)
    assert "- Which state's weight: all 7 DUQ runs weigh a transition by its next state s' (the paper's Eq. 7). " in reading
    # (the solvers of finished runs: the DUQ run in progress has recorded no fit yet)
    # no fit recorded its solver: nothing said of ours, the paper's quoted
    assert ("- Clusters, by the solver each finished DUQ run's fit recorded: not recorded 6. The paper applied \"k-means "
            "or mini-batch k-means, depending on the dataset size, implemented in scikit-learn\" (its Section 4.4), "
            "and does not say which its 1M-state datasets got.") in reading
    # Each algorithm's best cell against the dataset's own score: 42 / 40, 50 / 60.
    assert ("- CQL's best cell scores 42.00 (hopper, DUQ, n=2), 105% of that dataset's own score (40.0); "
            "its 2 cells range from 15.00 to 42.00.") in reading
    assert "- BCQ's best cell scores 50.00 (walker2d, " in reading  # a tie of the two rewards
    assert "83% of that dataset's own score (60.0); its 2 cells range from 50.00 to 50.00." in reading
    # The sweep's best and worst setting beside the original reward (CQL on hopper: 15).
    assert ("- Settings sweep (CQL on hopper, 2 settings with finished runs): best 35.00 (1024 clusters, "
            "range [-10, 25]), worst 30.00 (256 clusters, range [-10, 25]); the original reward 15.00 "
            "(best − original +20.00, one seed; the best of 2 settings, picked after the fact, so biased upward); "
            "the best is 88% of the dataset's own score (40.0).") in reading
    assert ("- DUQ keeps 75.0% of the dataset's reward (where reward and weight are uncorrelated across states) "
            "with 256 clusters, range [-10, 25] "
            "(the only setting whose runs recorded their fit).") in reading
    assert "![hopper](curves_hopper.png)" in lines and (tmp_path / "out" / "curves_hopper.png").exists()


def test_paper_table_is_the_papers():
    lines = paper_table1().splitlines()
    assert lines[0] == "| Algorithm | Reward | hopper-medium | halfcheetah-medium | walker2d-medium | ant-medium |"
    # every cell of the paper's Table 1 (its text: "CQL original 79.84 \\pm 4.98 24.38 \\pm 1.69 ...")
    assert lines[2:] == [
        "| CQL | original | **79.84 ± 4.98** | 24.38 ± 1.69 | 75.73 ± 0.92 | 4.77 ± 0.16 |",
        "| CQL | DUQ | 30.01 ± 0.03 | **40.21 ± 5.42** | **81.35 ± 0.26** | **18.33 ± 3.25** |",
        "| BCQ | original | **74.48 ± 2.95** | 41.09 ± 0.07 | 69.55 ± 2.90 | 75.99 ± 3.46 |",
        "| BCQ | DUQ | 30.25 ± 0.05 | **43.29 ± 0.02** | **72.17 ± 1.70** | **90.35 ± 0.43** |",
        "| SAC | original | 0.71 ± 0.04 | 10.96 ± 3.03 | **1.89 ± 1.61** | -46.72 ± 0.17 |",
        "| SAC | DUQ | **0.75 ± 0.02** | **41.63 ± 1.64** | 1.61 ± 1.42 | **-46.62 ± 0.13** |",
    ]


def test_work_left_in_cpu_hours():
    from torchrl_duq.report import _work_left

    status = {"steps_left": {"sac": 36_000, "cql": 90_000}}
    # 36,000 steps at 10 updates/s = 3,600 s = 1 hour; CQL has no run yet.
    assert _work_left(status, {"sac": 10.0}) == (
        "CQL 90,000 steps (no speed measured yet); SAC 36,000 steps ≈ 1.0 CPU-hours of updates at 10.0 updates/s"
    )
    assert _work_left({"steps_left": {}}, {"sac": 10.0}) == "nothing"


def test_sweep_reading_ranges_the_kept_share():
    from torchrl_duq.report import _sweep_reading

    def run(k, score, kept):
        cfg = {"algo": "sac", "env": "halfcheetah", "duq": True, "n_clusters": k, "sigmoid_range": [-25.0, 10.0]}
        return {"config": cfg, "result": {"final_score": score, "duq_fit": {"state_weight_mean": kept}}}

    lines = _sweep_reading([run(256, 4.0, 0.6), run(256, 6.0, 0.8), run(4096, 1.0, 0.05)], {})
    assert lines == [
        "- Settings sweep (SAC on halfcheetah, 2 settings with finished runs): best 5.00 (256 clusters, "
        "range [-25, 10]), worst 1.00 (4096 clusters, range [-25, 10]).",
        "- DUQ keeps from 5.0% (4096 clusters, range [-25, 10]) to 70.0% (256 clusters, range [-25, 10]) "
        "of the dataset's reward across those settings (where reward and weight are uncorrelated across states).",
    ]
    # beside the original reward: 5.0 +- 1.0 against 0.1 +- 0.1 is beyond the seeds' spread
    with_base = _sweep_reading([run(256, 4.0, 0.6), run(256, 6.0, 0.8)], {("sac", "original", "halfcheetah"): [0.0, 0.2]})
    assert with_base[0] == ("- Settings sweep (SAC on halfcheetah, 1 setting with finished runs): 5.00 (256 clusters, "
                            "range [-25, 10]); the original reward 0.10 (DUQ − original +4.90, beyond seed SDs).")
    assert _sweep_reading([], {}) == []


def test_sweep_given_as_a_grid_shares_table1_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # Table 1's DUQ runs use 1024 clusters; the sweep's 1024 setting points at them.
    fake_run("runs", "hopper", "cql", True, 0, [1.0, 20.0], steps=20, n_clusters=1024, n_iter=40,
             solver={"backend": "torch", "algorithm": "lloyd", "kmeans_kwargs": {}})
    fake_run("runs", "hopper", "cql", False, 0, [1.0, 5.0], steps=20)
    fake_run("sweep/k256", "hopper", "cql", True, 0, [1.0, 8.0], steps=20, n_clusters=256, n_iter=33,
             solver={"backend": "sklearn", "algorithm": "lloyd", "kmeans_kwargs": {"n_init": 3}})
    fake_run("sweep/k64", "hopper", "cql", True, 0, [1.0], steps=10, n_clusters=64)  # not in the grid
    grid = tmp_path / "sweep.yaml"
    grid.write_text(
        "base: {dataset: hopper-medium, algo: cql, duq: true, steps: 20}\n"
        "grid: {n_clusters: [256, 1024], seed: [0]}\n"
        "overrides:\n"
        "  - {match: {n_clusters: 256}, set: {out_dir: sweep/k256}}\n"
        "  - {match: {n_clusters: 1024}, set: {out_dir: runs}}\n"
    )
    page = write_report("runs", "out", sweep_dir=str(grid))["readme_path"].read_text()
    lines = page.splitlines()
    assert "| 256 | 8.00 (n=1) |" in lines and "| 1024 | 20.00 (n=1) |" in lines
    assert not any(line.startswith("| 64 |") for line in lines)
    assert "The original reward (whether on the same file is not recorded): 5.00 (n=1)." in lines
    # The 1024 setting's run is Table 1's: counted once in the header, the budget and the reading.
    assert "from the run files (3 runs, 3 finished)" in lines[2]
    assert any(line.startswith("| CQL | 3 | 20 |") for line in lines)
    assert "- Which state's weight: all 2 DUQ runs weigh" in page
    assert ("- Clusters, by the solver each finished DUQ run's fit recorded: sklearn lloyd (n_init=3) 1, torch lloyd 1; "
            "the fits that recorded their iterations ran 33, 40. The torch Lloyd fits started from k-means++") in page
    # A folder still works, and reads every run under it.
    page = write_report("runs", "out", sweep_dir="sweep")["readme_path"].read_text()
    assert "| 64 | 1.00 (n=1) |" in page.splitlines() and "| 1024 |" not in page


def test_two_sweeps_get_a_section_and_a_reading_each(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fake_run("runs", "hopper", "cql", False, 0, [5.0], steps=10)
    for k, value in ((256, 30.0), (1024, 35.0)):
        fake_run(f"cql/k{k}", "hopper", "cql", True, 0, [value], steps=10, n_clusters=k)
    fake_run("bcq/k256", "walker2d", "bcq", True, 0, [50.0], steps=10, n_clusters=256)
    fake_run("bcq/k256", "walker2d", "bcq", True, 1, [54.0], steps=10, n_clusters=256)
    page = write_report("runs", "out", sweep_dir=["cql", "bcq"])["readme_path"].read_text()
    cql = page[page.index("## DUQ settings: CQL on hopper"):page.index("## DUQ settings: BCQ on walker2d")]
    assert "| 256 | 30.00 (n=1) |" in cql.splitlines() and "| 1024 | 35.00 (n=1) |" in cql.splitlines()
    assert "The original reward (whether on the same file is not recorded): 5.00 (n=1)." in cql.splitlines()
    bcq = page[page.index("## DUQ settings: BCQ on walker2d"):page.index("## Reading")]
    assert "| 256 | 52.00 ± 2.00 (n=2) |" in bcq.splitlines() and "1024" not in bcq
    assert "Warning: the sweep" not in page  # each sweep is one algorithm on one environment
    assert "from the run files (5 runs, 5 finished)" in page.splitlines()[2]
    reading = page[page.index("## Reading"):]
    # Table 1 holds a single cell, so no range of cells: 5 / 40
    assert "- CQL's only cell scores 5.00 (hopper, original, n=1), 12% of that dataset's own score (40.0).\n" in reading
    assert ("- Settings sweep (CQL on hopper, 2 settings with finished runs): best 35.00 (1024 clusters, "
            "range [-10, 25]), worst 30.00 (256 clusters, range [-10, 25]); the original reward 5.00") in reading
    assert ("- Settings sweep (BCQ on walker2d, 1 setting with finished runs): 52.00 (256 clusters, "
            "range [-10, 25]); that is 87% of the dataset's own score (60.0).") in reading
    # `--sweep` repeats on the command line, in the order given
    from torchrl_duq.cli import main

    command = "torchrl-duq report runs --sweep cql --sweep bcq --out cli"
    assert main(command.split()[1:]) == 0
    cli_page = (tmp_path / "cli" / "README.md").read_text()
    assert f"Generated by `{command}`" in cli_page
    assert cli_page == write_report("runs", "out", sweep_dir=["cql", "bcq"], command=command)["readme_path"].read_text()


def test_sweep_mixing_algorithms_environments_or_weighted_states_is_flagged(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fake_run("sweep/a", "hopper", "cql", True, 0, [10.0], steps=10)
    fake_run("sweep/b", "walker2d", "cql", True, 0, [50.0], steps=10)
    fake_run("sweep/c", "hopper", "cql", True, 1, [30.0], steps=10, weight_on="current")
    page = write_report("sweep", "out", sweep_dir="sweep")["readme_path"].read_text()
    assert ("Warning: the sweep's DUQ runs mix CQL on hopper (weight on current), CQL on hopper (weight on next), "
            "CQL on walker2d (weight on next); each cell above pools them by clusters and range.") in page
    fake_run("alone", "hopper", "cql", True, 0, [10.0], steps=10)
    page = write_report("sweep", "out", sweep_dir="alone")["readme_path"].read_text()
    assert "Warning: the sweep" not in page


def _on_file(run_dir, mean):
    files = RunFiles(run_dir)
    config = json.loads(files.config.read_text())
    config["dataset_metadata"]["return_mean"] = mean
    files.write_json(files.config, config)


def test_sweep_setting_whose_seeds_trained_on_other_files_is_flagged(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fake_run("runs", "hopper", "iql", False, 0, [20.0], steps=10)
    _on_file("runs/hopper/iql-original/seed0", 1152.2836086)
    for seed, mean in ((0, 1152.2836037), (1, 1152.2836087), (2, 1152.2836087)):
        fake_run("sweep/k256", "hopper", "iql", True, seed, [30.0 + seed], steps=10, n_clusters=256)
        _on_file(f"sweep/k256/hopper/iql-duq/seed{seed}", mean)
    for seed in (0, 1):  # two seeds on one file: nothing to flag
        fake_run("sweep/k1024", "hopper", "iql", True, seed, [40.0], steps=10, n_clusters=1024)
        _on_file(f"sweep/k1024/hopper/iql-duq/seed{seed}", 1152.2836087)
    page = write_report("runs", "out", sweep_dir="sweep")["readme_path"].read_text()
    section = page[page.index("## DUQ settings: IQL on hopper"):page.index("## Reading")]
    # One line for the 256 setting. Its two files differ at the 5th decimal, but Table 1's file differs
    # from one of them at the 7th: the page prints every file with 7, as its Datasets table does.
    assert ("Warning: the seeds of the setting 256 clusters, range [-10, 25] differ in dataset file "
            "return mean 1152.2836037 / return mean 1152.2836087.") in section.splitlines()
    assert "setting 1024" not in section
    datasets = page[page.index("## Datasets"):page.index("## Table 1")]
    assert [m in datasets for m in ("| 1152.2836037 |", "| 1152.2836086 |", "| 1152.2836087 |")] == [True] * 3


def test_sweeps_missing_repeated_or_unfinished(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fake_run("runs", "hopper", "cql", False, 0, [5.0], steps=10)
    fake_run("sweep/k256", "hopper", "cql", True, 0, [30.0], steps=10, n_clusters=256)
    with pytest.raises(FileNotFoundError, match="--sweep swep: no such grid file or run folder"):
        write_report("runs", "out", sweep_dir=["sweep", "swep"])
    assert not (tmp_path / "out").exists()  # refused before anything is written
    # the same sweep twice (once as ./sweep) is one section
    page = write_report("runs", "out", sweep_dir=["sweep", "./sweep"])["readme_path"].read_text()
    assert page.count("## DUQ settings: CQL on hopper") == 1 and page.count("- Settings sweep (CQL") == 1
    # a sweep whose runs have not finished yet says so instead of an empty table
    fake_run("later", "walker2d", "bcq", True, 0, [1.0], finished=False, steps=20)
    page = write_report("runs", "out", sweep_dir=["sweep", "later"])["readme_path"].read_text()
    later = page[page.index("## DUQ settings: BCQ on walker2d"):page.index("## Reading")]
    assert later.splitlines()[2:5] == ["Final normalised score, mean ± SD (ddof = 0) (n) over finished seeds.", "",
                                       "No finished runs yet."]
    assert "- Settings sweep (BCQ" not in page


def test_run_in_two_grids_is_listed_once_in_progress(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fake_run("runs", "hopper", "cql", True, 0, [3.0], finished=False, steps=20)
    grids = []
    for name in ("a", "b"):
        grids.append(tmp_path / f"{name}.yaml")
        grids[-1].write_text("out_dir: runs\nbase: {steps: 20}\ngrid:\n  dataset: [hopper-medium]\n  algo: [cql]\n"
                             "  duq: [true]\n  seed: [0]\n")
    lines = write_report("runs", "out", grids=grids)["readme_path"].read_text().splitlines()
    assert lines.count("- `runs/hopper/cql-duq/seed0`: 10 / 20") == 1
    assert f"| `{grids[1]}` | 1 | 0 | 1 | 0 |" in lines


def test_reading_reports_how_restarted_runs_reproduced(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fake_run("runs", "hopper", "cql", False, 0, [1.0, 2.0], steps=20)
    fake_run("runs", "hopper", "cql", True, 0, [1.0, 3.0], steps=20)
    page = write_report("runs", "out")["readme_path"].read_text()
    assert "- Restarts:" not in page
    for dir_, reproduced in (("runs/hopper/cql-original/seed0", 2), ("runs/hopper/cql-duq/seed0", 1)):
        files = RunFiles(dir_)
        files.write_json(files.result, {**files.read_result(), "previous_evals": {"rows": 2, "reproduced": reproduced}})
    page = write_report("runs", "out")["readme_path"].read_text()
    assert ("- Restarts: 2 finished runs trained again from step 0 after losing their checkpoints "
            "(`runs/hopper/cql-duq/seed0`, `runs/hopper/cql-original/seed0`); 3 of the earlier training's 4 "
            "evaluations came out identical (every return and loss): the rest differ: see each run's "
            "`evals.previous.jsonl`.") in page
    # a restart on another file of the dataset is no reproduction check: it is said apart
    files = RunFiles("runs/hopper/cql-duq/seed0")
    files.write_json(files.result, {**files.read_result(), "previous_evals": {
        "rows": 2, "reproduced": 0, "other_data": {"return_mean": [1152.28, 1151.99]}}})
    page = write_report("runs", "out")["readme_path"].read_text()
    assert ("- Restarts on other data: 1 finished run trained again from step 0 on another file of its dataset "
            "than its earlier training had (see Datasets; `runs/hopper/cql-duq/seed0`); the earlier rows stay in "
            "`evals.previous.jsonl`, not compared and not scored.") in page
    assert ("- Restarts: 1 finished run trained again from step 0 after losing its checkpoint "
            "(`runs/hopper/cql-original/seed0`); 2 of the earlier training's 2 evaluations came out identical") in page


def test_curves_keep_settings_apart_and_match_seeds_by_step(tmp_path, monkeypatch):
    from torchrl_duq.report import _curve_key, _mean_curve, collect_runs, plot_curves

    monkeypatch.chdir(tmp_path)
    fake_run("runs", "hopper", "sac", True, 0, [10.0, 20.0], steps=20)
    fake_run("runs", "hopper", "sac", True, 0, [50.0, 60.0], steps=20, weight_on="current")
    fake_run("runs", "hopper", "sac", True, 1, [12.0, 22.0], steps=20)
    runs = collect_runs("runs")
    # weight_on="current" runs were drawn into the same "DUQ" curve as the others
    assert len({_curve_key(r) for r in runs}) == 2
    # seeds evaluated at other intervals meet where their steps do (rows 0..n averaged step 10 with 20)
    a, b = runs[0], dict(runs[0], evals=[{"step": 20, "epoch": 2.0, "score_mean": 40.0}])
    epochs, mean, sd = _mean_curve([a, b])
    assert epochs.tolist() == [2.0] and mean.tolist() == [(a["evals"][1]["score_mean"] + 40.0) / 2]
    import matplotlib.pyplot as plt

    drawn = []
    monkeypatch.setattr(plt.Axes, "plot", lambda self, *args, **kw: drawn.append(kw) or [])
    monkeypatch.setattr(plt.Axes, "legend", lambda self, *args, **kw: None)
    plot_curves([b], tmp_path / "out")
    assert drawn[0]["marker"] == "o"  # one evaluation: a point, where a line drew nothing
    plot_curves(runs, tmp_path / "out")
    labels = sorted((kw["label"], kw["linestyle"]) for kw in drawn[1:])
    assert labels == [
        ("SAC – DUQ W(s) [-10,25] – 1024 clusters (1 seed)", ":"),
        ("SAC – DUQ [-10,25] – 1024 clusters (2 seeds)", "-"),
    ]
    with pytest.raises(ValueError, match="window must be a positive number of evaluations, got 0"):
        write_report("runs", "report", window=0)
    assert not (tmp_path / "report").exists()


def test_curves_draw_the_moving_averages_of_the_seeds_mean_and_sd(tmp_path, monkeypatch):
    # the values drawn, by hand: seeds [10, 20, 30] and [30, 40, 70] -> mean [20, 30, 50], SD (ddof 0)
    # [10, 10, 20]; trailing averages of 2: mean [20, 25, 40], SD [10, 10, 15]
    import matplotlib.pyplot as plt

    from torchrl_duq.report import collect_runs, plot_curves

    monkeypatch.chdir(tmp_path)
    fake_run("runs", "hopper", "cql", False, 0, [10.0, 20.0, 30.0])
    fake_run("runs", "hopper", "cql", False, 1, [30.0, 40.0, 70.0])
    lines, bands = [], []
    monkeypatch.setattr(plt.Axes, "plot", lambda self, *args, **kw: lines.append(args) or [])
    monkeypatch.setattr(plt.Axes, "fill_between", lambda self, *args, **kw: bands.append(args))
    monkeypatch.setattr(plt.Axes, "legend", lambda self, *args, **kw: None)
    plot_curves(collect_runs("runs"), tmp_path / "out", window=2)
    (x, y), = lines
    assert list(x) == [1.0, 2.0, 3.0] and list(y) == [20.0, 25.0, 40.0]
    (bx, low, high), = bands
    assert list(bx) == [1.0, 2.0, 3.0] and list(low) == [10.0, 15.0, 25.0] and list(high) == [30.0, 35.0, 55.0]


def test_datasets_table_names_the_generator_and_flags_mixed_seeds(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fake_run("runs", "hopper", "cql", False, 0, [1.0, 2.0], steps=20)  # recorded no generator: v1
    fake_run("runs", "hopper", "cql", False, 1, [1.0, 4.0], steps=20)
    files = RunFiles("runs/hopper/cql-original/seed1")
    config = files.read_config()
    files.write_json(files.config, {**config, "dataset_metadata": {**config["dataset_metadata"], "generator_version": 2}})
    page = write_report("runs", "out")["readme_path"].read_text()
    lines = page.splitlines()
    assert "| hopper | – | – | – | – | 40.0 | 44.0 | v1 | not recorded | 1 |" in lines
    assert "| hopper | – | – | – | – | 40.0 | 44.0 | v2 | not recorded | 1 |" in lines
    assert "Generator v1 (datasets made before the fix)" in page
    assert ("D4RL's medium: the normalised score near which D4RL's own medium datasets sit, from the figures of this "
            "project's datasets issue (#4)") in page
    assert "Warning: the seeds of CQL original on hopper differ in dataset generator v1 / v2." in page
    assert "made more than once" not in page
    # a v1 and a v2 file made on one machine have the same returns (the fix moved 16 states, not a
    # reward): returns that differ are another machine's sample (walker2d-medium's v1 and v2 files)
    files.write_json(files.config, {**files.read_config(), "dataset_metadata": {
        **files.read_config()["dataset_metadata"], "return_mean": 1151.99}})
    page = write_report("runs", "out")["readme_path"].read_text()
    assert "hopper: made more than once from the same policy and seed, on different machines" in page
    assert "Generator v2 gave each rollout env an equal share" not in page  # no v3 file beside it
    # a v3 file draws other episodes than a v2 one on the same machine: named, not put down to the CPU
    fake_run("runs", "hopper", "cql", False, 2, [1.0, 3.0], steps=20)
    files_v3 = RunFiles("runs/hopper/cql-original/seed2")
    files_v3.write_json(files_v3.config, {**files_v3.read_config(), "dataset_metadata": {
        **files_v3.read_config()["dataset_metadata"], "generator_version": 3, "return_mean": 1160.0}})
    files.write_json(files.config, {**files.read_config(), "dataset_metadata": {
        **files.read_config()["dataset_metadata"], "return_mean": None}})
    page = write_report("runs", "out")["readme_path"].read_text()
    assert ("Generator v2 gave each rollout env an equal share of the steps and cut the episode it was running when "
            "the share ran out") in page
    assert "made more than once" not in page
    assert ("Warning: the seeds of CQL original on hopper differ in dataset generator v1 / v2 / v3; dataset file "
            "return mean 1160.00 / return mean not recorded.") in page


def test_a_dataset_made_again_on_another_machine_is_its_own_row_and_mixed_cells_are_flagged(tmp_path, monkeypatch):
    # the same policy, seed and generator made other data on another CPU (hopper-medium's 1M file:
    # return mean 1152.28 on the Intel machine of the first sessions, 1151.99 on an AMD EPYC)
    monkeypatch.chdir(tmp_path)
    base = {"name": "hopper-medium", "policy_sha256": "9bb5fa877d79cecc", "seed": 0, "size": 1000000,
            "generator_version": 2, "normalized_score": 36.0}
    machines = {0: {"return_mean": 1152.2836}, 1: {"return_mean": 1151.9918, "cpu": "AMD EPYC", "mujoco_version": "4.2.0",
                                                   "torch_version": "2.13.0+cpu", "workers": 2, "num_envs": 16}}
    for seed, (duq, made) in enumerate([(False, 0), (False, 1), (True, 1), (True, 1)]):
        fake_run("runs", "hopper", "cql", duq, seed, [1.0, 2.0 + seed], steps=20)
        files = RunFiles(f"runs/hopper/cql-{'duq' if duq else 'original'}/seed{seed}")
        files.write_json(files.config, {**files.read_config(), "dataset_metadata": {**base, **machines[made]}})
    page = write_report("runs", "out")["readme_path"].read_text()
    lines = page.splitlines()
    assert "| hopper-medium | 1000000 | 0 | 9bb5fa877d79 | 1152.28 | 36.0 | 44.0 | v2 | not recorded | 1 |" in lines
    assert ("| hopper-medium | 1000000 | 0 | 9bb5fa877d79 | 1151.99 | 36.0 | 44.0 | v2 | "
            "AMD EPYC, MuJoCo 4.2.0, torch 2.13.0+cpu, 2 rollout workers of 16 envs | 3 |") in lines
    assert "hopper: made more than once from the same policy and seed, on different machines" in page
    # the original reward's seeds trained on the two files; the DUQ seeds on one
    assert ("Warning: the seeds of CQL original on hopper differ in dataset file return mean 1151.99 / "
            "return mean 1152.28.") in page
    assert "CQL DUQ on hopper differ" not in page


def test_files_whose_return_means_differ_past_two_decimals_are_printed_apart(tmp_path, monkeypatch):
    # hopper-medium's 1M file as two Intel machines made it (2026-12-14 and 2026-12-21)
    monkeypatch.chdir(tmp_path)
    base = {"name": "hopper-medium", "policy_sha256": "9bb5fa877d79cecc", "seed": 0, "size": 1000000,
            "generator_version": 2, "normalized_score": 36.0}
    for seed, mean in enumerate([1152.283603702125, 1152.2836086604345]):
        fake_run("runs", "hopper", "cql", False, seed, [1.0, 2.0], steps=20)
        files = RunFiles(f"runs/hopper/cql-original/seed{seed}")
        files.write_json(files.config, {**files.read_config(), "dataset_metadata": {**base, "return_mean": mean}})
    page = write_report("runs", "out")["readme_path"].read_text()
    lines = page.splitlines()
    assert "| hopper-medium | 1000000 | 0 | 9bb5fa877d79 | 1152.28360 | 36.0 | 44.0 | v2 | not recorded | 1 |" in lines
    assert "| hopper-medium | 1000000 | 0 | 9bb5fa877d79 | 1152.28361 | 36.0 | 44.0 | v2 | not recorded | 1 |" in lines
    assert ("Warning: the seeds of CQL original on hopper differ in dataset file return mean 1152.28360 / "
            "return mean 1152.28361.") in page


def test_budget_gives_the_speed_of_each_cpu_apart(tmp_path, monkeypatch):
    # rows timed before the CPU was recorded, and rows of an AMD machine (CQL ran ~10 updates/s on
    # the first sessions' Intel machine, ~6 on the AMD EPYC)
    monkeypatch.chdir(tmp_path)
    fake_run("runs", "hopper", "cql", False, 0, [1.0, 2.0], steps=20, speeds=[10.0, 9.0])
    fake_run("runs", "hopper", "cql", True, 0, [1.0, 3.0], steps=20, speeds=[6.0, 5.0])
    files = RunFiles("runs/hopper/cql-duq/seed0")
    files.write_evals([{**row, "cpu": "AMD EPYC"} for row in files.read_evals()])
    lines = write_report("runs", "out")["readme_path"].read_text().splitlines()
    assert ("| CQL | 2 | 20 | 256 | 5.12 | 400 | every 10000 steps, 10 episodes | "
            "9.5 (CPU not recorded), 5.5 (AMD EPYC) |") in lines


def test_a_cell_whose_seeds_differ_in_any_training_setting_is_flagged(tmp_path):
    # the networks, learning rates, loss arguments and evaluation episodes were pooled silently
    import dataclasses

    from torchrl_duq.report import _CELL_SETTINGS, _FREE_SETTINGS

    fake_run(tmp_path / "a", "hopper", "cql", False, 0, [1.0, 2.0], steps=20, hidden=(64, 64), eval_episodes=5)
    fake_run(tmp_path / "b", "hopper", "cql", False, 1, [1.0, 4.0], steps=20, loss_kwargs={"with_lagrange": False},
             num_threads=2, device="cpu", logger="csv")
    table = table1(collect_runs(tmp_path))
    assert table.endswith(
        "\nWarning: the seeds of CQL original on hopper differ in hidden [256, 256] / [64, 64]; loss_kwargs "
        '{"with_lagrange": false} / {}; eval_episodes 10 / 5.\n'
    )
    # settings a run does not read, or reads as the same, are not differences: the DUQ fields of the
    # original reward, BCQ's VAE on IQL, IQL's reward scale left to its paper (None) or set (True),
    # loss arguments in another order
    fake_run(tmp_path / "c", "hopper", "iql", False, 0, [1.0, 2.0], steps=20, vae_hidden=(32,), reward_scale=None,
             reward_scale_on="original", loss_kwargs={"a": 1, "b": 2})
    fake_run(tmp_path / "d", "hopper", "iql", False, 1, [1.0, 4.0], steps=20, vae_hidden=(256, 256), reward_scale=True,
             reward_scale_on="shaped", loss_kwargs={"b": 2, "a": 1})
    runs = [r for r in collect_runs(tmp_path) if r["config"]["algo"] == "iql"]
    assert "Warning" not in table1(runs)
    # every setting of a run is either compared or named free to differ (a new field must be placed)
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    assert set(_CELL_SETTINGS) | set(_FREE_SETTINGS) == fields and not set(_CELL_SETTINGS) & set(_FREE_SETTINGS)


def test_rewards_on_different_files_and_the_current_state_variant_are_named(tmp_path, monkeypatch):
    # IQL on hopper: the original reward's seeds on one file, DUQ's on another machine's (the page
    # compared them silently and called the sweep's original "on the same data"); W(s) beside them
    monkeypatch.chdir(tmp_path)

    def on_file(reward, seed, score, mean, **fields):
        fake_run("runs", "hopper", "iql", reward != "original", seed, [1.0, score], steps=20, **fields)
        kind = {"original": "original", "DUQ": "duq"}.get(reward, "duq-current")
        files = RunFiles(f"runs/hopper/iql-{kind}/seed{seed}")
        config = files.read_config()
        files.write_json(files.config, {**config, "dataset_metadata": {**config["dataset_metadata"], "return_mean": mean}})

    for seed, score in enumerate([10.0, 20.0]):
        on_file("original", seed, score, 1152.2836)
        on_file("DUQ", seed, score + 30.0, 1151.9918)
        on_file("DUQ W(s)", seed, score + 1.0, 1152.2836, weight_on="current")
    assert {p.name for p in (tmp_path / "runs" / "hopper").iterdir()} == {"iql-original", "iql-duq", "iql-duq-current"}
    page = write_report("runs", "out", sweep_dir="runs/hopper/iql-duq")["readme_path"].read_text()
    lines = page.splitlines()
    assert ("Warning: IQL on hopper compares rewards trained on different files of the dataset (original on "
            "return mean 1152.28; DUQ on return mean 1151.99; DUQ W(s) on return mean 1152.28).") in lines
    assert ("The original reward (trained on return mean 1152.28; the sweep's runs on return mean 1151.99): "
            "15.00 ± 5.00 (n=2).") in lines
    # a file not recorded (older runs) is not called different, nor the same
    from torchrl_duq.report import _mixed_rewards

    runs = collect_runs("runs")
    for run in runs:
        if run["config"]["duq"]:
            run["config"]["dataset_metadata"].pop("return_mean")
    assert _mixed_rewards([r for r in runs if r["result"] is not None]) == ""
    # DUQ - original: 30 beyond 7.07 + 7.07 (ddof = 1); W(s) - original: 1 within
    # DUQ on the other file: the cell says so; W(s), on the original's file, does not
    assert "| IQL | +30.00 (beyond seed SDs, 14.14; different files) / – |" in lines
    assert "| IQL W(s) | +1.00 (within seed SDs, 14.14) / – |" in lines
    reading = page[page.index("## Reading"):]
    assert "- DUQ helps beyond the seeds' spread: IQL on hopper (+30.0)." in reading
    # W(s) trained on the original's file (DUQ on another): nothing said of files in its line
    assert ("- DUQ W(s) − original: IQL on hopper +1.00 (n=2 / 2, within the seeds' spread); -29.00 from DUQ's own "
            "row (DUQ − original +30.00, n=2 / 2, beyond the seeds' spread).") in reading
    assert "DUQ scores higher than the original reward in 1 of 1 cells with both rewards finished;" in reading
    # none beyond the spread where the paper has the cell: said so, not "0 of 0"
    from torchrl_duq.report import _reading

    rows = [{"algo": "cql", "env": "hopper", "reward": "DUQ", "delta": 1.0, "clear": False, "paper": -49.83, "one_seed": True}]
    assert ("- Against the paper: none of our 1 comparable differences is beyond the seeds' spread yet (one seed, "
            "or within it); their signs agree with the paper's in 0, which the seeds cannot yet tell from chance.") in _reading(rows, [], [])
    # a difference of exactly 0 has no sign: it agrees with neither a paper's loss nor its gain
    for paper in (-49.83, 2.0):
        tie = [{**rows[0], "delta": 0.0, "paper": paper}]
        assert "their signs agree with the paper's in 0," in _reading(tie, [], [])


def test_cql_multiplier_at_the_end_is_read_from_the_results():
    from torchrl_duq.report import _multiplier_reading

    def run(env, duq, alpha_prime):
        result = {"final_score": 1.0, "final_coefficients": {"alpha": 0.5, "alpha_prime": alpha_prime}}
        return {"config": {"algo": "cql", "env": env, "duq": duq, "weight_on": "next"}, "result": result}

    runs = [run("halfcheetah", False, 0.0126), run("hopper", False, 0.4), run("hopper", False, 0.6),
            run("hopper", True, 0.867), {"config": {"algo": "cql", "env": "walker2d", "duq": False}, "result": {}}]
    assert _multiplier_reading(runs) == [
        "- CQL's Lagrange multiplier α' at the end of training (1 at the start; it weighs the conservative penalty "
        "and shrinks while the penalty's gap stays under its threshold, so near 0 CQL trains as offline SAC does; "
        "n counts the runs that recorded it): "
        "hopper original 0.5 (n=2), DUQ 0.867 (n=1); halfcheetah original 0.0126 (n=1). It is tuned as in "
        "d3rlpy's default CQL, whose learning rates are the paper's; d3rlpy's pre-2.0 D4RL script fixed α' at 1 instead "
        "(alpha_learning_rate=0), which these runs do not, and its 2.x one tunes it from e at 3e-4 with weight 10 "
        "on D4RL's medium-v0 datasets."
    ]
    assert _multiplier_reading(runs[-1:]) == []


def test_reward_scale_is_read_from_the_results_per_cell():
    from torchrl_duq.report import _reward_scale_reading

    def run(env, duq, scale, algo="iql"):
        result = {"final_score": 1.0, "preprocess": {} if scale is None else {"reward_scale": scale}}
        return {"config": {"algo": algo, "env": env, "duq": duq, "weight_on": "next"}, "result": result}

    runs = [run("walker2d", True, 0.5), run("hopper", False, 0.3), run("hopper", False, 0.2), run("hopper", True, 0.731),
            run("ant", False, None), run("hopper", False, None, algo="td3bc")]
    assert _reward_scale_reading(runs) == [
        "- IQL's reward scale (1000 over the range of episode returns of the reward it trains on, so fitted after "
        "DUQ's shaping, as a user of the algorithm on a shaped dataset would fit it, except in the rows at the original "
        "reward's scale; a larger scale also sharpens the "
        "advantage weights, whose temperature acts on the scaled advantage, so a DUQ cell differs from the original "
        "in that too): hopper original 0.25 (n=2), DUQ 0.731 (n=1); walker2d DUQ 0.5 (n=1)."
    ]
    assert _reward_scale_reading(runs[-2:]) == []


def test_sweep_reading_takes_the_best_settings_own_files_and_names_other_files_of_the_original():
    from torchrl_duq.report import _sweep_reading

    def run(k, score, own, mean, duq=True, finished=True):
        cfg = {"algo": "iql", "env": "hopper", "duq": duq, "n_clusters": k, "sigmoid_range": [-10.0, 25.0],
               "weight_on": "next", "dataset_metadata": {"normalized_score": own, "return_mean": mean}}
        return {"config": cfg, "result": {"final_score": score} if finished else None}

    # the sweep's first run is unfinished and on another file: the best setting's own files (40 and 20) count
    sweep = [run(256, 0.0, 80.0, 1000.0, finished=False), run(256, 10.0, 80.0, 1000.0),
             run(1024, 30.0, 40.0, 1100.0), run(1024, 30.0, 20.0, 1100.0)]
    original = [run(1024, 20.0, 40.0, 1200.0, duq=False), run(1024, 22.0, 40.0, 1200.0, duq=False)]
    (line,) = _sweep_reading(sweep, {("iql", "original", "hopper"): [20.0, 22.0]}, original)
    assert line == (
        "- Settings sweep (IQL on hopper, 2 settings with finished runs): best 30.00 (1024 clusters, range "
        "[-10, 25]), worst 10.00 (256 clusters, range [-10, 25]); the original reward 21.00 (best − original "
        "+9.00, beyond seed SDs; the best of 2 settings, picked after the fact, so biased upward; the two "
        "trained on different files of the dataset, see the sweep's section); the best is 100% of the "
        "dataset's own score (30.0).")
    # on the same file, nothing is said of files; a dataset scoring 0 gives no share of its score
    same = [run(1024, 30.0, 0.0, 1200.0)]
    (line,) = _sweep_reading(same, {("iql", "original", "hopper"): [20.0, 22.0]}, original)
    assert line == ("- Settings sweep (IQL on hopper, 1 setting with finished runs): 30.00 (1024 clusters, range "
                    "[-10, 25]); the original reward 21.00 (DUQ − original +9.00, one seed).")


def test_reading_counts_one_seed_cells_among_the_higher_and_the_cells_shared_with_the_paper():
    from torchrl_duq.report import _reading

    rows = [{"algo": "cql", "env": "hopper", "reward": "DUQ", "delta": 2.0, "clear": False, "paper": -49.83, "one_seed": False},
            {"algo": "cql", "env": "ant", "reward": "DUQ", "delta": 6.0, "clear": False, "paper": 1.0, "one_seed": True},
            {"algo": "bcq", "env": "hopper", "reward": "DUQ", "delta": -1.0, "clear": False, "paper": 2.0, "one_seed": True},
            {"algo": "iql", "env": "hopper", "reward": "DUQ", "delta": 7.0, "clear": False, "paper": None, "one_seed": False}]
    text = _reading(rows, [], [])
    assert ("- DUQ scores higher than the original reward in 3 of 4 cells with both rewards finished (1 of the 3, "
            "and 2 of the 4, with one seed of a reward);") in text
    # IQL is not in the paper: of the 3 shared cells the paper's DUQ is higher in 2 (ant, BCQ hopper), ours in 2
    assert ("- The paper reports DUQ higher in 9 of its 12 cells, on D4RL's datasets, over 2 seeds; on the 3 of them "
            "where both our rewards have finished, the paper's DUQ is higher in 2 and ours in 2 (both in 1).") in text.splitlines()
    assert "- The paper reports DUQ higher in 9 of its 12 cells, on D4RL's datasets, over 2 seeds." in _reading([], [], []).splitlines()


def test_table1_warns_when_a_cells_rewards_finished_at_different_budgets(tmp_path):
    # Table 1 counts each run finished at its own budget: an original at 30 steps beside DUQ at 20 is named
    fake_run(tmp_path, "hopper", "cql", False, 0, [1.0, 2.0, 3.0], steps=30)
    fake_run(tmp_path, "hopper", "cql", True, 0, [1.0, 2.0], steps=20)
    fake_run(tmp_path, "hopper", "cql", True, 1, [1.0, 4.0], steps=20)
    fake_run(tmp_path, "walker2d", "cql", False, 0, [1.0, 2.0], steps=20)
    fake_run(tmp_path, "walker2d", "cql", True, 0, [1.0, 2.0], steps=20)
    lines = table1(collect_runs(tmp_path)).splitlines()
    assert [line for line in lines if "budgets" in line] == [
        "Warning: CQL on hopper compares rewards trained for different budgets (original 30 steps of 256; DUQ 20 steps of 256)."]


def test_table1_of_no_finished_run_says_so(tmp_path):
    fake_run(tmp_path, "hopper", "cql", False, 0, [1.0], finished=False)
    assert table1(collect_runs(tmp_path)) == "No finished runs yet.\n"
    write_report(tmp_path, tmp_path / "out")
    assert (tmp_path / "out" / "table1.md").read_text() == TABLE1_CAPTION + "No finished runs yet.\n"


def test_a_curve_is_its_finished_seeds_where_some_have_finished(tmp_path, monkeypatch):
    # a seed still training would cut the curve to the steps it has reached (here 1 of 3)
    import matplotlib.axes

    drawn = []
    real_plot = matplotlib.axes.Axes.plot

    def plot(self, x, y, *args, **kwargs):
        drawn.append((list(x), list(y), kwargs.get("label")))
        return real_plot(self, x, y, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", plot)
    fake_run(tmp_path, "hopper", "cql", False, 0, [1.0, 2.0, 3.0])
    fake_run(tmp_path, "hopper", "cql", False, 1, [3.0, 4.0, 5.0])
    fake_run(tmp_path, "hopper", "cql", False, 2, [9.0], finished=False)
    fake_run(tmp_path, "hopper", "cql", True, 0, [7.0], finished=False)  # none finished: the seeds there are
    write_report(tmp_path, tmp_path / "out", window=1)
    assert drawn == [
        ([1.0], [7.0], "CQL – DUQ [-10,25] – 1024 clusters (1 seed)"),
        ([1.0, 2.0, 3.0], [2.0, 3.0, 4.0], "CQL – original (2 seeds; 1 in progress not drawn)"),
    ]


def test_reading_sentences_hold_for_equal_shares_a_zero_score_and_no_gain():
    from torchrl_duq.report import _level_reading, _reading, _sweep_reading

    def run(k, score, kept, own=30.0, scale=None, duq=True):
        cfg = {"algo": "iql", "env": "hopper", "duq": duq, "n_clusters": k, "sigmoid_range": [-10.0, 25.0],
               "weight_on": "next", "dataset_metadata": {"normalized_score": own}}
        result = {"final_score": score, "duq_fit": {"state_weight_mean": kept}, "preprocess": {"reward_scale": scale}}
        return {"config": cfg, "result": result}

    # two settings keeping the same share: a range from it to it, not "the only setting"
    lines = _sweep_reading([run(256, 4.0, 0.5), run(1024, 6.0, 0.5)], {})
    assert lines[1] == ("- DUQ keeps from 50.0% (256 clusters, range [-10, 25]) to 50.0% (256 clusters, range "
                        "[-10, 25]) of the dataset's reward across those settings (where reward and weight are "
                        "uncorrelated across states).")
    # a dataset at (or below) the random policy's score: no share of it, and no division by 0
    assert _level_reading([run(256, 4.0, 0.5, own=0.0)], {("iql", "DUQ", "hopper"): [4.0]}) == [
        "- IQL's only cell scores 4.00 (hopper, DUQ, n=1)."]
    # IQL's scale fitted on the shaped reward is named beside the best setting
    original = [run(1024, 20.0, None, scale=0.3, duq=False), run(1024, 22.0, None, scale=0.3, duq=False)]
    (line, _) = _sweep_reading([run(4096, 60.0, 0.015, scale=43.0)], {("iql", "original", "hopper"): [20.0, 22.0]},
                               original)
    assert line.endswith("; its reward scale is 43 against the original's 0.3 (fitted on the shaped reward), which "
                         "also sharpens the advantage weights, so the difference is not DUQ's reweighting alone.")
    # DUQ higher nowhere, with one-seed cells: no "0 of the 0"
    rows = [{"algo": "cql", "env": "hopper", "reward": "DUQ", "delta": -2.0, "clear": False, "paper": 1.0, "one_seed": True},
            {"algo": "cql", "env": "ant", "reward": "DUQ", "delta": -6.0, "clear": True, "paper": 1.0, "one_seed": False}]
    text = _reading(rows, [], [])
    assert ("- DUQ scores higher than the original reward in 0 of 2 cells with both rewards finished (1 of the 2 "
            "with one seed of a reward); the difference exceeds the sum of the two cells' sample SDs (ddof = 1, "
            "cells of 2 or more seeds each) in 0 of those and, the other way, DUQ is clearly lower in 1.") in text
    assert "- DUQ hurts beyond the seeds' spread: CQL on ant (-6.0)." in text


def test_cql_with_alpha_fixed_is_read_beside_table1s_cql(tmp_path, monkeypatch):
    # the diagnostic grid's runs have a page of their own; the main page's reading gives their scores
    # beside Table 1's CQL, since they bear on that row
    monkeypatch.chdir(tmp_path)
    fake_run("runs", "walker2d", "cql", False, 0, [0.5, 1.0], steps=20)
    fake_run("runs", "walker2d", "cql", False, 1, [0.5, 3.0], steps=20)
    fake_run("runs", "walker2d", "cql", True, 0, [0.5, 2.0], steps=20)
    fixed = {"loss_kwargs": {"with_lagrange": False}, "steps": 20}
    fake_run("fixed", "walker2d", "cql", False, 0, [5.0, 20.0], **fixed)
    fake_run("fixed", "walker2d", "cql", True, 0, [5.0, 7.5], **fixed)
    fake_run("fixed", "walker2d", "cql", True, 1, [5.0], finished=False, **fixed)
    grid = tmp_path / "fixed.yaml"
    grid.write_text("out_dir: fixed\nbase: {algo: cql, dataset: walker2d-medium, steps: 20, loss_kwargs: {with_lagrange: false}}\n"
                    "grid: {duq: [false, true], seed: [0, 1]}\n")
    line = ("- CQL with α' fixed at 1 (`with_lagrange: false`, as d3rlpy's pre-2.0 D4RL script had it; the runs of "
            f"`{grid}`, not in Table 1), final score: walker2d original 20 (n=1), DUQ 7.5 (n=1); Table 1's CQL "
            "(α' tuned) on the same environments: walker2d original 2 (n=2), DUQ 2 (n=1). With fewer than 3 seeds "
            "a cell, a diagnostic, not a result.")
    page = write_report("runs", "out", grids=[str(grid)])["readme_path"].read_text()
    assert line in page.splitlines()
    # the page reads the diagnostic's runs, so its header counts them (it said "3 runs, 3 finished")
    assert "from the run files (6 runs, 5 finished)" in page.splitlines()[2]
    # on the diagnostic's own page its runs are Table 1's: no such line
    page = write_report("fixed", "out2", grids=[str(grid)])["readme_path"].read_text()
    assert "fixed at 1" not in page and "| CQL | original | **20.00 (n=1)** |" in page.splitlines()
    assert "from the run files (3 runs, 2 finished)" in page.splitlines()[2]  # each run once


def test_a_run_of_another_configuration_in_a_grids_folder_is_not_counted_as_finished(tmp_path, monkeypatch):
    # report --grid counted it as finished ("Left to run: nothing") where sweep --dry-run said mismatch
    monkeypatch.chdir(tmp_path)
    fake_run("runs", "hopper", "cql", False, 0, [1.0, 2.0], steps=20, eval_episodes=1)
    grid = tmp_path / "grid.yaml"
    grid.write_text("out_dir: runs\nbase: {algo: cql, dataset: hopper-medium, steps: 20, eval_episodes: 2}\ngrid: {seed: [0]}\n")
    status = grid_status(grid)
    assert (status["finished"], status["not_started"], status["mismatch"]) == (0, 1, [str(Path("runs/hopper/cql-original/seed0"))])
    assert status["steps_left"] == {"cql": 20}
    page = write_report("runs", "out", grids=[str(grid)])["readme_path"].read_text()
    assert f"| `{grid}` | 1 | 0 | 0 | 1 |" in page.splitlines()
    assert "- `runs/hopper/cql-original/seed0`" in page.splitlines() and "calls them `mismatch`" in page
