"""Fine-tuning (`train.init_from`) and training on several data folders (`data.roots`)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
import torch

from vid2depth.cli import build_parser, main
from vid2depth.cli.train import build_config
from vid2depth.config import Config, load_config
from vid2depth.data.dataset import EpochBatchSampler, MixedDataset
from vid2depth.data.format import FormatError
from vid2depth.training.checkpoint import load_checkpoint, load_models, save_checkpoint
from vid2depth.training.distributed import DistInfo
from vid2depth.training.trainer import _Run, train

from corridor_world import tiny_config, write_corridor_dataset


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def source_run(tmp_path_factory: pytest.TempPathFactory, corridor_root: Path) -> Path:
    """A finished 3-step run to start from."""
    run = tmp_path_factory.mktemp("source") / "run"
    train(tiny_config(corridor_root, "train.max_steps=3"), run)
    return run / "checkpoints" / "last.pt"


class TestInitFrom:
    def test_weights_equal_the_source_optimizer_and_step_fresh(
        self, corridor_root: Path, source_run: Path, tmp_path: Path
    ) -> None:
        source = load_checkpoint(source_run)
        config = tiny_config(corridor_root, f"train.init_from={source_run}", "train.lr=5e-4", "train.seed=3")
        run = _Run(config, tmp_path / "run", resume=False, info=DistInfo(), device=torch.device("cpu"))
        try:
            for net, key in ((run.depth_net, "depth_net"), (run.pose_net, "pose_net")):
                state = net.state_dict()
                assert state.keys() == source[key].keys()
                for name, tensor in state.items():
                    assert torch.equal(tensor, source[key][name]), name
            assert run.optimizer.state_dict()["state"] == {}
            assert run.optimizer.param_groups[0]["lr"] == 5e-4
            assert run.progress.step == 0 and run.progress.best_value is None
        finally:
            run.writer.close()

    def test_run_records_its_source(self, corridor_root: Path, source_run: Path, tmp_path: Path) -> None:
        config = tiny_config(corridor_root, f"train.init_from={source_run}", "train.max_steps=1")
        result = train(config, tmp_path / "run")
        assert result.step == 1
        state = load_checkpoint(result.last_checkpoint)
        assert state["step"] == 1
        # Adam's own step count: one step in this run, not the source's three.
        assert {float(s["step"]) for s in state["optimizer"]["state"].values()} == {1.0}
        assert state["init_from"] == {"path": str(source_run), "digest": load_checkpoint(source_run)["digest"]}
        assert load_config(tmp_path / "run" / "config.yaml").train.init_from == str(source_run)
        # A resumed fine-tuning run keeps the record and takes its weights from its own last.pt.
        train(config.with_overrides(["train.max_steps=2"]), tmp_path / "run", resume=True)
        assert load_checkpoint(result.last_checkpoint)["init_from"] == state["init_from"]

    @pytest.mark.parametrize(
        "override, message",
        [
            ("model.width=0.25", "model.width is 0.125 there but 0.25 in this run"),
            ("model.batch_norm=false", "model.batch_norm is True there but False in this run"),
        ],
    )
    def test_refuses_another_architecture(
        self, corridor_root: Path, source_run: Path, tmp_path: Path, override: str, message: str
    ) -> None:
        config = tiny_config(corridor_root, f"train.init_from={source_run}", override)
        with pytest.raises(ValueError, match=f"{source_run}: cannot initialize from a different architecture: {message}"):
            train(config, tmp_path / "run")
        assert not (tmp_path / "run" / "checkpoints" / "last.pt").exists()

    def test_cli_init_from_and_resume_exclude_each_other(
        self, corridor_root: Path, source_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture
    ) -> None:
        with pytest.raises(SystemExit) as exit_info:
            main(["train", "--out", str(tmp_path / "run"), "--resume", "--init-from", str(source_run)])
        assert exit_info.value.code == 2
        assert "--init-from: not allowed with argument --resume" in capsys.readouterr().err

    def test_cli_fine_tunes(self, corridor_root: Path, source_run: Path, tmp_path: Path) -> None:
        args = ["train", "--data", str(corridor_root), "--out", str(tmp_path / "run"), "--init-from", str(source_run),
                "--width-mult", "0.125", "--set", "model.pose_width=0.125", "--height", "32", "--width", "96", "--batch-size", "2", "--num-workers", "0",
                "--icp-weight", "0", "--device", "cpu", "--max-steps", "1"]  # fmt: skip
        assert main(args) == 0
        assert load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["init_from"]["path"] == str(source_run)

    def test_cli_missing_source_is_one_line(self, corridor_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        missing = tmp_path / "nowhere.pt"
        args = ["train", "--data", str(corridor_root), "--out", str(tmp_path / "run"), "--init-from", str(missing),
                "--height", "32", "--width", "96", "--num-workers", "0", "--device", "cpu"]  # fmt: skip
        assert main(args) == 2
        assert f"{missing}: checkpoint not found" in capsys.readouterr().err
        assert not (tmp_path / "run" / "checkpoints" / "last.pt").exists()

    def test_old_single_root_checkpoint_still_loads(self, source_run: Path, tmp_path: Path) -> None:
        state = load_checkpoint(source_run)
        config = state["config"]
        root = config["data"].pop("roots")[0]
        config["data"]["root"] = root  # the layout of checkpoints written before data.roots
        del config["train"]["init_from"]
        save_checkpoint(tmp_path / "old.pt", {k: v for k, v in state.items() if k not in ("format_version", "digest")})
        _, _, loaded = load_models(tmp_path / "old.pt", device="cpu")
        assert loaded.data.roots == (root,)


@pytest.fixture(scope="module")
def two_folders(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("two")
    return (
        write_corridor_dataset(base / "big", num_train=8, num_val=2, seed=1),
        write_corridor_dataset(base / "small", num_train=2, num_val=1, seed=2),
    )


class TestSeveralFolders:
    def test_weighted_epoch_counts(self, two_folders: tuple[Path, Path]) -> None:
        big, small = two_folders
        config = tiny_config(big, f"data.roots={json.dumps([str(big), str(small)])}", "data.weights=[1, 1]").data
        dataset = MixedDataset(config, "train")
        assert dataset.sizes == [8, 2] and len(dataset) == 10
        sampler = EpochBatchSampler(len(dataset), 2, seed=0, shuffle=True, drop_last=True,
                                    folder_sizes=dataset.sizes, folder_weights=config.weights)  # fmt: skip
        for epoch in range(3):
            sampler.set_epoch(epoch)
            names = [dataset[i]["name"] for batch in sampler for i in batch]
            folders = Counter(name.split(":")[0] for name in names)
            assert folders == {"big": 5, "small": 5}
            # The small folder's two examples take turns: 3 + 2 or 2 + 3, never 4 + 1.
            assert sorted(Counter(n for n in names if n.startswith("small")).values()) == [2, 3]
            # Big examples do not repeat within an epoch while some are unseen.
            assert max(Counter(n for n in names if n.startswith("big")).values()) == 1

    def test_weighted_epochs_are_pure_resumable_and_shard(self) -> None:
        def batches(epoch: int, start: int = 0, rank: int = 0, world_size: int = 1) -> list[list[int]]:
            sampler = EpochBatchSampler(10, 4, seed=7, shuffle=True, drop_last=True, rank=rank,
                                        world_size=world_size, folder_sizes=(8, 2), folder_weights=(1, 1))  # fmt: skip
            sampler.set_epoch(epoch, start)
            return list(sampler)

        assert batches(1) == batches(1) and batches(1) != batches(2)
        assert batches(1, start=1) == batches(1)[1:]
        shards = zip(batches(1, rank=0, world_size=2), batches(1, rank=1, world_size=2))
        assert [sorted(a + b) for a, b in shards] == [sorted(batch) for batch in batches(1)]

    def test_weights_three_to_one(self, two_folders: tuple[Path, Path]) -> None:
        big, small = two_folders
        config = tiny_config(big, f"data.roots={json.dumps([str(big), str(small)])}", "data.weights=[1, 3]").data
        dataset = MixedDataset(config, "train")
        sampler = EpochBatchSampler(len(dataset), 1, seed=4, shuffle=True, drop_last=True,
                                    folder_sizes=dataset.sizes, folder_weights=config.weights)  # fmt: skip
        sampler.set_epoch(0)
        counts = Counter("small" if i >= 8 else "big" for batch in sampler for i in batch)
        assert counts == {"big": 3, "small": 7}  # shares 2.5 and 7.5: the tied remainder goes to the first

    def test_each_example_keeps_its_intrinsics(self, tmp_path: Path) -> None:
        a = write_corridor_dataset(tmp_path / "a", num_train=2, num_val=1)
        b = write_corridor_dataset(tmp_path / "b", num_train=2, num_val=1)
        for path in (b / "corridor").glob("*_cam.txt"):
            K = [float(v) for v in path.read_text().replace(",", " ").split()]
            K[0] *= 1.5  # fx of folder b only
            path.write_text(",".join(f"{v}" for v in K) + "\n")
        config = tiny_config(a, f"data.roots={json.dumps([str(a), str(b)])}").data
        dataset = MixedDataset(config, "train")
        fx = [float(dataset[i]["K"][0, 0]) for i in range(len(dataset))]
        assert fx[2] == pytest.approx(1.5 * fx[0]) and fx[0] == fx[1] and fx[2] == fx[3]

    def test_refuses_folders_of_another_size(self, tmp_path: Path) -> None:
        a = write_corridor_dataset(tmp_path / "a", num_train=2, num_val=1)
        b = write_corridor_dataset(tmp_path / "b", num_train=2, num_val=1, width=64)
        config = tiny_config(a, f"data.roots={json.dumps([str(a), str(b)])}").data
        with pytest.raises(FormatError, match=f"data folders {a} and {b} hold examples of different sizes: 32x288 and 32x192"):
            MixedDataset(config, "train")

    def test_trains_and_validates_each_folder(self, two_folders: tuple[Path, Path], tmp_path: Path) -> None:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        big, small = two_folders
        args = build_parser().parse_args(["train", "--data", str(big), "--data", str(small), "--out", "r"])
        roots = build_config(args).data.roots
        assert roots == (str(big.resolve()), str(small.resolve()))
        config = tiny_config(big, f"data.roots={json.dumps(list(roots))}", "data.weights=[1, 1]")
        result = train(config, tmp_path / "run")
        assert result.step == 5  # 10 examples an epoch, batch 2
        record = read_jsonl(tmp_path / "run" / "metrics.jsonl")[-1]
        per_folder = record["val_folders"]
        assert set(per_folder) == {"big", "small"}
        # The aggregate is the mean over the union of the val splits (2 and 1 examples).
        for name in ("loss", "abs_rel"):
            expected = (2 * per_folder["big"][name] + per_folder["small"][name]) / 3
            assert record["val"][name] == pytest.approx(expected)
        assert result.best_metric == "abs_rel" and result.best_value == pytest.approx(record["val"]["abs_rel"])
        events = EventAccumulator(str(tmp_path / "run" / "tensorboard"))
        events.Reload()
        assert {"val/abs_rel", "val/big/abs_rel", "val/small/loss"} <= set(events.Tags()["scalars"])

    def test_config_refuses_bad_weights(self) -> None:
        with pytest.raises(ValueError, match="data.weights needs one weight per folder"):
            Config.from_dict({"data": {"roots": ["a", "b"], "weights": [1.0]}})
        with pytest.raises(ValueError, match="not all 0"):
            Config.from_dict({"data": {"roots": ["a", "b"], "weights": [0, 0]}})
        with pytest.raises(ValueError, match="names a folder twice"):
            Config.from_dict({"data": {"roots": ["a", "a"]}})
        with pytest.raises(ValueError, match="both data.root"):
            Config.from_dict({"data": {"root": "a", "roots": ["b"]}})
