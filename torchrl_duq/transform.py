"""DUQTransform: DUQ reward shaping as a TorchRL transform."""
from __future__ import annotations

import numbers
import secrets
import sys
import warnings
import weakref
from typing import Any, Iterator, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import (
    CatTensors,
    Compose,
    DTypeCastTransform,
    MultiStepTransform,
    ObservationNorm,
    RenameTransform,
    Transform,
)

from torchrl_duq._argtypes import scalar_bool
from torchrl_duq.exceptions import DegenerateFitWarning, NotFittedError
from torchrl_duq.functional import (
    _check_range,
    _version_of,
    augment_centers,
    counts_to_weights,
    nearest_center,
    standardization_stats,
    standardize,
)
from torchrl_duq.kmeans import check_backend, check_finite, check_seed, fit_centers

__all__ = ["DUQTransform"]

#: transforms that write the states without changing their values (the units check skips them)
_UNITS_KEPT = (Compose, DTypeCastTransform, RenameTransform, CatTensors)

_FITTED = ("loc_", "scale_", "cluster_centers_", "counts_", "weights_", "inertia_", "n_iter_", "fit_token_")
#: the fitted buffers in the module's float dtype (float32, or float64 after .double())
_MODULE_DTYPE = ("loc_", "scale_", "cluster_centers_", "weights_")


class DUQTransform(Transform):
    r"""Discrete Uncertainty Quantification: scales rewards by how often the dataset visits a region.

    :meth:`fit` standardises the dataset's states, clusters them with k-means
    into ``n_clusters`` Voronoi regions :math:`R_i`, counts the states in each
    (:math:`\mathrm{DUQ}(x) = |R_i|`, Eq. 6 of the paper) and squashes the
    counts into weights with a sigmoid over ``sigmoid_range``. On every sample
    from a replay buffer (or every env step) the reward is rewritten (Eq. 7):

    .. math::
        x_i = \text{low} + \frac{c_i - c_{\min}}{c_{\max} - c_{\min}}(\text{high} - \text{low}),
        \quad W_i = \sigma(x_i), \quad r_\text{DUQ} = r \cdot W(s')

    The original reward is kept under ``original_reward_key`` so nothing is
    lost; a sampled batch that already holds it was shaped before (the
    transform appended twice) and is refused rather than weighed twice, as
    are shaped data extended into a buffer with DUQ, before they are written.
    Stored values are never modified; when :meth:`fit` is given a
    replay buffer with an in-memory storage, it adds one integer column
    (``("next", cache_key)``, or ``cache_key`` for ``weight_on="current"``)
    holding each transition's cluster code, so that sampling costs a table
    look-up instead of a nearest-centroid search; the column comes out in
    sampled batches too. It is written into the storage's TensorDict, which
    is the user's own one if it was passed to ``TensorStorage(data)``
    (``cache_key=None`` adds nothing). New data written with ``extend`` get the column from
    the transform's inverse pass. Each code also carries a fingerprint of its
    row's features and of the fit, checked on every sample: rows whose column
    is missing, stems from another fit, or whose data were overwritten since,
    are searched exactly, so the column can cost time but not give a wrong
    weight. Locked or memory-mapped storages (such as
    TorchRL's dataset buffers) are left alone, and every batch is searched.
    After a :class:`~torchrl.envs.transforms.MultiStepTransform` the sampled reward is
    the n-step sum, and DUQ weighs it by :math:`W` of the state n steps on (the row's
    ``("next", state_key)``). Appended after it, DUQ writes no column on ``extend`` (the
    transform runs after DUQ there, and holds rows back and folds them; a warning says so,
    once); insert DUQ first (``rb.insert_transform(0, duq)``) to keep the column. To weigh
    each step of the sum by :math:`W` of its own next state, shape the transitions before
    they are folded: ``rb.extend(duq(td))`` into a buffer holding the
    ``MultiStepTransform`` and no DUQ.

    Called on a TensorDict (``duq(td)``), the transform returns a new one that
    shares ``td``'s tensors except the shaped reward, which is new; the kept
    original is ``td``'s reward tensor itself (so an in-place edit of it edits
    ``td``'s, as editing any tensor of a batch would). ``td`` itself is left as it
    was, as the stored rows are when TorchRL hands a transform the storage's own
    TensorDict. Use the returned TensorDict.
    In an env, ``weight_on="current"`` with state features records :math:`W(s)` of each
    state under :attr:`state_weight_key` (``"duq_state_weight"``, an observation entry) at
    reset and in each step's output, where DUQ sees the state, and weighs the next step by
    it; with state-action features it reads :math:`(s, a)` from the step's input.
    ``in_keys`` and ``out_keys`` follow from ``state_key``, ``action_key``,
    ``reward_key`` and ``original_reward_key``; set those instead.

    Args:
        n_clusters (int, optional): number of Voronoi regions. Default: ``1024``.

    Keyword Args:
        sigmoid_range (pair of float, optional): ``(low, high)`` input range of
            the sigmoid. Default: ``(-10.0, 25.0)`` (the paper's Table 2).
        weight_on (str, optional): ``"next"`` weighs by the next state
            :math:`s'` (Eq. 7), ``"current"`` by :math:`s` (Algorithm 2).
            Default: ``"next"`` for state features, ``"current"`` for state-action.
        features (str, optional): ``"state"`` clusters states (the paper);
            ``"state_action"`` clusters state-action pairs, so the weight says
            which actions are known in a state (the paper's future work); it
            weighs :math:`(s, a)` of each transition. Default: ``"state"``.
        state_key (NestedKey, optional): the state entry :math:`s`; with
            ``weight_on="next"`` :math:`s'` is read from ``("next", state_key)``.
            Default: ``"observation"``.
        action_key (NestedKey, optional): the action entry (state-action
            features only). Default: ``"action"``.
        reward_key (NestedKey, optional): the reward entry of replay-buffer
            data; in an env its ``"next"`` prefix is dropped. Default: ``("next", "reward")``.
        original_reward_key (NestedKey, optional): where the unshaped reward is
            kept; ``None`` keeps nothing. Default: ``("next", "reward_original")``.
        cache_key (str, optional): name of the cluster column (``None``: never
            add one). Default: ``"duq_cluster"``.
        normalize (bool, optional): z-score features before clustering;
            ``False`` keeps their scale (they are still centred, which leaves
            the Voronoi regions unchanged and keeps float32 distances exact).
            Default: ``True``.
        backend (str or estimator, optional): ``"torch"`` (:class:`~torchrl_duq.KMeans`),
            ``"sklearn"`` (scikit-learn, as in the paper) or any estimator with
            ``fit`` and ``cluster_centers_``. Default: ``"torch"``.
        algorithm (str, optional): ``"lloyd"`` or ``"minibatch"``. Default: ``"lloyd"``.
        kmeans_kwargs (dict, optional): extra arguments of the backend
            (``max_iter``, ``tol``, ``batch_size``...). The torch Lloyd backend
            runs at most ``max_iter=20`` iterations per stage unless told
            otherwise; scikit-learn runs with its own defaults. Default: ``None``.
        seed (int, optional): seed of the k-means. Default: ``None``.
        device (torch.device, optional): where to fit; the fitted buffers then
            live there (move them with ``.to``). Default: where the transform was moved
            (``duq.to("cuda").fit(rb)`` fits on the GPU), else the data's device.

    Attributes:
        sigmoid_range (tuple of float): the sigmoid's input range; setting it
            re-shapes a fit's weights (:meth:`set_sigmoid_range`).
        loc_, scale_ (Tensor): standardisation statistics, ``[D]``.
        cluster_centers_ (Tensor): ``[K, D]`` centroids, in standardised units (centred raw
            units with ``normalize=False``).
        counts_ (Tensor): ``[K]`` dataset states per region, :math:`|R_i|`.
        weights_ (Tensor): ``[K]`` weights :math:`W_i`.
        inertia_ (Tensor): sum of squared distances of the fitted points to
            their centroid (in the same units).
        n_iter_ (Tensor): k-means iterations run.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> obs = torch.cat([torch.zeros(6, 2), torch.ones(2, 2)])  # 6 states in one place, 2 in another
        >>> data = TensorDict({
        ...     "observation": obs,
        ...     "action": torch.zeros(8, 1),
        ...     "next": {"observation": obs, "reward": torch.ones(8, 1)},
        ... }, batch_size=[8])
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=8)
        >>> _ = rb.extend(data)
        >>> duq = DUQTransform(n_clusters=2, sigmoid_range=(-1.0, 1.0), seed=0).fit(rb)
        >>> sorted(duq.counts_.tolist())
        [2, 6]
        >>> rb.append_transform(duq)  # doctest: +ELLIPSIS
        TensorDictReplayBuffer(...)
        >>> batch = rb.sample()
        >>> batch
        TensorDict(batch_size=[8], device=cpu, fields={
            action: f32[1],
            index: i64[],
            next: {
                duq_cluster: i64[],
                observation: f32[2],
                reward: f32[1],
                reward_original: f32[1]},
            observation: f32[2]})
        >>> sorted(set(batch["next", "reward"].flatten().tolist()))  # sigmoid(-1), sigmoid(1)
        [0.2689414322376251, 0.7310585975646973]
    """

    ERR_NOT_FITTED = (
        "This DUQTransform is not fitted yet: call transform.fit(data) with the offline "
        "dataset (a replay buffer, its storage, a TensorDict or a tensor of states) first."
    )

    def __init__(
        self,
        n_clusters: int = 1024,
        *,
        sigmoid_range: Sequence[float] = (-10.0, 25.0),
        weight_on: str | None = None,
        features: str = "state",
        state_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = ("next", "reward"),
        original_reward_key: NestedKey | None = ("next", "reward_original"),
        cache_key: str | None = "duq_cluster",
        normalize: bool = True,
        backend: Any = "torch",
        algorithm: str = "lloyd",
        kmeans_kwargs: dict | None = None,
        seed: int | None = None,
        device: torch.device | str | None = None,
    ):
        if features not in ("state", "state_action"):
            raise ValueError(f"features must be 'state' or 'state_action', got {features!r}.")
        if weight_on is None:
            weight_on = "next" if features == "state" else "current"
        if weight_on not in ("next", "current"):
            raise ValueError(f"weight_on must be 'next' or 'current', got {weight_on!r}.")
        if features == "state_action" and weight_on == "next":
            raise ValueError(
                "features='state_action' weighs the pair (s, a) of each transition, and a "
                "transition holds no action for s'; use weight_on='current' (the default for "
                "state-action features)."
            )
        if not isinstance(n_clusters, numbers.Integral) or isinstance(n_clusters, bool) or n_clusters < 1:
            raise ValueError(f"n_clusters must be a positive int, got {n_clusters!r}.")
        n_clusters = int(n_clusters)  # numpy integers from a config or a grid
        state_key, action_key, reward_key = (_key(n, k) for n, k in (
            ("state_key", state_key), ("action_key", action_key), ("reward_key", reward_key)))
        if original_reward_key is not None:
            original_reward_key = _key("original_reward_key", original_reward_key)
        if cache_key is not None:
            cache_key = _key("cache_key", cache_key)
        normalize = _flag("normalize", normalize)
        key = unravel_key(state_key)
        if key == "next" or (isinstance(key, tuple) and key[0] == "next"):
            own = key[1:] if isinstance(key, tuple) else ()
            raise ValueError(
                f"state_key={state_key!r} names a next-state entry; pass the state's own key "
                f"({(own[0] if len(own) == 1 else own) or 'observation'!r}): weight_on='next' (the "
                "default) reads s' from ('next', state_key), weight_on='current' reads s."
            )
        self.sigmoid_range = sigmoid_range
        self.n_clusters = n_clusters
        self.weight_on = weight_on
        self.features = features
        self.state_key = unravel_key(state_key)
        self.action_key = unravel_key(action_key)
        self.reward_key = unravel_key(reward_key)
        self.original_reward_key = (
            unravel_key(original_reward_key) if original_reward_key is not None else None
        )
        if self.original_reward_key is not None and self.original_reward_key == self.reward_key:
            raise ValueError(
                f"original_reward_key={original_reward_key!r} is the reward's own key: the kept original "
                "would be overwritten by the shaped reward. Pass another key (the default "
                "('next', 'reward_original')), or None to keep no copy."
            )
        self.cache_key = cache_key
        if cache_key is not None:
            taken = {self.state_key, self.action_key, self.reward_key, self.original_reward_key}
            taken |= {unravel_key(("next", k)) for k in taken if k is not None}
            taken |= {k for name in _TORCHRL_ENTRIES for k in (name, ("next", name))}
            if unravel_key(cache_key) in taken or self._cache_entry() in taken:
                raise ValueError(
                    f"cache_key={cache_key!r} names one of the dataset's own entries: the cluster column "
                    "would overwrite it. Pass another name (the default 'duq_cluster'), or None for no column."
                )
        self.normalize = normalize
        self.backend = backend
        self.algorithm = algorithm
        self.kmeans_kwargs = dict(kmeans_kwargs or {})
        own = {"n_clusters": "n_clusters", "seed": "seed", "random_state": "seed", "device": "device",
               "backend": "backend", "algorithm": "algorithm"}
        taken = sorted(set(self.kmeans_kwargs) & set(own))
        if taken:
            raise ValueError(
                f"kmeans_kwargs may not set {taken}: they are DUQTransform's own arguments; "
                f"pass them as DUQTransform({', '.join(dict.fromkeys(f'{own[k]}=...' for k in taken))})."
            )
        check_backend(backend, algorithm, self.kmeans_kwargs)
        check_seed(seed)  # here, not at fit: before a dataset is loaded and sampled
        self.seed = int(seed) if isinstance(seed, numbers.Integral) else seed
        self.fit_device = device
        super().__init__(in_keys=self._keys_in(), out_keys=self._keys_out())
        # Empty until fit: buffers (not attributes) so that state_dict, .to and
        # torch.save carry the fit, and an unfitted transform saves, copies and
        # loads like any module (a fitted buffer is never empty).
        for name in _FITTED:
            self.register_buffer(name, torch.empty(0))

    # ------------------------------------------------------------------- keys
    def _keys_in(self) -> list[NestedKey]:
        keys = [self._feature_key(self.state_key)]
        if self.features == "state_action":
            keys.append(self.action_key)
        return [*keys, self.reward_key]

    def _keys_out(self) -> list[NestedKey]:
        keys = [self.reward_key]
        if self.original_reward_key is not None:
            keys.append(self.original_reward_key)
        return keys

    # TorchRL's in_keys/out_keys, derived from the keys DUQ reads and writes, which are
    # named by state_key, action_key, reward_key and original_reward_key: setting them to
    # other keys would be silently ignored by the shaping, so it is refused instead.
    @property
    def in_keys(self) -> list[NestedKey]:
        return _DerivedKeys("in_keys", self._keys_in())

    @in_keys.setter
    def in_keys(self, value) -> None:
        self._check_keys("in_keys", value, self._keys_in())

    @property
    def out_keys(self) -> list[NestedKey]:
        return _DerivedKeys("out_keys", self._keys_out())

    @out_keys.setter
    def out_keys(self, value) -> None:
        self._check_keys("out_keys", value, self._keys_out())

    @staticmethod
    def _check_keys(name: str, value, keys: list[NestedKey]) -> None:
        given = [value] if isinstance(value, (str, tuple)) else list(value or [])
        if [unravel_key(k) for k in given] != list(keys):
            raise AttributeError(_keys_message(name, list(keys), f"got {given}"))

    # ------------------------------------------------------------------ state
    def __getattr__(self, name: str):
        if name in _FITTED:
            buffer = self._buffers.get(name)
            if buffer is None or buffer.numel() == 0:
                raise NotFittedError(f"{name} is not available. {self.ERR_NOT_FITTED}")
        return super().__getattr__(name)

    @property
    def sigmoid_range(self) -> tuple[float, float]:
        return self.__dict__["_sigmoid_range"]

    @sigmoid_range.setter
    def sigmoid_range(self, sigmoid_range: Sequence[float]) -> None:
        low_high = _check_range(sigmoid_range)
        self.__dict__["_sigmoid_range"] = low_high
        if "_buffers" in self.__dict__ and self.is_fitted:
            self.weights_ = self._weights_from_counts()

    def _apply(self, fn, *args, **kwargs):
        # .double() (and any cast or move) through nn.Module: the weights, the counts' sigmoid, are
        # then recomputed in float64 rather than kept as float32's values in a float64 tensor
        out = super()._apply(fn, *args, **kwargs)
        self._rederive_weights()
        return out

    def _rederive_weights(self) -> None:
        weights = self._buffers.get("weights_")
        if weights is not None and weights.numel() and weights.dtype == torch.float64 and self.is_fitted:
            self._buffers["weights_"] = self._weights_from_counts()

    def _weights_from_counts(self) -> torch.Tensor:
        # the fit's counts through the sigmoid of this range, in the weights' device and dtype
        # (float32, or float64 after .double())
        old = self._buffers["weights_"]
        return counts_to_weights(self._buffers["counts_"], self.sigmoid_range, dtype=old.dtype).to(old.device)

    def __setstate__(self, state: dict) -> None:
        # modules pickled before sigmoid_range became a property kept it as a plain attribute
        if "sigmoid_range" in state:
            state = {**state, "_sigmoid_range": _check_range(state["sigmoid_range"])}
            del state["sigmoid_range"]
        super().__setstate__(state)

    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` has run (or a fitted ``state_dict`` was loaded)."""
        return self._buffers["counts_"].numel() > 0

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise NotFittedError(self.ERR_NOT_FITTED)

    def get_extra_state(self) -> dict:
        # Saved beside the buffers, so that a fit is never loaded into a
        # transform that would read it differently.
        return {
            "n_clusters": self.n_clusters,
            "weight_on": self.weight_on,
            "features": self.features,
            "normalize": self.normalize,
            "sigmoid_range": self.sigmoid_range,
            # what the fit clustered ("stored", "through", "transformed" or None: see fit), and
            # the transforms before it that wrote the states it clustered (see _units_writers)
            "fit_states": self.__dict__.get("_fit_states"),
            "fit_through": self.__dict__.get("_fit_through"),
        }

    def set_extra_state(self, state: dict) -> None:
        # checked in _load_from_state_dict before anything is copied; the loaded
        # weights are the fit's own, so the range is set without re-shaping them
        loaded = _check_range(state["sigmoid_range"])
        with_fit = self.__dict__.pop("_loading_fit", True)
        if loaded != self.sigmoid_range:
            warnings.warn(
                (f"The loaded fit's sigmoid_range {loaded} replaces this transform's "
                 f"{self.sigmoid_range}; set transform.sigmoid_range after loading to re-shape "
                 "the loaded counts with another range.") if with_fit else
                (f"The state_dict's sigmoid_range {loaded} replaces this transform's {self.sigmoid_range}, "
                 "and re-shapes its counts (the state_dict holds no fit: a partial load, as TorchRL's "
                 "EnvCreator makes); set transform.sigmoid_range after loading for another range."),
                UserWarning,
                stacklevel=_user_stacklevel(),
            )
        if with_fit:
            self.__dict__["_sigmoid_range"] = loaded
        else:  # (strict=False without the buffers) the range of the weights kept: re-shaped as the setter does
            self.sigmoid_range = loaded
        fitted_on = state.get("fit_states")  # (absent from the fits of older code: not known)
        self.__dict__["_fit_states"] = fitted_on
        self.__dict__["_states_transformed"] = fitted_on == "transformed"
        through = state.get("fit_through", [] if fitted_on == "stored" else None)
        self.__dict__["_fit_through"] = None if through is None else [
            (w[0], tuple(tuple(k) if isinstance(k, list) else k for k in w[1]), *w[2:]) for w in through
        ]
        self.__dict__.pop("_warned_units", None)
        self.__dict__.pop("_units_passed", None)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        extra = state_dict.get(prefix + "_extra_state")
        if extra is not None:
            mine = self.get_extra_state()
            # (keys this code does not know, from a later version, are not compared)
            wrong = {k: (v, mine[k]) for k, v in extra.items()
                     if k in mine and k not in ("sigmoid_range", "fit_states", "fit_through") and mine[k] != v}
            if wrong:
                details = ", ".join(f"{k}={v!r} (this transform: {m!r})" for k, (v, m) in wrong.items())
                raise ValueError(
                    f"This state_dict was fitted with {details}; build the DUQTransform with the same "
                    "settings before loading it."
                )
        given = {name: state_dict.get(prefix + name) for name in _FITTED}
        fitted = [name for name, value in given.items() if value is not None and value.numel() > 0]
        if fitted and len(fitted) < len(_FITTED):
            # (strict=False would load the part, and the transform would call itself fitted)
            lacking = [name for name in _FITTED if name not in fitted]
            raise ValueError(
                f"This state_dict holds part of a fit: {', '.join(lacking)} "
                f"{'is' if len(lacking) == 1 else 'are'} missing or empty. Load a whole fit (a fitted "
                "transform's state_dict()), or fit the transform again."
            )
        centers = state_dict.get(prefix + "cluster_centers_")
        if centers is not None and centers.numel() > 0:
            k, d = centers.shape
            expected = {"counts_": (k,), "weights_": (k,), "loc_": (d,), "scale_": (d,)}
            for name, shape in expected.items():
                value = state_dict.get(prefix + name)
                if value is not None and tuple(value.shape) != shape:
                    raise ValueError(f"state_dict entry {name} has shape {tuple(value.shape)}, expected {shape}.")
            if k != self.n_clusters:
                raise ValueError(
                    f"This state_dict holds {k} clusters but the transform has n_clusters={self.n_clusters}."
                )
        # A fit replaces the transform's own (or its emptiness): buffers take the
        # shape of what is loaded; an unfitted state_dict unfits. New tensors, never
        # copies into the old ones, which another transform may share.
        for name in _FITTED:
            value = state_dict.get(prefix + name)
            mine = self._buffers[name]
            if value is not None:
                # the buffers that follow the module's float dtype keep it, fitted or not (after
                # .double(), say), as PyTorch's load into a cast module does; the others (counts,
                # the float64 inertia) are loaded as they were saved
                follows = name in _MODULE_DTYPE and mine.is_floating_point() and value.is_floating_point()
                self._buffers[name] = torch.empty_like(value, device=mine.device, dtype=mine.dtype if follows else value.dtype)
        # for set_extra_state: the range belongs to loaded weights, or to the ones this transform keeps
        self.__dict__["_loading_fit"] = any(value is not None for value in given.values())
        try:
            super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        finally:
            self.__dict__.pop("_loading_fit", None)
        self._rederive_weights()  # a float32 fit loaded into a float64 module: its weights at float64

    def set_container(self, container) -> None:
        # TorchRL refuses a transform whose parent (an env) is set, but lets an env or another buffer
        # take over one that a replay buffer's transforms hold: TransformedEnv(env, duq) moved the
        # buffer's DUQ into the env without a word, and the buffer's guard against shaped rollouts,
        # which reads "no parent" as "in a buffer", went off with it. A Compose of the user's may
        # hand it on (TorchRL flattens a Compose appended to another), so the rule is the buffer's:
        # the DUQ of a buffer it was appended to, fitted on, sampled or extended through stays among its
        # transforms.
        if container is not None:
            for held in self._buffers_holding():
                inside = list(_walk(held))
                if any(t is self for t in inside) and not any(t is container for t in inside):
                    # TorchRL's Compose.append and insert put it in their list first: take it out
                    # again, so that the refused env or buffer is left as it was
                    listed = getattr(container, "transforms", None)
                    if listed is not None:
                        for i in reversed(range(len(listed))):
                            if listed[i] is self:
                                del listed[i]
                    raise AttributeError(
                        "This DUQTransform is held by the transforms of a replay buffer (one it was appended "
                        "to, fitted on, sampled or extended through, or a copy of one), and a transform has one "
                        "container (its checks would read the other's): give the env or the other buffer "
                        "duq.clone(), a copy with the same fit, or take it out of the buffer first "
                        "(rb.transform.pop(i)). Nothing was added."
                    )
        super().set_container(container)
        if isinstance(container, Compose):  # appended to a buffer (rb.append_transform, transform=...)?
            self._note_calling_buffer()

    def train(self, mode: bool = True) -> "DUQTransform":
        # A replay buffer's constructor sets its transform to eval mode: a Compose of the user's that
        # it keeps whole (transform=Compose(..., duq)) told this transform of no buffer when it was
        # built, and this call is the buffer's first word to it
        super().train(mode)
        self._note_calling_buffer()
        return self

    def _outer_compose(self):
        # the outermost Compose holding this transform (a buffer's own, on its sampling path), or None
        outer = None
        for container, _ in self._holding_composes():
            outer = container
        return outer

    def _buffers_holding(self) -> list:
        # the transforms (Composes) of the replay buffers known to hold this one (those it was appended
        # to, fitted on, sampled or extended through) and, in a copy of such a buffer (deepcopy,
        # pickle), the Compose it came in
        held = [getattr(ref(), "_transform", None) for ref in self.__dict__.get("_fit_buffers", ())]
        if self.__dict__.get("_held_by_buffer"):
            held.append(self._outer_compose())
        return [h for h in held if h is not None]

    def _note_buffer(self) -> None:
        # On a sampling or extend path: the replay buffer calling holds this transform, known from
        # now on; a Compose of the user's called directly is no buffer's and is not noted. Once
        # known, a look-up.
        outer = self._outer_compose()
        if outer is None:
            return
        known = self.__dict__.get("_fit_buffers", ())
        if not any(getattr(ref(), "_transform", None) is outer for ref in known):
            self._note_calling_buffer()

    def _note_calling_buffer(self) -> None:
        # The replay buffer whose method (append_transform, its constructor, sample, extend) is a
        # few frames up this call, if one is: it holds this transform from now on (read through
        # its _transform when checked, which its constructor has not set yet)
        from torchrl.data import ReplayBuffer

        frame = sys._getframe(2)
        for _ in range(12):
            if frame is None:
                return
            caller = frame.f_locals.get("self")
            # (by type: isinstance asks an object's __class__, which a proxy's __getattr__ may recurse on)
            if issubclass(type(caller), ReplayBuffer):
                self._know_buffers([caller])
                return
            frame = frame.f_back

    def _know_buffers(self, buffers: list) -> None:
        # the replay buffers known to hold this transform, for set_container (weak references,
        # each once; those since collected dropped)
        known = [ref for ref in self.__dict__.get("_fit_buffers", ())
                 if ref() is not None and not any(ref() is b for b in buffers)]
        self.__dict__["_fit_buffers"] = [*known, *map(weakref.ref, buffers)]

    def __getstate__(self) -> dict:
        state = super().__getstate__()
        # weak references, for set_container's check only: a copy knows whether it came in a buffer's transforms
        held = self._buffers_holding()
        state["_held_by_buffer"] = any(t is self for h in held for t in _walk(h))
        state.pop("_fit_buffers", None)
        state.pop("_units_passed", None)  # a check's memo of this process's statistics objects
        state.pop("_step_action", None)  # an env step's action, between its inverse pass and _step
        return state

    def clone(self) -> "DUQTransform":
        """A copy without parent whose fit is its own (TorchRL's clone shares tensors)."""
        other = super().clone()
        # its own container, which its checks are about: warned of afresh (TorchRL's clone copies
        # __dict__), and no buffer of the original's holds it
        for name in ("_fit_buffers", "_held_by_buffer", "_warned_units", "_warned_stale", "_warned_inverse",
                     "_units_passed"):
            other.__dict__.pop(name, None)
        for name in _FITTED:
            other._buffers[name] = self._buffers[name].clone()
        return other

    def extra_repr(self) -> str:
        fitted = f", inertia={float(self.inertia_):.4g}" if self.is_fitted else ", fitted=False"
        return (
            f"n_clusters={self.n_clusters}, sigmoid_range={self.sigmoid_range}, "
            f"weight_on={self.weight_on!r}, features={self.features!r}{fitted}"
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.extra_repr()})"

    # -------------------------------------------------------------- features
    def _feature_key(self, state_key: NestedKey) -> NestedKey:
        # Replay-buffer data: s' lives under "next".
        if self.weight_on == "next":
            return unravel_key(("next", state_key))
        return state_key

    def _features(self, td: TensorDictBase, state_key: NestedKey) -> torch.Tensor:
        states = _vector(td, state_key, "state_key")
        if self.features == "state_action":
            actions = _vector(td, self.action_key, "action_key")
            return torch.cat([states.to(torch.float32), actions.to(torch.float32)], -1)
        return states

    def _fit_features(self, data) -> tuple[torch.Tensor, TensorDictBase | None, bool]:
        """Features of the dataset's current states, the writable storage if there is one, and
        whether the buffer's transforms before this one change the stored states."""
        from torchrl.data import ReplayBuffer
        from torchrl.data.replay_buffers.storages import Storage, TensorStorage

        storage_td = None
        if isinstance(data, ReplayBuffer):
            if len(data.transform) and self._transforms_change_states(data):
                # fit on what sampling will weigh; no cluster column: the stored states are not those
                return self._transformed_features(data), None, True
            data = data.storage
        if isinstance(data, Storage):
            if not isinstance(data, TensorStorage):
                raise TypeError(
                    f"Cannot read the states of a {type(data).__name__}: fit needs a tensor "
                    "storage (LazyTensorStorage, LazyMemmapStorage, ...) that holds data."
                )
            if not getattr(data, "initialized", False):
                raise ValueError(
                    f"The buffer is empty (its {type(data).__name__} holds nothing yet): extend it with the "
                    "dataset (rb.extend(td)) before fit."
                )
            stored = data._storage
            if not isinstance(stored, TensorDictBase):
                raise TypeError("fit needs a storage of TensorDicts, not of plain tensors.")
            rows = _written_rows(data)
            if not stored.is_locked and not stored.is_memmap():
                storage_td = stored
            data = stored[:rows] if rows < stored.shape[0] else stored
        if isinstance(data, TensorDictBase):
            mask = _padding_mask(data)
            if mask is not None:
                storage_td = None  # the column's rows are the storage's, padding included; x's are not
                data = data[mask]
            data = _real_rows(data)
            x = self._features(data, self.state_key)
            if self.weight_on == "next" and (storage_td is None or self.cache_key is None):
                # no column to write, whose making checks them: check s' here, not at the first sample
                next_key = self._feature_key(self.state_key)
                if data.get(next_key, None) is not None:
                    nxt = self._features(data, next_key)
                    self._check_next_finite(nxt.reshape(-1, nxt.shape[-1]))
            if x.ndim > 2:
                # per-agent states of a nested TensorDict: one row per agent, and no column (the
                # storage's rows hold several agents each)
                return x.reshape(-1, x.shape[-1]), None, False
            return x, storage_td, False
        if isinstance(data, torch.Tensor) or hasattr(data, "__array__"):
            x = torch.as_tensor(data)
            if x.ndim != 2:
                raise ValueError(
                    f"A tensor passed to fit must be [N, D] features, got shape {tuple(x.shape)}."
                )
            return x, None, False
        raise TypeError(
            f"fit expects a replay buffer, a storage, a TensorDict or a [N, D] tensor, "
            f"got {type(data).__name__}."
        )

    # -------------------------------------------------------------------- fit
    def _fit_device_for(self, x: torch.Tensor) -> torch.device:
        # ``device``; else where the transform was moved (``duq.to("cuda").fit(rb)``, the
        # PyTorch habit: its buffers, empty until fit, went there); else the data's
        if self.fit_device is not None:
            return torch.device(self.fit_device)
        here = self._buffers["loc_"].device  # empty before a fit, and moved with the module
        return here if here.type != "cpu" else x.device

    def fit(self, data) -> "DUQTransform":
        """Fits the clusters, counts and weights on the offline dataset and returns ``self``.

        Args:
            data: a replay buffer (incl. TorchRL's ``D4RLExperienceReplay`` and
                ``MinariExperienceReplay``), its storage, a ``TensorDict`` of
                transitions, or a ``[N, D]`` tensor of features (states, or
                states and actions concatenated for ``features="state_action"``).
                Trajectories padded to one length (``split_trajs=True``, TorchRL's
                ``split_trajectories``) count only the steps their ``"mask"`` marks.

        A second call replaces the first fit. Nothing is changed, in the
        transform or in the data, before every check has passed.
        """
        from torchrl.data import ReplayBuffer
        from torchrl.data.replay_buffers.storages import Storage

        x, storage_td, transformed = self._fit_features(data)
        # what the fit clustered: "transformed" states (the buffer's transforms before this one
        # change them); "through" transforms that leave them as stored (a DoubleToFloat cast);
        # "stored" states with no transform between; None for a TensorDict or tensor, whose units
        # are not known. Only a "stored" fit is checked against transforms added before it later.
        preceding = self._preceding(data) if isinstance(data, ReplayBuffer) else []
        if transformed:
            fit_states = "transformed"
        elif preceding:
            fit_states = "through"
        else:
            fit_states = "stored" if isinstance(data, (ReplayBuffer, Storage)) else None
        # the transforms the fit's states went through that write them: sampling checks that the
        # same ones come before this transform (None: units not known, for a TensorDict or tensor)
        fit_through = None if fit_states is None else self._units_writers([t for top in preceding for t in _walk(top)])
        self._check_cache_target(storage_td)
        if x.shape[0] == 0:
            raise ValueError("The dataset is empty: fit needs at least n_clusters states.")
        if x.is_complex():
            raise TypeError(f"States must be real numbers, got dtype {x.dtype}.")
        if x.dtype == torch.bool:
            x = x.to(torch.float32)  # one-hot states (TorchRL's OneHot specs are bool), as state-action features take them
        if x.shape[0] < self.n_clusters:
            raise ValueError(
                f"n_clusters={self.n_clusters} is larger than the number of states "
                f"({x.shape[0]}); use n_clusters <= {x.shape[0]} or a larger dataset."
            )
        check_finite(x, "states")
        self._check_reward_dtype(data)
        cache_features = self._column_features(x, storage_td)
        device = self._fit_device_for(x)
        # Centring is always applied: it leaves the Voronoi regions unchanged and
        # keeps float32 distances exact for states far from the origin;
        # normalize=False only skips the scaling.
        loc, scale = standardization_stats(x)
        if not self.normalize:
            scale = torch.ones_like(scale)
        loc, scale = loc.to(device), scale.to(device)
        z = standardize(x.to(device), loc, scale)
        kwargs = dict(self.kmeans_kwargs)
        if isinstance(self.backend, str) and self.backend == "torch" and self.algorithm == "lloyd":
            # 20 Lloyd iterations on the subsample, then 20 on all states: within
            # 1% of scikit-learn's converged inertia at 1/20 to 1/30 of its time (+0.34% on
            # synthetic data, +0.60% on hopper-medium's states at 32x)
            # (benchmarks/README.md); counts barely move after that.
            kwargs.setdefault("max_iter", 20)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DegenerateFitWarning)
            centers, labels, inertia, n_iter = fit_centers(
                z, self.n_clusters, backend=self.backend, algorithm=self.algorithm,
                seed=self.seed, device=device, **kwargs,
            )
        counts = torch.bincount(labels, minlength=self.n_clusters)
        empty = int((counts == 0).sum())
        if empty:
            warnings.warn(
                f"{empty} of n_clusters={self.n_clusters} clusters hold no state (fewer distinct "
                "states than clusters, or a centroid the iterations left without states); they get "
                "the lowest weight, and as the "
                "smallest count (0) they set the low end of the sigmoid range for all others.",
                DegenerateFitWarning,
                stacklevel=2,
            )
        token = torch.tensor(1 + secrets.randbelow(2**31 - 1), device=device)
        codes = None
        if cache_features is not None:
            cache_labels = labels if self.weight_on == "current" else nearest_center(
                standardize(cache_features.to(device), loc, scale), augment_centers(centers)
            )
            codes = self._column(storage_td, cache_features, cache_labels, int(token))
        # Everything is computed: only now are the transform and the storage changed. The float
        # buffers keep the module's dtype (float32, or float64 after .double(), fitted or not)
        kept = {name: self._buffers[name].dtype for name in _MODULE_DTYPE}
        weights = counts_to_weights(counts, self.sigmoid_range, dtype=kept["weights_"])
        self.loc_ = loc.to(kept["loc_"])
        self.scale_ = scale.to(kept["scale_"])
        self.cluster_centers_ = centers.to(kept["cluster_centers_"])
        self.counts_ = counts
        self.weights_ = weights.to(device=device, dtype=kept["weights_"])
        self.inertia_ = torch.tensor(inertia, dtype=torch.float64, device=device)
        self.n_iter_ = torch.tensor(n_iter, device=device)
        self.fit_token_ = token
        # states the buffer's transforms change: a column of the stored ones would never match
        # what sampling weighs, so extend writes none either (kept by a clone and in the state_dict)
        self.__dict__["_states_transformed"] = transformed
        self.__dict__["_fit_states"] = fit_states
        self.__dict__["_fit_through"] = fit_through
        # every buffer it was fitted on, for set_container: the buffer, or those reading the storage
        # it was given (TorchRL's storages list them: Storage.attach)
        self._know_buffers([data] if isinstance(data, ReplayBuffer) else [
            b for b in getattr(data, "_attached_entities", ()) if isinstance(b, ReplayBuffer)])
        for said in ("_warned_units", "_warned_stale", "_units_passed"):  # a new fit is checked afresh
            self.__dict__.pop(said, None)
        if codes is not None:
            storage_td.set(self._cache_entry(), codes)
        return self

    def _preceding(self, rb) -> list:
        # the buffer's transforms that run before this one on sampling (all of them if it is not
        # appended yet), other DUQTransforms left out: what shapes the states this one will see
        out = []
        for t in rb.transform:
            if any(inner is self for inner in _walk(t)):
                break
            if not any(isinstance(inner, DUQTransform) for inner in _walk(t)):
                out.append(t)
        return out

    def _through(self, transforms: list, td: TensorDictBase) -> TensorDictBase:
        for t in transforms:
            td = t(td)
        return td

    def _transforms_change_states(self, rb) -> bool:
        # On sampling this transform sees the states after the buffer's transforms before it: do
        # they change them (ObservationNorm, ...)? Probe a few stored rows, on a copy.
        before_me = self._preceding(rb)
        if not before_me or len(rb) == 0:
            return False
        stored = rb.storage._storage[: min(_written_rows(rb.storage), 64)]
        seen = self._through(before_me, stored.clone())
        state_key, next_key = unravel_key(self.state_key), unravel_key(self._feature_key(self.state_key))
        keys = [next_key, state_key]
        if self.features == "state_action":
            keys.append(unravel_key(self.action_key))
        changed = set()
        for key in dict.fromkeys(keys):
            before, after = stored.get(key, None), seen.get(key, None)
            if before is None:
                if after is not None:
                    changed.add(key)  # made by the transforms (RenameTransform, CatTensors, ...)
            elif (
                after is None or after.shape != before.shape
                or not torch.equal(after.to(torch.float32), before.to(torch.float32))
            ):
                changed.add(key)
        if (self.weight_on == "next" and self.features == "state" and stored.get(state_key, None) is None
                and seen.get(state_key, None) is not None and seen.get(next_key, None) is None):
            # the transforms make s (CatTensors, RenameTransform) and no s': every sample would
            # fail on the missing next states, with a hint at state_key rather than at the transforms
            raise ValueError(
                f"The buffer's transforms before this DUQTransform make the states {state_key!r} but not the "
                f"next states {next_key!r}, which each sample weighs (weight_on='next'). Make those too (a "
                f"second transform of the 'next' entries, e.g. CatTensors(in_keys=[('next', ...), ...], "
                f"out_key={next_key!r})), or weigh each transition by its state (weight_on='current')."
            )
        if (next_key != state_key and stored.get(next_key, None) is not None and stored.get(state_key, None) is not None
                and (next_key in changed) != (state_key in changed)):
            # the fit clusters s as the transforms give it and sampling weighs s' as they give it:
            # a transform of one alone (an env's ObservationNorm copied with in_keys=["observation"])
            # would weigh states of other units than the centroids', with no sign of it
            which, other = (state_key, next_key) if state_key in changed else (next_key, state_key)
            raise ValueError(
                f"The buffer's transforms before this DUQTransform change {which!r} but not {other!r}: the fit "
                f"clusters the states {state_key!r} and each sample weighs its next states {next_key!r}, which would "
                f"then be in other units. Give the transform both keys (e.g. ObservationNorm(in_keys=["
                f"{state_key!r}, {next_key!r}], ...)), or fit DUQ before adding it and put it after DUQ."
            )
        return bool(changed)

    def _transformed_features(self, rb) -> torch.Tensor:
        # the states as sampling gives them: the buffer's transforms run on copies of the stored
        # rows, in chunks (indexing rb[:] would hand TorchRL 0.15's in-place transforms, such as
        # ObservationNorm, the storage itself, and change it)
        before_me = self._preceding(rb)
        chunks, next_key = [], self._feature_key(self.state_key)
        for chunk in _stored_copies(rb.storage):
            out = _real_rows(self._through(before_me, chunk))
            features = self._features(out, self.state_key)
            chunks.append(features.reshape(-1, features.shape[-1]))  # per-agent states: a row each
            if self.weight_on == "next" and out.get(next_key, None) is not None:
                # what sampling will weigh: say now, not at every sample, that it cannot
                nxt = self._features(out, next_key)
                self._check_next_finite(nxt.reshape(-1, nxt.shape[-1]))
        return torch.cat(chunks)

    def _check_next_finite(self, nxt: torch.Tensor) -> None:
        try:
            check_finite(nxt, "next states")
        except ValueError as err:
            raise ValueError(f"{err} {self._NEXT_NAN_HINT}") from None

    #: where weight_on="next" meets next states that are NaN on purpose
    _NEXT_NAN_HINT = (
        "Next states left NaN on purpose (TorchRL's NextStateReconstructor leaves them so at the end "
        "of each trajectory or slice of a compact buffer) cannot be weighed: weigh each transition by "
        "its state s instead (weight_on='current')."
    )

    def _check_cache_target(self, storage_td, extended: bool = False) -> None:
        # the cluster column may replace its own earlier column, nothing of the user's: a DUQ
        # column is int64 of the storage's shape, each written code at least the mark (see
        # _code_mark), and 0 in the rows never written; data being extended may carry rows of
        # such a column that were never written, all 0 (a slice of another DUQ buffer)
        if storage_td is None or self.cache_key is None:
            return
        existing = storage_td.get(self._cache_entry(), None)
        if existing is None or (
            existing.dtype == torch.int64 and tuple(existing.shape) == tuple(storage_td.shape)
            and (_is_code_column(existing) or (extended and not existing.any()))
        ):
            return
        holder = "The data being extended hold" if extended else "The storage already holds"
        raise ValueError(
            f"{holder} {self._cache_entry()!r} ({existing.dtype}, shape "
            f"{tuple(existing.shape)}), which is not a DUQ cluster column: writing the column would "
            f"overwrite it. Pass another cache_key (now {self.cache_key!r}), or cache_key=None."
        )

    def _check_reward_dtype(self, data) -> None:
        # A buffer's stored integer rewards would fail on its first sample: say so at fit.
        # Only for a buffer without transforms (one may cast the rewards); a TensorDict or
        # storage may serve another use (an env, a buffer with a cast).
        from torchrl.data import ReplayBuffer

        if isinstance(data, ReplayBuffer) and len(data.transform) == 0:
            stored = getattr(data.storage, "_storage", None)
            reward = stored.get(self.reward_key, None) if isinstance(stored, TensorDictBase) else None
            if reward is not None:
                _check_float_reward(reward, self.reward_key)

    def _column_features(self, x: torch.Tensor, storage_td) -> torch.Tensor | None:
        # the features the cluster column describes: s' (weight_on="next") or x itself
        if storage_td is None or self.cache_key is None:
            return None
        if self.weight_on == "current":
            return x
        features = self._features(_written(storage_td, x.shape[0]), self._feature_key(self.state_key))
        self._check_next_finite(features)
        return features

    def label(self, data) -> "DUQTransform":
        """Writes this fit's cluster column into a replay buffer's in-memory storage, as :meth:`fit` does.

        For a fit that was loaded (``load_state_dict``) rather than made on the
        buffer: sampling then reads each transition's cluster instead of searching
        it (the same weights either way). Locked and memory-mapped storages are
        left alone, as :meth:`fit` leaves them. Returns ``self``.
        """
        self._check_fitted()
        x, storage_td, _ = self._fit_features(data)
        self._check_cache_target(storage_td)
        features = self._column_features(x, storage_td)
        if features is None:
            return self
        storage_td.set(self._cache_entry(), self._column(storage_td, features, self._assign(features), self._token()))
        return self

    def fit_summary(self) -> dict[str, float]:
        """What the fit made of the dataset, as plain numbers (for logs and run files).

        ``state_weight_mean`` is the weight averaged over the fitted states
        (not over clusters): the share of the dataset's reward DUQ keeps when
        the rewards are alike. Check it before training: near 0, DUQ all but
        erases the reward (see the README's caveat on many clusters).

        Examples:
            >>> duq = DUQTransform(n_clusters=2, sigmoid_range=(-1.0, 1.0), seed=0)
            >>> summary = duq.fit(torch.cat([torch.zeros(6, 2), torch.ones(2, 2)])).fit_summary()
            >>> summary["counts_min"], summary["counts_max"], round(summary["state_weight_mean"], 4)
            (2, 6, 0.6155)
        """
        self._check_fitted()
        counts = self.counts_.double()
        weights = self.weights_.double()
        return {
            "n_clusters": self.n_clusters,
            "sigmoid_range": list(self.sigmoid_range),
            "inertia": float(self.inertia_),
            "n_iter": int(self.n_iter_),
            "counts_min": int(counts.min()),
            "counts_median": float(counts.median()),
            "counts_max": int(counts.max()),
            "weights_mean": float(weights.mean()),
            "state_weight_mean": float((counts * weights).sum() / counts.sum()),
            "weight_below_0.5": int((weights < 0.5).sum()),
        }

    def set_sigmoid_range(self, sigmoid_range: Sequence[float]) -> "DUQTransform":
        """Re-shapes the fitted counts with a new range, without clustering again; returns ``self``.

        The same as setting :attr:`sigmoid_range`.

        Examples:
            >>> duq = DUQTransform(n_clusters=2, sigmoid_range=(-1.0, 1.0), seed=0)
            >>> duq = duq.fit(torch.tensor([[0.0], [0.0], [0.0], [5.0]]))
            >>> duq.set_sigmoid_range((-2.0, 2.0)).weights_.sort().values
            tensor([0.1192, 0.8808])
        """
        self.sigmoid_range = sigmoid_range
        return self

    # ----------------------------------------------------------------- cache
    # The cluster column holds, per stored transition, code = M + h * K + cluster,
    # where h is a fingerprint (about 50 bits) of the transition's own features
    # and of the fit (fit_token_), and M the multiple of K just below 2**62, which
    # marks the column as DUQ's (an int64 entry of the user's under the same name
    # lacks it, and is never overwritten); code % K is the cluster. On sampling, h is
    # recomputed from the sampled features: a row overwritten without the inverse pass,
    # a row of another fit or of another transform fails the check and is searched
    # exactly, so a stale column can cost time but not give a wrong weight.
    def _code_mark(self) -> int:
        return _CODE_MARK // self.n_clusters * self.n_clusters

    def _cache_entry(self) -> NestedKey:
        return unravel_key(("next", self.cache_key)) if self.weight_on == "next" else self.cache_key

    def _fingerprint(self, features: torch.Tensor, token: int) -> torch.Tensor:
        d = features.shape[-1]
        mult = self.__dict__.get("_fp_mult")
        if mult is None or mult.shape[0] != d or mult.device != features.device:
            g = torch.Generator().manual_seed(0x5EED)
            mult = (torch.randint(0, 2**61, (d,), generator=g) * 2 + 1).to(features.device)
            self.__dict__["_fp_mult"] = mult
        bits = features.to(torch.float32).contiguous().view(torch.int32).to(torch.int64)
        # int64 products and sums wrap around: a multiplicative hash of the bits
        rows = bits.reshape(-1, d)
        flat = _hash_rows(rows, mult, matmul=rows.device.type == "cpu")
        flat.add_(token * 0x9E3779B97F4A7C15 % 2**62)
        return flat.bitwise_and_(self._fp_mask()).reshape(features.shape[:-1])

    def _fp_mask(self) -> int:
        # fingerprints keep the bits that leave room for h * K + cluster below 2**62
        return (1 << (62 - self.n_clusters.bit_length())) - 1

    def _column(self, storage_td: TensorDictBase, features: torch.Tensor, labels: torch.Tensor, token: int) -> torch.Tensor:
        # the cluster column of a storage whose first len(features) transitions, row after row,
        # have these features and labels; 0 in the rows never written
        codes = torch.zeros(storage_td.shape, dtype=torch.int64, device=storage_td.device)
        codes.view(-1)[: features.shape[0]] = self._codes(features, labels, token).to(codes.device)
        return codes

    def _codes(self, features: torch.Tensor, labels: torch.Tensor, token: int) -> torch.Tensor:
        fp = self._fingerprint(features, token)
        return (fp * self.n_clusters + labels.to(fp.device)).add_(self._code_mark())

    def _derived(self, name: str, source: torch.Tensor, make):
        # Small values derived from a buffer, recomputed when the buffer is
        # replaced (the cache holds the buffer itself, so a new tensor can never
        # pass for it) or written in place (load_state_dict copies into it).
        cached = self.__dict__.get(name)
        version = _version_of(source)  # (None for an inference tensor: recomputed each time)
        if cached is None or cached[0] is not source or version is None or cached[1] != version:
            cached = (source, version, make(source))
            self.__dict__[name] = cached
        return cached[2]

    def _token(self) -> int:
        return self._derived("_token_cache", self.fit_token_, int)

    def _cached_labels(self, td: TensorDictBase, features: torch.Tensor):
        """Labels from the cluster column, and which rows passed the check (``None``: all)."""
        if self.cache_key is None:
            return None, None
        codes = td.get(self._cache_entry(), None)
        if codes is None or codes.dtype != torch.int64:
            return None, None  # a batch cast as a whole (td.double()) cast its column too: search it
        if codes.shape != features.shape[:-1]:
            return None, None  # one code per row, several states per row (per-agent): search them
        fp = self._fingerprint(features, self._token())
        labels = codes.sub(fp.to(codes.device), alpha=self.n_clusters).sub_(self._code_mark())
        valid = (labels >= 0) & (labels < self.n_clusters)
        if bool(valid.all()):
            return labels, None
        if valid.numel() >= _STALE_BATCH and not bool(valid.any()):
            self._warn_if_written_for_other_states(codes, fp.to(codes.device))
        return labels, valid

    def _warn_if_written_for_other_states(self, codes: torch.Tensor, fp: torch.Tensor) -> None:
        # A column no row of which matches: written for other states, or by another fit of these
        # states (a loaded clone, a refit)? A fit adds the same number to every fingerprint of its
        # column, so that the column's fingerprints less these rows' own differ by one number per
        # fit when the states are those it was written for, and at random when they are not.
        # Warned about once per transform.
        if self.__dict__.get("_warned_stale"):
            return
        written = (codes - self._code_mark()).div(self.n_clusters, rounding_mode="floor")
        offsets = (written - fp).bitwise_and(self._fp_mask())
        if offsets.unique().numel() <= offsets.numel() // 2:
            return
        self.__dict__["_warned_stale"] = True
        warnings.warn(
            f"None of the {codes.numel()} sampled rows has the states its cluster column was "
            "written for. If a transform that changes states (ObservationNorm, ...) was added "
            "before this DUQTransform after its fit, the weights are those of transformed states "
            "measured against centroids of the stored ones: fit again after adding it (fit(rb) "
            "clusters the states as the buffer's transforms give them). If the stored data were "
            "replaced, or another DUQTransform (other n_clusters or features) was fitted on this "
            "buffer since and its column replaced this one's, the weights are right (every row is "
            "searched), and label(rb) restores this transform's look-up.",
            UserWarning,
            stacklevel=_user_stacklevel(),
        )

    def _aug(self) -> torch.Tensor:
        return self._derived("_aug_cache", self.cluster_centers_, augment_centers)

    def _assign(self, x: torch.Tensor) -> torch.Tensor:
        centers = self.cluster_centers_
        if x.shape[-1] != centers.shape[1]:
            what = "states" if self.features == "state" else "state-action features"
            raise ValueError(
                f"DUQTransform was fitted on {what} of dimension {centers.shape[1]} but got "
                f"dimension {x.shape[-1]}; pass data from the same environment or fit again."
            )
        batch = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        if x.dtype.is_floating_point and not torch.isfinite(x).all():
            hint = f" {self._NEXT_NAN_HINT}" if self.weight_on == "next" else ""
            raise ValueError(
                f"{int((~torch.isfinite(x).all(-1)).sum())} states hold NaN or inf; DUQ "
                f"cannot place them in a cluster. Repair or drop those transitions.{hint}"
            )
        z = standardize(x.to(centers.device), self.loc_, self.scale_)
        return nearest_center(z, self._aug()).reshape(batch)

    def predict(self, data) -> torch.Tensor:
        """Cluster index of each transition (of its ``s'`` or ``s`` per ``weight_on``).

        Args:
            data: a TensorDict of transitions, or a tensor of features ``[..., D]``.

        Returns:
            a long tensor of the data's batch shape.
        """
        self._check_fitted()
        if isinstance(data, TensorDictBase):
            return self._assign(self._features(data, self._feature_key(self.state_key)))
        return self._assign(torch.as_tensor(data))

    def weight(self, data) -> torch.Tensor:
        """DUQ weight :math:`W` of each transition (or of each row of a feature tensor).

        Examples:
            >>> duq = DUQTransform(n_clusters=2, sigmoid_range=(-1.0, 1.0), seed=0)
            >>> duq = duq.fit(torch.tensor([[0.0], [0.0], [0.0], [5.0]]))
            >>> duq.weight(torch.tensor([[0.1], [4.9]]))
            tensor([0.7311, 0.2689])
        """
        return self.weights_[self.predict(data)]

    def _weights_for(self, td: TensorDictBase) -> torch.Tensor:
        weights = self.weights_
        features = self._features(td, self._feature_key(self.state_key))
        labels, valid = self._cached_labels(td, features)
        if labels is None:
            return weights[self._assign(features).to(weights.device)]
        if valid is not None:
            # rows without a fresh code for these very features: search them
            labels = labels.clone()
            labels[~valid] = self._assign(features[~valid.to(features.device)]).to(labels.device)
        return weights[labels.to(weights.device)]

    def _reshape_reward(self, td: TensorDictBase, reward, reward_key, original_key, weights) -> TensorDictBase:
        _check_float_reward(reward, reward_key)
        if weights.dtype != reward.dtype or weights.device != reward.device:
            weights = weights.to(device=reward.device, dtype=reward.dtype)
        # weights have the batch shape; rewards usually carry a trailing [1]
        if tuple(reward.shape[: weights.ndim]) != tuple(weights.shape):
            raise ValueError(
                f"The reward {reward_key!r} has shape {tuple(reward.shape)}, not one reward per weighed "
                f"state: the states at {self.state_key!r} give weights of shape {tuple(weights.shape)} "
                "(per-agent states beside a shared reward?), and the product would change the reward's "
                "shape. Point reward_key at rewards of the states' shape (the agents' own, e.g. "
                "('next', 'agents', 'reward')) or state_key at states of the reward's."
            )
        if reward.ndim > weights.ndim:
            weights = weights.reshape(weights.shape + (1,) * (reward.ndim - weights.ndim))
        if original_key is not None:
            td.set(original_key, reward)
        td.set(reward_key, reward * weights)
        return td

    # ---------------------------------------------------------- replay buffer
    @dispatch(source="in_keys", dest="out_keys")
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Returns a sampled batch with its reward rewritten; the input is left as it was (use the result).

        Unlike most TorchRL transforms, which write into the TensorDict they are given, it returns
        a new TensorDict holding the input's tensors, the shaped reward and the kept original:
        ``duq(batch); loss(batch)`` would train on the unshaped reward, ``loss(duq(batch))`` does not.
        TorchRL 0.15's ``rb[:]`` on a full buffer hands the transforms the storage's own TensorDict,
        and shaping it in place would change the stored rewards.
        """
        self._check_fitted()
        reward = _get(tensordict, self.reward_key)  # a missing reward fails before anything is written
        if self._shaped_before(tensordict):
            key = self.original_reward_key
            raise ValueError(
                f"The batch already holds {key!r}: its reward {self.reward_key!r} was shaped before "
                "(this transform appended twice, or data stored after shaping, e.g. rollouts of an env "
                "with DUQ), and weighing it again would compound the weights and overwrite the kept "
                "original. Append the transform once; sample already shaped data without DUQ; or "
                f"{self._restore_hint()} before storing it."
            )
        if self.original_reward_key is None:
            self._check_once(None, "replay buffer")  # no column marks a shaped batch: look for another DUQ before this one
        self._check_units_before_me()
        self._note_buffer()
        weights = self._weights_for(tensordict)
        return self._reshape_reward(tensordict.copy(), reward, self.reward_key, self.original_reward_key, weights)

    def _shaped_before(self, td: TensorDictBase) -> bool:
        # the kept original marks a reward this transform (or another DUQ) already shaped
        return self.original_reward_key is not None and td.get(self.original_reward_key, None) is not None

    def _restore_hint(self) -> str:
        key = self.original_reward_key
        return (f"restore the original reward (td.set({self.reward_key!r}, td.get({key!r})), then "
                f"td = td.exclude({key!r}))")

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is not None:
            if self.features == "state_action":
                # The env's step input reaches _step after every inverse pass, those of the
                # transforms before this one (which run after it: an action rescaling) too: keep
                # the action as it is here, where this transform sits, for this step's _step
                action = tensordict.get(self._env_key(self.action_key), None)
                self.__dict__["_step_action"] = None if action is None else action.clone()
            return tensordict  # an env's inverse pass carries actions in: nothing to label
        if self._shaped_before(tensordict):
            # stored, its column would mark the buffer's every later batch shaped (and zero the
            # original reward of the rows written before), so that every sample fails
            raise ValueError(
                f"The data being written hold {self.original_reward_key!r}: their reward "
                f"{self.reward_key!r} was shaped by DUQ already (a batch sampled from a buffer with "
                "DUQ, the output of duq(td), or rollouts of an env with DUQ). Stored in this buffer, "
                "whose DUQ shapes the reward on sampling, they would be weighed twice and every later "
                f"sample would fail; nothing was written. {_upper_first(self._restore_hint())} before "
                "extending."
            )
        self._note_buffer()
        # Data written to a buffer after the fit get their cluster column, so
        # that sampling them stays a look-up.
        if (
            self.is_fitted and self.cache_key is not None
            and not self.__dict__.get("_states_transformed") and not self._inverse_after_me()
        ):
            self._check_cache_target(tensordict, extended=True)
            features = self._features(tensordict, self._feature_key(self.state_key))
            if features.shape[:-1] != tensordict.batch_size:
                return tensordict  # per-agent states (nested): no column, as fit writes none
            tensordict.set(self._cache_entry(), self._codes(features, self._assign(features), self._token()))
        return tensordict

    def _inverse_after_me(self) -> bool:
        # On extend a buffer's Compose runs its transforms' inverse passes in reverse: those
        # before this one run after it. MultiStepTransform keeps its last n steps back, to join
        # them to the next extend's rows, and folds them: rows written so get no column (the
        # join would fail on it); sampling searches their clusters instead. Said once.
        held = next((t for container, node in self._holding_composes()
                     for t in _walk_siblings(container, node, before=True) if _holds_rows_back(t)), None)
        if held is not None and not self.__dict__.get("_warned_inverse"):
            self.__dict__["_warned_inverse"] = True
            warnings.warn(
                f"{type(held).__name__} comes before this DUQTransform in the buffer's "
                "transforms, so it runs after it on extend, holds rows back and folds "
                "them: extended rows get no cluster column, and sampling searches their "
                "clusters (slower, same weights). Insert DUQ before it "
                "(rb.insert_transform(0, duq)) to keep the column.",
                UserWarning,
                stacklevel=_user_stacklevel(),
            )
        return held is not None

    # -------------------------------------------------------------------- env
    def _env_key(self, key: NestedKey | None) -> NestedKey | None:
        if key is None:
            return None
        if isinstance(key, tuple) and key[0] == "next":
            return unravel_key(key[1:])
        return key

    #: In an env, where ``weight_on="current"`` (state features) keeps W(s) of each state as this
    #: transform saw it, at reset and in each step's output, for the step taken from that state:
    #: the step's input holds the state after the transforms that follow this one (an
    #: ObservationNorm appended after DUQ), which are not the units of the fit.
    state_weight_key = "duq_state_weight"

    def _carries_state_weight(self) -> bool:
        return self.weight_on == "current" and self.features == "state"

    def _state_weight(self, tensordict: TensorDictBase) -> torch.Tensor:
        self._check_fitted()
        return self.weights_[self._assign(self._features(tensordict, self.state_key))]

    def _record_state_weight(self, tensordict: TensorDictBase) -> None:
        # float32, as its spec (_state_weight_spec) says, whatever the fit's dtype (.double())
        tensordict.set(self.state_weight_key, self._state_weight(tensordict).to(torch.float32))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # s' is in the step's output; W(s), for weight_on="current", in its input (recorded at
        # reset or by the step before); s and a, for state-action features, in the input
        if self._carries_state_weight():
            weights = tensordict.get(self.state_weight_key, None)
            if weights is None:
                raise RuntimeError(
                    f"weight_on='current' weighs each step by W(s), which this DUQTransform records under "
                    f"{self.state_weight_key!r} at reset and in each step's output; the step's input holds "
                    "none. Step from the env's reset() output or from the previous step's (step_mdp), as "
                    "env.rollout does, and keep the entry in a transform after this one that selects or "
                    "excludes entries (ExcludeTransform, SelectTransform)."
                )
            self._record_state_weight(next_tensordict)
            return self._weigh_step(next_tensordict, weights)
        if self.weight_on == "current":
            self._check_state_kept_after()
        if self.features == "state_action":
            action = self.__dict__.pop("_step_action", None)  # (a step's own: taken once)
            if action is not None:
                tensordict = tensordict.copy().set(self._env_key(self.action_key), action)
        return self._weigh_step(next_tensordict, self._state_weight(next_tensordict if self.weight_on == "next" else tensordict))

    def _check_state_kept_after(self) -> None:
        # weight_on="current" with state-action features reads s from the step's input: the state
        # the whole env made, after the transforms that follow this one, where the fit's data were
        # read before them (state features carry W(s) instead: state_weight_key)
        keys = {unravel_key(self.state_key)}
        for container, node in self._holding_composes():
            for t in _walk_siblings(container, node, before=False):
                written = _written_keys(t)
                if written & keys:
                    raise RuntimeError(
                        f"weight_on='current' reads each step's state s from the env's input, after "
                        f"{type(t).__name__}, which follows this DUQTransform and writes "
                        f"{sorted(map(str, written & keys))}: s would be weighed in other units than the "
                        f"states it was fitted on. Put the DUQTransform after {type(t).__name__} with a fit of the "
                        f"states as {type(t).__name__} gives them (fit a buffer whose transforms hold it), or "
                        "weigh states alone (features='state'), whose W(s) is recorded where DUQ sees s."
                    )

    def _units_keys(self, in_env: bool) -> set:
        # the entries whose units the weights depend on: the weighed state (and the action, for
        # state-action features), as the buffer's transforms or the env's name them
        keys = {self._feature_key(self.state_key)}
        if self.features == "state_action":
            keys.add(self.action_key)
        return {unravel_key(self._env_key(k) if in_env else k) for k in keys}

    def _units_writers(self, transforms, in_env: bool = False) -> list[tuple[str, tuple]]:
        # (type name, entries written) of each transform that writes what the weights read, in
        # the order given (Composes through their contents, DUQTransforms left out, and those that
        # move values without changing them: casts, such as the DoubleToFloat a Gymnasium MuJoCo
        # env usually gets, renames and concatenations, which a buffer may need and an env not)
        keys, out = self._units_keys(in_env), []
        for t in transforms:
            if isinstance(t, (DUQTransform, *_UNITS_KEPT)):
                continue
            written = _written_keys(t) & keys
            if written:
                record = (type(t).__name__, tuple(sorted(written, key=str)))
                stats = _norm_stats(t)
                out.append(record if stats is None else (*record, stats))
        return out

    def _check_units_before_me(self) -> None:
        # Are the states this transform weighs in the units of its fit? The fit recorded the
        # transforms its states went through that write them (none for a fit of the stored
        # states), an ObservationNorm's loc and scale with it; those that now come before it in the
        # buffer's or env's transforms should be the same: an ObservationNorm appended before it
        # after a fit of the stored states, one of other statistics in their place, a DUQ
        # fitted through one and then inserted in front of it, or a fit of a buffer's states used
        # in an env behind an ObservationNorm would place states of other units among the
        # centroids. A fit through transforms that did not change the states ("through": a cast)
        # is only warned of a writer it did not go through. The cluster column's check catches a
        # fit of the stored states where there is a column; this catches the rest, from the
        # transforms' out_keys. Said once per fit; the fit of a TensorDict or tensor, whose units
        # are not known, and a transform called on a TensorDict of its own are not checked.
        then = self.__dict__.get("_fit_through")
        if then is None or self.__dict__.get("_warned_units"):
            return
        composes = list(self._holding_composes())
        if not composes:
            return
        in_env = self.parent is not None
        before = [t for container, node in reversed(composes) for t in _walk_siblings(container, node, before=True)]
        now = self._units_writers(before, in_env)
        passed = self.__dict__.get("_units_passed")
        if passed is not None and len(passed) == len(now) and all(
            a[:2] == b[:2] and len(a) == len(b) and all(x is y for x, y in zip(a[2:], b[2:])) for a, b in zip(now, passed)
        ):
            return  # the writers and the very statistics objects that passed last time (see _norm_stats)
        if in_env:  # recorded in the buffer's names
            then = [(w[0], tuple(sorted({unravel_key(self._env_key(k)) for k in w[1]}, key=str)), *w[2:]) for w in then]
        if self.__dict__.get("_fit_states") == "transformed":
            same = len(now) == len(then) and all(map(_same_writer, now, then))
        else:
            same = all(any(_same_writer(w, t) for t in then) for w in now)
        if same:
            # held, so that the statistics' copies stay these very objects while they are current
            self.__dict__["_units_passed"] = now
            return
        self.__dict__["_warned_units"] = self.__dict__["_warned_stale"] = True
        where = "env" if in_env else "buffer"
        if not then and in_env:
            # the buffer's stored states may have been collected through this very transform
            name, written = now[0][:2]
            message = (
                f"{name} comes before this DUQTransform in the env's transforms and writes "
                f"{', '.join(map(repr, written))}, and the fit clustered a buffer's states as they were stored: "
                f"unless they were stored in the units {name} gives (collected through it), the weights place "
                f"states of other units among the centroids. Put DUQ before {name}, or fit it on states as the "
                "env's transforms give them; if the stored states are in those units, filter this warning "
                "(warnings.filterwarnings)."
            )
        elif not then:
            name, written = now[0][:2]
            message = (
                f"{name} comes before this DUQTransform in the {where}'s transforms and writes "
                f"{', '.join(map(repr, written))}, but the fit clustered the states as stored: the weights place "
                "transformed states among centroids of untransformed ones. Fit again after adding it (fit(rb) "
                "clusters the states as the buffer's transforms give them), or put it after DUQ."
            )
        elif [w[:2] for w in now] == [w[:2] for w in then]:  # the same transforms, other statistics
            names = ", ".join(dict.fromkeys(w[0] for w, t in zip(now, then) if not _same_writer(w, t)))
            message = (
                f"The fit clustered the states as {names} gave them, but the {names} before this DUQTransform in "
                f"this {where} has other statistics (loc and scale): the weights place states of other units among "
                f"the centroids. Give it the loc and scale of the one the fit went through, or fit DUQ again "
                "through this one."
            )
        else:
            def names(writers):
                return ", ".join(f"{w[0]} (writing {', '.join(map(repr, w[1]))})" for w in writers)

            message = (
                f"The fit clustered the states as {names(then)} gave them (fit(rb) runs the buffer's "
                f"transforms before DUQ), but in this {where} this DUQTransform weighs them after "
                f"{names(now) if now else 'no transform that writes them'}: the weights place states of other "
                "units among the centroids. Put DUQ back after the transforms its fit went through, or fit it "
                "again on states as the transforms before it here give them."
            )
        warnings.warn(message, UserWarning, stacklevel=_user_stacklevel())

    def _holding_composes(self) -> Iterator[tuple[Any, Any]]:
        # (compose, node) for each Compose holding this transform, innermost first: node is this
        # transform or the Compose inside ``compose`` that holds it
        node = self
        while True:
            container = node.__dict__.get("_container")  # the holder itself (.container is the env)
            if isinstance(container, weakref.ref):
                container = container()
            if not isinstance(container, Compose):
                return
            yield container, node
            node = container

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # What TorchRL runs on a step's output alone (Compose._call, ...): it holds s', not s.
        if isinstance(next_tensordict.get("next", None), TensorDictBase):
            # A whole transition, which no step's output is: TorchRL's invert wrapper hands extend's
            # data here (rb.append_transform(duq, invert=True)). Weighed as a step's output, its
            # root would be read as s', which is s there, and the sampling pass would refuse the
            # stored rows as shaped.
            raise RuntimeError(
                "DUQTransform got a whole transition (it holds a 'next' entry) where TorchRL passes a "
                "step's output: rb.append_transform(duq, invert=True) does this on extend. DUQ shapes "
                "the reward when a buffer samples: append it without invert=True. To store shaped "
                "rewards instead, extend a buffer that holds no DUQ with duq(td). Nothing was written."
            )
        if self.weight_on == "current":
            raise RuntimeError(
                "weight_on='current' weighs each step by its state s, which a step's output "
                "(next_tensordict) does not hold; use the transform through TransformedEnv "
                "(_step) or a replay buffer (forward), or weight_on='next'."
            )
        return self._weigh_step(next_tensordict, self._state_weight(next_tensordict))

    def _check_once_in_env(self) -> None:
        # In an env the step's output has no mark of an earlier shaping (TorchRL copies the
        # input's "next" entries into it): look for another DUQ before this one instead,
        # up the Composes that hold it (a few list scans per step).
        self._check_once(self._env_key(self.original_reward_key))

    def _check_once(self, key, where: str = "env") -> None:
        # another DUQTransform earlier in the Composes holding this one (of an env or a replay
        # buffer) writing the original reward to ``key``; for a DUQ that keeps none (key None),
        # any earlier DUQ: only one that keeps the original under its own key is a deliberate second
        for container, node in self._holding_composes():
            if sum(sibling is node for sibling in container) > 1:
                raise RuntimeError(  # (node: this transform, or a Compose that holds it)
                    f"This {where} holds this DUQTransform twice (appended twice?): each "
                    f"{'step' if where == 'env' else 'sampled'} reward would be weighed twice. Append it once."
                )
            for t in _walk_siblings(container, node, before=True):
                if not isinstance(t, DUQTransform):
                    continue
                same_reward = t._env_key(t.reward_key) == self._env_key(self.reward_key)
                if same_reward if key is None else t._env_key(t.original_reward_key) == key:
                    if key is None:
                        what = "two DUQTransforms, the second keeping no original reward"
                        fix = ("keep the original (original_reward_key=('next', 'reward_original'), the "
                               "default) on a deliberately second one, which then refuses shaped data")
                    else:
                        what = f"two DUQTransforms writing the original reward to {key!r}"
                        fix = "give a deliberately second DUQTransform another original_reward_key"
                    unit = "step's" if where == "env" else "sampled"
                    raise RuntimeError(
                        f"This {where} applies DUQ twice ({what}): each {unit} reward would be "
                        f"weighed twice. Append the transform once, or {fix}."
                    )

    def _weigh_step(self, next_tensordict: TensorDictBase, weights: torch.Tensor) -> TensorDictBase:
        # the step's reward times ``weights`` (W of the state it is weighed by)
        self._check_once_in_env()
        self._check_units_before_me()
        reward_key = self._env_key(self.reward_key)
        reward = _get(next_tensordict, reward_key)
        return self._reshape_reward(
            next_tensordict, reward, reward_key, self._env_key(self.original_reward_key), weights
        )

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        key = self._env_key(self.original_reward_key)
        if key is not None and self.parent is not None:
            tensordict_reset.set(key, self._env_reward_spec(self.parent.full_reward_spec).zero())
        if self._carries_state_weight():
            self._record_state_weight(tensordict_reset)
        return tensordict_reset

    def _state_weight_spec(self, observation_spec: Composite):
        state = observation_spec[self.state_key]
        return Bounded(low=0.0, high=1.0, shape=state.shape[:-1], device=state.device, dtype=torch.float32)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Adds the kept original reward, as the env's reward spec (what TorchRL's RewardSum does).

        For code that calls the spec API directly; a :class:`~torchrl.envs.TransformedEnv`
        builds its specs through :meth:`transform_output_spec`.
        """
        if self._carries_state_weight() and self.state_weight_key not in observation_spec.keys(True, True):
            observation_spec[self.state_weight_key] = self._state_weight_spec(observation_spec)
        key = self._env_key(self.original_reward_key)
        if key is None or self.parent is None or key in observation_spec.keys(True, True):
            return observation_spec
        observation_spec[key] = _holding_zero(self._env_reward_spec(self.parent.full_reward_spec))
        return observation_spec

    def _env_reward_spec(self, reward_specs: Composite):
        # the spec of the reward this transform shapes, in an env's (full) reward specs
        key = self._env_key(self.reward_key)
        spec = reward_specs.get(key, None)
        if spec is None:
            raise KeyError(
                f"DUQTransform(reward_key={self.reward_key!r}) shapes the env's reward {key!r}, which the "
                f"env does not have; its rewards: {sorted(map(str, reward_specs.keys(True, True)))}. Pass "
                "reward_key=('next', <one of them>)."
            )
        return spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        """The env's reward specs, the shaped reward's widened where it is bounded: ``r * W`` with
        ``W`` in (0, 1) lies between ``min(low, 0)`` and ``max(high, 0)``."""
        reward_spec[self._env_key(self.reward_key)] = _holding_zero(self._env_reward_spec(reward_spec))
        return reward_spec

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        # Only the kept original reward is new; the base class's check would
        # look for our replay-buffer ("next", ...) keys in the env's specs.
        key = self._env_key(self.original_reward_key)
        if self._carries_state_weight():
            observations = output_spec["full_observation_spec"]
            if self.state_weight_key in observations.keys(True, True):
                raise RuntimeError(
                    f"This env already records {self.state_weight_key!r} before this DUQTransform (another "
                    "DUQTransform with weight_on='current' earlier in the env): the two would read each "
                    "other's W(s). Give this one another state_weight_key (an attribute), or append one."
                )
            observations[self.state_weight_key] = self._state_weight_spec(observations)
        if key is not None:
            if key in output_spec["full_observation_spec"].keys(True, True):
                raise RuntimeError(
                    f"This env applies DUQ twice: before this transform, the original reward already goes "
                    f"to {key!r} (another DUQTransform earlier in the env, in an inner TransformedEnv or "
                    "in a batched env's workers), so each step's reward would be weighed twice. Append "
                    "the transform once, or give a deliberately second DUQTransform another "
                    "original_reward_key."
                )
            # the reset writes 0 there (as RewardSum's episode_reward): a bounded reward's spec holds it
            output_spec["full_observation_spec"][key] = _holding_zero(self._env_reward_spec(output_spec["full_reward_spec"]))
        output_spec["full_reward_spec"] = self.transform_reward_spec(output_spec["full_reward_spec"])
        return output_spec


def _holding_zero(spec):
    """A copy of a reward's spec that holds 0 too: a bounded one widened to ``min(low, 0)`` and
    ``max(high, 0)`` (``r * W`` with ``W`` in (0, 1) lies there, and a reset writes 0)."""
    if not isinstance(spec, Bounded):
        return spec.clone()
    return Bounded(low=spec.space.low.clamp(max=0), high=spec.space.high.clamp(min=0),
                   shape=spec.shape, device=spec.device, dtype=spec.dtype)


#: a cluster column's codes are at least the multiple of K just below this (below it without the mark)
_CODE_MARK = 1 << 62


def _is_code_column(values: torch.Tensor) -> bool:
    # written codes are at least the mark of their fit's K (any K < 2**32), rows never written
    # are 0; at least one code was written
    written = values != 0
    return bool(written.any()) and bool((values[written] >= _CODE_MARK - (1 << 32)).all())


#: sampled rows from which a cluster column matching none of them is warned about
_STALE_BATCH = 16
#: rows per pass of a buffer's transforms when fit reads the states they give
_TRANSFORM_CHUNK = 65_536
#: entries of TorchRL's offline layout a cluster column may never take the name of
_TORCHRL_ENTRIES = ("observation", "action", "reward", "done", "terminated", "truncated", "episode",
                    "index", "priority", "td_error", "collector", "steps_to_next_obs")


def _user_stacklevel() -> int:
    # the stacklevel of the first caller outside torch, torchrl, tensordict and this package
    # (a warning raised inside load_state_dict points at the user's call)
    import os
    import sys

    import tensordict as _tensordict
    import torchrl as _torchrl

    roots = tuple(
        os.path.dirname(m.__file__) + os.sep
        for m in (torch, _torchrl, _tensordict, sys.modules[__name__.split(".")[0]])
    )
    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_code.co_filename.startswith(roots):
        frame, level = frame.f_back, level + 1
    return level


def _hash_rows(rows: torch.Tensor, mult: torch.Tensor, *, matmul: bool) -> torch.Tensor:
    # the wrapped int64 sum of rows * mult, two ways: torch.mv is ~2.5x faster on CPU, and CUDA
    # has no integer matmul (a product, in place on rows, and a sum); the same arithmetic
    return torch.mv(rows, mult) if matmul else rows.mul_(mult).sum(-1)


def _holds_rows_back(transform) -> bool:
    # whether a transform's inverse pass (a buffer's extend) keeps rows back to join them to the
    # next extend's (MultiStepTransform's last n steps): those rows, written before the fit, lack
    # the column that DUQ's inverse pass gives the new ones, and the join fails. Other inverse
    # passes change values or shapes, which the codes' fingerprints catch.
    return isinstance(transform, MultiStepTransform)


def _upper_first(text: str) -> str:
    # str.capitalize would lower the rest (the key names in it)
    return text[:1].upper() + text[1:]


def _walk_siblings(container, node, *, before: bool):
    # every transform (through Composes) that ``container`` holds before ``node`` (before=True)
    # or after it; ``node`` is held by ``container`` (see DUQTransform._holding_composes)
    siblings = list(container)
    at = next(i for i, t in enumerate(siblings) if t is node)
    for sibling in siblings[:at] if before else siblings[at + 1:]:
        yield from _walk(sibling)


def _written_keys(transform) -> set:
    # the entries a transform writes (its out_keys), as unravelled keys
    return {unravel_key(k) for k in getattr(transform, "out_keys", None) or ()}


def _flag(name: str, value: Any) -> bool:
    # a boolean argument (scalar_bool's), or 0 / 1
    flag = scalar_bool(value)
    if flag is not None:
        return flag
    if isinstance(value, numbers.Integral) and value in (0, 1):
        return bool(value)
    raise ValueError(f"{name} must be True or False, got {value!r} (a {type(value).__name__}).")


def _key(name: str, key: Any) -> NestedKey:
    # a constructor's key argument, unravelled; TorchRL's own error for a bad one names neither the
    # argument nor what a key is ("key should be a Sequence<NestedKey>")
    try:
        if key == ():
            raise ValueError
        return unravel_key(key)
    except (TypeError, RuntimeError, ValueError, IndexError):
        raise ValueError(
            f"{name} must be a TensorDict key: a string or a tuple of strings, e.g. ('next', 'reward'); "
            f"got {key!r}."
        ) from None


#: transform -> (what its statistics' tensors are now, a CPU copy of them): the units check runs
#: on every sample, and copying the statistics there would be a host sync on a GPU
_STATS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _norm_stats(transform) -> dict | None:
    """An ObservationNorm's ``loc``, ``scale`` (float64 CPU copies) and ``standard_normal``: the
    statistics that set the units it writes, for the units check to tell two of them apart.
    ``None`` for other transforms (a VecNorm's running statistics change as it runs) and for one
    whose statistics are not initialised yet.

    Copied again when a tensor is replaced or changed in place (``init_stats`` and
    ``load_state_dict`` copy into it, which bumps its version counter), and on every call for
    inference tensors, which keep no version counter. A write that bypasses the counter
    (``loc.data.add_(1)``, ``loc.numpy()[:] = ...``) goes unseen until then."""
    if not isinstance(transform, ObservationNorm):
        return None
    # (its buffers read directly: nn.Module's attribute lookup was a third of the check's time)
    buffers = transform._buffers
    loc, scale, normal = (buffers[name] if name in buffers else getattr(transform, name, None)
                          for name in ("loc", "scale", "standard_normal"))
    if not (isinstance(loc, torch.Tensor) and isinstance(scale, torch.Tensor)) or isinstance(
        loc, torch.nn.parameter.UninitializedTensorMixin
    ) or isinstance(scale, torch.nn.parameter.UninitializedTensorMixin):
        return None
    try:
        now = (id(loc), loc._version, loc.data_ptr(), id(scale), scale._version, scale.data_ptr(),
               (id(normal), normal._version) if isinstance(normal, torch.Tensor) else normal)
    except RuntimeError:  # an inference tensor: no version counter to key a copy by
        now = None
    cached = _STATS.get(transform)
    if now is not None and cached is not None and cached[0] == now:
        return cached[1]
    stats = {
        "loc": loc.detach().to("cpu", torch.float64, copy=True),
        "scale": scale.detach().to("cpu", torch.float64, copy=True),
        "standard_normal": bool(normal),
    }
    if now is not None:
        _STATS[transform] = (now, stats)
    return stats


def _same_stats(a: dict, b: dict) -> bool:
    # the same statistics up to float32 rounding (the same loc held as float32 and float64, a
    # scalar and a full vector of it); shapes that do not broadcast are other statistics
    if a["standard_normal"] != b["standard_normal"]:
        return False
    try:
        return all(torch.allclose(*torch.broadcast_tensors(a[k], b[k]), rtol=1e-5, atol=1e-7) for k in ("loc", "scale"))
    except RuntimeError:
        return False


def _same_writer(now: tuple, then: tuple) -> bool:
    # the same transform writing the same entries, and with the same statistics where both
    # records have them (fits saved before they were recorded have none)
    if now[:2] != then[:2]:
        return False
    stats = [w[2] for w in (now, then) if len(w) > 2 and isinstance(w[2], dict)]
    return len(stats) < 2 or _same_stats(*stats)


def _walk(transform):
    # a transform and, through Composes, everything inside it
    if transform is None:
        return
    yield transform
    if isinstance(transform, Compose):
        for t in transform:
            yield from _walk(t)


def _check_float_reward(reward: torch.Tensor, key: NestedKey) -> None:
    if not reward.dtype.is_floating_point:
        raise TypeError(
            f"The reward entry {key!r} has dtype {reward.dtype}: multiplied by weights in "
            "(0, 1) it would be truncated. Store rewards as floats (e.g. reward.float() before "
            "extending the buffer, or a DoubleToFloat/DTypeCastTransform in the env)."
        )


def _get(td: TensorDictBase, key: NestedKey) -> torch.Tensor:
    value = td.get(key, None)
    if value is None:
        keys = sorted(str(k) for k in td.keys(include_nested=True, leaves_only=True))
        raise KeyError(
            f"DUQTransform needs the entry {key!r}, which is not in the data (entries present: "
            f"{keys}). Pass the right state_key / action_key / reward_key to DUQTransform."
        )
    return value


def _keys_message(name: str, keys: list, what: str) -> str:
    return (
        f"DUQTransform's {name} are {keys}, set by its state_key, action_key, reward_key and "
        f"original_reward_key; {what}. Build the transform with those instead, e.g. "
        "DUQTransform(state_key='obs', reward_key=('next', 'rew'))."
    )


class _DerivedKeys(list):
    """A transform's in_keys/out_keys as a list that refuses changes in place (they would be ignored)."""

    def __init__(self, name: str, keys: list) -> None:
        super().__init__(keys)
        self._name = name

    def _refuse(self, *args, **kwargs):
        raise AttributeError(_keys_message(self._name, list(self), "they cannot be changed in place"))

    append = extend = insert = remove = pop = clear = sort = reverse = _refuse
    __setitem__ = __delitem__ = __iadd__ = __imul__ = _refuse

    def __reduce__(self):  # pickles (and copies) as the plain list it is
        return list, (list(self),)


def _written_rows(storage) -> int:
    """How many rows of a tensor storage's TensorDict hold data: a prefix along its first dimension
    (a trajectory storage, ndim=2, fills rows of [steps, trajectories])."""
    return len(storage) if getattr(storage, "ndim", 1) == 1 else storage.shape[0]


def _stored_copies(storage, chunk: int = _TRANSFORM_CHUNK) -> Iterator[TensorDictBase]:
    """Copies of a tensor storage's written rows (along its first dimension), ``chunk`` rows at a
    time: what the buffer's transforms may be run on without touching the storage."""
    stored, n = storage._storage, _written_rows(storage)
    for start in range(0, n, chunk):
        yield stored[start : min(n, start + chunk)].clone()


def _padding_mask(td: TensorDictBase) -> torch.Tensor | None:
    """The ``"mask"`` of TorchRL's padded-trajectory layout (``split_trajectories``, the
    ``split_trajs=True`` of its offline datasets and collectors: ``[trajectories, max_len]``
    padded with zeros), under the root or a prefix such as ``"collector"``; None otherwise."""
    if td.batch_dims < 2:
        return None
    masks = {}
    for key in td.keys(include_nested=True, leaves_only=True):
        if (key if isinstance(key, str) else key[-1]) == "mask" and (not isinstance(key, tuple) or key[0] != "next"):
            value = td.get(key)
            if isinstance(value, torch.Tensor) and value.dtype == torch.bool and value.shape == td.batch_size:
                masks[key] = value
    if not masks:
        return None
    first = next(iter(masks.values()))
    if any(not torch.equal(mask, first) for mask in masks.values()):
        raise ValueError(
            f"The data hold several trajectory masks that disagree ({sorted(map(str, masks))}): DUQ cannot tell "
            "which rows are padding. Keep the one split_trajectories wrote, or store the transitions unsplit."
        )
    return first


def _real_rows(td: TensorDictBase) -> TensorDictBase:
    """The transitions of ``td`` along one batch dimension: its rows, or, in the padded-trajectory
    layout, the rows its mask marks valid (the padding's zeros are no states of the dataset)."""
    mask = _padding_mask(td)
    if mask is not None:
        return td[mask]
    return td if td.batch_dims == 1 else td.reshape(-1)


def _written(storage_td: TensorDictBase, n: int) -> TensorDictBase:
    """The first ``n`` stored transitions, row after row, as one batch dimension (a prefix of
    whole rows along the first dimension for trajectory storages)."""
    per_row = storage_td.shape[1:].numel()
    return storage_td[: n // per_row].reshape(-1)


def _vector(td: TensorDictBase, key: NestedKey, argument: str) -> torch.Tensor:
    """The entry at ``key``, one vector per element of the batch of the TensorDict holding it
    (a nested one, as TorchRL's multi-agent ``("agents", ...)`` groups of batch [N, agents], may
    have more dimensions than ``td``); a clear error otherwise."""
    value = _get(td, key)
    holder = td.get(key[:-1]) if isinstance(key, tuple) and len(key) > 1 else td
    batch = holder.batch_size if isinstance(holder, TensorDictBase) else td.batch_size
    if value.ndim == len(batch):
        raise ValueError(
            f"DUQ clusters one vector per transition, but {key!r} holds one number per element of a "
            f"batch of shape {tuple(batch)} (a discrete action's index, say). One-hot encode a discrete "
            f"entry (a OneHot action spec; distances between indices mean nothing to k-means), or give "
            f"a scalar one a last dimension of 1 (UnsqueezeTransform(-1) before DUQ), or set {argument} "
            "to a vector entry."
        )
    if value.ndim != len(batch) + 1:
        per_row = tuple(value.shape[len(batch) :])
        raise ValueError(
            f"DUQ clusters one vector per transition, but {key!r} has shape {per_row} per element "
            f"of a batch of shape {tuple(batch)}. Flatten it to one vector per transition "
            f"(TorchRL's FlattenObservation or CatTensors, before DUQ), keep per-agent states in a "
            f"TensorDict whose batch size counts the agents (e.g. [N, agents], as TorchRL's "
            f"multi-agent envs nest them), or set {argument} to a vector entry."
        )
    return value
