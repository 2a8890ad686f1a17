import dataclasses
import json
import os
import re
import socket
import warnings
from pathlib import Path

import pytest
import torch

from torchrl_duq.sweep import expand_grid, load_grid, parse_only, run_sweep, select
from torchrl_duq.train import RunFiles, TrainConfig


@pytest.fixture(scope="module")
def hopper_file(hopper_rollout_file):
    return hopper_rollout_file


def tiny_grid(out_dir, dataset, **grid):
    return {
        "out_dir": str(out_dir),
        "base": {"dataset": str(dataset), "steps": 20, "batch_size": 32, "hidden": [16], "vae_hidden": [16],
                 "eval_interval": 10, "eval_episodes": 1, "eval_max_steps": 20, "n_clusters": 8, "logger": ""},
        "grid": grid or {"algo": ["td3bc"], "duq": [False, True]},
    }


class TestExpand:
    def test_product_and_overrides(self):
        spec = {
            "base": {"steps": 100},
            "grid": {"dataset": ["hopper-medium", "walker2d-medium"], "algo": ["cql", "bcq"], "duq": [False, True], "seed": [0, 1, 2]},
            "overrides": [{"match": {"dataset": "walker2d-medium", "algo": "cql", "duq": True}, "set": {"n_clusters": 512}}],
        }
        runs = expand_grid(spec)
        assert len(runs) == 24
        assert {(c.env, c.algo, c.duq, c.n_clusters) for c in runs if c.n_clusters != 1024} == {("walker2d", "cql", True, 512)}
        assert sum(c.n_clusters == 512 for c in runs) == 3
        assert all(c.steps == 100 for c in runs)

    def test_errors_before_running(self):
        with pytest.raises(ValueError, match="Unknown TrainConfig field\\(s\\) \\['clusters'\\] in grid"):
            expand_grid({"grid": {"clusters": [1]}})
        with pytest.raises(ValueError, match="Unknown algorithm 'dqn'"):
            expand_grid({"grid": {"algo": ["dqn"]}})
        with pytest.raises(ValueError, match="share the run directory .*n_clusters: 256 vs 4096"):
            expand_grid({"grid": {"duq": [True], "n_clusters": [256, 4096]}})
        with pytest.raises(ValueError, match="share the run directory .*steps: 10 vs 20"):
            expand_grid({"grid": {"steps": [10, 20]}})
        with pytest.raises(ValueError, match="non-empty list"):
            expand_grid({"grid": {"seed": 3}})
        with pytest.raises(ValueError, match="Unknown grid section"):
            expand_grid({"runs": {}})
        with pytest.raises(ValueError, match=r"overrides\[0\] must have exactly the keys 'match' and 'set', got \['match'\]"):
            expand_grid({"grid": {"seed": [0]}, "overrides": [{"match": {"seed": 0}}]})

    def test_a_grid_file_of_the_wrong_shape_is_named(self, tmp_path):
        cases = {
            "empty.yaml": ("", r"empty.yaml holds nothing; a grid file is a mapping of out_dir, base, grid and overrides"),
            "list.yaml": ("- grid: {seed: [0]}\n", r"list.yaml holds list \[\{'grid'"),
            "bad.yaml": ("grid: {seed: [0\n", r"bad.yaml is not valid YAML \("),
            "bad.json": ('{"grid": ', r"bad.json is not valid JSON \("),
            # a key given twice: PyYAML and json kept the last without a word
            "twice.yaml": ("grid:\n  seed: [0, 1, 2]\n  algo: [sac]\n  seed: [0]\n",
                           r"twice.yaml is not valid YAML \(.*'seed' is given twice in one mapping: keep one"),
            "twice.json": ('{"grid": {"seed": [0, 1, 2], "seed": [0]}}', r"twice.json gives \['seed'\] twice in one object"),
        }
        for name, (text, message) in cases.items():
            (tmp_path / name).write_text(text)
            with pytest.raises(ValueError, match=message):
                load_grid(tmp_path / name)
        with pytest.raises(ValueError, match=r"The grid gives out_dir twice, 'a' at the top and 'b' in base: keep one"):
            expand_grid({"out_dir": "a", "base": {"out_dir": "b"}, "grid": {"seed": [0]}})  # the top won, unsaid
        assert {c.out_dir for c in expand_grid({"out_dir": "a", "base": {"out_dir": "a"}, "grid": {"seed": [0]}})} == {"a"}
        with pytest.raises(ValueError, match=r"The grid's base must be a mapping of TrainConfig fields, e.g. base: "
                                             r"\{steps: 50000\}; got \[\{'steps': 10\}\]"):
            expand_grid({"base": [{"steps": 10}], "grid": {"seed": [0]}})
        with pytest.raises(ValueError, match=r"The grid's grid must be a mapping"):
            expand_grid({"grid": [{"seed": [0]}]})
        with pytest.raises(ValueError, match=r"The grid's overrides must be a list of \{match: \{...\}, set: \{...\}\} rules"):
            expand_grid({"grid": {"seed": [0]}, "overrides": {"match": {"seed": 0}, "set": {"steps": 5}}})
        with pytest.raises(ValueError, match=r"overrides\[0\].set must be a mapping of TrainConfig fields, got \['steps'\]"):
            expand_grid({"grid": {"seed": [0]}, "overrides": [{"match": {"seed": 0}, "set": ["steps"]}]})

    def test_a_list_field_written_as_one_list_is_named_with_the_fix(self):
        # sigmoid_range: [-10, 25] tried the "ranges" -10 and 25 ("cannot unpack non-iterable int object")
        with pytest.raises(ValueError, match=r"grid.sigmoid_range is a list of the values the grid tries.*"
                                             r"write \[\[-10, 25\]\] to try \[-10, 25\] alone"):
            expand_grid({"grid": {"sigmoid_range": [-10, 25]}})
        with pytest.raises(ValueError, match=r"write \[\[256, 256\]\] to try \[256, 256\] alone"):
            expand_grid({"grid": {"hidden": [256, 256]}})
        runs = expand_grid({"base": {"steps": "5e4", "duq": True}, "grid": {"sigmoid_range": [[-25, 10]]}})
        assert [(c.steps, c.sigmoid_range) for c in runs] == [(50_000, (-25.0, 10.0))]

    def test_an_invalid_value_names_its_grid_point_and_override(self):
        with pytest.raises(ValueError, match=r"seed must be an integer, got 1.5 .*\(in the grid point \{'seed': 1.5\}\)"):
            expand_grid({"grid": {"seed": [0, 1.5]}})
        rules = [{"match": {"seed": 1}, "set": {"steps": 1.5}}]
        with pytest.raises(ValueError, match=r"steps must be an integer, got 1.5 .*\(in the grid point \{'seed': 1\}, "
                                             r"with overrides\[0\]\)"):
            expand_grid({"grid": {"seed": [0, 1]}, "overrides": rules})
        with pytest.raises(ValueError, match=r"write each as a list, e.g. \[\[256, 256\], \[512, 512\]\] for two; "
                                             r"got \[\[256, 256\], 512\]"):
            expand_grid({"grid": {"hidden": [[256, 256], 512]}})

    def test_an_override_that_matches_no_run_is_refused(self):
        grid = {"dataset": ["hopper-medium", "walker2d-medium"], "algo": ["cql"], "duq": [True]}
        typo = {"match": {"dataset": "walker2d-meduim"}, "set": {"n_clusters": 512}}
        with pytest.raises(ValueError, match=r"overrides\[1\] \(match \{'dataset': 'walker2d-meduim'\}\) matches no "
                                             r"run of the grid, so its set \{'n_clusters': 512\} would change nothing"):
            expand_grid({"grid": grid, "overrides": [{"match": {"algo": "cql"}, "set": {"steps": 10}}, typo]})
        # each rule matches the grid point as written, not what an earlier rule set
        rules = [{"match": {"dataset": "walker2d-medium"}, "set": {"n_clusters": 8}},
                 {"match": {"n_clusters": 8}, "set": {"steps": 10}}]
        with pytest.raises(ValueError, match=r"overrides\[1\] \(match \{'n_clusters': 8\}\) matches no run"):
            expand_grid({"grid": grid, "overrides": rules})

    def test_an_override_that_makes_two_grid_points_one_run_is_refused(self):
        with pytest.raises(ValueError, match=r"The overrides make two points of the grid \(seed: 0 vs 1\) the same run, "
                                             r".*seed1: an override's set takes the place of a value the grid varies"):
            expand_grid({"grid": {"seed": [0, 1]}, "overrides": [{"match": {"seed": 0}, "set": {"seed": 1}}]})
        # a field the run does not read still makes one run (weight_on of the original reward)
        runs = expand_grid({"grid": {"duq": [False], "weight_on": ["next", "current"]}})
        assert [(c.duq, c.weight_on) for c in runs] == [(False, "next")]

    def test_only_and_overrides_read_a_field_left_to_the_algorithm_as_it_does(self):
        runs = expand_grid({"grid": {"algo": ["td3bc", "sac"]},
                            "overrides": [{"match": {"state_norm": True}, "set": {"steps": 10}}]})
        # TD3+BC normalises its states (its paper's preprocessing; state_norm: null leaves it to the algorithm)
        assert [(c.algo, c.steps == 10, c.state_norm) for c in runs] == [("td3bc", True, None), ("sac", False, None)]
        assert [c.algo for c in select(runs, {"state_norm": [True]})] == ["td3bc"]
        assert [c.algo for c in select(runs, {"state_norm": [None]})] == ["td3bc", "sac"]

    def test_a_learning_rate_left_to_the_algorithm_matches_as_it_trains(self, tmp_path, capsys):
        # actor_lr: null is the paper's rate (CQL 1e-4, BCQ 1e-3): --only and a resume read it so
        runs = expand_grid({"grid": {"algo": ["cql", "bcq", "sac"]}})
        assert [c.algo for c in select(runs, {"actor_lr": [1e-4]})] == ["cql"]
        assert [c.algo for c in select(runs, {"critic_lr": [1e-3]})] == ["bcq"]
        assert [c.algo for c in select(runs, {"actor_lr": [None]})] == ["cql", "bcq", "sac"]
        assert TrainConfig(algo="cql").differences(TrainConfig(algo="cql", actor_lr=1e-4).to_dict()) == {}
        assert TrainConfig(algo="cql").differences(TrainConfig(algo="cql", actor_lr=3e-4).to_dict()) == {
            "actor_lr": (3e-4, 1e-4)}
        # a rate no run trains with names the rates they do
        grid = tmp_path / "grid.yaml"
        grid.write_text(f"out_dir: {tmp_path / 'runs'}\ngrid:\n  algo: [cql, bcq]\n")
        from torchrl_duq.cli import main

        with pytest.raises(ValueError, match=r"no run of .*grid.yaml has actor_lr 0.0005; its runs' values: 0.0001, 0.001\."):
            main(["sweep", str(grid), "--only", "actor_lr=5e-4", "--dry-run"])

    def test_ray_refusals_and_warnings_come_before_any_run_file_is_read(self, tmp_path, monkeypatch):
        import torchrl_duq.sweep as sweep

        configs = expand_grid({"out_dir": str(tmp_path), "grid": {"seed": [0]}})
        monkeypatch.setattr(sweep, "_status", lambda cfg: pytest.fail("read a run's files first"))
        with pytest.raises(ValueError, match=r"time_limit \(--time-limit\) schedules local runs"):
            run_sweep(configs, backend="ray", time_limit=60.0, progress=False)
        with pytest.warns(UserWarning, match=r"parallel \(--parallel\) sets the local backend's runs"):
            with pytest.raises(pytest.fail.Exception, match="read a run's files first"):
                run_sweep(configs, backend="ray", parallel=4, progress=False)

    def test_a_missing_grid_file_and_an_unknown_backend(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="No grid file at .*nowhere.yaml"):
            load_grid(tmp_path / "nowhere.yaml")
        configs = expand_grid({"out_dir": str(tmp_path), "grid": {"seed": [0]}})
        with pytest.raises(ValueError, match="Unknown sweep backend 'slurm': use 'local' or 'ray'"):
            run_sweep(configs, backend="slurm", progress=False)
        assert not any(tmp_path.iterdir())  # nothing ran

    def test_weight_on_against_the_original_reward(self):
        # the original reward reads no DUQ field: one run, beside the two readings of DUQ
        runs = expand_grid({"grid": {"duq": [False, True], "weight_on": ["next", "current"]}})
        assert sorted(str(c.run_dir()) for c in runs) == [
            "runs/hopper/cql-duq-current/seed0", "runs/hopper/cql-duq/seed0", "runs/hopper/cql-original/seed0"]

    def test_override_on_a_derived_field(self):
        spec = {"grid": {"dataset": ["hopper-medium", "ant-medium"]}, "overrides": [{"match": {"env": "ant"}, "set": {"n_clusters": 4096}}]}
        assert [(c.env, c.n_clusters) for c in expand_grid(spec)] == [("hopper", 1024), ("ant", 4096)]

    def test_override_match_reads_values_as_only_does(self, tmp_path):
        # YAML 1.1 reads 1e-4 as a string: the match compared it raw and never fired
        path = tmp_path / "grid.yaml"
        path.write_text(
            "base: {duq: true}\ngrid:\n  actor_lr: [1e-4, 3e-4]\n"
            "overrides:\n  - {match: {actor_lr: 1e-4}, set: {out_dir: lr-a}}\n"
            "  - {match: {actor_lr: 3e-4}, set: {out_dir: lr-b, n_clusters: 512}}\n"
        )
        runs = expand_grid(load_grid(path))
        assert [(c.actor_lr, c.out_dir, c.n_clusters) for c in runs] == [(1e-4, "lr-a", 1024), (3e-4, "lr-b", 512)]
        # a flag is not a number: {seed: true} matched seed 1; it matches no run
        with pytest.raises(ValueError, match=r"overrides\[0\] \(match \{'seed': True\}\) matches no run"):
            expand_grid({"grid": {"seed": [0, 1]}, "overrides": [{"match": {"seed": True}, "set": {"n_clusters": 512}}]})

    def test_yaml_file(self, tmp_path):
        path = tmp_path / "grid.yaml"
        path.write_text("base:\n  steps: 10\ngrid:\n  algo: [sac, iql]\n")
        assert [c.algo for c in expand_grid(load_grid(path))] == ["sac", "iql"]


class TestSelect:
    def test_only_keeps_matching_runs(self):
        runs = expand_grid({"grid": {"dataset": ["hopper-medium", "ant-medium"], "algo": ["cql", "sac"], "seed": [0, 1]}})
        only = parse_only(["algo=sac", "env=ant,hopper", "seed=1"])
        assert only == {"algo": ["sac"], "env": ["ant", "hopper"], "seed": [1]}
        assert [(c.env, c.algo, c.seed) for c in select(runs, only)] == [("hopper", "sac", 1), ("ant", "sac", 1)]
        assert select(runs, {}) == runs

    def test_only_reads_yaml_values(self):
        import itertools

        from torchrl_duq.train import TrainConfig

        runs = [
            TrainConfig(sigmoid_range=r, actor_lr=lr, duq=d).validate()
            for r, lr, d in itertools.product([(-10.0, 25.0), (-25.0, 10.0)], [1e-4, 3e-4], [False, True])
        ]
        only = parse_only(["sigmoid_range=[-25, 10]", "actor_lr=1e-4", "duq=true"])
        assert [(c.sigmoid_range, c.actor_lr, c.duq) for c in select(runs, only)] == [((-25.0, 10.0), 1e-4, True)]
        # a flag is not a number: duq=1 selects nothing (1 == True in Python)
        assert select(runs, parse_only(["duq=1"])) == []
        # a grid file's 1e-4 (a string to YAML 1.1) is a number to the config
        assert expand_grid({"base": {"actor_lr": "1e-4"}})[0].actor_lr == 1e-4
        # and in a loss's keyword arguments (it reached the loss as a string, failing at its first update)
        assert expand_grid({"base": {"loss_kwargs": {"alpha_prime": "1e-4", "loss_function": "l2"}}})[0].loss_kwargs == {
            "alpha_prime": 1e-4, "loss_function": "l2"}
        with pytest.raises(ValueError, match="TrainConfig.actor_lr must be a number, got 'fast'"):
            expand_grid({"base": {"actor_lr": "fast"}})

    def test_bad_only(self):
        with pytest.raises(ValueError, match="FIELD=VALUE"):
            parse_only(["algo"])
        with pytest.raises(ValueError, match="Unknown TrainConfig field\\(s\\) \\['algorithm'\\] in --only"):
            parse_only(["algorithm=sac"])

    def test_cli_dry_run_lists_the_selected_runs(self, tmp_path, capsys, monkeypatch):
        from torchrl_duq.cli import main

        grid = tmp_path / "grid.yaml"
        grid.write_text(f"out_dir: {tmp_path}\ngrid:\n  algo: [cql, sac]\n  seed: [0, 1]\n")
        # seed 1's run files came without their checkpoint (a fresh clone of committed results)
        RunFiles(tmp_path / "hopper/sac-original/seed1").write_evals([{"step": 10, "score_mean": 1.0}])
        assert main(["sweep", str(grid), "--dry-run", "--only", "algo=sac"]) == 0
        lines = capsys.readouterr().out.splitlines()
        assert lines == [f"new          {tmp_path}/hopper/sac-original/seed0",
                         f"restart      {tmp_path}/hopper/sac-original/seed1", "2 runs"]
        with pytest.raises(ValueError, match=r"--only algo: no run of .* has algo 'iql'; its runs' values: \"cql\", \"sac\""):
            main(["sweep", str(grid), "--dry-run", "--only", "algo=iql"])
        # a typo beside a value that matches: sac alone was swept, without a word
        with pytest.raises(ValueError, match=r"--only algo: no run of .* has algo 'sacc'"):
            main(["sweep", str(grid), "--dry-run", "--only", "algo=sac,sacc"])
        with pytest.raises(ValueError, match=r"--only seed: no run of .* has seed 2 or 3; its runs' values: 0, 1"):
            main(["sweep", str(grid), "--dry-run", "--only", "seed=0,2,3"])
        # a run another process trains now is listed as running, by the pid its lock names
        from torchrl_duq.train.loop import run_lock

        with run_lock(tmp_path / "hopper/sac-original/seed0"):
            assert main(["sweep", str(grid), "--dry-run", "--only", "algo=sac"]) == 0
            assert capsys.readouterr().out.splitlines()[0] == (
                f"running      {tmp_path}/hopper/sac-original/seed0  (being trained by pid {os.getpid()})")
        # a lock file a killed process left names no one (the lock above removed the folder it made)
        (tmp_path / "hopper/sac-original/seed0").mkdir()
        (tmp_path / "hopper/sac-original/seed0/.lock").write_text(json.dumps({"pid": 2**22 + 1, "host": socket.gethostname()}))
        assert main(["sweep", str(grid), "--dry-run", "--only", "algo=sac"]) == 0
        assert capsys.readouterr().out.splitlines() == lines
        # and so does one whose pid another process has taken since (it was listed as running):
        # the process's start time, or the boot, is not the one the lock recorded
        from torchrl_duq.train.loop import _process_identity, lock_holder

        lock = tmp_path / "hopper/sac-original/seed0/.lock"
        now = {"pid": os.getppid(), "host": socket.gethostname(), **_process_identity(os.getppid())}
        lock.write_text(json.dumps(now))
        assert lock_holder(lock.parent) == now and now["start"] > 0 and now["boot"]
        for other in ({"start": now["start"] + 1}, {"boot": "another boot"}):
            lock.write_text(json.dumps({**now, **other}))
            assert lock_holder(lock.parent) is None
        assert main(["sweep", str(grid), "--dry-run", "--only", "algo=sac"]) == 0
        assert capsys.readouterr().out.splitlines() == lines
        # --device moves the runs, not their directories (a run's device is not part of it)
        assert main(["sweep", str(grid), "--dry-run", "--only", "algo=sac", "--device", "cpu"]) == 0
        assert capsys.readouterr().out.splitlines() == lines
        # a CPU machine may list a grid's GPU runs (it refuses to train them: see test_train)
        assert main(["sweep", str(grid), "--dry-run", "--only", "algo=sac", "--device", "cuda"]) == 0
        assert capsys.readouterr().out.splitlines() == lines
        if not torch.cuda.is_available():  # and refuses a local sweep of them once, before any worker starts
            import torchrl_duq.sweep as sweep

            monkeypatch.setattr(sweep, "run_sweep", lambda *a, **k: pytest.fail("started the runs"))
            with pytest.raises(ValueError, match="sees no CUDA device"):
                main(["sweep", str(grid), "--only", "algo=sac", "--device", "cuda"])


@pytest.mark.parametrize("parallel,threads,expected,device", [
    (None, None, (4, 1), "cpu"),  # one run per core
    (None, 2, (2, 2), "cpu"),  # threads given alone: the runs their threads fit in the 4 cores
    (None, 3, (1, 3), "cpu"),
    (2, None, (2, 2), "cpu"),  # parallel given alone: the cores shared between its runs
    (3, 3, (3, 3), "cpu"),  # both given: as asked
    (None, None, (1, 4), "cuda"),  # GPU runs: one at a time on the one device they name, not one per core
    (2, None, (2, 2), "cuda"),  # unless --parallel says how many share it
])
def test_local_runs_side_by_side_fit_the_cores(monkeypatch, tmp_path, parallel, threads, expected, device):
    import torchrl_duq.sweep as sweep

    seen = []

    def run_processes(jobs, n, admit=None):
        seen.append((n, {args[1] for _, args in jobs}))
        return iter(())

    monkeypatch.setattr(sweep.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(sweep, "_run_processes", run_processes)
    configs = expand_grid({"out_dir": str(tmp_path), "grid": {"seed": list(range(6))}})
    configs = [dataclasses.replace(c, device=device) for c in configs]  # (no GPU needed to schedule them)
    if expected[0] * expected[1] > 4:
        with pytest.warns(UserWarning, match=r"3 runs side by side at 3 torch threads each take 9 threads on 4 cores: "
                                             r"they slow each other.*product is at most 4"):
            run_sweep(configs, parallel=parallel, threads=threads, progress=False)
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            run_sweep(configs, parallel=parallel, threads=threads, progress=False)
    assert seen == [(expected[0], {expected[1]})]


def test_loss_kwargs_in_scientific_notation_match_as_the_config_reads_them(tmp_path):
    # YAML 1.1's 5e-1 is a string: the config read it as 0.5, while an override's match and
    # --only compared the string, so an override spelled as in base matched no run
    import yaml

    spec = yaml.safe_load(f"out_dir: {tmp_path}\nbase: {{algo: cql, loss_kwargs: {{min_q_weight: 5e-1}}}}\n"
                          "grid: {seed: [0, 1]}\noverrides:\n  - {match: {seed: 1, loss_kwargs: {min_q_weight: 5e-1}}, "
                          "set: {gamma: 0.9}}\n")
    configs = expand_grid(spec)
    assert [(c.loss_kwargs, c.gamma) for c in configs] == [({"min_q_weight": 0.5}, 0.99), ({"min_q_weight": 0.5}, 0.9)]
    for spelling in ("5e-1", "0.5"):
        assert select(configs, parse_only([f"loss_kwargs={{min_q_weight: {spelling}}}"])) == configs
    assert select(configs, parse_only(["loss_kwargs={min_q_weight: 5e-2}"])) == []


def test_a_runs_threads_are_its_share_of_the_runs_asked_for_not_of_those_left(monkeypatch, tmp_path):
    # --parallel 2 on 2 cores resuming one run: it trained at 2 threads, where its earlier rows and
    # the time limit's estimate are at 1
    import torchrl_duq.sweep as sweep

    seen = []

    def run_processes(jobs, n, admit=None):
        seen.append((n, {args[1] for _, args in jobs}))
        return iter(())

    monkeypatch.setattr(sweep.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(sweep, "_run_processes", run_processes)
    (config,) = expand_grid({"out_dir": str(tmp_path), "grid": {"seed": [0]}})
    run_sweep([config], parallel=2, progress=False)
    run_sweep([config], progress=False)  # the default: a run per core
    assert seen == [(1, {1}), (1, {1})]


class TestRun:
    def test_local_runs_then_skips(self, tmp_path, hopper_file):
        configs = expand_grid(tiny_grid(tmp_path, hopper_file))
        records = run_sweep(configs, parallel=2, threads=1, progress=False)
        assert sorted(r["status"] for r in records) == ["done", "done"]
        by_run = {r["run"]: r for r in records}
        for cfg in configs:
            files = RunFiles(cfg.run_dir())
            result = files.read_result()
            assert result["steps"] == 20 and result["duq"] == cfg.duq
            assert by_run[str(cfg.run_dir())]["final_score"] == result["final_score"] == files.read_evals()[-1]["score_mean"]
            assert [row["step"] for row in files.read_evals()] == [10, 20]
        stamps = [RunFiles(c.run_dir()).result.stat().st_mtime_ns for c in configs]
        again = run_sweep(configs, parallel=2, threads=1, progress=False)
        assert [r["status"] for r in again] == ["skipped", "skipped"]
        assert [RunFiles(c.run_dir()).result.stat().st_mtime_ns for c in configs] == stamps

    def test_a_run_another_process_trains_is_left_to_it(self, tmp_path, hopper_file):
        from torchrl_duq.train.loop import run_lock

        configs = expand_grid(tiny_grid(tmp_path, hopper_file))
        busy = configs[1].run_dir()
        with run_lock(busy):  # as another process training it would
            records = {r["run"]: r for r in run_sweep(configs, parallel=1, threads=1, progress=False)}
        assert records[str(configs[0].run_dir())]["status"] == "done"
        assert records[str(busy)]["status"] == "busy" and "is being trained by pid" in records[str(busy)]["error"]
        assert RunFiles(busy).status() == "new"

    def test_longer_budget_resumes(self, tmp_path, hopper_file):
        spec = tiny_grid(tmp_path, hopper_file, algo=["td3bc"])
        run_sweep(expand_grid(spec), parallel=1, threads=1, progress=False)
        spec["base"]["steps"] = 30
        (cfg,) = expand_grid(spec)
        from torchrl_duq.sweep import _status

        assert _status(cfg) == "interrupted"  # finished at 20: continues from its checkpoint
        ckpt = RunFiles(cfg.run_dir()).checkpoint
        saved = ckpt.read_bytes()
        ckpt.unlink()
        assert _status(cfg) == "restart"  # without it, training starts again from step 0
        ckpt.write_bytes(saved)
        (record,) = run_sweep([cfg], parallel=1, threads=1, progress=False)
        assert record["status"] == "done"
        assert [row["step"] for row in RunFiles(cfg.run_dir()).read_evals()] == [10, 20, 30]

    def test_cli_prints_the_summary_and_fails_when_a_run_failed(self, tmp_path, hopper_file, capsys, monkeypatch):
        import yaml

        from torchrl_duq.cli import main

        grid = tmp_path / "grid.yaml"
        grid.write_text(yaml.safe_dump(tiny_grid(tmp_path / "runs", hopper_file, algo=["td3bc"], env=["hopper", "walker2d"])))
        assert main(["sweep", str(grid), "--parallel", "1", "--threads", "2"]) == 1  # walker2d cannot read hopper data
        out = capsys.readouterr().out.splitlines()
        assert "1 done, 0 already finished, 0 being trained by another process, 1 failed" in out
        assert [line.split(":")[0] for line in out if line.startswith("FAILED")] == [f"FAILED {tmp_path}/runs/walker2d/td3bc-original/seed0"]
        assert out[-1] == "(TORCHRL_DUQ_TRACEBACK=1 shows each failed run's traceback)"
        # asked for, the worker's traceback follows its FAILED line
        monkeypatch.setenv("TORCHRL_DUQ_TRACEBACK", "1")
        assert main(["sweep", str(grid)]) == 1
        out = capsys.readouterr().out
        failed = out[out.index("FAILED "):]
        assert "\nTraceback (most recent call last):\n" in failed and failed.splitlines()[-1].endswith("Is this the dataset of another environment?")
        monkeypatch.delenv("TORCHRL_DUQ_TRACEBACK")
        # each run trained with the threads it was given (the config's default is 1), and torch used them
        files = RunFiles(tmp_path / "runs/hopper/td3bc-original/seed0")
        assert files.read_config()["num_threads"] == 2
        assert [row["threads"] for row in files.read_evals()] == [2] * len(files.read_evals())
        grid.write_text(yaml.safe_dump(tiny_grid(tmp_path / "runs", hopper_file, algo=["td3bc"])))
        assert main(["sweep", str(grid)]) == 0
        assert "0 done, 1 already finished, 0 being trained by another process, 0 failed" in capsys.readouterr().out

    def test_a_failed_run_does_not_stop_the_others(self, tmp_path, hopper_file):
        spec = tiny_grid(tmp_path, hopper_file, algo=["td3bc"], env=["hopper", "walker2d"])
        records = {r["run"].split("/")[-3]: r for r in run_sweep(expand_grid(spec), parallel=2, threads=1, progress=False)}
        assert records["hopper"]["status"] == "done"
        assert records["walker2d"]["status"] == "failed"
        assert "observation" in records["walker2d"]["error"].lower() or "shape" in records["walker2d"]["error"].lower()

    def test_a_dead_process_costs_its_own_job_only(self):
        import operator
        import os
        import time

        from torchrl_duq.sweep import _run_processes

        jobs = [(operator.add, (1, 2)), (os._exit, (3,)), (time.sleep, (0.5,)), (operator.mul, ("x", 1 << 20))]
        # os._exit kills its process while the sleep is running beside it; a result larger
        # than a pipe's buffer comes back whole
        assert sorted(_run_processes(jobs, parallel=2)) == [
            (0, 3, None), (1, None, 3), (2, None, None), (3, "x" * (1 << 20), None)
        ]

    def test_refused_jobs_are_yielded_unstarted(self):
        import operator
        import signal

        from torchrl_duq.sweep import _run_processes

        def stuck(*_):
            raise TimeoutError("_run_processes waited with nothing running")

        previous = signal.signal(signal.SIGALRM, stuck)
        signal.alarm(60)
        try:
            jobs = [(operator.add, (1, 2)), (operator.add, (3, 4))]
            assert sorted(_run_processes(jobs, 2, admit=lambda i: {"refused": i} if i == 1 else None),
                          key=lambda r: r[0]) == [(0, 3, None), (1, {"refused": 1}, None)]
            # every job refused: nothing to wait for
            assert list(_run_processes(jobs, 2, admit=lambda i: {"refused": i})) == [
                (0, {"refused": 0}, None), (1, {"refused": 1}, None)]
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, previous)

    def test_no_run_outlives_a_stopped_sweep(self):
        import multiprocessing as mp
        import operator
        import time

        from torchrl_duq.sweep import _run_processes

        started = time.monotonic()
        runs = _run_processes([(operator.add, (1, 2)), (time.sleep, (60,))], parallel=2)
        assert next(runs) == (0, 3, None)
        runs.close()  # as Ctrl-C or an error in the sweep would
        assert mp.active_children() == [] and time.monotonic() - started < 30

    def test_a_finished_run_of_another_config_is_not_skipped(self, tmp_path, hopper_file):
        from torchrl_duq.sweep import _status, run_standing

        spec = tiny_grid(tmp_path, hopper_file, algo=["td3bc"])
        (cfg,) = expand_grid(spec)
        run_sweep([cfg], parallel=1, threads=1, progress=False)
        spec["base"]["batch_size"] = 16  # the grid changed; the run directory is the same
        (changed,) = expand_grid(spec)
        assert (_status(cfg), _status(changed)) == ("finished", "mismatch")
        assert (run_standing(cfg), run_standing(changed)) == (("finished", {}), ("mismatch", {}))
        (record,) = run_sweep([changed], parallel=1, threads=1, progress=False)
        assert record["status"] == "failed" and "ConfigMismatchError" in record["error"] and "batch_size" in record["error"]

    def test_a_run_finished_under_other_algorithm_settings_is_not_counted(self, tmp_path, hopper_file):
        import json

        from torchrl_duq.sweep import _status, run_standing
        from torchrl_duq.train import ConfigMismatchError, RunFiles, train

        spec = tiny_grid(tmp_path, hopper_file, algo=["td3bc"])
        (cfg,) = expand_grid(spec)
        run_sweep([cfg], parallel=1, threads=1, progress=False)
        files = RunFiles(cfg.run_dir())
        saved = files.read_config()
        assert saved["loss_settings"]["alpha"] == 2.5 and _status(cfg) == "finished"
        # the code's defaults changed after the run finished (as CQL's did): not this code's result
        (files.dir / "config.json").write_text(json.dumps({**saved, "loss_settings": {**saved["loss_settings"], "alpha": 5.0}}))
        # the sweep runs it (to fail naming the settings); the report counts it stale, by what changed
        assert _status(cfg) == "mismatch" and run_standing(cfg) == ("stale", {"alpha": (5.0, 2.5)})
        with pytest.raises(ConfigMismatchError, match=r"other algorithm settings than this code's \(alpha: saved 5.0 vs now 2.5\)"):
            train(cfg)
        (record,) = run_sweep([cfg], parallel=1, threads=1, progress=False)
        assert record["status"] == "failed" and "alpha: saved 5.0 vs now 2.5" in record["error"]
        # a run saved before settings were recorded cannot be compared: it stays finished
        (files.dir / "config.json").write_text(json.dumps({k: v for k, v in saved.items() if k != "loss_settings"}))
        assert _status(cfg) == "finished" and train(cfg)["steps"] == cfg.steps

    def test_an_unreadable_run_file_fails_that_run_only(self, tmp_path, hopper_file):
        from torchrl_duq import sweep

        configs = expand_grid(tiny_grid(tmp_path, hopper_file, algo=["td3bc"], seed=[0, 1]))
        bad, good = (RunFiles(cfg.run_dir()) for cfg in configs)
        good.write_evals([{"step": 10, "score_mean": 1.0, "updates_per_s": 50.0}])
        bad.write_evals([{"step": 10, "score_mean": 1.0, "updates_per_s": 10.0}])
        conflict = bad.evals.read_text() + "<<<<<<< HEAD\n"  # a merge conflict
        bad.evals.write_text(conflict)
        assert [sweep._status(cfg) for cfg in configs] == ["unreadable", "restart"]
        assert sweep.measured_speeds(configs) == {"td3bc": 50.0}  # the readable run's rows time the grid
        records = {r["run"]: r for r in run_sweep(configs, parallel=1, threads=1, progress=False)}
        failed, done = records[str(bad.dir)], records[str(good.dir)]
        assert failed["status"] == "failed" and "RunFileError" in failed["error"] and "evals.jsonl line 2" in failed["error"]
        assert done["status"] == "done" and bad.evals.read_text() == conflict

    def test_a_damaged_file_beside_a_checkpoint_is_listed_unreadable(self, tmp_path, hopper_file):
        # a checkpoint made the run "interrupted" before either file was read (--dry-run said so,
        # where the README says "unreadable"); an intact checkpoint still reads as interrupted
        from torchrl_duq import sweep

        configs = expand_grid(tiny_grid(tmp_path, hopper_file, algo=["td3bc"], seed=[0, 1, 2]))
        cut, garbage, intact = (RunFiles(cfg.run_dir()) for cfg in configs)
        for files in (cut, garbage, intact):
            files.write_evals([{"step": 10, "score_mean": 1.0, "updates_per_s": 10.0}])
            files.save_checkpoint({"step": 10})
        cut.evals.write_text(cut.evals.read_text() + '{"step": 20, "sco')  # a line cut short
        garbage.checkpoint.write_bytes(b"garbage")
        assert [sweep._status(cfg) for cfg in configs] == ["unreadable", "unreadable", "interrupted"]

    def test_a_ray_task_runs_in_the_drivers_folder(self, tmp_path, monkeypatch):
        # a task runs in its worker's own folder, where the grid's relative out_dir and dataset
        # file would name other files; the config (the run's identity) is left as the grid gives it
        import os

        import torchrl_duq.train as train_module
        from torchrl_duq.sweep import _run_one

        seen = []

        def fake_train(cfg):
            seen.append((os.getcwd(), cfg.out_dir, cfg.dataset))
            return {"final_score": 1.0}

        (cfg,) = expand_grid({"out_dir": "runs", "grid": {"dataset": ["hopper-mine.hdf5"]}})
        monkeypatch.setattr(train_module, "train", fake_train)
        monkeypatch.chdir("/")  # the worker's own folder
        record = _run_one(cfg.to_dict(), torch.get_num_threads(), str(tmp_path))
        assert seen == [(str(tmp_path), "runs", "hopper-mine.hdf5")]
        assert record == {"run": "runs/hopper/cql-original/seed0", "status": "done", "final_score": 1.0}
        # a node without the driver's folder fails that run, saying so (not as a dead worker)
        record = _run_one(cfg.to_dict(), torch.get_num_threads(), str(tmp_path / "elsewhere"))
        assert record["status"] == "failed" and len(seen) == 1
        assert record["error"].startswith(f"FileNotFoundError: this node has no {tmp_path}/elsewhere, the driver's "
                                          "folder ([Errno 2] No such file or directory")
        assert "a shared filesystem" in record["error"]
        # a node with a folder of its own at the driver's path: the driver's mark is not there
        record = _run_one(cfg.to_dict(), torch.get_num_threads(), str(tmp_path), mark=".torchrl-duq-sweep-1-2")
        assert record["status"] == "failed" and len(seen) == 1
        assert record["error"].startswith(f"FileNotFoundError: this node's {tmp_path}/runs is not the driver's: the mark "
                                          "the driver left there (.torchrl-duq-sweep-1-2) is missing")
        (tmp_path / "runs").mkdir()
        (tmp_path / "runs" / ".torchrl-duq-sweep-1-2").write_text("")
        assert _run_one(cfg.to_dict(), torch.get_num_threads(), str(tmp_path), mark=".torchrl-duq-sweep-1-2")["status"] == "done"

    def test_a_dead_ray_worker_is_recorded_not_raised(self):
        from concurrent.futures.process import BrokenProcessPool

        from torchrl_duq.sweep import _collect

        (cfg,) = expand_grid({"grid": {"algo": ["cql"]}})

        def dead():
            raise BrokenProcessPool("A process in the process pool was terminated abruptly")

        record = _collect(dead, cfg)
        assert record == {
            "run": str(cfg.run_dir()),
            "status": "failed",
            "error": "worker died: BrokenProcessPool: A process in the process pool was terminated abruptly",
        }

    def test_ray_backend(self, tmp_path, hopper_file):
        ray = pytest.importorskip("ray")
        configs = expand_grid(tiny_grid(tmp_path, hopper_file))
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        try:
            records = run_sweep(configs, backend="ray", progress=False)
        finally:
            ray.shutdown()
        assert sorted(r["status"] for r in records) == ["done", "done"]
        by_run = {r["run"]: r for r in records}
        for cfg in configs:  # each record is the run it names, trained to its budget
            files = RunFiles(cfg.run_dir())
            result = files.read_result()
            assert result["steps"] == 20 and result["duq"] == cfg.duq
            assert by_run[str(cfg.run_dir())]["final_score"] == result["final_score"] == files.read_evals()[-1]["score_mean"]
            assert [row["step"] for row in files.read_evals()] == [10, 20]
        # the driver's marks, which each task found on the one node, are gone
        assert not [p for cfg in configs for p in Path(cfg.out_dir).glob(".torchrl-duq-sweep*")]


PARENT = """
import sys, time
from torchrl_duq.sweep import _run_processes

def work(path):
    import os
    open(path, "w").write(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    list(_run_processes([(work, (sys.argv[1],))], parallel=1))
"""


def _touch(path):
    open(path, "w").close()


def test_a_worker_whose_sweep_died_while_it_started_runs_nothing(tmp_path):
    # the death signal is set only once the worker has imported torch: a sweep killed in those
    # seconds leaves a worker whose parent is already another process, and it exits at once
    import multiprocessing as mp
    import os

    from torchrl_duq.sweep import _child

    ctx = mp.get_context("spawn")
    for parent, expected in [(os.getpid(), True), (os.getpid() + 10**6, False)]:
        receive, send = ctx.Pipe(duplex=False)
        marker = tmp_path / f"ran-{expected}"
        worker = ctx.Process(target=_child, args=(send, _touch, (str(marker),), parent))
        worker.start()
        send.close()
        worker.join(120)
        assert marker.exists() is expected
        assert worker.exitcode == (0 if expected else 1)


def _interrupted():
    raise KeyboardInterrupt


def test_a_worker_stopped_by_ctrl_c_exits_without_a_traceback(capfd):
    # Ctrl-C reaches every run's process: each printed a KeyboardInterrupt traceback under the
    # sweep's own one-line message
    import multiprocessing as mp

    from torchrl_duq.sweep import _child

    receive, send = mp.get_context("spawn").Pipe(duplex=False)
    worker = mp.get_context("spawn").Process(target=_child, args=(send, _interrupted, ()))
    worker.start()
    send.close()
    worker.join(120)
    assert worker.exitcode == 130
    assert "Traceback" not in capfd.readouterr().err
    with pytest.raises(EOFError):  # it sent nothing: the sweep reads the run as stopped, not failed
        receive.recv()


@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_local_workers_die_with_the_sweep(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    script, pid_file = tmp_path / "parent.py", tmp_path / "worker.pid"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script), str(pid_file)])
    try:
        for _ in range(600):
            if pid_file.exists() and pid_file.read_text():
                break
            time.sleep(0.1)
        worker = int(pid_file.read_text())
        os.kill(parent.pid, signal.SIGKILL)  # the sweep dies without cleaning up
        parent.wait()
        for _ in range(100):
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            os.kill(worker, signal.SIGKILL)
            pytest.fail("the sweep's worker outlived it")
    finally:
        parent.kill()


class TestTimeLimit:
    def test_a_run_that_would_not_finish_in_time_waits_and_a_shorter_one_starts(self, tmp_path, hopper_file):
        # sac at 1 update/s needs 20 steps * 1.1 = 22 s, over the 15 s limit; td3bc at 100/s needs 0.22 s
        configs = expand_grid(tiny_grid(tmp_path, hopper_file, algo=["sac", "td3bc"]))
        records = run_sweep(configs, parallel=1, threads=1, progress=False, time_limit=15.0,
                            speeds={"sac": 1.0, "td3bc": 100.0})
        by_algo = {r["run"].split("/")[-2].split("-")[0]: r for r in records}
        assert by_algo["td3bc"]["status"] == "done" and by_algo["sac"]["status"] == "deferred"
        # in seconds, where hours to 0.1 read "0.0 h" on both sides
        assert re.fullmatch(r"expected to need 22 s \(20 steps at 1\.00 updates/s\), 1[0-5] s of the time limit left",
                            by_algo["sac"]["error"]), by_algo["sac"]["error"]
        assert RunFiles(configs[0].run_dir()).status() == "new" and not configs[0].run_dir().exists()
        # a run of unmeasured speed is not held back
        (record,) = run_sweep(configs[:1], parallel=1, threads=1, progress=False, time_limit=15.0, speeds={})
        assert record["status"] == "done"
        with pytest.raises(ValueError, match="time_limit \\(--time-limit\\) schedules local runs"):
            run_sweep(configs, backend="ray", progress=False, time_limit=15.0)

    def test_an_algorithm_not_timed_yet_starts_while_time_is_left_and_its_first_run_judges_the_next(
            self, tmp_path, hopper_file, monkeypatch):
        from torchrl_duq import sweep

        configs = expand_grid(tiny_grid(tmp_path, hopper_file, algo=["td3bc"], seed=[0, 1]))
        real, seen = sweep.measured_speeds, []

        def slowed(cfgs, threads=None):  # the speeds the run files hold, as if a million times slower
            assert threads == 1  # the sweep's own count
            speeds = real(cfgs, threads)
            seen.append(speeds)
            return {algo: v / 1e6 for algo, v in speeds.items()}

        monkeypatch.setattr(sweep, "measured_speeds", slowed)
        first, second = run_sweep(configs, parallel=1, threads=1, progress=False, time_limit=60.0, speeds={})
        # no speed before the first run; its own rows timed td3bc before the second was judged
        assert seen[0] == {} and set(seen[1]) == {"td3bc"}
        assert first["status"] == "done" and second["status"] == "deferred"
        assert second["error"].startswith("expected to need ") and "updates/s" in second["error"]
        # with the time spent, an algorithm of unknown speed waits too
        monkeypatch.setattr(sweep, "measured_speeds", lambda cfgs, threads=None: {})
        (record,) = run_sweep(configs[1:], parallel=1, threads=1, progress=False, time_limit=1e-9, speeds={})
        assert record == {"run": str(configs[1].run_dir()), "status": "deferred",
                          "error": "no td3bc speed measured yet, and the time limit is spent"}
        assert RunFiles(configs[1].run_dir()).status() == "new"

    def test_measured_speeds_prefer_this_cpus_rows_and_count_steps_left(self, tmp_path):
        from torchrl_duq._machine import cpu_model
        from torchrl_duq.sweep import expected_seconds, measured_speeds

        configs = expand_grid({"out_dir": str(tmp_path), "base": {"steps": 100},
                               "grid": {"algo": ["cql", "bcq"], "seed": [0, 1]}})
        rows = {("cql", 0): [(6.0, cpu_model()), (8.0, cpu_model())], ("cql", 1): [(10.0, "another CPU")],
                ("bcq", 0): [(6.0, None), (5.0, "another CPU")]}
        for cfg in configs:
            if (cfg.algo, cfg.seed) in rows:
                files = RunFiles(cfg.run_dir())
                files.write_evals([{"step": 10 * (i + 1), "updates_per_s": v, **({"cpu": c} if c else {})}
                                   for i, (v, c) in enumerate(rows[cfg.algo, cfg.seed])])
        # cql: this CPU's rows only (6 and 8); bcq: none timed here, so every row (6 and 5)
        speeds = measured_speeds(configs)
        assert speeds == {"cql": 7.0, "bcq": 5.5}
        by_run = {(c.algo, c.seed): c for c in configs}
        # rows without a checkpoint (a restart) start again from step 0: 100 steps
        assert expected_seconds(by_run["cql", 0], speeds) == pytest.approx(100 / 7.0 * 1.1)
        checkpoint = RunFiles(by_run["cql", 0].run_dir()).checkpoint
        checkpoint.write_bytes(b"")  # unreadable: from the last row, step 20
        assert expected_seconds(by_run["cql", 0], speeds) == pytest.approx(80 / 7.0 * 1.1)
        torch.save({"step": 25, "loss": {"w": torch.zeros(3)}}, checkpoint)  # between evaluations: resumes at 25
        assert expected_seconds(by_run["cql", 0], speeds) == pytest.approx(75 / 7.0 * 1.1)
        torch.save({"step": 10}, checkpoint)  # older than the rows (a backup's): the run re-does them
        assert expected_seconds(by_run["cql", 0], speeds) == pytest.approx(90 / 7.0 * 1.1)
        assert expected_seconds(by_run["cql", 0], {}) is None

    def test_measured_speeds_prefer_rows_at_the_sweeps_thread_count(self, tmp_path, capsys):
        # rows timed alone at 16 threads would time a --parallel 16 --threads 1 sweep several times
        # too fast: the rows at the sweep's own count time it where there are any
        import yaml

        from torchrl_duq._machine import cpu_model
        from torchrl_duq.cli import main
        from torchrl_duq.sweep import measured_speeds

        grid = tmp_path / "grid.yaml"
        grid.write_text(yaml.safe_dump({"out_dir": str(tmp_path / "runs"), "base": {"steps": 36000},
                                        "grid": {"algo": ["cql", "bcq"], "seed": [0, 1]}}))
        by_run = {(c.algo, c.seed): c for c in expand_grid(load_grid(grid))}
        rows = {("cql", 0): [(20.0, 16), (30.0, 16)], ("cql", 1): [(5.0, 1), (6.0, 1)], ("bcq", 0): [(40.0, 16)],
                ("bcq", 1): [(10.0, None)]}
        for key, timed in rows.items():
            RunFiles(by_run[key].run_dir()).write_evals(
                [{"step": 5000 * (i + 1), "updates_per_s": v, "cpu": cpu_model(), **({"threads": n} if n else {})}
                 for i, (v, n) in enumerate(timed)])
        configs = list(by_run.values())
        assert measured_speeds(configs, 1) == {"cql": 5.5, "bcq": 25.0}  # bcq: no row at 1 thread, so all (40, 10)
        assert measured_speeds(configs, 16) == {"cql": 25.0, "bcq": 40.0}
        assert measured_speeds(configs) == {"cql": 13.0, "bcq": 25.0}  # no count given: every row (5, 6, 20, 30)
        assert main(["sweep", str(grid), "--dry-run", "--threads", "1"]) == 0
        out = capsys.readouterr().out.splitlines()
        assert out[0] == ("note: bcq is timed by rows at other torch thread counts (16, threads not recorded), none at "
                          "this sweep's 1 per run; the time limit's estimates for it are rough until a run of it at "
                          "that count records its own rows")
        assert not any(line.startswith("note: cql") for line in out)
        assert f"restart      {tmp_path}/runs/hopper/cql-original/seed0  ~2.0 h" in out  # 36,000 steps at 5.5, plus 10%

    def test_measured_speeds_count_only_rows_of_the_device_a_run_trains_on(self, tmp_path):
        # a GPU's speed does not time a CPU run, nor the reverse; rows before rows recorded their
        # device take their run's config.json's
        from torchrl_duq._machine import cpu_model
        from torchrl_duq.sweep import measured_speeds

        spec = {"out_dir": str(tmp_path), "base": {"steps": 100}, "grid": {"algo": ["cql"], "seed": [0, 1, 2]}}
        cpu_runs = expand_grid(spec)
        rows = {0: [(300.0, "cuda"), (6.0, "cpu")], 1: [(200.0, None)], 2: [(8.0, None)]}
        for cfg in cpu_runs:
            files = RunFiles(cfg.run_dir())
            files.write_evals([{"step": 10 * (i + 1), "updates_per_s": v, "cpu": cpu_model(), **({"device": d} if d else {})}
                               for i, (v, d) in enumerate(rows[cfg.seed])])
            files.write_json(files.config, {"device": "cuda:0" if cfg.seed == 1 else "cpu"})
        assert measured_speeds(cpu_runs) == {"cql": 7.0}  # 6 and 8
        gpu_runs = expand_grid({**spec, "base": {"steps": 100, "device": "cuda"}})
        assert measured_speeds(gpu_runs) == {"cql": 250.0}  # 300 and 200

    def test_cli_notes_an_algorithm_timed_only_by_other_cpus_rows(self, tmp_path, capsys, monkeypatch):
        # a time limit judged by another processor's speed can start a run that does not finish
        # in time: the sweep says which algorithms it times so, and by which CPUs
        import yaml

        from torchrl_duq._machine import cpu_model
        from torchrl_duq.cli import main

        grid = tmp_path / "grid.yaml"
        grid.write_text(yaml.safe_dump({"out_dir": str(tmp_path / "runs"), "base": {"steps": 36000},
                                        "grid": {"algo": ["bcq", "cql", "iql"], "seed": [0, 1]}}))
        by_run = {(c.algo, c.seed): c for c in expand_grid(load_grid(grid))}
        rows = {("bcq", 0): [(6.0, "Intel(R) Xeon(R) Processor")], ("bcq", 1): [(5.0, None)],
                ("cql", 0): [(7.0, "Intel(R) Xeon(R) Processor")], ("cql", 1): [(9.0, cpu_model())],
                ("iql", 0): [(60.0, "Intel(R) Xeon(R) Processor")]}
        for key, timed in rows.items():
            RunFiles(by_run[key].run_dir()).write_evals(
                [{"step": 5000, "updates_per_s": v, **({"cpu": c} if c else {})} for v, c in timed])
        note = ("note: bcq is timed by rows of other CPUs (CPU not recorded, Intel(R) Xeon(R) Processor), none of "
                f"this one ({cpu_model()}); its speed here may differ, so the time limit's estimates for it are "
                "rough until a run of it here records its own rows")
        assert main(["sweep", str(grid), "--dry-run", "--only", "algo=bcq,cql"]) == 0
        out = capsys.readouterr().out.splitlines()
        # cql has a row of this CPU: no note; iql is not selected
        assert out[0] == note and not any(line.startswith("note:") for line in out[1:])
        assert f"restart      {tmp_path}/runs/hopper/bcq-original/seed0  ~2.0 h" in out  # 36,000 steps at 5.5 (6 and 5), plus 10%
        assert main(["sweep", str(grid), "--dry-run", "--only", "algo=iql"]) == 0
        assert capsys.readouterr().out.splitlines()[0].startswith("note: iql is timed by rows of other CPUs "
                                                                  "(Intel(R) Xeon(R) Processor), none of this one")
        # a GPU run is timed by GPU rows, which name no CPU to compare
        assert main(["sweep", str(grid), "--dry-run", "--only", "algo=bcq", "--device", "cuda"]) == 0
        assert not any(line.startswith("note:") for line in capsys.readouterr().out.splitlines())
        # an algorithm whose selected runs are all finished is not timed, so not noted
        from torchrl_duq import sweep

        monkeypatch.setattr(sweep, "_status", lambda cfg: "finished" if cfg.algo == "bcq" else "new")
        assert main(["sweep", str(grid), "--dry-run", "--only", "algo=bcq"]) == 0
        assert not any(line.startswith("note:") for line in capsys.readouterr().out.splitlines())

    def test_cli_time_limit_and_dry_run_estimates(self, tmp_path, capsys):
        import yaml

        from torchrl_duq._machine import cpu_model
        from torchrl_duq.cli import main

        grid = tmp_path / "grid.yaml"
        grid.write_text(yaml.safe_dump({"out_dir": str(tmp_path / "runs"), "base": {"steps": 36000},
                                        "grid": {"algo": ["cql"], "seed": [0, 1]}}))
        (cfg, _) = expand_grid(load_grid(grid))
        RunFiles(cfg.run_dir()).write_evals([{"step": 5000, "updates_per_s": 11.0, "cpu": cpu_model()}])
        assert main(["sweep", str(grid), "--dry-run"]) == 0
        # 36,000 steps at 11 updates/s, plus 10%: 1.0 h
        assert capsys.readouterr().out.splitlines() == [
            f"restart      {tmp_path}/runs/hopper/cql-original/seed0  ~1.0 h",
            f"new          {tmp_path}/runs/hopper/cql-original/seed1  ~1.0 h", "2 runs"]
        # --device times the runs by rows of that device: none on a GPU yet, so no estimate
        assert main(["sweep", str(grid), "--dry-run", "--device", "cuda"]) == 0
        assert capsys.readouterr().out.splitlines() == [
            f"restart      {tmp_path}/runs/hopper/cql-original/seed0",
            f"new          {tmp_path}/runs/hopper/cql-original/seed1", "2 runs"]
        with pytest.raises(SystemExit):
            main(["sweep", str(grid), "--time-limit", "2 hours"])
        assert "Not a duration: '2 hours'; write e.g. 2h30m" in capsys.readouterr().err
        assert main(["sweep", str(grid), "--time-limit", "30m"]) == 0
        out = capsys.readouterr().out.splitlines()
        assert "0 done, 0 already finished, 0 being trained by another process, 0 failed, 2 left for next time (--time-limit)" in out
        assert f"deferred {tmp_path}/runs/hopper/cql-original/seed1: expected to need 1.0 h (36,000 steps at 11.0 updates/s), 30 min of the time limit left" in out


def test_records_come_back_in_the_grids_order_whatever_order_the_runs_finish_in(tmp_path, monkeypatch):
    # they came back as the runs finished (skipped ones first), so that record i was not config i
    from torchrl_duq import sweep
    from torchrl_duq.train import TrainConfig

    configs = expand_grid({"out_dir": str(tmp_path), "base": {"algo": "td3bc"}, "grid": {"seed": [0, 1, 2, 3]}})
    monkeypatch.setattr(sweep, "_status", lambda cfg: "finished" if cfg.seed == 2 else "new")

    def finishing_backwards(jobs, parallel, admit):
        for index in reversed(range(len(jobs))):
            cfg = TrainConfig(**jobs[index][1][0])
            yield index, {"run": str(cfg.run_dir()), "status": "done", "final_score": float(cfg.seed)}, 0

    monkeypatch.setattr(sweep, "_run_processes", finishing_backwards)
    records = run_sweep(configs, parallel=1, threads=1, progress=False)
    assert [r["run"] for r in records] == [str(c.run_dir()) for c in configs]
    assert [r["status"] for r in records] == ["done", "done", "skipped", "done"]
    assert [r.get("final_score") for r in records] == [0.0, 1.0, None, 3.0]


def test_the_cli_reads_each_runs_status_once(tmp_path, monkeypatch, capsys):
    # the listing, the device check and the sweep share one read of the run files
    import yaml

    import torchrl_duq.sweep as sweep
    from torchrl_duq.cli import main

    grid = tmp_path / "grid.yaml"
    grid.write_text(yaml.safe_dump(tiny_grid(tmp_path / "runs", tmp_path / "hopper.hdf5")))
    read = []
    monkeypatch.setattr(sweep, "_status", lambda cfg: read.append(cfg.duq) or "finished")
    for extra in ([], ["--time-limit", "1h"]):
        read.clear()
        assert main(["sweep", str(grid), *extra]) == 0
        assert sorted(read) == [False, True]
        assert "0 done, 2 already finished, 0 being trained by another process, 0 failed" in capsys.readouterr().out
    configs = expand_grid(load_grid(grid))
    with pytest.raises(ValueError, match="statuses has 1 entries for 2 configs: give one per config"):
        run_sweep(configs, statuses=["finished"], progress=False)
    read.clear()
    assert [r["status"] for r in run_sweep(configs, statuses=["finished"] * 2, progress=False)] == ["skipped"] * 2
    assert read == []
