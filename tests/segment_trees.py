"""Python stand-ins for TorchRL's C++ segment trees, for tests of prioritized sampling.

TorchRL 0.15.0's compiled extension (``torchrl._torchrl``) does not load against torch 2.13
(an undefined symbol), so ``PrioritizedSampler`` cannot be built with the pinned stack. These
trees hold the same values with the same semantics (``query`` reduces ``[l, r)``;
``scan_lower_bound`` gives the first index whose prefix sum is not less than the value, or the
size past the total), so the sampler's own Python code runs on them unchanged.
"""

from __future__ import annotations

import numpy as np
import torch


class _Tree:
    identity: float

    def __init__(self, size: int, dtype=np.float32) -> None:
        self.size = int(size)
        self.values = np.full(self.size, self.identity, dtype=dtype)

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index):
        if isinstance(index, torch.Tensor):
            return torch.as_tensor(self.values[index.cpu().numpy()])
        out = self.values[index]
        return out.item() if np.ndim(out) == 0 else out

    def __setitem__(self, index, value) -> None:
        if isinstance(index, torch.Tensor):
            index = index.cpu().numpy()
        if isinstance(value, torch.Tensor):
            if value.numel() > 1 and value.dtype != torch.from_numpy(self.values[:0]).dtype:
                # the compiled tree reads a tensor's memory as its own type
                raise TypeError(f"a {value.dtype} tensor written to a tree of {self.values.dtype}")
            value = value.cpu().numpy()
        self.values[index] = value

    def query(self, left: int, right: int) -> float:
        return self._reduce(self.values[max(int(left), 0):min(int(right), self.size)]).item()


class SumTree(_Tree):
    identity = 0.0

    @staticmethod
    def _reduce(values):
        return values.sum(dtype=values.dtype)

    def scan_lower_bound(self, value):
        wanted = value.cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
        scan = np.cumsum(self.values, dtype=self.values.dtype)
        index = np.searchsorted(scan, wanted.astype(self.values.dtype), side="left")
        index = np.where(wanted > scan[-1], self.size, index)
        return torch.as_tensor(index) if isinstance(value, torch.Tensor) else index


class MinTree(_Tree):
    identity = float(np.finfo(np.float32).max)

    @staticmethod
    def _reduce(values):
        return values.min() if values.size else np.float32(MinTree.identity)


def use_python_trees(monkeypatch) -> None:
    """Builds ``PrioritizedSampler``'s trees from these classes, where TorchRL's own do not load."""
    from torchrl.data.replay_buffers.samplers import prioritized

    if prioritized.SumSegmentTreeFp32 is not None:
        return  # the compiled trees load: test with them
    for name, tree, dtype in (("SumSegmentTreeFp32", SumTree, np.float32), ("MinSegmentTreeFp32", MinTree, np.float32),
                              ("SumSegmentTreeFp64", SumTree, np.float64), ("MinSegmentTreeFp64", MinTree, np.float64)):
        monkeypatch.setattr(prioritized, name, lambda size, tree=tree, dtype=dtype: tree(size, dtype))
