"""Batches of one object each, reshuffled per epoch, and their DataLoader.

A batch holds one object (the mesh edges of a batch are shared), which `ObjectBatchSampler`
guarantees, as the reference's `SameObjectBatchSampler`; `balanced_weights` gives balanced
contact sampling.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler


class ObjectBatchSampler(Sampler[list[int]]):
    """Batches of frames that share one object, reshuffled per epoch from (seed, epoch).

    Args:
      objects: (N,) object name of every dataset index.
      batch_size: frames per batch.
      shuffle: shuffle frames within each object and the order of the batches.
      seed: base seed; epoch e draws from `seed + e`, so a resumed run replays the same order.
      weights: optional (N,) sampling weights; then each epoch draws each object's frames with
        replacement in proportion to them (balanced contact sampling).
    """

    def __init__(self, objects: list[str], batch_size: int, shuffle: bool = True, seed: int = 0,
                 weights: np.ndarray | None = None):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.groups: dict[str, np.ndarray] = {}
        for name in dict.fromkeys(objects):
            self.groups[name] = np.array([i for i, n in enumerate(objects) if n == name])
        self.batch_size, self.shuffle, self.seed = batch_size, shuffle, seed
        self.weights = None if weights is None else np.asarray(weights, np.float64)
        self.epoch, self.skip = 0, 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        """Select the epoch's order; `skip` drops its first batches (resuming mid-epoch)."""
        self.epoch, self.skip = epoch, skip

    def batches(self) -> list[list[int]]:
        """All batches of the current epoch, in order."""
        gen = np.random.default_rng(self.seed + self.epoch)
        out = []
        for idx in self.groups.values():
            if self.weights is not None:
                w = self.weights[idx] / self.weights[idx].sum()
                idx = gen.choice(idx, size=len(idx), replace=True, p=w)
            elif self.shuffle:
                idx = gen.permutation(idx)
            out += [idx[i:i + self.batch_size].tolist() for i in range(0, len(idx), self.batch_size)]
        if self.shuffle:
            out = [out[i] for i in gen.permutation(len(out))]
        return out

    def __iter__(self) -> Iterator[list[int]]:
        yield from self.batches()[self.skip:]

    def __len__(self) -> int:
        return sum(math.ceil(len(g) / self.batch_size) for g in self.groups.values()) - self.skip


def balanced_weights(contact_counts: np.ndarray) -> np.ndarray:
    """Frame weights that give frames with and without hand contact equal total mass.

    Balanced contact sampling (HACO, cited in the paper Sec. 2.1) counters the class imbalance
    of mostly non-contact frames; a class that is absent gets no mass.
    """
    has = np.asarray(contact_counts) > 0
    n_pos, n_neg = int(has.sum()), int((~has).sum())
    w = np.where(has, 0.5 / max(n_pos, 1), 0.5 / max(n_neg, 1))
    return w / w.sum()


def make_loader(dataset, batch_size: int, *, shuffle: bool, seed: int = 0,
                workers: int = 0, device: str | torch.device = "cpu", balanced: bool = False):
    """A DataLoader of object-grouped batches and its sampler.

    Args:
      dataset: the split (an `egophi.learn.data.dataset.EgoPHIDataset`).
      batch_size: frames per batch.
      shuffle: reshuffle each epoch (train) or keep the dataset order (evaluation).
      seed: sampler seed.
      workers: DataLoader worker processes.
      device: the training device; CUDA pins memory.
      balanced: balanced contact sampling (see `balanced_weights`).

    Returns:
      (loader, sampler); call `sampler.set_epoch(e)` before each epoch.
    """
    from torch.utils.data import DataLoader

    weights = balanced_weights(dataset.frame_contact_counts()) if balanced else None
    sampler = ObjectBatchSampler(dataset.object_of, batch_size, shuffle=shuffle, seed=seed, weights=weights)
    # A private generator: worker seeding must not draw from the global RNG, or a resumed run
    # would see a different model RNG stream than the uninterrupted one.
    generator = torch.Generator().manual_seed(seed)
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=dataset.collate, num_workers=workers,
                        pin_memory=torch.device(device).type == "cuda", generator=generator)
    return loader, sampler


def loader_throughput(dataset, batch_size: int = 8, workers: int = 8, batches: int = 50,
                      device: torch.device | str = "cpu", progress: bool = True) -> dict:
    """Samples/s of a training loader (`make_loader`, shuffled) alone, without a model:
    decoding, resizing, targets, collate, pinned host memory and the copy to `device`.

    The first batch (worker start-up) is timed apart; epochs restart until `batches` more
    batches have been read.

    Returns:
      dict with `frames`, `batch`, `workers`, `device`, `batches`, `first_batch_s`,
      `samples_per_s`, `image_size`.
    """
    import time

    from tqdm import tqdm

    device = torch.device(device)

    def to_device(x):  # as `learn.data.dataset.to_device` (which imports this module)
        if isinstance(x, torch.Tensor):
            return x.to(device, non_blocking=True)
        return {k: to_device(v) for k, v in x.items()} if isinstance(x, dict) else x

    loader, sampler = make_loader(dataset, batch_size, shuffle=True, workers=workers,
                                  device=device)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    epoch, n, samples, first_s = 0, 0, 0, None
    bar = tqdm(total=batches + 1, desc="loader", disable=not progress)
    start = time.perf_counter()
    while n <= batches:
        sampler.set_epoch(epoch)
        for batch in loader:
            batch = to_device(batch)
            sync()
            bar.update()
            if first_s is None:
                first_s = time.perf_counter() - start
                start = time.perf_counter()
            else:
                samples += batch["image"].shape[0]
            n += 1
            if n > batches:
                break
        epoch += 1
    seconds = time.perf_counter() - start
    bar.close()
    return {"split": getattr(dataset, "split", None), "frames": len(dataset),
            "batch": batch_size, "workers": workers, "device": str(device), "batches": batches,
            "first_batch_s": first_s, "samples_per_s": samples / max(seconds, 1e-9),
            "image_size": getattr(dataset, "input_size", None)}
