"""``torchrl-duq report``: the paper's Table 1 and learning curves from run files.

Reads every run directory under ``RUNS_DIR`` (a ``config.json`` with an
``evals.jsonl``, as :func:`torchrl_duq.train.train` writes them) and writes:

- ``table1.md``: mean ± SD over seeds of the final D4RL normalised score, one
  row per algorithm and reward (original, DUQ), one column per environment;
  the better reward of each algorithm and environment in bold (the paper bolds
  only the cells where DUQ is better). SDs are population SDs (ddof = 0); a cell
  with one seed shows no SD. Only finished runs (with a ``result.json``) enter
  the table.
- ``curves_<env>.png``: the normalised score against epochs, averaged over
  seeds (a band of ± SD where there are several) and smoothed with a moving
  average, original (dashed) vs DUQ (solid) for each algorithm (the paper's
  Figures 4 to 6). Unfinished runs are drawn too, up to the evaluations all
  seeds of a group reached.
- ``README.md``: the whole results page — what has run (against the grid
  files, when given), the budget next to the paper's, our Table 1 and the
  paper's, DUQ minus original side by side, the DUQ-settings sweeps (``--sweep``,
  a section each), the curves, and a reading whose every number is computed here. Nothing in it
  is typed by hand: rerun the command after more runs finish.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Sequence

import numpy as np

from torchrl_duq.envs import ENVS
from torchrl_duq.sweep import speed_text
from torchrl_duq.train.config import TrainConfig, _resolved

__all__ = [
    "PAPER_TABLE1",
    "collect_grid_runs",
    "collect_runs",
    "grid_status",
    "kept_share_table",
    "moving_average",
    "paper_epochs",
    "plot_curves",
    "readme",
    "sweep_table",
    "table1",
    "update_speeds",
    "write_report",
]

ALGO_ORDER = ("cql", "bcq", "sac", "iql", "td3bc")
ALGO_NAMES = {"cql": "CQL", "bcq": "BCQ", "sac": "SAC", "iql": "IQL", "td3bc": "TD3+BC"}

#: The paper's Table 1: (algorithm, reward) -> env -> (mean, SD) of the D4RL normalised
#: score over two seeds, on D4RL's own ``*-medium-v?`` datasets.
PAPER_TABLE1: dict[tuple[str, str], dict[str, tuple[float, float]]] = {
    ("cql", "original"): {"hopper": (79.84, 4.98), "halfcheetah": (24.38, 1.69), "walker2d": (75.73, 0.92), "ant": (4.77, 0.16)},
    ("cql", "DUQ"): {"hopper": (30.01, 0.03), "halfcheetah": (40.21, 5.42), "walker2d": (81.35, 0.26), "ant": (18.33, 3.25)},
    ("bcq", "original"): {"hopper": (74.48, 2.95), "halfcheetah": (41.09, 0.07), "walker2d": (69.55, 2.9), "ant": (75.99, 3.46)},
    ("bcq", "DUQ"): {"hopper": (30.25, 0.05), "halfcheetah": (43.29, 0.02), "walker2d": (72.17, 1.70), "ant": (90.35, 0.43)},
    ("sac", "original"): {"hopper": (0.71, 0.04), "halfcheetah": (10.96, 3.03), "walker2d": (1.89, 1.61), "ant": (-46.72, 0.17)},
    ("sac", "DUQ"): {"hopper": (0.75, 0.02), "halfcheetah": (41.63, 1.64), "walker2d": (1.61, 1.42), "ant": (-46.62, 0.13)},
}
#: The paper's training budget (Table 2), in epochs over the 1M-transition dataset; on ant,
#: 250 for every algorithm: Table 2 gives 250 for ant's DUQ rows and no epochs for its original
#: rows, which are taken to have run as long (an assumption; the page says so).
PAPER_EPOCHS = {"cql": 400, "bcq": 400, "sac": 250}
PAPER_EPOCHS_ANT = 250


def paper_epochs(algo: str, env: str) -> int | None:
    """The paper's epochs for one algorithm on one environment (None: not in the paper).

    Examples:
        >>> paper_epochs("cql", "hopper"), paper_epochs("cql", "ant"), paper_epochs("iql", "hopper")
        (400, 250, None)
    """
    if algo not in PAPER_EPOCHS:
        return None
    return PAPER_EPOCHS_ANT if env == "ant" else PAPER_EPOCHS[algo]
#: Where D4RL's own medium datasets sit, in normalised score (as issue 4 gives them).
D4RL_MEDIUM_SCORES = {"hopper": 44.0, "halfcheetah": 41.0, "walker2d": 62.0, "ant": 80.0}


def _read_run(run_dir: str | Path, steps: int | None = None) -> dict | None:
    """One run's files, or None when it has no evaluation yet.

    Its result counts (else ``result`` is None: in progress) only if it is the
    last word of the run (no evaluation after it, and its config's budget no
    larger: a run extended to more steps leaves its old result behind) and,
    given ``steps``, reached that budget.
    """
    from torchrl_duq.train.loop import RunFiles  # (here: the report's help starts without torch)

    files = RunFiles(run_dir)
    evals, config = files.read_evals(), files.read_config()
    if not evals or config is None:
        return None
    # the budget asked for (a grid's), else the run's own: a run extended past a grid's budget
    # keeps that grid's result until its next evaluation (the sweep skips it still: its result
    # is there, with its row)
    result = files.finished_result(steps if steps is not None else config.get("steps") or 0)
    if result is not None and evals[-1]["step"] != result["steps"]:
        result = None
    return {"dir": files.dir, "config": TrainConfig.with_defaults(config), "evals": evals, "result": result,
            "stale": _stale_settings(config) if result is not None else None}


def _is_stale(run: dict) -> bool:
    return run["result"] is not None and bool(run.get("stale"))


def _current(runs) -> list[dict]:
    """The runs but those finished under other algorithm settings than this code's."""
    return [run for run in runs if not _is_stale(run)]


def _stale_settings(config: dict) -> str | None:
    """How a run's recorded algorithm settings differ from this code's (None: they agree, or none recorded)."""
    from torchrl_duq.train.factories import settings_for
    from torchrl_duq.train.loop import settings_differences

    if config.get("loss_settings") is None:
        return None  # nothing recorded to compare (and no agent to build)
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    now = settings_for(TrainConfig.from_dict({k: v for k, v in config.items() if k in names}))
    return _settings_text(settings_differences(config, now)) or None


def _settings_text(differences: dict[str, tuple]) -> str:
    return ", ".join(f"{k} {was!r} (now {now!r})" for k, (was, now) in differences.items())


def collect_runs(runs_dir: str | Path) -> list[dict]:
    """Every run under ``runs_dir``: ``{"dir", "config", "evals", "result"}`` (``result`` None if unfinished).

    Examples:
        >>> import tempfile
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_duq import make_env
        >>> from torchrl_duq.train import TrainConfig, train
        >>> data = make_env("hopper", seed=0).rollout(200, break_when_any_done=False)
        >>> out = tempfile.mkdtemp()
        >>> for seed in (0, 1):
        ...     rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200))
        ...     _ = rb.extend(data)
        ...     _ = train(TrainConfig(algo="td3bc", dataset="hopper-random", seed=seed, steps=20, batch_size=32,
        ...         hidden=(16,), eval_interval=10, eval_episodes=1, eval_max_steps=20, out_dir=out, progress=False), rb)
        >>> [(run["config"]["seed"], run["result"]["steps"], len(run["evals"])) for run in collect_runs(out)]
        [(0, 20, 2), (1, 20, 2)]
    """
    runs = [_read_run(config.parent) for config in sorted(Path(runs_dir).rglob("config.json"))]
    return [run for run in runs if run is not None]


def collect_grid_runs(grid_path: str | Path) -> list[dict]:
    """The runs of a grid file's configurations that have started, wherever their ``out_dir`` puts them.

    A settings sweep may share runs with another grid (a setting equal to Table 1's
    points its ``out_dir`` at Table 1's runs, so they are trained once).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> grid = Path(tempfile.mkdtemp()) / "grid.yaml"
        >>> _ = grid.write_text(f"out_dir: {grid.parent}\\ngrid:\\n  seed: [0, 1]\\n")
        >>> collect_grid_runs(grid)  # nothing has run yet
        []
    """
    from torchrl_duq.sweep import expand_grid, load_grid

    runs = [_read_run(cfg.run_dir(), cfg.steps) for cfg in expand_grid(load_grid(grid_path))]
    return [run for run in runs if run is not None]


def _sweep_runs(sweep) -> list[dict]:
    """One ``--sweep``: a grid file (its configurations' runs) or a folder (every run under it)."""
    if not Path(sweep).exists():
        raise FileNotFoundError(f"--sweep {sweep}: no such grid file or run folder; give the sweep's grid file "
                                "(e.g. results/grid_clusters.yaml) or the folder its runs are under.")
    if Path(sweep).is_file():
        return collect_grid_runs(sweep)
    return collect_runs(sweep)


def _sweeps(sweep_dir) -> list[list[dict]]:
    """``sweep_dir``: ``None``, one grid file or folder, or a sequence of them; one list of runs each
    (a sweep given twice is read once)."""
    if sweep_dir is None:
        return []
    if isinstance(sweep_dir, (str, Path)):
        sweep_dir = [sweep_dir]
    unique = list({Path(sweep).resolve(): sweep for sweep in sweep_dir}.values())
    return [_sweep_runs(sweep) for sweep in unique]


#: Table 1's rows per algorithm: the original reward, DUQ weighing s' (the paper's Eq. 7) and, where
#: such runs exist, DUQ weighing s (``weight_on="current"``, its Algorithm 2)
DUQ_CURRENT = "DUQ W(s)"
#: DUQ with the reward scale of the original reward (reward_scale_on="original"), a control of IQL's
DUQ_SCALED = "DUQ, original's scale"
REWARDS = ("original", "DUQ", DUQ_CURRENT, DUQ_SCALED)
#: what a row of a variant of DUQ adds to the algorithm's name, where rows are named by algorithm
_VARIANT = {"DUQ": "", DUQ_CURRENT: " W(s)", DUQ_SCALED: " (original's scale)"}


def _reward(run: dict) -> str:
    cfg = run["config"]
    if not cfg["duq"]:
        return "original"
    if cfg.get("reward_scale_on", "shaped") == "original":
        return DUQ_SCALED
    return DUQ_CURRENT if cfg.get("weight_on", "next") == "current" else "DUQ"


def _envs(runs: list[dict]) -> list[str]:
    present = {run["config"]["env"] for run in runs}
    return [env for env in ENVS if env in present]


def moving_average(values, window: int) -> np.ndarray:
    """Trailing moving average; the first points average what there is so far.

    Examples:
        >>> moving_average([0.0, 2.0, 4.0, 6.0], 2)
        array([0., 1., 3., 5.])
    """
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"The moving-average window must be a positive number of evaluations, got {window!r}.")
    values = np.asarray(values, dtype=float)
    cumsum = np.concatenate([[0.0], np.cumsum(values)])
    idx = np.arange(1, len(values) + 1)
    start = np.maximum(idx - window, 0)
    return (cumsum[idx] - cumsum[start]) / (idx - start)


def final_scores(runs: list[dict]) -> dict[tuple[str, str, str], list[float]]:
    """``(algo, reward, env) -> [final score of each finished seed]``."""
    scores = defaultdict(list)
    for run in runs:
        if run["result"] is not None:
            cfg = run["config"]
            scores[cfg["algo"], _reward(run), cfg["env"]].append(run["result"]["final_score"])
    return dict(scores)


def _markdown_table1(cells: dict, envs: list[str], header: list[str], fmt) -> str:
    # cells: (algo, reward, env) -> values; fmt(values) -> (mean, text)
    lines = ["| Algorithm | Reward | " + " | ".join(header) + " |", "|---|---|" + "---|" * len(envs)]
    algos = [a for a in ALGO_ORDER if any(key[0] == a for key in cells)]
    for algo in algos:
        # the rows of DUQ's variants (W(s), the original's scale) only where such runs exist
        rewards = [r for r in REWARDS if r in ("original", "DUQ") or any(k[:2] == (algo, r) for k in cells)]
        for reward in rewards:
            row = []
            for env in envs:
                values = cells.get((algo, reward, env))
                if not values:
                    row.append("–")
                    continue
                mean, text = fmt(values)
                others = [fmt(cells[algo, r, env])[0] for r in rewards if r != reward and cells.get((algo, r, env))]
                row.append(f"**{text}**" if others and mean > max(others) else text)
            lines.append(f"| {ALGO_NAMES.get(algo, algo)} | {reward} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _mean_sd(values) -> tuple[float, str]:
    """``(mean, "mean ± SD (n=N)")``, the SD over seeds with ddof = 0; one seed has no SD to show.

    Examples:
        >>> _mean_sd([1.0, 3.0])[1], _mean_sd([5.0])[1]
        ('2.00 ± 1.00 (n=2)', '5.00 (n=1)')
    """
    mean = float(np.mean(values))
    if len(values) < 2:
        return mean, f"{mean:.2f} (n={len(values)})"
    return mean, f"{mean:.2f} ± {float(np.std(values)):.2f} (n={len(values)})"


#: the caption line of table1.md (the results page gives its own, longer one)
TABLE1_CAPTION = (
    "Final normalised score: mean ± SD over finished seeds (ddof = 0; no SD for one seed) of the last "
    "evaluation's mean over its episodes; the better reward per algorithm and environment in bold.\n\n"
)


def table1(runs: list[dict], *, file_decimals: dict[str, int] | None = None) -> str:
    """The markdown Table 1 of finished runs: mean ± SD (over seeds, ddof=0) of the final normalised score.

    ``file_decimals`` (per environment) prints the dataset files' return means in the mixed-file
    warnings; by default the decimals that tell ``runs``' files apart.

    Examples:
        >>> from torchrl_duq.train import TrainConfig
        >>> def run(duq, seed, score):
        ...     cfg = TrainConfig(algo="cql", dataset="hopper-medium", duq=duq, seed=seed).validate().to_dict()
        ...     return {"config": cfg, "result": {"steps": 50000, "final_score": score}}
        >>> print(table1([run(False, 0, 20.0), run(False, 1, 30.0), run(True, 0, 33.0), {**run(True, 1, 0.0), "result": None}]))
        | Algorithm | Reward | hopper-medium |
        |---|---|---|
        | CQL | original | 25.00 ± 5.00 (n=2) |
        | CQL | DUQ | **33.00 (n=1)** |
        <BLANKLINE>
    """
    finished = [run for run in runs if run["result"] is not None]
    if not finished:
        return "No finished runs yet.\n"
    envs = _envs(finished)
    datasets = defaultdict(set)
    for run in finished:
        datasets[run["config"]["env"]].add(Path(str(run["config"]["dataset"])).name.split(".")[0])
    header = [next(iter(datasets[env])) if len(datasets[env]) == 1 else env for env in envs]
    note = (
        f"\n{DUQ_CURRENT}: DUQ weighing each transition by its state s (`weight_on=\"current\"`, the paper's "
        "Algorithm 2); DUQ weighs its next state s' (Eq. 7).\n"
        if any(_reward(run) == DUQ_CURRENT for run in finished) else ""
    ) + (
        f"\n{DUQ_SCALED}: DUQ with the reward scale fitted on the original reward of its own dataset file "
        "(`reward_scale_on=\"original\"`), where DUQ fits it on the shaped reward.\n"
        if any(_reward(run) == DUQ_SCALED for run in finished) else ""
    )
    return (_markdown_table1(final_scores(finished), envs, header, _mean_sd) + note
            + _mixed_settings(finished, decimals=file_decimals) + _mixed_rewards(finished, file_decimals))


def _files_text(means, decimals: int) -> str:
    return " / ".join(sorted(_instance_text(mean, decimals) for mean in means))


def _files_by_reward(runs: list[dict]) -> dict[tuple[str, str], dict[str, set]]:
    """``(algo, env) -> reward -> {dataset file}``: the recorded files each reward's seeds trained on
    (``None`` for a run of older code, which did not record its file)."""
    files = defaultdict(lambda: defaultdict(set))
    for run in runs:
        files[run["config"]["algo"], run["config"]["env"]][_reward(run)].add(_data_instance(run))
    return files


def _mixed_rewards(finished: list[dict], decimals: dict[str, int] | None = None) -> str:
    """A warning line per algorithm and environment whose rewards' seeds trained for different budgets
    (steps and batch size: Table 1 counts each run finished at its own budget, whatever a grid asks now)
    or on different files of the dataset (a comparison of DUQ with the original across samples of the
    data), else nothing."""
    files, budgets = _files_by_reward(finished), defaultdict(lambda: defaultdict(set))
    for run in finished:
        budgets[run["config"]["algo"], run["config"]["env"]][_reward(run)].add(
            f"{run['result']['steps']:,} steps of {run['config']['batch_size']}")
    decimals = {**_mean_decimals(finished), **(decimals or {})}
    lines = []
    for (algo, env), by_reward in sorted(budgets.items()):
        if len({frozenset(v) for v in by_reward.values()}) > 1:
            what = "; ".join(f"{reward} {' / '.join(sorted(by_reward[reward]))}" for reward in REWARDS if reward in by_reward)
            lines.append(f"\nWarning: {ALGO_NAMES.get(algo, algo)} on {env} compares rewards trained for different "
                         f"budgets ({what}).\n")
    for (algo, env), by_reward in sorted(files.items()):
        # files not recorded (runs of older code) cannot be told apart: only recorded ones are compared
        known = [frozenset(v) for v in by_reward.values() if None not in v]
        if len(known) > 1 and len(set(known)) > 1:
            what = "; ".join(f"{reward} on {_files_text(by_reward[reward], decimals[env])}"
                             for reward in REWARDS if reward in by_reward)
            lines.append(f"\nWarning: {ALGO_NAMES.get(algo, algo)} on {env} compares rewards trained on different "
                         f"files of the dataset ({what}).\n")
    return "".join(lines)


def _on_other_files(finished: list[dict]) -> set[tuple[str, str, str]]:
    """``(algo, env, reward)`` of the DUQ rows whose seeds' recorded dataset files are not those of
    the same algorithm's original-reward seeds on that environment (files not recorded, by runs of
    older code, cannot be told apart and are not counted)."""
    return {
        (algo, env, reward)
        for (algo, env), by_reward in _files_by_reward(finished).items()
        for reward, theirs in by_reward.items()
        if reward != "original" and "original" in by_reward
        and None not in theirs | by_reward["original"] and theirs != by_reward["original"]
    }


#: What the seeds of one cell must share to be averaged together: every setting of the training
#: but the seed, the budget (compared on its own) and how the run was executed (where its files go,
#: its device, threads, logger, checkpoints, kernels and progress bar).
_CELL_SETTINGS = (
    "dataset", "batch_size", "n_clusters", "sigmoid_range", "weight_on", "actor_lr", "critic_lr", "gamma",
    "tau", "hidden", "vae_hidden", "loss_kwargs", "state_norm", "reward_scale", "reward_scale_on",
    "eval_episodes", "eval_max_steps", "bf16",
)
#: The settings a cell's seeds may differ in: the cell itself (algo, env, duq), the seed, the budget,
#: and how the run was executed; every other TrainConfig field is one of _CELL_SETTINGS (a test says so).
_FREE_SETTINGS = ("algo", "env", "duq", "seed", "steps", "eval_interval", "checkpoint_interval", "out_dir",
                  "resume", "logger", "fast_kernels", "device", "num_threads", "progress")


def _table1_cell(run: dict) -> tuple[str, str, str]:
    return run["config"]["algo"], _reward(run), run["config"]["env"]


def _table1_cell_name(cell: tuple[str, str, str]) -> str:
    algo, reward, env = cell
    return f"{ALGO_NAMES.get(algo, algo)} {reward} on {env}"


def _mixed_settings(finished: list[dict], cell=_table1_cell, name=_table1_cell_name, decimals=None) -> str:
    """A warning line per cell whose seeds ran with different settings or data (else nothing).

    ``cell(run)`` is the cell a run counts in (Table 1's by default), ``name(cell)`` how the warning names it,
    ``decimals`` (per environment) those of the files' return means (default: what tells ``finished``'s apart).
    """
    cells = defaultdict(lambda: defaultdict(set))
    for run in finished:
        cfg = run["config"]
        values = cells[cell(run)]
        values["steps"].add(run["result"]["steps"])
        # the settings the run reads, a preprocessing left to the algorithm's paper (None) as it applies it
        resolved = _resolved(cfg)
        for key in _CELL_SETTINGS:
            if TrainConfig.reads(cfg["algo"], cfg["duq"], key):
                values[key].add(json.dumps(resolved.get(key), sort_keys=True))
        if cfg.get("loss_settings") is not None:  # recorded by runs started since it exists
            values["loss_settings"].add(json.dumps(cfg["loss_settings"], sort_keys=True))
        values["dataset generator"].add(f"v{_generator_version(run)}")
        values["dataset file"].add(_data_instance(run))
    lines = []
    decimals = {**_mean_decimals(finished), **(decimals or {})}
    envs = {cell(run): run["config"]["env"] for run in finished}
    for key, values in sorted(cells.items()):
        values["dataset file"] = {_instance_text(mean, decimals[envs[key]]) for mean in values["dataset file"]}
        mixed = {k: sorted(map(str, v)) for k, v in values.items() if len(v) > 1}
        if mixed:
            what = "; ".join(f"{k} {' / '.join(v)}" for k, v in mixed.items())
            lines.append(f"\nWarning: the seeds of {name(key)} differ in {what}.\n")
    return "".join(lines)


def paper_table1(envs: list[str] | None = None) -> str:
    """The paper's Table 1 in the same layout (its n is 2 seeds)."""
    envs = envs or [env for env in ENVS if env in PAPER_TABLE1["cql", "original"]]
    cells = {(algo, reward, env): PAPER_TABLE1[algo, reward][env] for algo, reward in PAPER_TABLE1 for env in envs}
    return _markdown_table1(
        cells, envs, [f"{env}-medium" for env in envs], lambda v: (v[0], f"{v[0]:.2f} ± {v[1]:.2f}")
    )


def _mean_curve(group: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and SD of the score over seeds at the evaluation steps all of them reached.

    Seeds are matched by gradient step (not by row: seeds evaluated at other intervals
    meet only where their steps do); the x axis is the first seed's epochs at those steps.
    """
    by_step = [{row["step"]: row for row in run["evals"]} for run in group]
    steps = sorted(set.intersection(*(set(rows) for rows in by_step)))
    epochs = np.array([by_step[0][s]["epoch"] for s in steps])
    scores = np.array([[rows[s]["score_mean"] for s in steps] for rows in by_step])
    return epochs, scores.mean(0), scores.std(0)


def _curve_key(run: dict) -> tuple:
    """What makes a curve: runs of one algorithm and reward with the same DUQ settings and dataset."""
    cfg = run["config"]
    duq = (cfg.get("weight_on", "next"), cfg["n_clusters"], tuple(cfg["sigmoid_range"])) if cfg["duq"] else ()
    return (cfg["algo"], _reward(run), duq, str(cfg["dataset"]))


def plot_curves(runs: list[dict], out_dir: str | Path, *, window: int = 5) -> list[Path]:
    """One learning-curve PNG per environment; returns their paths.

    Each curve is one algorithm and reward (and DUQ setting and dataset): the mean over its
    seeds at the steps all of them reached, a moving average of ``window`` evaluations, with
    a band of one SD where there are two seeds or more. Where some of its seeds have finished,
    the curve is theirs: a seed still training would cut it to the steps that seed has reached
    (its label counts the seeds left out).

    Examples:
        >>> import tempfile
        >>> from torchrl_duq.train import TrainConfig
        >>> def run(duq, seed, scores):
        ...     cfg = TrainConfig(algo="cql", dataset="hopper-medium", duq=duq, seed=seed).validate().to_dict()
        ...     rows = [{"step": 5000 * (i + 1), "epoch": 1.28 * (i + 1), "score_mean": s} for i, s in enumerate(scores)]
        ...     return {"config": cfg, "evals": rows, "result": None}
        >>> runs = [run(False, 0, [10.0, 20.0]), run(False, 1, [12.0, 24.0]), run(True, 0, [15.0, 30.0])]
        >>> [path.name for path in plot_curves(runs, tempfile.mkdtemp())]
        ['curves_hopper.png']
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_duq.train.loop import _atomic_write

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for env in _envs(runs):
        groups = defaultdict(list)
        for run in runs:
            if run["config"]["env"] == env:
                groups[_curve_key(run)].append(run)
        datasets = {key[3] for key in groups}
        fig, ax = plt.subplots(figsize=(7, 4.5))
        colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        for key, group in sorted(groups.items(), key=lambda kv: (ALGO_ORDER.index(kv[0][0]), kv[0][1:])):
            algo, reward, duq, dataset = key
            drawn = [run for run in group if run["result"] is not None] or group
            epochs, scores, spread = _mean_curve(drawn)
            color = colors[ALGO_ORDER.index(algo) % len(colors)]
            label = f"{ALGO_NAMES[algo]} – {reward}"
            if duq:
                weight_on, n_clusters, (low, high) = duq
                label += f" [{low:g},{high:g}] – {n_clusters} clusters"
            label += f" – {Path(dataset).name}" if len(datasets) > 1 else ""
            mean = moving_average(scores, window)
            left_out = len(group) - len(drawn)
            ax.plot(
                epochs,
                mean,
                linestyle={"original": "--", "DUQ": "-", DUQ_SCALED: "-."}.get(reward, ":"),
                marker="o" if len(epochs) == 1 else None,  # one evaluation is a point, not a line
                color=color,
                label=f"{label} ({len(drawn)} seed{'s' if len(drawn) > 1 else ''}"
                      + (f"; {left_out} in progress not drawn" if left_out else "") + ")",
            )
            if len(drawn) > 1:
                sd = moving_average(spread, window)
                ax.fill_between(epochs, mean - sd, mean + sd, color=color, alpha=0.12, linewidth=0)
        ax.set_xlabel("epoch (passes over the dataset)")
        ax.set_ylabel(f"normalised score (moving average of {window})")
        ax.set_title(f"{env}: original vs DUQ reward")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / f"curves_{env}.png"
        _atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
        plt.close(fig)
        paths.append(path)
    return paths


def grid_status(grid_path: str | Path) -> dict:
    """Where a sweep grid stands, from its run files (checkpoints are not needed).

    Returns:
        ``{"grid", "runs", "finished", "in_progress": [(run_dir, step, steps)], "restarted",
        "not_started", "plan", "steps_left"}``; a run is in progress when it has evaluations but no
        ``result.json`` at its steps; ``restarted`` maps the in-progress runs that train again
        without their checkpoint to the earlier training's ``(rows, last step)``
        (``evals.previous.jsonl``); ``plan`` says in words how many runs of each algorithm and budget the grid holds;
        ``steps_left`` maps each algorithm to the gradient steps its unfinished runs still need
        (counted from their last evaluation, as a resumed run may redo the steps after it);
        ``stale`` lists ``(run_dir, how)`` for the runs finished under other algorithm settings than
        this code's (counted as not started: they train again from step 0 once moved away);
        ``mismatch`` the run folders that hold another configuration's run (``sweep --dry-run``'s
        ``mismatch``; counted as not started, whatever they finished).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> grid = Path(tempfile.mkdtemp()) / "grid.yaml"
        >>> _ = grid.write_text(f"out_dir: {grid.parent}\\nbase:\\n  steps: 1000\\ngrid:\\n  algo: [cql, iql]\\n  seed: [0, 1]\\n")
        >>> status = grid_status(grid)
        >>> status["runs"], status["finished"], status["not_started"], status["steps_left"]
        (4, 0, 4, {'cql': 2000, 'iql': 2000})
    """
    from torchrl_duq.sweep import expand_grid, load_grid, run_standing
    from torchrl_duq.train.loop import RunFiles

    configs = expand_grid(load_grid(grid_path))
    finished, in_progress, restarted, new, stale, mismatch = 0, [], {}, 0, [], []
    steps_left = defaultdict(int)
    for cfg in configs:
        standing, settings = run_standing(cfg)
        if standing == "finished":
            finished += 1
            continue
        if standing != "unfinished":  # to train again, from step 0
            if standing == "mismatch":
                mismatch.append(str(cfg.run_dir()))
            else:
                stale.append((str(cfg.run_dir()), _settings_text(settings)))
            new += 1
            steps_left[cfg.algo] += cfg.steps
            continue
        files = RunFiles(cfg.run_dir())
        evals, previous = files.read_evals(), files.read_previous()
        if evals or previous:
            in_progress.append((str(cfg.run_dir()), evals[-1]["step"] if evals else 0, cfg.steps))
        else:
            new += 1
        if previous:
            restarted[str(cfg.run_dir())] = (len(previous), previous[-1]["step"])
        steps_left[cfg.algo] += cfg.steps - (evals[-1]["step"] if evals else 0)
    plan = defaultdict(int)
    for cfg in configs:
        plan[ALGO_NAMES.get(cfg.algo, cfg.algo), cfg.steps, cfg.batch_size, cfg.eval_interval, cfg.eval_episodes] += 1
    plan_text = "; ".join(
        f"{n} {algo} runs of {steps} steps (batch {batch}), evaluated every {every} steps on {episodes} episodes"
        for (algo, steps, batch, every, episodes), n in plan.items()
    )
    return {"grid": str(grid_path), "runs": len(configs), "finished": finished, "in_progress": in_progress,
            "restarted": restarted, "not_started": new, "plan": plan_text, "steps_left": dict(steps_left),
            "stale": stale, "mismatch": mismatch}


def update_speeds(runs: list[dict]) -> dict[str, float]:
    """``algo -> median updates/s`` over every evaluation row of ``runs`` that recorded one on a CPU.

    Each row's ``updates_per_s`` times the gradient steps of its interval alone (sampling
    included, evaluation left out), on the machine and with the neighbours the run had. Rows
    of a run on a GPU (the row's ``device``, else its config's) are left out: the page counts CPU-hours.

    Examples:
        >>> runs = [{"config": {"algo": "sac"}, "evals": [{"updates_per_s": v} for v in (60.0, 70.0, 90.0)]},
        ...         {"config": {"algo": "cql"}, "evals": [{"step": 10}]}]
        >>> update_speeds(runs)
        {'sac': 70.0}
        >>> update_speeds(runs + [{"config": {"algo": "sac", "device": "cuda"}, "evals": [{"updates_per_s": 900.0}]}])
        {'sac': 70.0}
    """
    speeds = defaultdict(list)
    for run in runs:
        speeds[run["config"]["algo"]] += [row["updates_per_s"] for row in _cpu_rows(run)]
    return {algo: float(np.median(values)) for algo, values in speeds.items() if values}


def _cpu_rows(run: dict) -> list[dict]:
    # the rows that timed updates on a CPU (a row's device, else its run's: a GPU's speed is no
    # CPU-hour's)
    device = run["config"].get("device") or "cpu"
    return [row for row in run["evals"]
            if "updates_per_s" in row and str(row.get("device", device)).split(":")[0] == "cpu"]


def speeds_by_cpu(runs: list[dict]) -> dict[str, dict[str | None, float]]:
    """``algo -> {cpu: median updates/s}`` as :func:`update_speeds`, apart by the CPU each row
    was timed on (``None`` for rows made before the CPU was recorded).

    Examples:
        >>> runs = [{"config": {"algo": "cql"}, "evals": [{"updates_per_s": 9.0}, {"updates_per_s": 11.0}]},
        ...         {"config": {"algo": "cql"}, "evals": [{"updates_per_s": 6.0, "cpu": "AMD EPYC"}]}]
        >>> speeds_by_cpu(runs)
        {'cql': {None: 10.0, 'AMD EPYC': 6.0}}
    """
    speeds = defaultdict(lambda: defaultdict(list))
    for run in runs:
        for row in _cpu_rows(run):
            speeds[run["config"]["algo"]][row.get("cpu")].append(row["updates_per_s"])
    return {algo: {cpu: float(np.median(v)) for cpu, v in by_cpu.items()} for algo, by_cpu in speeds.items()}


def _speed_text(by_cpu: dict[str | None, float]) -> str:
    if list(by_cpu) == [None]:
        return f"{by_cpu[None]:.1f}"
    order = sorted(by_cpu, key=lambda cpu: (cpu is not None, cpu or ""))
    return ", ".join(f"{by_cpu[cpu]:.1f} ({cpu or 'CPU not recorded'})" for cpu in order)


def _work_left(status: dict, speeds: dict[str, float]) -> str:
    """The steps a grid still needs per algorithm, in CPU-hours of updates where a speed was measured."""
    parts = []
    for algo in [a for a in ALGO_ORDER if status["steps_left"].get(a)] + sorted(set(status["steps_left"]) - set(ALGO_ORDER)):
        steps = status["steps_left"][algo]
        text = f"{ALGO_NAMES.get(algo, algo)} {steps:,} steps"
        if algo in speeds:
            # the speed to the digits the hours were computed with (4.96, not 5.0, for 48.2 h)
            text += f" ≈ {steps / speeds[algo] / 3600:.1f} CPU-hours of updates at {speed_text(speeds[algo])} updates/s"
        else:
            text += " (no speed measured yet)"
        parts.append(text)
    return "; ".join(parts) if parts else "nothing"


def _kept_share(run: dict) -> float | None:
    """The DUQ fit's ``state_weight_mean`` a finished run recorded (runs made before it was recorded: None)."""
    return ((run["result"] or {}).get("duq_fit") or {}).get("state_weight_mean")


def _mean_n(values) -> str:
    return f"{float(np.mean(values)):.3f} (n={len(values)})"


def kept_share_table(runs: list[dict]) -> str | None:
    """Per algorithm and environment: the mean weight per dataset state of the DUQ runs' fits.

    It is the share of the reward DUQ keeps (for rewards alike across states); ``None``
    when no finished run recorded its fit.

    Examples:
        >>> cfg = {"algo": "cql", "env": "hopper", "duq": True}
        >>> run = {"config": cfg, "result": {"duq_fit": {"state_weight_mean": 0.25}}}
        >>> print(kept_share_table([run, {"config": cfg, "result": None}]))
        | Algorithm | hopper |
        |---|---|
        | CQL | 0.250 (n=1) |
        <BLANKLINE>
    """
    cells = defaultdict(list)
    for run in runs:
        share = _kept_share(run)
        if share is not None:
            cells[(run["config"]["algo"], _reward(run)), run["config"]["env"]].append(share)
    if not cells:
        return None
    envs = [env for env in ENVS if any(env == e for _, e in cells)]
    lines = ["| Algorithm | " + " | ".join(envs) + " |", "|---|" + "---|" * len(envs)]
    # one row per algorithm and DUQ reward (weighing s' or s)
    kinds = sorted({k for k, _ in cells}, key=lambda k: (ALGO_ORDER.index(k[0]) if k[0] in ALGO_ORDER else len(ALGO_ORDER), k))
    for algo, reward in kinds:
        row = [_mean_n(cells[(algo, reward), env]) if cells.get(((algo, reward), env)) else "–" for env in envs]
        name = ALGO_NAMES.get(algo, algo) + _VARIANT[reward]
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _setting(run: dict) -> tuple:
    """A DUQ run's sweep setting: ``(n_clusters, sigmoid_range)``."""
    return run["config"]["n_clusters"], tuple(run["config"]["sigmoid_range"])


def _original_files(runs: list[dict], cfg: dict) -> set:
    """The dataset files (:func:`_data_instance`) that ``runs``' finished original-reward seeds of
    ``cfg``'s algorithm and environment trained on."""
    return {_data_instance(r) for r in runs
            if r["result"] is not None and _table1_cell(r) == (cfg["algo"], "original", cfg["env"])}


def _by_setting(runs: list[dict], value: str) -> dict[tuple, list[float]]:
    """``(n_clusters, sigmoid_range) -> values`` over the finished DUQ runs: every such setting is a
    key, with ``value="score"`` their final scores, with ``value="kept"`` the kept shares recorded."""
    cells = defaultdict(list)
    for run in runs:
        if run["result"] is not None and run["config"]["duq"]:
            cfg = run["config"]
            v = run["result"]["final_score"] if value == "score" else _kept_share(run)
            cells[_setting(run)] += [] if v is None else [v]
    return dict(cells)


def _setting_name(setting: tuple) -> str:
    k, (low, high) = setting
    return f"{k} clusters, range [{low:g}, {high:g}]"


def _mixed_sweep_cells(runs: list[dict], decimals: dict[str, int] | None = None) -> str:
    """A warning line per setting of a sweep whose seeds ran with different settings or data."""
    finished = [run for run in runs if run["result"] is not None and run["config"]["duq"]]
    return _mixed_settings(
        finished, cell=_setting,
        name=lambda setting: f"the setting {_setting_name(setting)}", decimals=decimals,
    )


def _mixed_sweep(runs: list[dict]) -> str:
    """A warning line when a sweep's DUQ runs are not all one algorithm, environment and weighted state:
    its cells pool runs by (clusters, range) only."""
    kinds = sorted({(r["config"]["algo"], r["config"]["env"], r["config"].get("weight_on", "next"))
                    for r in runs if r["config"]["duq"]})
    if len(kinds) < 2:
        return ""
    names = ", ".join(f"{ALGO_NAMES.get(a, a)} on {e} (weight on {w})" for a, e, w in kinds)
    return (f"Warning: the sweep's DUQ runs mix {names}; each cell above pools them by clusters and range. "
            "Give each its own sweep directory or grid.\n")


def sweep_table(runs: list[dict], value: str = "score") -> str:
    """The DUQ-settings sweep: rows ``n_clusters``, columns sigmoid range, cells over finished runs.

    ``value="score"``: mean ± SD (n) of the final normalised score; ``value="kept"``: the
    mean (n) of the fits' weight per dataset state, the share of the reward DUQ keeps.

    Examples:
        >>> from torchrl_duq.train import TrainConfig
        >>> def run(score, **setting):
        ...     cfg = TrainConfig(algo="iql", dataset="hopper-medium", duq=True, **setting).validate().to_dict()
        ...     return {"config": cfg, "result": {"final_score": score, "duq_fit": {"state_weight_mean": score / 100}}}
        >>> runs = [run(30.0, n_clusters=256), run(34.0, n_clusters=256, seed=1), run(28.0, sigmoid_range=(-5.0, 5.0))]
        >>> print(sweep_table(runs))
        | clusters | range [-10, 25] | range [-5, 5] |
        |---|---|---|
        | 256 | 32.00 ± 2.00 (n=2) | – |
        | 1024 | – | 28.00 (n=1) |
        <BLANKLINE>
        >>> print(sweep_table(runs, "kept"))
        | clusters | range [-10, 25] | range [-5, 5] |
        |---|---|---|
        | 256 | 0.320 (n=2) | – |
        | 1024 | – | 0.280 (n=1) |
        <BLANKLINE>
    """
    scores = _by_setting(runs, value)
    fmt = (lambda v: _mean_sd(v)[1]) if value == "score" else _mean_n
    # the same rows and columns whatever the value, so that the two tables line up
    clusters = sorted({k for k, _ in scores})
    ranges = sorted({r for _, r in scores})
    lines = [
        "| clusters | " + " | ".join(f"range [{lo:g}, {hi:g}]" for lo, hi in ranges) + " |",
        "|---|" + "---|" * len(ranges),
    ]
    for k in clusters:
        cells = [fmt(scores[k, r]) if scores.get((k, r)) else "–" for r in ranges]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _epochs(cfg: dict) -> float:
    """Passes over the dataset a run's budget makes."""
    return cfg["steps"] * cfg["batch_size"] / cfg["dataset_size"]


def _budget(runs: list[dict]) -> str:
    """Per algorithm: the steps, batch, epochs and evaluation settings its runs used, and their speed."""
    lines = [
        "| Algorithm | runs | gradient steps | batch | epochs of the dataset | paper's epochs | evaluation | updates/s (median) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    by_algo = defaultdict(list)
    for run in runs:
        by_algo[run["config"]["algo"]].append(run["config"])
    by_cpu = speeds_by_cpu(runs)
    for algo in [a for a in ALGO_ORDER if a in by_algo]:
        configs = by_algo[algo]

        def values(key) -> str:  # the distinct values over the algorithm's runs
            return ", ".join(str(v) for v in sorted({key(c) for c in configs}, key=str))

        lines.append(
            f"| {ALGO_NAMES.get(algo, algo)} | {len(configs)} | {values(lambda c: c['steps'])} | "
            f"{values(lambda c: c['batch_size'])} | "
            f"{values(lambda c: round(_epochs(c), 2))} | "
            f"{values(lambda c: paper_epochs(algo, c['env']) or '–')} | "
            f"{values(lambda c: 'every %d steps, %d episodes' % (c['eval_interval'], c['eval_episodes']))} | "
            f"{_speed_text(by_cpu[algo]) if algo in by_cpu else '–'} |"
        )
    return "\n".join(lines) + "\n"


def _generator_version(run: dict) -> int:
    """The dataset generator that made a run's data (1 for files made before it was recorded)."""
    meta = run["config"].get("dataset_metadata") or {}
    return int(meta.get("generator_version", 1))


def _data_instance(run: dict) -> float | None:
    """Which file of its dataset a run trained on, by the file's mean episode return: the same
    name, policy, seed and generator make other data on another machine (see :func:`_datasets`)."""
    return (run["config"].get("dataset_metadata") or {}).get("return_mean")


def _decimals(values) -> int:
    """The fewest decimals (2 at least) that print the distinct ``values`` apart: two files of a
    dataset can differ in the eighth significant digit of their return mean.

    >>> _decimals([1151.99, 1152.28]), _decimals([1152.283603702125, 1152.2836086604345])
    (2, 5)
    """
    values = {v for v in values if v is not None}
    return next((d for d in range(2, 13) if len({f"{v:.{d}f}" for v in values}) == len(values)), 13)


def _mean_decimals(runs: list[dict]) -> dict[str, int]:
    """Per environment, the decimals that print the return means of its runs' files apart."""
    means = defaultdict(set)
    for run in runs:
        means[run["config"]["env"]].add(_data_instance(run))
    return {env: _decimals(values) for env, values in means.items()}


def _page_decimals(runs: list[dict], sweeps: Sequence[list[dict]]) -> dict[str, int]:
    """:func:`_mean_decimals` over every run the results page names (Table 1's and the sweeps'),
    so that the page and ``table1.md`` print each file one way."""
    return _mean_decimals([*runs, *(run for sweep in sweeps for run in sweep)])


def _instance_text(mean: float | None, decimals: int) -> str:
    return f"return mean {mean:.{decimals}f}" if mean is not None else "return mean not recorded"


def _made_on(meta: dict) -> str:
    parts = [meta.get("cpu")] + [f"{name} {meta[key]}" for name, key in
                                 (("MuJoCo", "mujoco_version"), ("torch", "torch_version"), ("NumPy", "numpy_version")) if meta.get(key)]
    if meta.get("workers") is not None:  # recorded by runs started since 2026-12-23
        workers = meta["workers"]
        parts.append(f"{workers} rollout worker{'s' if workers != 1 else ''}"
                     + (f" of {meta['num_envs']} envs" if meta.get("num_envs") is not None else ""))
    return ", ".join(p for p in parts if p) or "not recorded"


def _datasets(runs: list[dict]) -> str:
    seen, counts = {}, defaultdict(int)
    for run in runs:
        meta = run["config"].get("dataset_metadata") or {}
        key = (run["config"]["env"], meta.get("policy_sha256"), meta.get("size"), meta.get("seed"), _generator_version(run),
               meta.get("return_mean"))
        seen.setdefault(key, meta)
        counts[key] += 1
    lines = [
        "| dataset | transitions | seed | behaviour policy (sha256) | return mean | normalised score | D4RL's medium | "
        "generator | made on | runs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = list(ENVS)
    decimals = _mean_decimals(runs)
    for key, meta in sorted(seen.items(), key=lambda kv: (order.index(kv[0][0]) if kv[0][0] in order else len(order), kv[0][4],
                                                          kv[0][5] is not None, kv[0][5] or 0.0)):
        env, sha, size, seed, version, mean = key
        score = meta.get("normalized_score")
        lines.append(
            f"| {meta.get('name', env)} | {size if size is not None else '–'} | {seed if seed is not None else '–'} | "
            f"{sha[:12] if sha else '–'} | {f'{mean:.{decimals[env]}f}' if mean is not None else '–'} | "
            f"{f'{score:.1f}' if score is not None else '–'} | "
            f"{D4RL_MEDIUM_SCORES.get(env, '–')} | v{version} | {_made_on(meta)} | {counts[key]} |"
        )
    lines.append(
        "\nD4RL's medium: the normalised score near which D4RL's own medium datasets sit, from the figures "
        "of this project's datasets issue (#4); not checked against D4RL's files, which the machines that "
        "made these results could not download."
    )
    if any(key[4] < 2 for key in seen):
        lines.append(
            "\nGenerator v1 (datasets made before the fix): each rollout env's first episode stored the "
            "episode's second-to-last state as its first state, so the first transition of 16 episodes "
            "per dataset (16 of 1,000,000 with 16 envs) starts from a wrong state; rewards, actions and "
            "every other state are those of v2 made on the same machine. Regenerate with `torchrl-duq dataset make NAME --size "
            "1000000 --seed 0 --overwrite`."
        )
    if any(key[4] == 2 for key in seen) and any(key[4] >= 3 for key in seen):
        lines.append(
            "\nGenerator v2 gave each rollout env an equal share of the steps and cut the episode it was running "
            "when the share ran out (about 32 cut episodes per 1M file of 2 workers x 16 envs); v3 keeps the "
            "first episodes in the order they started and cuts only the last of each worker's share, as D4RL's "
            "rollouts cut only their last. Files of the two are other samples of the same behaviour."
        )
    # v1 and v2 of one machine have the same returns (any of the two counts); v3 draws other rows
    instances = defaultdict(set)
    for env, sha, size, seed, version, mean in seen:
        instances[env, sha, size, seed, version >= 3].add(mean)
    twice = sorted({key[0] for key, means in instances.items() if len(means) > 1})
    if twice:
        lines.append(
            f"\n{', '.join(twice)}: made more than once from the same policy and seed, on different "
            "machines, and the files differ (their return means above): each is its own sample of the same "
            "behaviour. The likeliest cause is the CPU: the policy's float32 matrix products take other "
            "kernels on another processor, and the dynamics amplify a rounding difference (MuJoCo 3.17.0 and "
            "4.2.0 make the same file on one machine). Each run records the file it trained on; a Table 1 "
            "cell or a sweep setting whose seeds trained on different files is flagged under its table."
        )
    return "\n".join(lines) + "\n"


def _difference(a, b) -> tuple[float, bool]:
    """``mean(a) - mean(b)``, and whether it is clear: both have 2+ seeds and it exceeds the sum of their
    sample SDs (ddof = 1; the tables' ddof = 0 SDs understate the spread of 2-3 seeds). A screen for
    a handful of seeds, not a significance test.

    >>> _difference([40.0, 44.0], [10.0, 20.0])  # 27 > 2.83 + 7.07
    (27.0, True)
    >>> _difference([3.0, 5.0, 7.0], [0.0, 1.0, 2.0])  # 4 > 2 + 1, where ddof = 0 gives 1.63 + 0.82
    (4.0, True)
    >>> _difference([3.0, 5.0, 7.0], [0.0, 2.0, 4.0])[1]  # 3 < 2 + 2
    False
    """
    delta = float(np.mean(a) - np.mean(b))
    if min(len(a), len(b)) < 2:
        return delta, False
    return delta, abs(delta) > float(np.std(a, ddof=1) + np.std(b, ddof=1))


def _differences(scores: dict, envs: list[str], other_files=frozenset()) -> tuple[str, list[dict]]:
    """DUQ minus original per (algorithm, env), ours next to the paper's; also the rows for the reading.
    ``other_files``: the ``(algo, env, reward)`` whose seeds trained on other files of the dataset than
    the original reward's (:func:`_on_other_files`), marked in their cell."""
    rows = []
    lines = ["| Algorithm | " + " | ".join(f"{env}: ours / paper" for env in envs) + " |", "|---|" + "---|" * len(envs)]
    for algo in [a for a in ALGO_ORDER if any(k[0] == a for k in scores)]:
        # DUQ (s', Eq. 7) for every algorithm; DUQ W(s) where such runs exist
        for reward in [r for r in REWARDS[1:] if r == "DUQ" or any(k[:2] == (algo, r) for k in scores)]:
            cells = []
            for env in envs:
                orig, duq = scores.get((algo, "original", env)), scores.get((algo, reward, env))
                paper = None
                if reward == "DUQ" and (algo, "DUQ") in PAPER_TABLE1 and env in PAPER_TABLE1[algo, "DUQ"]:
                    paper = PAPER_TABLE1[algo, "DUQ"][env][0] - PAPER_TABLE1[algo, "original"][env][0]
                paper_text = f"{paper:+.2f}" if paper is not None else "–"
                if not orig or not duq:
                    cells.append(f"– / {paper_text}")
                    continue
                delta, clear = _difference(duq, orig)
                one_seed = min(len(orig), len(duq)) < 2
                rows.append({"algo": algo, "env": env, "reward": reward, "delta": delta, "clear": clear,
                             "paper": paper, "one_seed": one_seed, "n": (len(duq), len(orig))})
                sds = None if one_seed else float(np.std(duq, ddof=1) + np.std(orig, ddof=1))
                note = "one seed" if one_seed else f"{'beyond' if clear else 'within'} seed SDs, {sds:.2f}"
                note += "; different files" if (algo, env, reward) in other_files else ""
                cells.append(f"{delta:+.2f} ({note}) / {paper_text}")
            name = ALGO_NAMES.get(algo, algo) + _VARIANT[reward]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", rows


def _restart_reading(runs: list[dict]) -> list[str]:
    """How the finished runs that trained again without their checkpoint compare with their earlier training."""
    redone = [(run, run["result"]["previous_evals"]) for run in runs
              if run["result"] is not None and run["result"].get("previous_evals")]
    elsewhere = [run for run, p in redone if p.get("other_data")]
    redone = [(run, p) for run, p in redone if not p.get("other_data")]
    out = []
    if elsewhere:
        names = ", ".join(f"`{run['dir']}`" for run in elsewhere)
        their = "their" if len(elsewhere) > 1 else "its"
        out.append(f"- Restarts on other data: {len(elsewhere)} finished run{'s' if len(elsewhere) > 1 else ''} "
                   f"trained again from step 0 on another file of {their} dataset than {their} earlier training "
                   f"had (see Datasets; {names}); the earlier rows stay in `evals.previous.jsonl`, not compared "
                   "and not scored.")
    if not redone:
        return out
    rows = sum(p["rows"] for _, p in redone)
    same = sum(p["reproduced"] for _, p in redone)
    names = ", ".join(f"`{run['dir']}`" for run, _ in redone)
    verdict = ("training is bit-for-bit reproducible from its seed here" if same == rows
               else "the rest differ: see each run's `evals.previous.jsonl`")
    return out + [
        f"- Restarts: {len(redone)} finished run{'s' if len(redone) > 1 else ''} trained again from step 0 "
        f"after losing {'their checkpoints' if len(redone) > 1 else 'its checkpoint'} ({names}); "
        f"{same} of the earlier training's {rows} evaluations came out identical (every return and loss): {verdict}."
    ]


def _level_reading(runs: list[dict], scores: dict) -> list[str]:
    """Per algorithm: its best cell against the behaviour policy's score on that cell's dataset files,
    and its spread."""
    behaviour = defaultdict(set)  # the files' own scores, per Table 1 cell
    for run in runs:
        score = (run["config"].get("dataset_metadata") or {}).get("normalized_score")
        if score is not None:
            behaviour[_table1_cell(run)].add(score)
    out = []
    for algo in [a for a in ALGO_ORDER if any(k[0] == a for k in scores)]:
        means = {(reward, env): float(np.mean(v)) for (a, reward, env), v in scores.items() if a == algo}
        reward, env = best = max(means, key=means.get)
        which = "best cell" if len(means) > 1 else "only cell"
        n = len(scores[algo, reward, env])
        line = f"- {ALGO_NAMES.get(algo, algo)}'s {which} scores {means[best]:.2f} ({env}, {reward}, n={n})"
        own = sorted(behaviour.get((algo, reward, env), ()))
        if own and float(np.mean(own)) > 0:  # (a share of a score at or below the random policy's says nothing)
            text = f"{own[0]:.1f}" if f"{own[0]:.1f}" == f"{own[-1]:.1f}" else f"{own[0]:.1f}–{own[-1]:.1f}: its seeds' files"
            line += f", {means[best] / float(np.mean(own)):.0%} of that dataset's own score ({text})"
        if len(means) > 1:
            line += f"; its {len(means)} cells range from {min(means.values()):.2f} to {max(means.values()):.2f}"
        out.append(line + ".")
    return out


def _env_reward_means(values: dict) -> str:
    """``{(env, reward): [values]}`` as "env reward mean (n=..), reward mean (n=..); env ...", in
    the report's order of environments and rewards."""
    return "; ".join(
        f"{env} " + ", ".join(f"{reward} {float(np.mean(values[env, reward])):.3g} (n={len(values[env, reward])})"
                              for reward in REWARDS if (env, reward) in values)
        for env in ENVS if any((env, reward) in values for reward in REWARDS)
    )


def _multiplier_reading(runs: list[dict]) -> list[str]:
    """CQL's Lagrange multiplier at the end of its runs that recorded it, per environment and reward."""
    ends = defaultdict(list)
    for run in runs:
        coefficients = (run["result"] or {}).get("final_coefficients") or {}
        if run["config"]["algo"] == "cql" and "alpha_prime" in coefficients:
            ends[run["config"]["env"], _reward(run)].append(coefficients["alpha_prime"])
    if not ends:
        return []
    return [f"- CQL's Lagrange multiplier α' at the end of training (1 at the start; it weighs the conservative "
            f"penalty and shrinks while the penalty's gap stays under its threshold, so near 0 CQL trains as "
            f"offline SAC does; n counts the runs that recorded it): {_env_reward_means(ends)}. It is tuned as in d3rlpy's default CQL, whose learning "
            f"rates are the paper's; d3rlpy's pre-2.0 D4RL script fixed α' at 1 instead (alpha_learning_rate=0), which "
            f"these runs do not, and its 2.x one tunes it from e at 3e-4 with weight 10 on D4RL's medium-v0 "
            f"datasets."]


def _fixed_alpha_reading(finished: list[dict], scores: dict, grid_runs: dict | None = None) -> list[str]:
    """The final scores of CQL with α' fixed (``with_lagrange: false``) in the grids' runs
    (``grid_runs``: each grid's, by its path) that are not on this page (its diagnostic grid has a
    page of its own), beside this page's CQL."""
    here = {Path(run["dir"]).resolve() for run in finished}
    ends, where = defaultdict(list), []
    for grid, runs in (grid_runs or {}).items():
        for run in runs:
            cfg = run["config"]
            if (run["result"] is None or Path(run["dir"]).resolve() in here or cfg["algo"] != "cql"
                    or (cfg.get("loss_kwargs") or {}).get("with_lagrange", True)):
                continue
            ends[cfg["env"], _reward(run)].append(run["result"]["final_score"])
            if str(grid) not in where:
                where.append(str(grid))
    if not ends:
        return []
    tuned = {(env, reward): scores["cql", reward, env] for env in {env for env, _ in ends} for reward in REWARDS
             if ("cql", reward, env) in scores}
    line = (f"- CQL with α' fixed at 1 (`with_lagrange: false`, as d3rlpy's pre-2.0 D4RL script had it; the runs of "
            f"{', '.join(f'`{g}`' for g in where)}, not in Table 1), final score: {_env_reward_means(ends)}")
    if tuned:
        line += f"; Table 1's CQL (α' tuned) on the same environments: {_env_reward_means(tuned)}"
    few = max(len(v) for v in ends.values()) < 3
    return [line + (". With fewer than 3 seeds a cell, a diagnostic, not a result." if few else ".")]


def _reward_scale(run: dict) -> float | None:
    """The reward scale ``run``'s algorithm fitted (IQL), ``None`` where it fits none or has not finished."""
    return ((run["result"] or {}).get("preprocess") or {}).get("reward_scale")


def _reward_scale_reading(runs: list[dict]) -> list[str]:
    """The reward scale the runs that scale their reward (IQL) fitted, per environment and reward."""
    scales = defaultdict(lambda: defaultdict(list))
    for run in runs:
        if (scale := _reward_scale(run)) is not None:
            scales[run["config"]["algo"]][run["config"]["env"], _reward(run)].append(scale)
    return [
        f"- {ALGO_NAMES.get(algo, algo)}'s reward scale (1000 over the range of episode returns of the reward it "
        f"trains on, so fitted after DUQ's shaping, as a user of the algorithm on a shaped dataset would fit it, "
        f"except in the rows at the original reward's scale; "
        f"a larger scale also sharpens the advantage weights, whose temperature acts on the scaled advantage, "
        f"so a DUQ cell differs from the original in that too): {_env_reward_means(cells)}."
        for algo, cells in scales.items()
    ]


def _sweep_reading(sweep_runs: list[dict], scores: dict, table_runs: Sequence[dict] = ()) -> list[str]:
    """The settings sweep in a sentence or two: its best and worst setting, the original beside them
    (``scores``' cell of Table 1's finished ``table_runs``, whose files it names where they differ from
    the best setting's)."""
    cells = _by_setting(sweep_runs, "score")
    kept = {key: v for key, v in _by_setting(sweep_runs, "kept").items() if v}
    if not cells:
        return []
    cfg = sweep_runs[0]["config"]
    means = {key: float(np.mean(v)) for key, v in cells.items()}
    best, worst = max(means, key=means.get), min(means, key=means.get)

    single = len(cells) == 1
    line = f"- Settings sweep ({ALGO_NAMES.get(cfg['algo'], cfg['algo'])} on {cfg['env']}, "
    if single:
        line += f"1 setting with finished runs): {means[best]:.2f} ({_setting_name(best)})"
    else:
        line += (f"{len(cells)} settings with finished runs): best {means[best]:.2f} ({_setting_name(best)}), "
                 f"worst {means[worst]:.2f} ({_setting_name(worst)})")
    best_runs = [run for run in sweep_runs if run["result"] is not None and run["config"]["duq"] and _setting(run) == best]
    base = scores.get((cfg["algo"], "original", cfg["env"]))
    if base:
        delta, clear = _difference(cells[best], base)
        spread = "one seed" if min(len(cells[best]), len(base)) < 2 else f"{'beyond' if clear else 'within'} seed SDs"
        picked = "" if single else f"; the best of {len(cells)} settings, picked after the fact, so biased upward"
        theirs, ours = _original_files(list(table_runs), cfg), {_data_instance(r) for r in best_runs}
        files = ("" if None in theirs | ours or theirs == ours or not theirs
                 else "; the two trained on different files of the dataset, see the sweep's section")
        line += (f"; the original reward {float(np.mean(base)):.2f} ({'DUQ' if single else 'best'} − original "
                 f"{delta:+.2f}, {spread}{picked}{files})")
    own = [score for run in best_runs if (score := (run["config"].get("dataset_metadata") or {}).get("normalized_score")) is not None]
    if own and np.mean(own) > 0:  # the best setting's own files' score (no share of a score at or below random)
        line += (f"; {'that' if single else 'the best'} is {means[best] / float(np.mean(own)):.0%} of the dataset's "
                 f"own score ({float(np.mean(own)):.1f})")
    line += _scale_note(best_runs, [r for r in table_runs if r["result"] is not None
                                    and _table1_cell(r) == (cfg["algo"], "original", cfg["env"])], single)
    out = [line + "."]
    if kept:
        shares = {key: float(np.mean(v)) for key, v in kept.items()}
        low, high = min(shares, key=shares.get), max(shares, key=shares.get)
        uncorrelated = "where reward and weight are uncorrelated across states"
        if len(shares) == 1:
            out.append(f"- DUQ keeps {shares[low]:.1%} of the dataset's reward ({uncorrelated}) with {_setting_name(low)} "
                       "(the only setting whose runs recorded their fit).")
        else:
            out.append(f"- DUQ keeps from {shares[low]:.1%} ({_setting_name(low)}) to {shares[high]:.1%} ({_setting_name(high)}) "
                       f"of the dataset's reward across those settings ({uncorrelated}).")
    return out


def _scale_note(duq_runs: list[dict], original_runs: list[dict], single: bool) -> str:
    """Where the algorithm fits a reward scale (IQL), the setting's against the original reward's:
    DUQ's shaping narrows the returns' range, and the larger scale also sharpens the advantage
    weights, so the setting's difference is not DUQ's reweighting alone."""
    def scale(runs):
        found = [v for run in runs if (v := _reward_scale(run)) is not None]
        return float(np.mean(found)) if found else None

    mine, theirs = scale(duq_runs), scale(original_runs)
    if mine is None or theirs is None or abs(mine - theirs) <= 0.1 * abs(theirs):
        return ""
    whose = "its" if single else "the best setting's"
    return (f"; {whose} reward scale is {mine:.3g} against the original's {theirs:.3g} (fitted on the shaped "
            "reward), which also sharpens the advantage weights, so the difference is not DUQ's reweighting alone")


def _sign(x: float) -> int:
    """-1, 0 or 1: a difference of exactly 0 agrees in sign only with another 0."""
    return (x > 0) - (x < 0)


def _reading(rows: list[dict], statuses: list[dict], budget_runs: list[dict], more: list[str] = ()) -> str:
    out = []
    paper_cells = [(a, e) for (a, r) in PAPER_TABLE1 if r == "DUQ" for e in PAPER_TABLE1[a, r]]
    paper_up = sum(PAPER_TABLE1[a, "DUQ"][e][0] > PAPER_TABLE1[a, "original"][e][0] for a, e in paper_cells)
    for st in statuses:
        if st["finished"] < st["runs"]:
            out.append(
                f"- `{st['grid']}` is not complete: {st['finished']} of {st['runs']} runs finished, "
                f"{len(st['in_progress'])} in progress, {st['not_started']} not started. "
                "Cells with fewer than the grid's seeds are a progress report, not a result."
            )
        else:
            out.append(f"- `{st['grid']}`: all {st['runs']} runs finished.")
    current = [r for r in rows if r.get("reward", "DUQ") != "DUQ"]
    rows = [r for r in rows if r.get("reward", "DUQ") == "DUQ"]
    if not rows:
        out.append("- No (algorithm, environment) cell has finished runs of both the original reward and DUQ "
                   "(weighing s') yet: nothing to compare" + (" with the paper." if current else "."))
    else:
        up = [r for r in rows if r["delta"] > 0]
        clear_up = [r for r in up if r["clear"]]
        clear_down = [r for r in rows if r["delta"] < 0 and r["clear"]]
        one_seed = sum(r.get("one_seed", False) for r in rows)
        one_up = sum(r.get("one_seed", False) for r in up)
        seeds = ""
        if one_seed:
            seeds = (f" ({one_up} of the {len(up)}, and {one_seed} of the {len(rows)}, with one seed of a reward)"
                     if up else f" ({one_seed} of the {len(rows)} with one seed of a reward)")
        out.append(
            f"- DUQ scores higher than the original reward in {len(up)} of {len(rows)} cells with both rewards "
            f"finished{seeds}; the difference exceeds the sum of the two cells' sample SDs (ddof = 1, cells of "
            f"2 or more seeds each) in {len(clear_up)} of those and, the other way, DUQ is clearly lower in "
            f"{len(clear_down)}. With 2-3 seeds this is a screen, not a significance test."
        )
        for label, group in (("helps", clear_up), ("hurts", clear_down)):
            if group:
                cells = ", ".join(f"{ALGO_NAMES.get(r['algo'], r['algo'])} on {r['env']} ({r['delta']:+.1f})" for r in group)
                out.append(f"- DUQ {label} beyond the seeds' spread: {cells}.")
        with_paper = [r for r in rows if r["paper"] is not None]
        if with_paper:
            clear = [r for r in with_paper if r["clear"]]
            agree = sum(_sign(r["delta"]) == _sign(r["paper"]) for r in clear)
            rest = [r for r in with_paper if not r["clear"]]
            rest_agree = sum(_sign(r["delta"]) == _sign(r["paper"]) for r in rest)
            if clear:
                line = (f"- Against the paper: where our difference is beyond the seeds' spread, its sign agrees "
                        f"with the paper's in {agree} of {len(clear)} comparable cells")
                if rest:
                    line += (f"; in the other {len(rest)} (one seed, or within the spread) the signs agree in "
                             f"{rest_agree}, which the seeds cannot yet tell from chance")
            else:
                line = (f"- Against the paper: none of our {len(rest)} comparable differences is beyond the seeds' "
                        f"spread yet (one seed, or within it); their signs agree with the paper's in {rest_agree}, "
                        "which the seeds cannot yet tell from chance")
            out.append(line + ".")
    for r in current:
        note = "one seed" if r.get("one_seed") else ("beyond" if r["clear"] else "within") + " the seeds' spread"
        n = f"n={r['n'][0]} / {r['n'][1]}"
        line = (f"- {r['reward']} − original: {ALGO_NAMES.get(r['algo'], r['algo'])} on {r['env']} "
                f"{r['delta']:+.2f} ({n}, {note}")
        if r.get("other_files"):
            line += "; the two trained on different files of the dataset, see the warnings under Table 1"
        duq = next((d for d in rows if (d["algo"], d["env"]) == (r["algo"], r["env"])), None)
        if duq is not None:  # a variant of DUQ is read against DUQ too
            own = "one seed" if duq.get("one_seed") else "beyond" if duq["clear"] else "within"
            own = own if duq.get("one_seed") else f"{own} the seeds' spread"
            line += (f"); {r['delta'] - duq['delta']:+.2f} from DUQ's own row (DUQ − original {duq['delta']:+.2f}, "
                     f"n={duq['n'][0]} / {duq['n'][1]}, {own})")
        out.append(line + (")." if duq is None else "."))
    shared = [r for r in rows if r["paper"] is not None]
    out.append(
        f"- The paper reports DUQ higher in {paper_up} of its {len(paper_cells)} cells, on D4RL's datasets, "
        "over 2 seeds" + (
            f"; on the {len(shared)} of them where both our rewards have finished, the paper's DUQ is higher in "
            f"{sum(r['paper'] > 0 for r in shared)} and ours in {sum(r['delta'] > 0 for r in shared)} (both in "
            f"{sum(r['paper'] > 0 and r['delta'] > 0 for r in shared)})"
            if shared else "") + "."
    )
    out += more
    ratios = []
    for run in budget_runs:
        cfg = run["config"]
        epochs = paper_epochs(cfg["algo"], cfg["env"])
        if epochs is not None:
            ratios.append(epochs / _epochs(cfg))
    if ratios:
        low, high = f"1/{max(ratios):.0f}", f"1/{min(ratios):.0f}"
        share = low if low == high else f"{low} to {high}"
        out.append(
            f"- Budget: our runs train for {share} of the paper's epochs (see Budget). "
            "Scores still rising at the last evaluation (see the curves) are not the paper's end points."
        )
    duq_runs = [run["config"] for run in budget_runs if run["config"].get("duq")]
    if duq_runs:
        on_next = sum(cfg.get("weight_on") == "next" for cfg in duq_runs)
        which = (
            f"all {on_next} DUQ runs weigh" if on_next == len(duq_runs)
            else f"{on_next} of the {len(duq_runs)} DUQ runs weigh"
        )
        rest = "" if on_next == len(duq_runs) else ", the others by its state s"
        out.append(
            f"- Which state's weight: {which} a transition by its next state s' (the paper's Eq. 7){rest}. "
            "The paper also writes the weight of the current state s (its Algorithm 2 and Section 4.3); "
            "`weight_on=\"current\"` is that reading."
        )
        fits = [run["result"].get("duq_fit") or {} for run in budget_runs
                if run["config"].get("duq") and run.get("result") is not None]
        iters = sorted({fit["n_iter"] for fit in fits if "n_iter" in fit})
        solvers = Counter(_solver_name(fit.get("solver")) for fit in fits)
        out.append(
            "- Clusters, by the solver each finished DUQ run's fit recorded: "
            + ", ".join(f"{name} {n}" for name, n in sorted(solvers.items(), key=lambda kv: (kv[0] == "not recorded", kv[0])))
            + (f"; the fits that recorded their iterations ran {', '.join(map(str, iters))}" if iters else "")
            + "."
            + (" The torch Lloyd fits started from k-means++ and ran 20 iterations on a subsample, then up to 20 "
               "on all states; on hopper-medium's states at k = 1024 that solver came within 1% of scikit-learn's "
               "inertia (benchmarks/README.md, section 1)." if solvers.get("torch lloyd") else "")
            + " The paper applied \"k-means or mini-batch k-means, depending on the dataset size, implemented "
            "in scikit-learn\" (its Section 4.4), and does not say which its 1M-state datasets got."
        )
    out.append(
        "- Our datasets are made here by our own SAC behaviour policies (see Datasets), not D4RL's files, in "
        "Gymnasium's v5 environments, at a fraction of the paper's budget: the absolute scores are not "
        "comparable with the paper's, and only the direction of DUQ's effect can be set beside the paper's, "
        "where it may not carry over either."
    )
    return "\n".join(out) + "\n"


def _solver_name(solver: dict | None) -> str:
    """A fit's recorded ``solver`` in words: ``"torch lloyd"``, with its ``kmeans_kwargs`` if any;
    ``"not recorded"`` for runs from before fits recorded it."""
    if not solver:
        return "not recorded"
    kwargs = solver.get("kmeans_kwargs") or {}
    extra = " (" + ", ".join(f"{k}={v}" for k, v in kwargs.items()) + ")" if kwargs else ""
    return f"{solver['backend']} {solver['algorithm']}{extra}"


def readme(runs: list[dict], *, sweeps: Sequence[list[dict]] = (), grids=(), command: str = "torchrl-duq report") -> str:
    """The results page (``README.md``) of ``runs`` (Table 1 runs) and ``sweeps`` (DUQ-settings sweeps,
    the runs of each; one section each), with the progress of ``grids`` (grid files).

    Examples:
        >>> from torchrl_duq.train import TrainConfig
        >>> def run(duq, seed, score):
        ...     cfg = TrainConfig(algo="cql", dataset="hopper-medium", duq=duq, seed=seed, steps=50000).validate()
        ...     rows = [{"step": 50000, "epoch": 12.8, "score_mean": score, "updates_per_s": 7.0}]
        ...     return {"dir": f"runs/{duq}/{seed}", "config": {**cfg.to_dict(), "dataset_size": 1_000_000},
        ...             "evals": rows, "result": {"steps": 50000, "final_score": score}}
        >>> page = readme([run(False, 0, 20.0), run(False, 1, 30.0), run(True, 0, 33.0), run(True, 1, 29.0)])
        >>> page.splitlines()[0]
        '# Results: DUQ on our medium datasets'
        >>> print(next(line for line in page.splitlines() if line.startswith("| CQL | +")))  # DUQ - original / the paper's
        | CQL | +6.00 (within seed SDs, 9.90) / -49.83 |
        >>> print(next(line for line in page.splitlines() if line.startswith("- Budget")))
        - Budget: our runs train for 1/31 of the paper's epochs (see Budget). Scores still rising at the last evaluation (see the curves) are not the paper's end points.
    """
    stale = list({Path(r["dir"]).resolve(): r for r in [*runs, *(r for sweep in sweeps for r in sweep)]
                  if _is_stale(r)}.values())
    runs, sweeps = _current(runs), [_current(sweep) for sweep in sweeps]
    finished = [run for run in runs if run["result"] is not None]
    statuses = [grid_status(grid) for grid in grids]
    envs = _envs(finished)
    scores = final_scores(finished)
    other_files = _on_other_files(finished)
    diff_table, rows = _differences(scores, envs, other_files)
    for row in rows:
        row["other_files"] = (row["algo"], row["env"], row["reward"]) in other_files
    # a sweep setting may point at Table 1's own runs (grid_clusters.yaml): count each run once; the
    # grids' runs elsewhere (a diagnostic grid's, which the reading quotes) are the page's too
    grid_runs = {grid: _current(collect_grid_runs(grid)) for grid in grids}  # read once, for the count and the reading
    all_runs = list({Path(run["dir"]).resolve(): run
                     for run in [*runs, *(r for sweep in sweeps for r in sweep), *(r for g in grid_runs.values() for r in g)]}.values())
    file_decimals = _page_decimals(runs, sweeps)  # one way to print each file, wherever the page names it
    versions = defaultdict(int)
    for run in all_runs:
        version = run["config"].get("code_version") or {}
        commit = version.get("git_commit")
        versions[(commit[:12] if commit else "unknown") + (" (uncommitted changes)" if version.get("git_dirty") else "")] += 1
    parts = [
        "# Results: DUQ on our medium datasets\n",
        f"Generated by `{command}` from the run files ({len(all_runs)} run{'' if len(all_runs) == 1 else 's'}, "
        f"{sum(r['result'] is not None for r in all_runs)} finished). Do not edit by hand: rerun the command.\n",
        "## What has run\n",
    ]
    if statuses:
        parts.append("| grid | runs | finished | in progress | not started |\n|---|---|---|---|---|")
        parts += [f"| `{st['grid']}` | {st['runs']} | {st['finished']} | {len(st['in_progress'])} | {st['not_started']} |" for st in statuses]
        progress = list({row[0]: row for st in statuses for row in st["in_progress"]}.values())
        restarted = {k: v for st in statuses for k, v in st["restarted"].items()}
        if progress:
            parts.append("\nIn progress (last evaluation / steps):\n")
            for run_dir, step, steps in progress:
                line = f"- `{run_dir}`: {step} / {steps}"
                if run_dir in restarted:
                    n_earlier, last = restarted[run_dir]
                    line += (f" (training again from step 0 without its checkpoint: the earlier training's "
                             f"{n_earlier} evaluations, to step {last}, wait in `evals.previous.jsonl`)")
                parts.append(line)
        mismatched = list(dict.fromkeys(run_dir for st in statuses for run_dir in st.get("mismatch", ())))
        if mismatched:
            parts.append("\nNot counted as their grid's runs: these folders hold another configuration's run (`sweep "
                         "--dry-run` calls them `mismatch`, and training them fails, naming the difference):\n")
            parts += [f"- `{run_dir}`" for run_dir in mismatched]
        parts.append("")
    if stale:
        parts.append(
            "Left out of every table: finished runs trained under other algorithm settings than this "
            "code's (the defaults changed since); the grid counts them as not started. Move them away "
            "to train them again:\n"
        )
        parts += [f"- `{run['dir']}`: {run['stale']}" for run in stale]
        parts.append("")
    if versions:
        parts.append("Code versions (git commit: runs): " + ", ".join(f"`{k}`: {v}" for k, v in sorted(versions.items())) + "\n")
    parts.append("## Budget\n")
    speeds = update_speeds(all_runs)
    for st in statuses:
        parts.append(f"- `{st['grid']}` plans: {st['plan']}. Left to run: {_work_left(st, speeds)}.")
    if statuses:
        parts.append(
            "\nupdates/s: the median over the runs' evaluation intervals of the gradient steps per second "
            "(sampling included, evaluation not) on a CPU (rows of runs on a GPU left out), one torch thread per "
            "run, apart by the CPU the rows were timed on where they recorded it; the CPU-hours left use the "
            "median over all of them."
        )
    parts.append("")
    if all_runs:
        parts += [
            _budget(all_runs),
            f"paper's epochs: its Table 2 (CQL and BCQ {PAPER_EPOCHS['cql']}, SAC {PAPER_EPOCHS['sac']}); on ant "
            f"{PAPER_EPOCHS_ANT} for every algorithm: Table 2 gives {PAPER_EPOCHS_ANT} for ant's DUQ rows and no "
            "epochs for its original rows, which are taken to have run as long (an assumption).\n",
        ]
    else:
        parts.append("No runs yet.\n")
    parts.append("## Datasets\n")
    parts.append(_datasets(all_runs) if all_runs else "No runs yet.\n")
    parts += [
        "## Table 1: final normalised score (ours)\n",
        "Mean ± SD over finished seeds (ddof = 0; no SD for one seed) of the last evaluation's mean over "
        "its episodes; the better reward per algorithm and environment in bold (the paper bolds only "
        "the cells where DUQ is better).\n",
        table1(runs, file_decimals=file_decimals),
        "## Table 1 in the paper\n",
        "D4RL's datasets, 2 seeds, 400 epochs (SAC 250; on ant 250 for the DUQ rows, Table 2 gives none for "
        "ant's original rows); bold: the better reward, as in our table.\n",
        paper_table1(),
        "## DUQ − original\n",
        "Mean difference of the final score; \"within seed SDs, X\" when it is no larger than X, the sum of the "
        "two cells' sample SDs (ddof = 1, so larger than the sum of Table 1's ddof = 0 SDs; a screen for 2-3 "
        "seeds, not a significance test), \"beyond seed SDs, X\" "
        "when it is larger, \"one seed\" when a reward has a single finished seed (nothing can be read from it "
        "yet); \"different files\" when the two rewards' seeds trained on different files of the dataset (see "
        "the warnings under Table 1).\n",
        diff_table if envs else "No cell has finished runs yet.\n",
    ]
    kept = kept_share_table(runs)
    if kept:
        parts += [
            "## How much reward DUQ keeps\n",
            "Mean DUQ weight per dataset state of each finished DUQ run's fit (`state_weight_mean`, "
            "mean over the runs that recorded it): the share of the dataset's reward the shaped reward keeps, "
            "where reward and weight are uncorrelated across states.\n",
            kept,
        ]
    for sweep in filter(None, sweeps):
        cfg = sweep[0]["config"]
        parts += [
            f"## DUQ settings: {ALGO_NAMES.get(cfg['algo'], cfg['algo'])} on {cfg['env']}\n",
            "Final normalised score, mean ± SD (ddof = 0) (n) over finished seeds.\n",
            sweep_table(sweep) if _by_setting(sweep, "score") else "No finished runs yet.\n",
        ]
        mixed = [_mixed_sweep(sweep), _mixed_sweep_cells(sweep, file_decimals).lstrip("\n")]
        parts += [m for m in mixed if m]
        if any(_kept_share(run) is not None for run in sweep):
            parts += ["Mean DUQ weight per dataset state of the fits (the share of the reward kept), mean (n).\n",
                      sweep_table(sweep, "kept")]
        base = scores.get((cfg["algo"], "original", cfg["env"]))
        if base:
            decimals = file_decimals.get(cfg["env"], 2)
            theirs = _original_files(finished, cfg)
            ours = {_data_instance(r) for r in sweep if r["result"] is not None and r["config"]["duq"]}
            if None in theirs or None in ours:
                where = "(whether on the same file is not recorded)"
            elif theirs == ours:
                where = "on the same data"
            else:
                where = f"(trained on {_files_text(theirs, decimals)}; the sweep's runs on {_files_text(ours, decimals)})"
            parts.append(f"The original reward {where}: {_mean_sd(base)[1]}.\n")
    curve_envs = _envs(runs)
    if curve_envs:
        parts.append("## Learning curves\n")
        parts += [f"![{env}](curves_{env}.png)\n" for env in curve_envs]
    extra = _level_reading(finished, scores) + _multiplier_reading(finished) + _fixed_alpha_reading(finished, scores, grid_runs)
    extra += _reward_scale_reading(finished)
    extra += [line for sweep in sweeps for line in _sweep_reading(list(sweep), scores, finished)]
    extra += _restart_reading(all_runs)
    parts += ["## Reading\n", _reading(rows, statuses, all_runs, extra)]
    return "\n".join(parts)


def write_report(
    runs_dir: str | Path, out_dir: str | Path, *, window: int = 5, sweep_dir=None, grids=(), command: str | None = None,
    any_settings: bool = False,
) -> dict:
    """Writes ``table1.md``, ``README.md`` and the curve PNGs of ``runs_dir`` into ``out_dir``.

    Args:
        runs_dir: root of the Table 1 run directories.
        out_dir: where the report goes.
        window (int): moving-average window of the curves, in evaluations.
        sweep_dir (optional): the DUQ-settings sweep: its grid file, or the root of its run directories;
            or a sequence of those, one section of the page each.
        grids (optional): grid files whose progress the page reports.
        command (str, optional): the command line printed at the top of the page.
        any_settings (bool): tabulate runs finished under other algorithm settings than this code's
            too (an archive of runs made under older defaults); by default they are listed and left out.

    Returns:
        ``{"table": markdown, "table_path": Path, "readme_path": Path, "plots": [Path, ...], "runs": int}``.

    Examples:
        >>> import tempfile
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_duq import make_env
        >>> from torchrl_duq.train import TrainConfig, train
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200))
        >>> _ = rb.extend(make_env("hopper", seed=0).rollout(200, break_when_any_done=False))
        >>> out = tempfile.mkdtemp()
        >>> _ = train(TrainConfig(algo="td3bc", dataset="hopper-random", steps=20, batch_size=32, hidden=(16,),
        ...     eval_interval=10, eval_episodes=1, eval_max_steps=20, out_dir=out, progress=False), rb)
        >>> report = write_report(out, f"{out}/report")
        >>> report["runs"], report["table_path"].name, report["readme_path"].name, [p.name for p in report["plots"]]
        (1, 'table1.md', 'README.md', ['curves_hopper.png'])
        >>> print(report["table"].splitlines()[0])
        | Algorithm | Reward | hopper-random |
    """
    moving_average([], window)  # a bad window is refused before anything is written
    runs = collect_runs(runs_dir)
    sweeps = _sweeps(sweep_dir)
    if any_settings:
        for run in [*runs, *(run for sweep in sweeps for run in sweep)]:
            run["stale"] = None
    if not runs and not any(sweeps) and not grids:
        where = f"under {runs_dir}" if Path(runs_dir).is_dir() else f"at {runs_dir}: there is no such folder (check the path)"
        raise FileNotFoundError(
            f"No run directories (config.json + evals.jsonl) {where}; "
            "pass --grid GRID.yaml to report a grid that has not started."
        )
    out_dir = Path(out_dir)
    # the page first: a grid file that cannot be read fails it before any file of the report is
    # replaced (a published table beside the old page)
    page = readme(runs, sweeps=sweeps, grids=grids, command=command or f"torchrl-duq report {runs_dir}")
    table = table1(_current(runs), file_decimals=_page_decimals(_current(runs), [_current(sweep) for sweep in sweeps]))
    out_dir.mkdir(parents=True, exist_ok=True)
    # each file whole or not at all (a report killed midway leaves the old one, not a cut one)
    from torchrl_duq.train.loop import _atomic_write

    table_path = out_dir / "table1.md"
    _atomic_write(table_path, lambda tmp: tmp.write_text(TABLE1_CAPTION + table))
    plots = plot_curves(_current(runs), out_dir, window=window)
    readme_path = out_dir / "README.md"
    _atomic_write(readme_path, lambda tmp: tmp.write_text(page))
    return {"table": table, "table_path": table_path, "readme_path": readme_path, "plots": plots, "runs": len(runs)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs_dir", help="root of the run directories (train's --out-dir)")
    parser.add_argument("--out", default=None, help="output folder; default: RUNS_DIR/report")
    parser.add_argument("--window", type=int, default=5, help="moving-average window, in evaluations (>= 1)")
    parser.add_argument(
        "--sweep", action="append", default=[],
        help="a DUQ-settings sweep: its grid file (its runs, wherever they are) or the root of its run directories "
        "(repeatable: one section each)",
    )
    parser.add_argument(
        "--grid", action="append", default=[], help="a grid file whose progress to report (repeatable)"
    )
    parser.add_argument(
        "--any-settings", action="store_true",
        help="tabulate runs finished under other algorithm settings than this code's too (an archive of runs "
        "made under older defaults); by default they are listed and left out",
    )


def run(args: argparse.Namespace) -> int:
    import shlex

    out = args.out or str(Path(args.runs_dir) / "report")
    words = ["torchrl-duq", "report", args.runs_dir]
    for sweep in args.sweep:
        words += ["--sweep", sweep]
    for grid in args.grid:
        words += ["--grid", grid]
    words += ["--out", out] + (["--window", str(args.window)] if args.window != 5 else [])
    words += ["--any-settings"] if args.any_settings else []
    command = " ".join(shlex.quote(w) for w in words)
    report = write_report(
        args.runs_dir, out, window=args.window, sweep_dir=args.sweep, grids=args.grid, command=command,
        any_settings=args.any_settings,
    )
    print(report["table"])
    print(json.dumps({"runs": report["runs"], "table": str(report["table_path"]), "readme": str(report["readme_path"]),
                      "plots": [str(p) for p in report["plots"]]}))
    return 0
