from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from vid2depth.config import DataConfig
from vid2depth.data.dataset import (
    EpochBatchSampler,
    ExampleDataset,
    collate_examples,
    epoch_order,
    make_loader,
    raise_batch_errors,
)
from vid2depth.data.format import ExampleRef, FormatError, write_example, write_split

H, W, N = 8, 16, 3
K = np.array([[10.0, 0.0, 7.5], [0.0, 11.0, 3.5], [0.0, 0.0, 1.0]])


def make_dataset(root: Path, num_train: int = 5, num_val: int = 2, depth: bool = True) -> Path:
    rng = np.random.default_rng(0)
    refs = []
    for i in range(num_train + num_val):
        ref = ExampleRef("seq", f"{i:04d}")
        frames = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(N)]
        depths = [np.full((H, W), 2.0 + i + n, np.float32) for n in range(N)] if depth else None
        write_example(root, ref, frames, K, depths=depths, image_format="png")
        refs.append(ref)
    write_split(root, "train", refs[:num_train])
    write_split(root, "val", refs[num_train:])
    return root


def data_config(root: Path, **kwargs) -> DataConfig:
    return DataConfig(roots=(str(root),), height=H, width=W, num_frames=N, **kwargs)


@pytest.fixture
def root(tmp_path: Path) -> Path:
    return make_dataset(tmp_path / "data")


class TestSamples:
    def test_sample_contents(self, root: Path) -> None:
        dataset = ExampleDataset(data_config(root), "train")
        assert len(dataset) == 5
        assert dataset.has_depth
        sample = dataset[2]
        assert sample["images"].shape == (N, 3, H, W) and sample["images"].dtype == torch.float32
        assert 0 <= sample["images"].min() and sample["images"].max() <= 1
        torch.testing.assert_close(sample["K"], torch.tensor(K, dtype=torch.float32))
        assert sample["name"] == "seq/0002" and sample["index"] == 2
        assert sample["depth"].shape == (N, 1, H, W)
        assert sample["depth"][1].unique().tolist() == [2.0 + 2 + 1]

    def test_frames_split_in_order(self, root: Path) -> None:
        from PIL import Image

        strip = np.array(Image.open(root / "seq" / "0001.png"))
        images = ExampleDataset(data_config(root), "train")[1]["images"]
        for n in range(N):
            expected = torch.from_numpy(strip[:, n * W : (n + 1) * W]).permute(2, 0, 1).float() / 255
            torch.testing.assert_close(images[n], expected)

    def test_without_depth(self, tmp_path: Path) -> None:
        root = make_dataset(tmp_path / "d", depth=False)
        dataset = ExampleDataset(data_config(root), "val")
        assert not dataset.has_depth and "depth" not in dataset[0]
        dataset = ExampleDataset(data_config(make_dataset(tmp_path / "e")), "val", load_depth=False)
        assert "depth" not in dataset[0]

    def test_augmentation_is_seeded_per_epoch_and_index(self, root: Path) -> None:
        dataset = ExampleDataset(data_config(root), "train", augment=True, seed=3)
        first = dataset[1]
        again = ExampleDataset(data_config(root), "train", augment=True, seed=3)[1]
        torch.testing.assert_close(first["images"], again["images"])
        torch.testing.assert_close(first["K"], again["K"])
        plain = ExampleDataset(data_config(root), "train")[1]
        assert not torch.equal(first["images"], plain["images"])
        dataset.set_epoch(1)
        assert not torch.equal(dataset[1]["images"], first["images"])
        assert first["images"].shape == (N, 3, H, W) and first["depth"].shape == (N, 1, H, W)
        assert 0 <= first["images"].min() and first["images"].max() <= 1


class TestBadData:
    def test_missing_and_empty_split(self, root: Path) -> None:
        with pytest.raises(FormatError, match="test.txt: split list is missing"):
            ExampleDataset(data_config(root), "test")
        (root / "empty.txt").write_text("\n")
        with pytest.raises(FormatError, match="empty.txt: split list is empty"):
            ExampleDataset(data_config(root), "empty")

    def test_missing_root(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match="nowhere"):
            ExampleDataset(data_config(tmp_path / "nowhere"), "train")
        with pytest.raises(ValueError, match="data.roots holds 0 folders"):
            ExampleDataset(DataConfig(height=H, width=W, num_frames=N), "train")

    def test_missing_files_caught_at_open(self, root: Path) -> None:
        (root / "seq" / "0003.png").unlink()
        (root / "seq" / "0004_cam.txt").unlink()
        with pytest.raises(FormatError, match=r"2 listed file\(s\) are missing: .*0003\.jpg.*0004_cam.txt"):
            ExampleDataset(data_config(root), "train")

    def test_corrupt_first_image_caught_at_open(self, root: Path) -> None:
        (root / "seq" / "0000.png").write_bytes(b"not an image at all")
        with pytest.raises(FormatError, match="0000.png: cannot read image"):
            ExampleDataset(data_config(root), "train")

    def test_truncated_image_caught_at_read(self, root: Path) -> None:
        path = root / "seq" / "0003.png"
        path.write_bytes(path.read_bytes()[:100])
        dataset = ExampleDataset(data_config(root), "train")
        with pytest.raises(FormatError, match="0003.png: cannot read image"):
            dataset[3]

    def test_wrong_size_image(self, root: Path) -> None:
        with pytest.raises(FormatError, match=r"0000.png: image is 8x48 but 3 frames of 8x24 need 8x72"):
            ExampleDataset(DataConfig(roots=(str(root),), height=H, width=24, num_frames=N), "train")

    def test_malformed_intrinsics(self, root: Path) -> None:
        (root / "seq" / "0002_cam.txt").write_text("1,2,3,4,5,6,7,8\n")
        (root / "seq" / "0003_cam.txt").write_text("10,0,70,0,11,3.5,0,0,1\n")  # cx outside the image
        (root / "seq" / "0004_cam.txt").write_text("10,0,7.5,0,11,3.5,0,0,1,oops\n")
        dataset = ExampleDataset(data_config(root), "train")
        with pytest.raises(FormatError, match="0002_cam.txt: expected 9 numbers"):
            dataset[2]
        with pytest.raises(FormatError, match="0003_cam.txt: .*cx=70"):
            dataset[3]
        with pytest.raises(FormatError, match="0004_cam.txt"):
            dataset[4]

    def test_bad_depth(self, root: Path) -> None:
        np.save(root / "seq" / "0001_depth.npy", np.zeros((H, 2 * W), np.float32))
        np.save(root / "seq" / "0002_depth.npy", np.full((H, N * W), np.nan, np.float32))
        (root / "seq" / "0003_depth.npy").unlink()
        dataset = ExampleDataset(data_config(root), "train")
        with pytest.raises(FormatError, match="0001_depth.npy"):
            dataset[1]
        with pytest.raises(FormatError, match="0002_depth.npy: depth must be finite"):
            dataset[2]
        with pytest.raises(FormatError, match="0003_depth.npy: ground-truth depth is missing"):
            dataset[3]

    @pytest.mark.parametrize("num_workers", [0, 2])
    def test_loader_reports_the_file_not_a_worker_traceback(self, root: Path, num_workers: int) -> None:
        path = root / "seq" / "0003.png"
        path.write_bytes(path.read_bytes()[:100])
        dataset = ExampleDataset(data_config(root), "train")
        sampler = EpochBatchSampler(len(dataset), 2, seed=0, shuffle=False, drop_last=False)
        with pytest.raises(FormatError) as info:
            for batch in make_loader(dataset, sampler, num_workers):
                raise_batch_errors(batch)
        message = str(info.value)
        assert "0003.png: cannot read image" in message
        assert "Traceback" not in message and "\n" not in message


class TestBatches:
    def test_collate(self, root: Path) -> None:
        dataset = ExampleDataset(data_config(root), "val")
        batch = collate_examples([dataset[0], dataset[1]])
        assert batch["images"].shape == (2, N, 3, H, W) and batch["K"].shape == (2, 3, 3)
        assert batch["name"] == ["seq/0005", "seq/0006"]
        raise_batch_errors(batch)
        failed = collate_examples([dataset[0], {"error": "x.jpg: broken"}])
        with pytest.raises(FormatError, match="x.jpg: broken"):
            raise_batch_errors(failed)

    def test_loader_matches_dataset(self, root: Path) -> None:
        dataset = ExampleDataset(data_config(root), "train", augment=True, seed=1)
        dataset.set_epoch(2)
        sampler = EpochBatchSampler(len(dataset), 2, seed=1, shuffle=True, drop_last=True)
        sampler.set_epoch(2)
        order = epoch_order(len(dataset), 1, 2)
        batches = list(make_loader(dataset, sampler, num_workers=2))
        assert len(batches) == 2
        for b, batch in enumerate(batches):
            for j in range(2):
                index = int(order[2 * b + j])
                assert batch["index"][j] == index
                torch.testing.assert_close(batch["images"][j], dataset[index]["images"])


class TestOrder:
    def test_pure_function_of_seed_and_epoch(self) -> None:
        a = epoch_order(10, seed=0, epoch=1)
        np.testing.assert_array_equal(a, epoch_order(10, seed=0, epoch=1))
        assert sorted(a.tolist()) == list(range(10))
        assert not np.array_equal(a, epoch_order(10, seed=0, epoch=2))
        assert not np.array_equal(a, epoch_order(10, seed=1, epoch=1))
        np.testing.assert_array_equal(epoch_order(5, 0, 3, shuffle=False), np.arange(5))

    def test_sampler_lengths(self) -> None:
        assert len(EpochBatchSampler(10, 4, 0, True, drop_last=True)) == 2
        assert len(EpochBatchSampler(10, 4, 0, False, drop_last=False)) == 3
        batches = list(EpochBatchSampler(10, 4, 0, False, drop_last=False))
        assert batches == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]

    def test_resume_from_a_batch(self) -> None:
        sampler = EpochBatchSampler(12, 3, seed=5, shuffle=True, drop_last=True)
        sampler.set_epoch(4)
        full = list(sampler)
        sampler.set_epoch(4, start_batch=2)
        assert list(sampler) == full[2:]
        with pytest.raises(ValueError, match="start_batch"):
            sampler.set_epoch(4, start_batch=5)
        with pytest.raises(ValueError, match="batch_size"):
            EpochBatchSampler(12, 0, 0, True, True)
