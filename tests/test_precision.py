from __future__ import annotations

import warnings

import pytest
import torch

from vid2depth import precision
from vid2depth.models import DepthNet, PoseNet
from vid2depth.precision import InferenceNet, cpu_flags, for_inference, resolve_precision

CPUINFO_AMX = "processor\t: 0\nflags\t\t: fpu sse avx512f amx_tile amx_bf16\nbugs\t\t: spectre\nprocessor\t: 1\n"
CPUINFO_AVX2 = "processor\t: 0\nflags\t\t: fpu sse avx2 fma\n"


class TestCpuDetection:
    def test_flags_of_the_first_processor(self) -> None:
        assert {"amx_bf16", "avx512f"} <= cpu_flags(CPUINFO_AMX)
        assert "spectre" not in cpu_flags(CPUINFO_AMX)  # the bugs line is not a flag
        assert cpu_flags("no flags here") == frozenset()

    @pytest.mark.parametrize("text, expected", [(CPUINFO_AMX, True), (CPUINFO_AVX2, False), (None, False)])
    def test_fast_bf16_from_cpuinfo(self, tmp_path, monkeypatch, text, expected) -> None:
        path = tmp_path / "cpuinfo"
        if text is not None:
            path.write_text(text)
        monkeypatch.setattr(precision, "CPUINFO", path)  # a missing file cannot tell: fp32
        monkeypatch.delenv(precision.CPU_BF16_ENV, raising=False)
        precision._cpu_flags_have_bf16.cache_clear()
        try:
            assert precision.cpu_has_fast_bf16() is expected
        finally:
            precision._cpu_flags_have_bf16.cache_clear()

    @pytest.mark.parametrize("text", [CPUINFO_AMX, CPUINFO_AVX2])
    @pytest.mark.parametrize("value, expected", [("0", False), ("1", True), ("", None), (" 1 ", True)])
    def test_the_environment_overrides_the_flags(self, tmp_path, monkeypatch, text, value, expected) -> None:
        path = tmp_path / "cpuinfo"
        path.write_text(text)
        monkeypatch.setattr(precision, "CPUINFO", path)
        monkeypatch.setenv(precision.CPU_BF16_ENV, value)
        precision._cpu_flags_have_bf16.cache_clear()
        try:
            flags = text is CPUINFO_AMX
            assert precision.cpu_has_fast_bf16() is (flags if expected is None else expected)
            assert resolve_precision("auto", "cpu") == ("bf16" if precision.cpu_has_fast_bf16() else "fp32")
        finally:
            precision._cpu_flags_have_bf16.cache_clear()

    def test_a_bad_override_names_the_variable_and_value(self, monkeypatch) -> None:
        monkeypatch.setenv(precision.CPU_BF16_ENV, "yes")
        with pytest.raises(ValueError, match="VID2DEPTH_CPU_BF16 .* got 'yes'"):
            resolve_precision("auto", "cpu")
        assert resolve_precision("fp32", "cpu") == "fp32"  # fp32 never asks


class TestDescription:
    @pytest.mark.parametrize("flags, expected", [
        ("fpu sse avx avx2 fma", "AVX2"),
        ("avx avx2 avx512f avx512bw", "AVX-512"),
        ("avx2 avx512f avx512_bf16", "AVX-512 + AVX512-BF16"),
        ("avx2 avx512f amx_tile amx_bf16 avx512_bf16", "AVX-512 + AVX512-BF16 + AMX-BF16"),
        ("fp asimd", ""),
    ])  # fmt: skip
    def test_instruction_set(self, flags, expected) -> None:
        assert precision.instruction_set(frozenset(flags.split())) == expected

    def test_cpu_description_names_the_model_and_the_override(self, tmp_path, monkeypatch) -> None:
        path = tmp_path / "cpuinfo"
        path.write_text("processor\t: 0\nmodel name\t: AMD EPYC 7B13\n" + CPUINFO_AVX2[len("processor\t: 0\n"):])
        monkeypatch.setattr(precision, "CPUINFO", path)
        monkeypatch.delenv(precision.CPU_BF16_ENV, raising=False)
        precision._cpu_flags_have_bf16.cache_clear()
        try:
            assert precision.cpu_description() == "AMD EPYC 7B13 (AVX2, no native bf16)"
            monkeypatch.setenv(precision.CPU_BF16_ENV, "1")
            assert precision.cpu_description() == "AMD EPYC 7B13 (AVX2, no native bf16, VID2DEPTH_CPU_BF16=1)"
        finally:
            precision._cpu_flags_have_bf16.cache_clear()


class TestResolve:
    @pytest.mark.parametrize("fast, expected", [(True, "bf16"), (False, "fp32")])
    def test_auto_on_cpu_follows_detection(self, monkeypatch, fast: bool, expected: str) -> None:
        monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: fast)
        assert resolve_precision("auto", "cpu") == expected

    @pytest.mark.parametrize("capability, expected", [((8, 0), "bf16"), ((9, 0), "bf16"), ((7, 0), "fp32"), ((7, 5), "fp32")])
    def test_auto_on_cuda_follows_compute_capability(self, monkeypatch, capability, expected: str) -> None:
        # V100 (7.0) and T4 (7.5) emulate bfloat16; A100 (8.0) and H100 (9.0) run it natively.
        monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability)
        monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: not (expected == "bf16"))
        assert resolve_precision("auto", "cuda:0") == expected

    def test_explicit_values_are_kept(self, monkeypatch) -> None:
        monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: True)
        assert resolve_precision("fp32", "cpu") == "fp32"
        assert resolve_precision("bf16", torch.device("cpu")) == "bf16"

    def test_explicit_bf16_without_support_warns_once(self, monkeypatch) -> None:
        monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: False)
        monkeypatch.setattr(precision, "_warned", set())
        with pytest.warns(RuntimeWarning, match="emulated"):
            assert resolve_precision("bf16", "cpu") == "bf16"
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert resolve_precision("bf16", "cpu") == "bf16"

    @pytest.mark.parametrize("size, expected", [((64, 64), "fp32"), ((32, 64), "fp32"), ((64, 65), "bf16"),
                                                ((32, 96), "bf16"), (None, "bf16")])
    def test_auto_trains_tiny_cpu_frames_in_fp32(self, monkeypatch, size, expected: str) -> None:
        # At <= 64x64 the last stride-2 convs see 1x1 features, where the CPU bf16 backward fails.
        monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: True)
        assert resolve_precision("auto", "cpu", size) == expected

    def test_tiny_frames_do_not_matter_on_cuda(self, monkeypatch) -> None:
        monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (9, 0))
        assert resolve_precision("auto", "cuda:0", (32, 64)) == "bf16"

    def test_explicit_bf16_on_tiny_cpu_frames_warns(self, monkeypatch) -> None:
        monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: True)
        monkeypatch.setattr(precision, "_warned", set())
        with pytest.warns(RuntimeWarning, match="non-finite gradients"):
            assert resolve_precision("bf16", "cpu", (32, 64)) == "bf16"

    def test_unknown(self) -> None:
        with pytest.raises(ValueError, match="fp16"):
            resolve_precision("fp16", "cpu")
        with pytest.raises(ValueError, match="resolve"):
            precision.autocast("auto", torch.device("cpu"))


class TestInferenceNet:
    def test_outputs_float32_close_to_the_network(self) -> None:
        torch.manual_seed(0)
        depth_net, pose_net = DepthNet(width=0.25).eval(), PoseNet(3, width=0.25).eval()
        image, stack = torch.rand(2, 3, 32, 64), torch.rand(2, 9, 32, 64)
        with torch.no_grad():
            want_disp, want_pose = depth_net(image), pose_net(stack)
            # bfloat16 keeps 8 significant bits: about 0.4 % per rounding, some hundred roundings deep.
            for name, tolerance in (("fp32", 1e-5), ("bf16", 2e-2)):
                depth_inf, pose_inf, resolved = for_inference(depth_net, pose_net, name, "cpu")
                assert resolved == name
                disps, motion = depth_inf(image), pose_inf(stack)
                assert [d.dtype for d in disps] == [torch.float32] * 4 and motion.dtype == torch.float32
                for got, want in zip(disps, want_disp):
                    assert ((got - want).abs() / want).mean() < tolerance, name
                assert (motion - want_pose).abs().mean() < tolerance * want_pose.abs().mean(), name
        # The originals are untouched: still float32 and contiguous.
        assert all(p.dtype == torch.float32 for p in depth_net.parameters())
        assert next(depth_net.parameters()).is_contiguous()

    @pytest.mark.parametrize("motion_features", ["affine_flow", "refined_affine_flow"])
    def test_pose_inputs_beyond_the_stack_run_in_bf16(self, motion_features) -> None:
        # The flows are computed in float32 (a float32 island) and must join the bfloat16 images
        # before the first conv, whose weights are bfloat16.
        torch.manual_seed(0)
        net = PoseNet(3, width=0.25, motion_features=motion_features).eval()
        if net.affine_pred is not None:
            torch.nn.init.normal_(net.affine_pred.weight, std=0.01)  # zero-started: make it count
        frames = torch.rand(1, 3, 32, 64).expand(3, -1, -1, -1)
        stack = torch.cat([torch.roll(frames[k : k + 1], shifts=k, dims=-1) for k in range(3)], dim=1)
        with torch.no_grad():
            want = InferenceNet(net, "fp32")(stack)
            got = InferenceNet(net, "bf16")(stack)
        assert got.dtype == torch.float32
        assert (got - want).abs().mean() < 3e-2 * want.abs().mean()

    def test_focal_relative_motion_runs_its_head_in_bf16(self) -> None:
        # With model.focal_relative_motion the intrinsics head runs on every call, whose weights
        # a bf16 InferenceNet makes bfloat16 while its island feeds it float32 features.
        torch.manual_seed(0)
        net = PoseNet(3, width=0.25, learn_intrinsics=True, focal_relative_motion=True).eval()
        torch.nn.init.normal_(net.intrinsics.linear.weight, std=1.0)  # zero-started: a camera off its start
        stack = torch.rand(2, 9, 32, 64)
        with torch.no_grad():
            want = InferenceNet(net, "fp32")(stack)
            got = InferenceNet(net, "bf16")(stack)
        assert got.dtype == torch.float32
        assert (got - want).abs().mean() < 3e-2 * want.abs().mean()

    def test_bf16_really_runs_in_bfloat16(self) -> None:
        torch.manual_seed(0)
        net = DepthNet(width=0.25).eval()
        image = torch.rand(1, 3, 32, 64)
        with torch.no_grad():
            fp32, bf16 = InferenceNet(net, "fp32")(image)[0], InferenceNet(net, "bf16")(image)[0]
        assert all(p.dtype == torch.bfloat16 for p in InferenceNet(net, "bf16").parameters())
        assert not torch.equal(fp32, bf16)

    def test_needs_a_resolved_precision(self) -> None:
        with pytest.raises(ValueError, match="resolve"):
            InferenceNet(DepthNet(width=0.25), "auto")
