from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from vid2depth.config import (
    GROUPS,
    REMOVED_FIELDS,
    REMOVED_VALUES,
    Config,
    DataConfig,
    LossConfig,
    ModelConfig,
    VEHICLE,
    TrainConfig,
    config_to_yaml,
    field_docs,
    load_config,
    options_markdown,
)

ROOT = Path(__file__).resolve().parents[1]


class TestDefaults:
    def test_paper_settings(self) -> None:
        config = Config()
        assert (config.data.height, config.data.width, config.data.num_frames) == (128, 416, 3)
        assert config.train.lr == 2e-4
        assert (config.train.beta1, config.train.beta2) == (0.9, 0.999)
        assert config.train.batch_size == 4
        assert config.train.weight_decay == 0.0
        assert config.data.gamma_range == (0.8, 1.2)
        assert config.data.brightness_range == (0.5, 2.0)
        assert config.data.color_range == (0.8, 1.2)
        assert config.data.scale_range == (1.0, 1.15)
        assert config.train.device == "auto"

    def test_frozen(self) -> None:
        config = Config()
        with pytest.raises(dataclasses.FrozenInstanceError):
            config.train.lr = 1.0  # type: ignore[misc]
        with pytest.raises(dataclasses.FrozenInstanceError):
            config.train = TrainConfig()  # type: ignore[misc]


class TestValidation:
    @pytest.mark.parametrize(
        "make, match",
        [
            (lambda: TrainConfig(lr=0.0), "train.lr"),
            (lambda: TrainConfig(beta1=1.0), "train.beta1"),
            (lambda: TrainConfig(batch_size=0), "train.batch_size"),
            (lambda: TrainConfig(max_steps=0), "train.max_steps"),
            (lambda: TrainConfig(time_budget_s=-1.0), "train.time_budget_s"),
            (lambda: TrainConfig(grad_clip_norm=0.0), "train.grad_clip_norm"),
            (lambda: TrainConfig(device="tpu"), "train.device"),
            (lambda: TrainConfig(seed=-1), "train.seed"),
            (lambda: TrainConfig(weight_decay=-0.1), "train.weight_decay"),
            (lambda: TrainConfig(val_min_depth=10.0, val_max_depth=5.0), "val_min_depth"),
            (lambda: DataConfig(height=0), "data.height"),
            (lambda: DataConfig(gamma_range=(1.2, 0.8)), "data.gamma_range"),
            (lambda: DataConfig(brightness_range=(0.0, 1.0)), "data.brightness_range"),
            (lambda: DataConfig(scale_range=(0.9, 1.1)), "data.scale_range"),
            (lambda: ModelConfig(motion_model="car"), "model.motion_model"),
            (lambda: ModelConfig(constant_speed=True), "model.constant_speed"),
            (lambda: ModelConfig(travel_offset="vertical"), "model.travel_offset"),
            (lambda: ModelConfig(learn_mount=True), "model.learn_mount"),
            (lambda: ModelConfig(motion_model="vehicle", learn_mount=True, mount_axes="x"), "model.mount_axes"),
            (lambda: ModelConfig(motion_model="vehicle", travel_offset="up"), "model.travel_offset"),
            (lambda: DataConfig(num_workers=-1), "data.num_workers"),
            (lambda: Config(data=DataConfig(num_frames=5)), "num_frames"),
            (lambda: Config(data=DataConfig(height=100)), "divisible"),
            (lambda: Config(model={"width": 1.0}), "Config.model"),  # type: ignore[arg-type]
        ],
    )
    def test_bad_values_name_the_field(self, make, match: str) -> None:
        with pytest.raises(ValueError, match=match):
            make()

    def test_cuda_index_accepted(self) -> None:
        assert TrainConfig(device="cuda:1").device == "cuda:1"

    def test_divisibility_follows_num_scales(self) -> None:
        Config(data=DataConfig(height=100, width=100), loss=LossConfig(num_scales=3))
        with pytest.raises(ValueError, match="4"):
            Config(data=DataConfig(height=102, width=100), loss=LossConfig(num_scales=3))


class TestDictRoundTrip:
    def test_round_trip(self) -> None:
        config = Config(
            data=DataConfig(roots=("/data",), height=64, width=208, scale_range=(1.0, 1.1)),
            model=ModelConfig(width=0.5),
            loss=LossConfig(icp_weight=0.0, use_ssim=False),
            train=TrainConfig(lr=1e-3, max_steps=10, grad_clip_norm=5.0),
        )
        tree = config.to_dict()
        assert tree["data"]["scale_range"] == [1.0, 1.1]  # plain builtins, no tuples
        assert Config.from_dict(tree) == config

    def test_yaml_round_trip(self, tmp_path: Path) -> None:
        config = Config(train=TrainConfig(seed=7, time_budget_s=30.0))
        path = tmp_path / "c.yaml"
        path.write_text(config_to_yaml(config))
        assert load_config(path) == config

    def test_missing_fields_take_defaults(self) -> None:
        assert Config.from_dict({"train": {"lr": 0.001}}) == Config(train=TrainConfig(lr=0.001))
        assert Config.from_dict({}) == Config()

    def test_unknown_group_and_field(self) -> None:
        with pytest.raises(ValueError, match="optim"):
            Config.from_dict({"optim": {}})
        with pytest.raises(ValueError, match="learning_rate"):
            Config.from_dict({"train": {"learning_rate": 1.0}})

    @pytest.mark.parametrize(
        "tree, match",
        [
            ({"train": {"batch_size": 2.5}}, "train.batch_size must be int"),
            ({"train": {"batch_size": True}}, "train.batch_size must be int"),
            ({"train": {"deterministic": "yes"}}, "train.deterministic must be bool"),
            ({"train": {"lr": "fast"}}, "train.lr must be float"),
            ({"data": {"gamma_range": [0.8]}}, "data.gamma_range must be a list of 2"),
            ({"data": {"root": 3}}, r"data.roots\[0\] must be str"),
            ({"train": "lr"}, "group 'train' must be a mapping"),
        ],
    )
    def test_wrong_types(self, tree: dict, match: str) -> None:
        with pytest.raises(ValueError, match=match):
            Config.from_dict(tree)

    def test_int_to_float_and_exponent_strings(self) -> None:
        # PyYAML reads "1e-4" (no dot) as a string; a float field accepts it.
        config = Config.from_dict(yaml.safe_load("train:\n  lr: 1e-4\n  time_budget_s: 60\n"))
        assert config.train.lr == pytest.approx(1e-4)
        assert isinstance(config.train.time_budget_s, float)


class TestOverrides:
    def test_dotted_overrides(self) -> None:
        config = Config().with_overrides(
            [
                "train.lr=1e-3",
                "train.max_steps=100",
                "loss.use_ssim=false",
                "data.scale_range=[1.0, 1.1]",
                "loss.icp_metric=point_to_point",
                "train.grad_clip_norm=null",
            ]
        )
        assert config.train.lr == pytest.approx(1e-3)
        assert config.train.max_steps == 100
        assert config.loss.use_ssim is False
        assert config.data.scale_range == (1.0, 1.1)
        assert config.loss.icp_metric == "point_to_point"
        assert config.train.grad_clip_norm is None

    def test_later_override_wins_and_original_unchanged(self) -> None:
        base = Config()
        config = base.with_overrides(["train.seed=1", "train.seed=2"])
        assert config.train.seed == 2
        assert base.train.seed == 0

    def test_the_vehicle_recipe_turns_its_mount_off_with_one_override(self) -> None:
        """`--vehicle --set model.learn_mount=false`: the recipe's `mount_axes=vertical` stays but
        acts only with the learned mount, so the config builds and compares equal, in effect, to one
        that never set it."""
        off = Config().with_overrides([*VEHICLE, "model.learn_mount=false"])
        assert not off.model.learn_mount and off.model.mount_axes == "vertical"
        plain = Config().with_overrides([o for o in VEHICLE if "mount" not in o])
        assert off.in_effect() == plain.in_effect() and off.to_dict() != plain.to_dict()
        on = Config().with_overrides(list(VEHICLE))
        assert on.in_effect()["model"]["mount_axes"] == "vertical"

    def test_string_fields_are_verbatim(self) -> None:
        config = Config().with_overrides(["data.root=/runs/a: b", "data.train_split=2024"])
        assert config.data.roots == ("/runs/a: b",)  # the older single-folder field, upgraded
        assert config.data.train_split == "2024"

    @pytest.mark.parametrize(
        "item, match",
        [
            ("train.lr", "GROUP.FIELD=VALUE"),
            ("lr=1", "GROUP.FIELD=VALUE"),
            ("optim.lr=1", "unknown group"),
            ("train.learning_rate=1", "unknown field train.learning_rate"),
            ("train.lr=-1", "train.lr must be > 0"),
            ("train.batch_size=[1", "not valid YAML"),
        ],
    )
    def test_bad_overrides(self, item: str, match: str) -> None:
        with pytest.raises(ValueError, match=match):
            Config().with_overrides([item])

    def test_overrides_validated_as_a_whole(self) -> None:
        with pytest.raises(ValueError, match="num_frames"):
            Config().with_overrides(["model.num_frames=5"])
        config = Config().with_overrides(["model.num_frames=5", "data.num_frames=5"])
        assert config.model.num_frames == 5


class TestLoadConfig:
    def test_file_then_overrides(self, tmp_path: Path) -> None:
        path = tmp_path / "c.yaml"
        path.write_text("train:\n  lr: 0.001\n  seed: 3\nmodel:\n  width: 0.5\n")
        config = load_config(path, ["train.seed=4"])
        assert (config.train.lr, config.train.seed, config.model.width) == (0.001, 4, 0.5)
        assert config.train.batch_size == 4

    def test_file_on_top_of_base(self, tmp_path: Path) -> None:
        path = tmp_path / "c.yaml"
        path.write_text("train:\n  epochs: 40\n")
        base = Config(train=TrainConfig(lr=1e-3, epochs=5))
        config = load_config(path, base=base)
        assert (config.train.lr, config.train.epochs) == (1e-3, 40)

    def test_empty_file_is_defaults(self, tmp_path: Path) -> None:
        path = tmp_path / "c.yaml"
        path.write_text("")
        assert load_config(path) == Config()

    def test_errors_name_the_file(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match="nope.yaml"):
            load_config(tmp_path / "nope.yaml")
        bad = tmp_path / "bad.yaml"
        bad.write_text("train: [1, 2\n")
        with pytest.raises(ValueError, match="bad.yaml.*YAML"):
            load_config(bad)
        wrong = tmp_path / "wrong.yaml"
        wrong.write_text("train:\n  lr: -1\n")
        with pytest.raises(ValueError, match="wrong.yaml.*train.lr"):
            load_config(wrong)
        scalar = tmp_path / "scalar.yaml"
        scalar.write_text("3\n")
        with pytest.raises(ValueError, match="scalar.yaml"):
            load_config(scalar)


class TestPrecision:
    def test_default_is_auto(self) -> None:
        assert Config().train.precision == "auto"

    def test_unknown_value_names_the_field(self) -> None:
        with pytest.raises(ValueError, match="train.precision"):
            TrainConfig(precision="fp16")

    @pytest.mark.parametrize("old, new", [("no", "fp32"), ("bf16", "bf16")])
    def test_legacy_mixed_precision_in_a_checkpoint_dict(self, old: str, new: str) -> None:
        # A checkpoint of an older version stores the whole tree with `mixed_precision`.
        tree = Config().to_dict()
        del tree["train"]["precision"]
        tree["train"]["mixed_precision"] = old
        assert Config.from_dict(tree).train.precision == new

    def test_legacy_mixed_precision_in_a_config_file(self, tmp_path: Path) -> None:
        # The file is merged onto the defaults, which carry `precision: auto`; the old key wins.
        path = tmp_path / "old.yaml"
        path.write_text("train:\n  mixed_precision: 'no'\n")
        assert load_config(path).train.precision == "fp32"

    def test_legacy_unquoted_no_override_and_both(self, tmp_path: Path) -> None:
        path = tmp_path / "old.yaml"
        path.write_text("train:\n  mixed_precision: no\n")  # YAML reads this as false
        assert load_config(path).train.precision == "fp32"
        assert load_config(None, ["train.mixed_precision=bf16"]).train.precision == "bf16"
        path.write_text("train:\n  mixed_precision: bf16\n  precision: fp32\n")
        with pytest.raises(ValueError, match="both train.mixed_precision"):
            load_config(path)

    def test_legacy_bad_value(self) -> None:
        with pytest.raises(ValueError, match="train.mixed_precision"):
            Config.from_dict({"train": {"mixed_precision": "fp16"}})


class TestRemovedOptions:
    """Options that measured no better are gone; configs and checkpoints that stored them at their
    old defaults (which changed nothing) still load, any other value is refused by name."""

    @pytest.mark.parametrize("key", sorted(REMOVED_FIELDS))
    def test_a_removed_field_at_its_old_default_loads(self, key: str, tmp_path: Path) -> None:
        group, name = key.split(".")
        tree = Config().to_dict()
        tree[group][name] = REMOVED_FIELDS[key]
        assert Config.from_dict(tree) == Config()
        path = tmp_path / "old.yaml"
        path.write_text(yaml.safe_dump({group: {name: REMOVED_FIELDS[key]}}))
        assert load_config(path) == Config()
        assert Config().with_overrides([f"{key}={REMOVED_FIELDS[key]}"]) == Config()
        assert name not in {f.name for f in dataclasses.fields(GROUPS[group])}

    @pytest.mark.parametrize("key, value", [
        ("loss.automask_stationary", 0.2), ("loss.automask_full_resolution", True), ("train.automask_warmup_steps", 300),
        ("train.lr_decay_fraction", 0.2), ("data.flip", True), ("data.rotation_deg", 0.5),
        ("data.crop", "principal_point"), ("train.rotation_pretrain_steps", 500), ("train.pose_warmup_steps", 200),
        ("train.intrinsics_hold_steps", 300), ("model.learn_mounting", True),
    ])
    def test_a_removed_field_set_otherwise_is_refused_in_one_line(self, key: str, value, tmp_path: Path) -> None:
        group, name = key.split(".")
        with pytest.raises(ValueError, match=rf"^{key} was removed") as error:
            Config.from_dict({group: {name: value}})
        assert "\n" not in str(error.value) and repr(value) in str(error.value)
        text = value if isinstance(value, str) else yaml.safe_dump(value).split("\n")[0]
        with pytest.raises(ValueError, match=rf"^{key} was removed"):
            Config().with_overrides([f"{key}={text}"])
        path = tmp_path / "old.yaml"
        path.write_text(yaml.safe_dump({group: {name: value}}))
        with pytest.raises(ValueError, match=rf"old.yaml: {key} was removed"):
            load_config(path)

    @pytest.mark.parametrize("key, value", [(key, value) for key, values in REMOVED_VALUES.items() for value in values])
    def test_a_removed_value_is_refused_by_name(self, key: str, value: str) -> None:
        group, name = key.split(".")
        overrides = [f"{key}={value}"] + (["model.motion_model=vehicle"] if name == "travel_offset" else [])
        with pytest.raises(ValueError, match=rf"^{key}={value} was removed"):
            Config().with_overrides(overrides)
        with pytest.raises(ValueError, match=rf"{key}={value} was removed"):
            Config.from_dict({group: {name: value, **({"motion_model": "vehicle"} if name == "travel_offset" else {})}})

    def test_the_field_count(self) -> None:
        assert sum(len(dataclasses.fields(group)) for group in GROUPS.values()) == 74


class TestOptionsDoc:
    def test_every_field_has_a_short_docstring(self) -> None:
        for name, group in GROUPS.items():
            docs = field_docs(group)
            assert list(docs) == [f.name for f in dataclasses.fields(group)], name
            long = [field for field, doc in docs.items() if len(doc) > 330]
            assert not long, (name, long)

    def test_docs_options_md_is_generated_from_the_config(self) -> None:
        """docs/options.md is `options_markdown()`: run `python scripts/options_doc.py` after
        changing a field."""
        assert (ROOT / "docs" / "options.md").read_text() == options_markdown()

    def test_it_lists_every_field_and_every_removed_option(self) -> None:
        text = options_markdown()
        for name, group in GROUPS.items():
            for f in dataclasses.fields(group):
                assert f"| `{name}.{f.name}` |" in text
        for key in (*REMOVED_FIELDS, *REMOVED_VALUES):
            assert f"- `{key}`" in text
