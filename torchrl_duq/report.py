"""``torchrl-duq report``: the paper's Table 1 and learning curves from run files.

Reads every run directory under ``RUNS_DIR`` (a ``config.json`` with an
``evals.jsonl``, as :func:`torchrl_duq.train.train` writes them) and writes:

- ``table1.md``: mean ± SD over seeds of the final D4RL normalised score, one
  row per algorithm and reward (original, DUQ), one column per environment;
  the better reward of each algorithm and environment in bold, as in the paper.
  Only finished runs (with a ``result.json``) enter the table.
- ``curves_<env>.png``: the normalised score against epochs, averaged over
  seeds (a band of ± SD where there are several) and smoothed with a moving
  average, original (dashed) vs DUQ (solid) for each algorithm (the paper's
  Figures 4 to 6). Unfinished runs are drawn too, up to the evaluations all
  seeds of a group reached.
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from torchrl_duq.envs import ENVS
from torchrl_duq.train.loop import RunFiles

__all__ = ["add_arguments", "collect_runs", "moving_average", "plot_curves", "run", "table1", "write_report"]

ALGO_ORDER = ("cql", "bcq", "sac", "iql", "td3bc")
ALGO_NAMES = {"cql": "CQL", "bcq": "BCQ", "sac": "SAC", "iql": "IQL", "td3bc": "TD3+BC"}


def collect_runs(runs_dir: str | Path) -> list[dict]:
    """Every run under ``runs_dir``: ``{"dir", "config", "evals", "result"}`` (``result`` None if unfinished)."""
    runs = []
    for config in sorted(Path(runs_dir).rglob("config.json")):
        files = RunFiles(config.parent)
        evals = files.read_evals()
        if evals:
            runs.append({"dir": files.dir, "config": files.read_config(), "evals": evals, "result": files.read_result()})
    return runs


def _reward(run: dict) -> str:
    return "DUQ" if run["config"]["duq"] else "original"


def _envs(runs: list[dict]) -> list[str]:
    present = {run["config"]["env"] for run in runs}
    return [env for env in ENVS if env in present]


def moving_average(values, window: int) -> np.ndarray:
    """Trailing moving average; the first points average what there is so far.

    Examples:
        >>> moving_average([0.0, 2.0, 4.0, 6.0], 2)
        array([0., 1., 3., 5.])
    """
    values = np.asarray(values, dtype=float)
    cumsum = np.concatenate([[0.0], np.cumsum(values)])
    idx = np.arange(1, len(values) + 1)
    start = np.maximum(idx - window, 0)
    return (cumsum[idx] - cumsum[start]) / (idx - start)


def table1(runs: list[dict]) -> str:
    """The markdown Table 1 of finished runs: mean ± SD (over seeds, ddof=0) of the final normalised score."""
    finished = [run for run in runs if run["result"] is not None]
    envs = _envs(finished)
    scores = defaultdict(list)
    datasets = defaultdict(set)
    for run in finished:
        cfg = run["config"]
        scores[cfg["algo"], _reward(run), cfg["env"]].append(run["result"]["final_score"])
        datasets[cfg["env"]].add(Path(str(cfg["dataset"])).name.split(".")[0])
    header = [ds.pop() if len(ds) == 1 else env for env, ds in ((env, set(datasets[env])) for env in envs)]
    lines = [
        "| Algorithm | Reward | " + " | ".join(header) + " |",
        "|---|---|" + "---|" * len(envs),
    ]
    algos = [a for a in ALGO_ORDER if any(key[0] == a for key in scores)]
    for algo in algos:
        for reward in ("original", "DUQ"):
            cells = []
            for env in envs:
                values = scores.get((algo, reward, env))
                if not values:
                    cells.append("–")
                    continue
                mean = float(np.mean(values))
                other = scores.get((algo, "DUQ" if reward == "original" else "original", env))
                cell = f"{mean:.2f} ± {float(np.std(values)):.2f} (n={len(values)})"
                cells.append(f"**{cell}**" if other and mean > float(np.mean(other)) else cell)
            lines.append(f"| {ALGO_NAMES.get(algo, algo)} | {reward} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _mean_curve(group: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and SD of the score over seeds at the evaluation points all of them reached."""
    n = min(len(run["evals"]) for run in group)
    epochs = np.array([row["epoch"] for row in group[0]["evals"][:n]])
    scores = np.array([[row["score_mean"] for row in run["evals"][:n]] for run in group])
    return epochs, scores.mean(0), scores.std(0)


def plot_curves(runs: list[dict], out_dir: str | Path, *, window: int = 5) -> list[Path]:
    """One learning-curve PNG per environment; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for env in _envs(runs):
        groups = defaultdict(list)
        for run in runs:
            cfg = run["config"]
            if cfg["env"] == env:
                groups[cfg["algo"], _reward(run)].append(run)
        fig, ax = plt.subplots(figsize=(7, 4.5))
        colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        for (algo, reward), group in sorted(groups.items(), key=lambda kv: (ALGO_ORDER.index(kv[0][0]), kv[0][1])):
            epochs, scores, spread = _mean_curve(group)
            cfg = group[0]["config"]
            color = colors[ALGO_ORDER.index(algo) % len(colors)]
            label = f"{ALGO_NAMES[algo]} – {reward}"
            if reward == "DUQ":
                low, high = cfg["sigmoid_range"]
                label += f" [{low:g},{high:g}] – {cfg['n_clusters']} clusters"
            mean = moving_average(scores, window)
            ax.plot(
                epochs,
                mean,
                linestyle="-" if reward == "DUQ" else "--",
                color=color,
                label=f"{label} ({len(group)} seed{'s' if len(group) > 1 else ''})",
            )
            if len(group) > 1:
                sd = moving_average(spread, window)
                ax.fill_between(epochs, mean - sd, mean + sd, color=color, alpha=0.12, linewidth=0)
        ax.set_xlabel("epoch (passes over the dataset)")
        ax.set_ylabel(f"normalised score (moving average of {window})")
        ax.set_title(f"{env}: original vs DUQ reward")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / f"curves_{env}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def write_report(runs_dir: str | Path, out_dir: str | Path, *, window: int = 5) -> dict:
    """Writes ``table1.md`` and the curve PNGs of ``runs_dir`` into ``out_dir``.

    Returns:
        ``{"table": markdown, "table_path": Path, "plots": [Path, ...], "runs": int}``.
    """
    runs = collect_runs(runs_dir)
    if not runs:
        raise FileNotFoundError(f"No run directories (config.json + evals.jsonl) under {runs_dir}.")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = table1(runs)
    table_path = out_dir / "table1.md"
    table_path.write_text(table)
    plots = plot_curves(runs, out_dir, window=window)
    return {"table": table, "table_path": table_path, "plots": plots, "runs": len(runs)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs_dir", help="root of the run directories (train's --out-dir)")
    parser.add_argument("--out", default=None, help="output folder; default: RUNS_DIR/report")
    parser.add_argument("--window", type=int, default=5, help="moving-average window, in evaluations")


def run(args: argparse.Namespace) -> int:
    out = args.out or str(Path(args.runs_dir) / "report")
    report = write_report(args.runs_dir, out, window=args.window)
    print(report["table"])
    print(json.dumps({"runs": report["runs"], "table": str(report["table_path"]), "plots": [str(p) for p in report["plots"]]}))
    return 0
