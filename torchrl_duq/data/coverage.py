"""State coverage of an offline dataset versus random exploration (the paper's Figure 1).

States are standardised with the dataset's mean and SD, projected to 2D
(PCA fitted on the dataset's states, or a joint t-SNE), and drawn three ways:
by source, and each source coloured by one chosen state dimension.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from torchrl_duq.envs import env_info

__all__ = ["plot_coverage", "random_states", "project_2d"]


def random_states(env: str, n: int, *, seed: int = 0) -> np.ndarray:
    """``n`` states visited by uniform random actions (resetting at each episode end).

    Examples:
        >>> random_states("hopper", 5).shape
        (5, 11)
    """
    import gymnasium as gym

    info = env_info(env)
    e = gym.make(info.gym_id, **info.gym_kwargs)
    e.action_space.seed(seed)
    obs, _ = e.reset(seed=seed)
    out = np.empty((n, info.obs_dim), dtype=np.float64)
    for i in range(n):
        out[i] = obs
        obs, _, term, trunc, _ = e.step(e.action_space.sample())
        if term or trunc:
            obs, _ = e.reset()
    e.close()
    return out


def project_2d(dataset_states: np.ndarray, other_states: np.ndarray, *, method: str = "pca", seed: int = 0):
    """2D coordinates of both state sets, standardised with the dataset's statistics.

    Args:
        dataset_states (ndarray): ``[N, d]``.
        other_states (ndarray): ``[M, d]``.

    Keyword Args:
        method (str, optional): ``"pca"`` (fitted on the dataset) or ``"tsne"`` (joint). Default: ``"pca"``.
        seed (int, optional): t-SNE seed. Default: ``0``.

    Returns:
        ``(xy_dataset [N, 2], xy_other [M, 2])``.

    Examples:
        >>> a, b = project_2d(np.random.randn(50, 4), np.random.randn(30, 4))
        >>> a.shape, b.shape
        ((50, 2), (30, 2))
    """
    mean, sd = dataset_states.mean(0), dataset_states.std(0) + 1e-6
    x, y = (dataset_states - mean) / sd, (other_states - mean) / sd
    if method == "pca":
        from sklearn.decomposition import PCA

        pca = PCA(2, random_state=seed).fit(x)
        return pca.transform(x), pca.transform(y)
    if method == "tsne":
        from sklearn.manifold import TSNE

        xy = TSNE(2, init="pca", random_state=seed, perplexity=30).fit_transform(np.concatenate([x, y]))
        return xy[: len(x)], xy[len(x):]
    raise ValueError(f"project_2d: method must be 'pca' or 'tsne', got {method!r}.")


def _checked_out(out: Path, overwrite: bool) -> Path:
    # the figure's path, checked before the data are read and projected (a minute for t-SNE):
    # savefig refused an unknown suffix (out.txt) only at the end
    from matplotlib.figure import Figure

    if out.is_dir():  # (before a suffix is added: figs/ would have become figs.png beside it)
        raise IsADirectoryError(f"plot_coverage: --out {out} is a folder; give a file path, e.g. {out / 'coverage.png'}.")
    if not out.suffix:
        out = out.with_suffix(".png")  # savefig would add it, and the path returned would not exist
    formats = Figure().canvas.get_supported_filetypes()
    if out.suffix[1:].lower() not in formats:
        raise ValueError(
            f"plot_coverage: cannot write a figure as {out.suffix!r} ({out}); give a .png path (or one of "
            f"{', '.join('.' + f for f in sorted(formats))})."
        )
    if out.is_dir():
        raise IsADirectoryError(f"plot_coverage: --out {out} is a folder; give a file path, e.g. {out / 'coverage.png'}.")
    if out.exists() and not overwrite:
        raise FileExistsError(
            f"plot_coverage: {out} exists; pass overwrite=True (--overwrite) to replace it, or another --out."
        )
    return out


def plot_coverage(
    name_or_path,
    *,
    root=None,
    out: str | Path | None = None,
    dim: int = 0,
    method: str = "pca",
    samples: int = 5_000,
    seed: int = 0,
    env: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes a PNG of a dataset's states against random-exploration states.

    Args:
        name_or_path: anything :func:`~torchrl_duq.data.load_dataset` accepts.

    Keyword Args:
        root (str or Path, optional): dataset root.
        out (str or Path, optional): the PNG. Default: ``<name>-coverage.png``.
        dim (int, optional): state dimension used as colour. Default: ``0``.
        method (str, optional): ``"pca"`` or ``"tsne"``. Default: ``"pca"``.
        samples (int, optional): states drawn from each source (all the dataset's
            where it holds fewer). Default: ``5000``.
        seed (int, optional): subsampling, exploration and projection seed. Default: ``0``.
        env (str, optional): the domain, for files that do not say.
        overwrite (bool, optional): replace an existing figure at ``out``. Default: ``False``.

    Returns:
        the PNG's path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_duq.data.loaders import load_transitions

    if samples < 1:
        raise ValueError(f"plot_coverage: samples (--samples) must be positive, got {samples}.")
    if method == "tsne" and 2 * samples <= 30:
        raise ValueError(
            f"plot_coverage: t-SNE's perplexity (30) needs more than 30 points; --samples {samples} gives "
            f"{2 * samples} (dataset and random states): use --samples 16 or more, or --method pca."
        )
    label = Path(str(name_or_path)).stem if out is None else Path(out).stem
    out = _checked_out(Path(out) if out is not None else Path(f"{label}-coverage.png"), overwrite)
    tr, metadata, env_name = load_transitions(name_or_path, root=root, env=env)
    obs = tr["observations"].astype(np.float64)
    if not 0 <= dim < obs.shape[1]:
        raise ValueError(f"plot_coverage: dim must be in [0, {obs.shape[1]}) for {env_name}, got {dim}.")
    rng = np.random.default_rng(seed)
    data = obs[rng.choice(len(obs), size=min(samples, len(obs)), replace=False)]
    rand = random_states(env_name, samples, seed=seed)
    xy_d, xy_r = project_2d(data, rand, method=method, seed=seed)

    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), sharex=True, sharey=True)
    axes[0].scatter(*xy_r.T, s=3, alpha=0.4, c="tab:orange", label=f"random exploration ({len(rand)})")
    axes[0].scatter(*xy_d.T, s=3, alpha=0.4, c="tab:blue", label=f"dataset ({len(data)})")
    axes[0].legend(markerscale=4, loc="best")
    axes[0].set_title("by source")
    vmin = min(data[:, dim].min(), rand[:, dim].min())
    vmax = max(data[:, dim].max(), rand[:, dim].max())
    for ax, xy, states, title in [(axes[1], xy_d, data, "dataset"), (axes[2], xy_r, rand, "random exploration")]:
        sc = ax.scatter(*xy.T, s=3, c=states[:, dim], cmap="viridis", vmin=vmin, vmax=vmax)
        ax.set_title(f"{title}, colour = state[{dim}]")
    fig.colorbar(sc, ax=axes[1:], label=f"state dimension {dim}")
    for ax in axes:
        ax.set_xlabel(f"{method.upper()} 1")
    axes[0].set_ylabel(f"{method.upper()} 2")
    score = metadata.get("normalized_score")
    fig.suptitle(
        f"{env_name}: {metadata.get('name', label)} states vs random exploration"
        + (f" (dataset score {score:.1f})" if score is not None else "")
    )
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out
