"""A torch Dataset over the prepared training format (`vid2depth.data.format`).

Bad data is caught before hours are lost: opening a split checks that its list exists and is
non-empty, that every listed example's image and intrinsics file exist, and reads the first
example fully (image size, intrinsics, ground-truth depth). Every later read raises
`FormatError` naming the file. Inside DataLoader workers errors travel back as data
(`collate_examples`, `raise_batch_errors`), so the training process reports the one clear
message instead of a worker traceback.

The data order is a pure function of (seed, epoch) (`epoch_order`), and augmentations are
seeded per (seed, epoch, index), so a resumed run reads exactly the batches it would have read.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from torch.utils.data import DataLoader, Dataset, Sampler, default_collate

from vid2depth.config import DataConfig
from vid2depth.data.augment import augment_example, example_rng, sample_augment_params
from vid2depth.data.format import (
    ExampleRef,
    FormatError,
    read_example_depth,
    read_example_image,
    read_intrinsics,
    read_split,
)
from vid2depth.geometry.camera import validate_intrinsics

MAX_LISTED_MISSING = 5
"""How many missing files an error message names before it only counts the rest."""


class ExampleDataset(Dataset):
    """The examples of one split.

    A sample is a dict: ``images`` `(N, 3, H, W)` float32 in [0, 1], ``K`` `(3, 3)` float32,
    ``name`` ``"FOLDER/FRAME_ID"``, ``index`` int, and ``depth`` `(N, 1, H, W)` float32 (metres,
    0 where unknown) when the split has ground truth and `load_depth` is set.

    Args:
        config: the data group; `height`, `width`, `num_frames` and the augmentation ranges are
            read from it.
        split: name of the split list, e.g. ``"train"``.
        augment: apply the augmentations (seeded per (seed, epoch, index)).
        seed: the run's seed.
        load_depth: read ground-truth depth where the split has it (decided on its first example).
        root: the folder to read; None: the only folder of `config.roots`.

    Raises:
        FormatError: when the split list is missing, malformed or empty, when an example's image
            or intrinsics file is missing, or when the first example is malformed.
    """

    def __init__(
        self,
        config: DataConfig,
        split: str,
        augment: bool = False,
        seed: int = 0,
        load_depth: bool = True,
        root: str | Path | None = None,
    ) -> None:
        if root is None:
            if len(config.roots) != 1:
                raise ValueError(
                    f"data.roots holds {len(config.roots)} folders, not one: pass the prepared data folder (--data DIR)"
                )
            root = config.roots[0]
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: data folder not found")
        self.config = config
        self.split = split
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        self.refs: list[ExampleRef] = read_split(self.root, split)
        self._check_files_exist()
        first = self.refs[0]
        self.has_depth = load_depth and first.depth_path(self.root).is_file()
        self._read(first)

    def _check_files_exist(self) -> None:
        missing = []
        for ref in self.refs:
            missing += [p for p in (ref.image_path(self.root), ref.cam_path(self.root)) if not p.is_file()]
        if missing:
            named = ", ".join(str(p) for p in missing[:MAX_LISTED_MISSING])
            more = f" and {len(missing) - MAX_LISTED_MISSING} more" if len(missing) > MAX_LISTED_MISSING else ""
            raise FormatError(
                f"{self.root / (self.split + '.txt')}: {len(missing)} listed file(s) are missing: {named}{more}"
            )

    def check_every_example(self) -> None:
        """Read every example once, so that a corrupt file stops the run before it starts.

        Raises:
            FormatError: naming the first unreadable or malformed file.
        """
        for ref in self.refs:
            self._read(ref)

    def median_intrinsics(self, max_examples: int = 256) -> np.ndarray:
        """`(3, 3)` element-wise median of the intrinsics of up to `max_examples` evenly spaced examples."""
        picks = np.unique(np.linspace(0, len(self.refs) - 1, min(max_examples, len(self.refs))).round().astype(int))
        return np.median(np.stack([read_intrinsics(self.refs[i].cam_path(self.root)) for i in picks]), axis=0)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose augmentations `__getitem__` draws."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.refs)

    def _read(self, ref: ExampleRef) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Read and check one example: images `(N, 3, H, W)`, K `(3, 3)`, depth `(N, 1, H, W)` or None."""
        num_frames, height, width = self.config.num_frames, self.config.height, self.config.width
        image_path = ref.image_path(self.root)
        frames = read_example_image(self.root, ref, num_frames)
        got = (frames[0].shape[0], frames[0].shape[1] * num_frames)
        if got != (height, num_frames * width):
            raise FormatError(
                f"{image_path}: image is {got[0]}x{got[1]} but {num_frames} frames of {height}x{width} "
                f"need {height}x{num_frames * width} (prepare the data at this size or set data.height/width)"
            )
        # (N, H, W, 3) uint8 -> (N, 3, H, W) float in [0, 1]
        images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float().div_(255.0)
        cam_path = ref.cam_path(self.root)
        K = torch.from_numpy(read_intrinsics(cam_path)).float()
        try:
            validate_intrinsics(K, height, width)
        except ValueError as error:
            raise FormatError(f"{cam_path}: {error}") from None
        depth = None
        if self.has_depth:
            depths = read_example_depth(self.root, ref, num_frames)
            if depths is None:
                raise FormatError(f"{ref.depth_path(self.root)}: ground-truth depth is missing (the split's first example has it)")
            if depths[0].shape != (height, width):
                raise FormatError(
                    f"{ref.depth_path(self.root)}: depth frames are {depths[0].shape}, expected {(height, width)}"
                )
            stacked = np.stack(depths)[:, None]  # (N, 1, H, W)
            if not np.all(np.isfinite(stacked)) or (stacked < 0).any():
                raise FormatError(f"{ref.depth_path(self.root)}: depth must be finite and >= 0 (0 = unknown)")
            depth = torch.from_numpy(stacked)
        return images, K, depth

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.example(index)

    def example(self, index: int, augment_index: int | None = None) -> dict[str, Any]:
        """Example `index`, its augmentations drawn for `augment_index` (default: `index`), so
        that `MixedDataset` can seed them by the example's index in the concatenation."""
        ref = self.refs[index]
        images, K, depth = self._read(ref)
        if self.augment:
            rng = example_rng(self.seed, self.epoch, index if augment_index is None else augment_index)
            params = sample_augment_params(rng, self.config, self.config.height, self.config.width)
            images, K, depth = augment_example(images, K, params, depth)
        sample: dict[str, Any] = {"images": images, "K": K, "name": ref.name(), "index": index}
        if depth is not None:
            sample["depth"] = depth
        return sample


class MixedDataset(Dataset):
    """One split of several data folders (`data.roots`), concatenated in their order.

    Index `i` is example `i - offsets[f]` of folder `f`; every example keeps its own folder's
    intrinsics and its sample ``name`` is prefixed by the folder's label. Folders must hold
    examples of one size (the same frame size and frame count), checked on their first examples.

    Args:
        as for `ExampleDataset`, which opens each folder of `config.roots`.
    Raises:
        FormatError: two folders hold examples of different sizes (naming both), or as
            `ExampleDataset`.
    """

    def __init__(
        self, config: DataConfig, split: str, augment: bool = False, seed: int = 0, load_depth: bool = True
    ) -> None:
        if not config.roots:
            raise ValueError("data.roots is empty: pass the prepared data folder(s) (--data DIR)")
        self.labels = folder_labels(config.roots)
        # Before each folder is checked against the config, so that the message names both folders.
        sized = [(root, size) for root in config.roots if (size := _first_example_size(Path(root), split))]
        for root, size in sized[1:]:
            if size != sized[0][1]:
                (first, (h0, w0)), (h1, w1) = sized[0], size
                raise FormatError(
                    f"data folders {first} and {root} hold examples of different sizes: {h0}x{w0} and {h1}x{w1} "
                    f"pixels (frames side by side); all folders must share frame size and frame count"
                )
        self.parts = [ExampleDataset(config, split, augment, seed, load_depth, root) for root in config.roots]
        self.sizes = [len(part) for part in self.parts]
        self.offsets = np.cumsum([0, *self.sizes]).tolist()

    @property
    def has_depth(self) -> bool:
        """Every folder's split has ground-truth depth."""
        return all(part.has_depth for part in self.parts)

    def check_every_example(self) -> None:
        """`ExampleDataset.check_every_example` of every folder."""
        for part in self.parts:
            part.check_every_example()

    def median_intrinsics(self) -> np.ndarray:
        """`(3, 3)` element-wise median of the folders' `ExampleDataset.median_intrinsics`."""
        return np.median(np.stack([part.median_intrinsics() for part in self.parts]), axis=0)

    def set_epoch(self, epoch: int) -> None:
        for part in self.parts:
            part.set_epoch(epoch)

    def __len__(self) -> int:
        return self.offsets[-1]

    def __getitem__(self, index: int) -> dict[str, Any]:
        folder = int(np.searchsorted(self.offsets, index, side="right")) - 1
        # Augmentations are seeded by the index in the concatenation, so that folders differ.
        sample = self.parts[folder].example(index - self.offsets[folder], index)
        sample["index"] = index
        if len(self.parts) > 1:
            sample["name"] = f"{self.labels[folder]}:{sample['name']}"
        return sample


def folder_labels(roots: Sequence[str]) -> list[str]:
    """Short unique labels of data folders for logs: their names, or their paths where names repeat."""
    names = [Path(root).name or str(root) for root in roots]
    return [name if names.count(name) == 1 else str(root) for name, root in zip(names, roots)]


def _first_example_size(root: Path, split: str) -> tuple[int, int] | None:
    """(height, width) of the image of the first example of `split` in `root` (all frames side by
    side), or None where it cannot be read (`ExampleDataset` then says why)."""
    try:
        with Image.open(read_split(root, split)[0].image_path(root)) as image:
            return image.height, image.width
    except (FormatError, OSError):
        return None


def epoch_order(num_examples: int, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
    """The order in which an epoch visits the examples: a pure function of (seed, epoch)."""
    if not shuffle:
        return np.arange(num_examples)
    return np.random.default_rng([seed, epoch]).permutation(num_examples)


def weighted_epoch_order(sizes: Sequence[int], weights: Sequence[float], seed: int, epoch: int) -> np.ndarray:
    """An epoch of `sum(sizes)` indices into the concatenated folders, folder `f` drawn in the
    share `weights[f] / sum(weights)`: a pure function of (seed, epoch), like `epoch_order`.

    The counts per folder are fixed (largest remainder); each folder's examples are taken in
    shuffled passes, so none repeats before all have been seen; the draws are then shuffled.
    """
    if len(sizes) != len(weights):
        raise ValueError(f"need one weight per folder, got {len(weights)} weights for {len(sizes)} folders")
    total = int(sum(sizes))
    shares = np.asarray(weights, dtype=np.float64) / float(sum(weights)) * total
    counts = np.floor(shares).astype(np.int64)
    # Largest remainder, ties to the first folder: the counts always sum to `total`.
    counts[np.argsort(-(shares - counts), kind="stable")[: total - int(counts.sum())]] += 1
    rng = np.random.default_rng([seed, epoch])
    offsets = np.cumsum([0, *sizes])
    draws = []
    for folder, (size, count) in enumerate(zip(sizes, counts.tolist())):
        if count and not size:
            raise ValueError(f"folder {folder} has no examples but weight {weights[folder]}")
        passes = [rng.permutation(size) for _ in range(-(-count // size) if count else 0)]
        draws.append(offsets[folder] + np.concatenate([np.empty(0, np.int64), *passes])[:count])
    return rng.permutation(np.concatenate(draws))


class EpochBatchSampler(Sampler[list[int]]):
    """Batches of indices in `epoch_order`, resumable from any batch of the epoch.

    Args:
        drop_last: drop the final incomplete batch (training keeps the batch size fixed).
        rank, world_size: under torchrun, process `rank` of `world_size` yields its share
            `batch[rank::world_size]` of each global batch, so the processes together see exactly
            the batches a single process would.
        folder_sizes, folder_weights: with weights, an epoch is `weighted_epoch_order` over
            folders of these sizes (summing to `num_examples`) instead of one permutation.
    """

    def __init__(
        self,
        num_examples: int,
        batch_size: int,
        seed: int,
        shuffle: bool,
        drop_last: bool,
        rank: int = 0,
        world_size: int = 1,
        folder_sizes: Sequence[int] = (),
        folder_weights: Sequence[float] = (),
    ) -> None:
        if folder_weights and (len(folder_sizes) != len(folder_weights) or sum(folder_sizes) != num_examples):
            raise ValueError(
                f"folder_sizes {list(folder_sizes)} and folder_weights {list(folder_weights)} must have one entry "
                f"per folder and the sizes must sum to num_examples={num_examples}"
            )
        if folder_weights and not shuffle:
            raise ValueError("weighted sampling draws a random epoch: it needs shuffle=True")
        self.folder_sizes = tuple(folder_sizes)
        self.folder_weights = tuple(folder_weights)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, {world_size}), got {rank}")
        if batch_size % world_size:
            raise ValueError(
                f"batch size {batch_size} must be divisible by the number of processes ({world_size})"
            )
        self.rank = rank
        self.world_size = world_size
        self.num_examples = num_examples
        self.batch_size = batch_size
        self.seed = seed
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.epoch = 0
        self.start_batch = 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        """Select the epoch and the first batch to yield (after a resume, the next unseen one)."""
        if not 0 <= start_batch <= len(self):
            raise ValueError(f"start_batch must be in [0, {len(self)}], got {start_batch}")
        self.epoch = epoch
        self.start_batch = start_batch

    def __len__(self) -> int:
        if self.drop_last:
            return self.num_examples // self.batch_size
        return -(-self.num_examples // self.batch_size)

    def __iter__(self) -> Iterator[list[int]]:
        if self.folder_weights:
            order = weighted_epoch_order(self.folder_sizes, self.folder_weights, self.seed, self.epoch)
        else:
            order = epoch_order(self.num_examples, self.seed, self.epoch, self.shuffle)
        for batch in range(self.start_batch, len(self)):
            indices = order[batch * self.batch_size : (batch + 1) * self.batch_size]
            yield indices[self.rank :: self.world_size].tolist()


class _ErrorsAsData(Dataset):
    """Wraps a dataset so that a read error becomes a sample ``{"error": message}``."""

    def __init__(self, dataset: ExampleDataset | MixedDataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, Any]:
        try:
            return self.dataset[index]
        except (FormatError, OSError) as error:
            return {"error": str(error)}


def collate_examples(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack samples into a batch, or return ``{"errors": [...]}`` if any sample failed to read."""
    errors = [s["error"] for s in samples if "error" in s]
    if errors:
        return {"errors": errors}
    return default_collate(samples)


def raise_batch_errors(batch: dict[str, Any]) -> None:
    """Raise the first read error carried by a batch from `make_loader` as a `FormatError`."""
    if "errors" in batch:
        raise FormatError(batch["errors"][0])


def make_loader(
    dataset: ExampleDataset | MixedDataset, sampler: EpochBatchSampler, num_workers: int, pin_memory: bool = False
) -> DataLoader:
    """A DataLoader whose batches come from `sampler`; check each batch with `raise_batch_errors`.

    Workers are not persistent, so each epoch's workers start from the dataset as it is when
    the epoch's iterator is made (after `set_epoch`). The loader draws its worker seeds from a
    generator of its own, never from the global RNG, whose state a checkpoint restores.
    """
    return DataLoader(
        _ErrorsAsData(dataset),
        batch_sampler=sampler,
        num_workers=num_workers,
        collate_fn=collate_examples,
        pin_memory=pin_memory,
        generator=torch.Generator().manual_seed(sampler.seed),
    )
