"""`model.learn_intrinsics` in the trainer: the paper's losses unchanged when off, the learned
camera wired into the losses, and a run's learned K as an output (metrics, checkpoint, commands)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import vid2depth.eval.infer as infer_module
from vid2depth.cli import main
from vid2depth.config import UNKNOWN_CAMERA_HFOV_DEG, LossConfig
from vid2depth.data.synthetic.render import Renderer
from vid2depth.data.synthetic.scene import make_scene
from vid2depth.data.synthetic.trajectory import rotation_ry_rx_rz
from vid2depth.eval.infer import checkpoint_intrinsics
from vid2depth.geometry.camera import intrinsics_from_hfov, scale_intrinsics
from vid2depth.losses.rotation import rotation_consistency_loss, turned_snippets
from vid2depth.losses.total import compute_losses
from vid2depth.models import build_models
from vid2depth.models.pose_net import OUTPUT_SCALE as POSE_OUTPUT_SCALE
from vid2depth.models.pose_net import IntrinsicsHead, focal_relative, start_focal
from vid2depth.training.checkpoint import load_checkpoint
from vid2depth.training.trainer import forward_losses, train

from corridor_world import HEIGHT, WIDTH, corridor_intrinsics, tiny_config


def _batch(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    images = torch.rand(2, 3, 3, HEIGHT, WIDTH, generator=generator)
    K = torch.as_tensor(corridor_intrinsics(HEIGHT, WIDTH), dtype=torch.float32).expand(2, 3, 3).clone()
    return images, K


def test_off_the_losses_are_the_papers_bit_for_bit(corridor_root: Path) -> None:
    # The composition forward_losses made before the option existed: both networks, then the
    # loss with the data's K.
    config = tiny_config(corridor_root, "train.precision=fp32", "loss.icp_weight=0.1")
    assert not config.model.learn_intrinsics
    images, K = _batch()
    torch.manual_seed(0)
    depth_net, pose_net = build_models(config.model)
    loss, terms, _, _ = forward_losses(depth_net, pose_net, images, K, config, "fp32")
    torch.manual_seed(0)
    depth_net, pose_net = build_models(config.model)
    flat = depth_net(images.reshape(6, 3, HEIGHT, WIDTH))
    disps = [[d.reshape(2, 3, 1, *d.shape[-2:])[:, i] for d in flat] for i in range(3)]
    expected, expected_terms, _ = compute_losses(
        list(images.unbind(1)), disps, pose_net(images.reshape(2, 9, HEIGHT, WIDTH)), K, config.loss
    )
    assert torch.equal(loss, expected)
    assert terms.keys() == expected_terms.keys()
    assert all(torch.equal(terms[name], expected_terms[name]) for name in terms)


@pytest.mark.parametrize("zoom", [1.0, 1.12])
def test_the_learned_camera_replaces_the_datas_through_each_examples_augmentation(
    corridor_root: Path, zoom: float
) -> None:
    # A fresh head predicts the nominal camera. Learning with reference intrinsics K_ref and an
    # example zoomed by `zoom` must give the losses of the nominal camera zoomed likewise (with
    # metric motions: focal-relative ones are read with each example's camera, the next test).
    config = tiny_config(corridor_root, "train.precision=fp32", "loss.icp_weight=0.1")
    learning = dataclasses.replace(
        config, model=dataclasses.replace(config.model, learn_intrinsics=True, focal_relative_motion=False))
    images, K_ref = _batch()
    K_example = K_ref.clone()
    K_example[1] = scale_intrinsics(K_ref[1], zoom, zoom)
    nominal = intrinsics_from_hfov(WIDTH, HEIGHT, UNKNOWN_CAMERA_HFOV_DEG)
    torch.manual_seed(0)
    depth_net, pose_net = build_models(learning.model)
    loss, terms, _, _ = forward_losses(depth_net, pose_net, images, K_example, learning, "fp32", K_reference=K_ref[0])
    torch.manual_seed(0)
    depth_net_off, pose_net_off = build_models(config.model)
    K_nominal = torch.stack([nominal, scale_intrinsics(nominal, zoom, zoom)])
    expected, _, _, _ = forward_losses(depth_net_off, pose_net_off, images, K_nominal, config, "fp32")
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    assert float(terms["intrinsics/fx"]) == pytest.approx(float(nominal[0, 0]), rel=1e-6)
    assert float(terms["intrinsics/cy"]) == pytest.approx(float(nominal[1, 2]), rel=1e-6)
    # The data's own focal length plays no part, only the augmentation K_ref -> K_example.
    K_other = K_ref.clone()
    K_other[:, 0, 0] *= 1.3
    K_other[:, 1, 1] *= 1.3
    K_other_example = K_other.clone()
    K_other_example[1] = scale_intrinsics(K_other[1], zoom, zoom)
    torch.manual_seed(0)
    depth_net_2, pose_net_2 = build_models(learning.model)
    loss_other, _, _, _ = forward_losses(
        depth_net_2, pose_net_2, images, K_other_example, learning, "fp32", K_reference=K_other[0]
    )
    torch.testing.assert_close(loss_other, loss, rtol=1e-5, atol=1e-6)
    loss.backward()
    assert float(pose_net.intrinsics.camera.grad[0].abs()) > 0  # the (square) focal length learns


def test_focal_relative_motions_are_read_with_each_examples_zoomed_camera(corridor_root: Path, monkeypatch) -> None:
    # The network saw example 1 zoomed by 1.12: its raw output stands for pixels of that zoomed
    # image, so the losses get it read with that example's camera (sideways parts / 1.12 for a
    # fresh camera, whose raw and metric outputs agree), example 0 as it is.
    import vid2depth.training.trainer as trainer

    config = tiny_config(corridor_root, "train.precision=fp32", "model.learn_intrinsics=true")
    images, K_ref = _batch()
    K_example = K_ref.clone()
    K_example[1] = scale_intrinsics(K_ref[1], 1.12, 1.12)
    passed = {}

    def capture(images, disps, egomotion, K, loss_config, icp_egomotion=None):
        passed.update(egomotion=egomotion, icp_egomotion=icp_egomotion, K=K)
        return compute_losses(images, disps, egomotion, K, loss_config, icp_egomotion)

    monkeypatch.setattr(trainer, "compute_losses", capture)
    torch.manual_seed(0)
    depth_net, pose_net = build_models(config.model)
    forward_losses(depth_net, pose_net, images, K_example, config, "fp32", K_reference=K_ref[0])
    with torch.no_grad():
        raw = pose_net(images.reshape(2, 9, HEIGHT, WIDTH))  # a fresh camera: the raw output
    expected = focal_relative(raw, passed["K"], start_focal(WIDTH))
    torch.testing.assert_close(passed["egomotion"].detach(), expected)
    torch.testing.assert_close(expected[0], raw[0])
    torch.testing.assert_close(expected[1, :, [0, 4]], raw[1, :, [0, 4]] / 1.12)
    torch.testing.assert_close(expected[1, :, [2, 5]], raw[1, :, [2, 5]])
    torch.testing.assert_close(passed["icp_egomotion"].detach(), expected)


def test_focal_relative_motion_moves_the_image_alike_whatever_the_focal_length() -> None:
    # focal_relative: tx, ry scale by f0 / fx, ty, rx by f0 / fy, tz and rz are kept; the identity
    # at the head's start. A sideways step's pixel motion f tx / Z is then f0 tx_network / Z for
    # any focal length.
    f0 = start_focal(WIDTH)
    motion = torch.tensor([[[0.1, 0.2, 0.3, 0.04, 0.05, 0.06]]])
    K = intrinsics_from_hfov(WIDTH, HEIGHT, UNKNOWN_CAMERA_HFOV_DEG)[None]
    torch.testing.assert_close(focal_relative(motion, K, f0), motion)
    K2 = K.clone()
    K2[0, 0, 0], K2[0, 1, 1] = 2 * f0, 4 * f0
    got = focal_relative(motion, K2, f0)
    torch.testing.assert_close(got, torch.tensor([[[0.05, 0.05, 0.3, 0.01, 0.025, 0.06]]]))
    depth = 5.0
    assert float(K2[0, 0, 0] * got[0, 0, 0] / depth) == pytest.approx(float(f0 * motion[0, 0, 0] / depth))


def test_a_global_camera_is_one_learned_camera_for_every_example(corridor_root: Path) -> None:
    # model.intrinsics_head="global": no weights on the features, so every example gets the same
    # camera, the 60 degree start when fresh; the loss's gradient reaches the camera's vector.
    config = tiny_config(corridor_root, "train.precision=fp32", "model.learn_intrinsics=true",
                         "model.intrinsics_head=global")
    depth_net, pose_net = build_models(config.model)
    assert pose_net.intrinsics.linear is None
    images, K = _batch()
    _, predicted = pose_net(images.reshape(2, 9, HEIGHT, WIDTH), with_intrinsics=True)
    torch.testing.assert_close(predicted, intrinsics_from_hfov(WIDTH, HEIGHT, UNKNOWN_CAMERA_HFOV_DEG).expand(2, 3, 3))
    loss, _, _, _ = forward_losses(depth_net, pose_net, images, K, config, "fp32", K_reference=K[0])
    loss.backward()
    assert float(pose_net.intrinsics.camera.grad[:2].abs().sum()) > 0
    with pytest.raises(ValueError, match="intrinsics_head"):
        tiny_config(corridor_root, "model.learn_intrinsics=true", "model.intrinsics_head=table")


@pytest.mark.parametrize("head", ["features", "global"])
def test_square_pixels_learn_one_focal_length(corridor_root: Path, head: str) -> None:
    config = tiny_config(corridor_root, "train.precision=fp32", "model.learn_intrinsics=true",
                         f"model.intrinsics_head={head}", "model.square_pixels=true")
    torch.manual_seed(0)
    _, pose_net = build_models(config.model)
    for parameter in pose_net.intrinsics.parameters():
        torch.nn.init.normal_(parameter, std=1.0)  # off the start, fx != fy were they free
    images, _ = _batch()
    with torch.no_grad():
        _, K = pose_net(images.reshape(2, 9, HEIGHT, WIDTH), with_intrinsics=True)
    torch.testing.assert_close(K[:, 1, 1], K[:, 0, 0])
    assert float((K[:, 0, 0] - start_focal(WIDTH)).abs().min()) > 1e-3


def test_learned_intrinsics_default_to_one_square_camera_and_focal_relative_motions(corridor_root: Path) -> None:
    learning = tiny_config(corridor_root, "model.learn_intrinsics=true")
    assert learning.model.motion_is_focal_relative
    _, pose_net = build_models(learning.model)
    assert pose_net.focal_relative_motion
    assert pose_net.intrinsics.linear is None and pose_net.intrinsics.square_pixels
    # Gordon et al.'s way, one set of overrides away: the camera from the bottleneck, fx and fy
    # apart, metric motions.
    gordon = tiny_config(corridor_root, "model.learn_intrinsics=true", "model.intrinsics_head=features",
                         "model.focal_relative_motion=false", "model.square_pixels=false")
    assert not gordon.model.motion_is_focal_relative
    _, pose_net = build_models(gordon.model)
    assert not pose_net.focal_relative_motion
    assert pose_net.intrinsics.linear is not None and not pose_net.intrinsics.square_pixels


def test_the_camera_options_do_nothing_without_learned_intrinsics(corridor_root: Path) -> None:
    for settings in ((), ("model.focal_relative_motion=true", "model.square_pixels=true")):
        config = tiny_config(corridor_root, *settings)
        assert not config.model.motion_is_focal_relative
        _, pose_net = build_models(config.model)
        assert pose_net.intrinsics is None and not pose_net.focal_relative_motion


def test_focal_relative_motion_reaches_the_focal_length_but_not_through_the_3d_loss(corridor_root: Path) -> None:
    # The pose network's motions carry the learned focal length: the photometric terms' gradient
    # reaches the head through the warp's K and the motions' scale; the 3D loss's through neither.
    config = tiny_config(corridor_root, "train.precision=fp32", "model.learn_intrinsics=true",
                         "model.focal_relative_motion=true", "model.intrinsics_head=features")
    images, K = _batch()
    icp_only = dataclasses.replace(config.loss, reconstruction_weight=0.0, ssim_weight=0.0, smoothness_weight=0.0,
                                   icp_weight=0.1)
    for loss_config, reaches in ((icp_only, False), (dataclasses.replace(config.loss, icp_weight=0.0), True)):
        torch.manual_seed(0)
        depth_net, pose_net = build_models(config.model)
        torch.nn.init.normal_(pose_net.intrinsics.linear.weight, std=1.0)  # off the start: the scale is not 1
        loss, terms, _, _ = forward_losses(depth_net, pose_net, images, K, config, "fp32", loss_config, K_reference=K[0])
        loss.backward()
        focal_grad = float(pose_net.intrinsics.linear.weight.grad[:2].abs().sum())
        assert (focal_grad > 1e-6) == reaches, (loss_config, focal_grad)
        assert float(pose_net.pred.weight.grad.abs().sum()) > 0  # the motions learn from either
        assert float(terms["intrinsics/fx"]) != pytest.approx(start_focal(WIDTH), rel=1e-3)


def test_rotation_consistency_with_focal_relative_motion_reads_the_turns_with_the_datas_camera(
    corridor_root: Path,
) -> None:
    # The extra stacks' motions are raw (image motion in units of f0) and the term reads them with
    # the data's K, the camera the turns were rendered with, whatever the learned camera; the
    # learned camera gets no gradient from it. Expected: the same network's raw motions (a metric
    # network built alike has the same weights) through focal_relative with the data's K.
    settings = ["train.precision=fp32", "loss.rotation_consistency_weight=1.0", "loss.rotation_consistency_angle=0.02"]
    metric = tiny_config(corridor_root, *settings)
    learning = tiny_config(corridor_root, *settings, "model.learn_intrinsics=true", "model.focal_relative_motion=true",
                           "model.intrinsics_head=features")
    only = dataclasses.replace(learning.loss, reconstruction_weight=0.0, ssim_weight=0.0, smoothness_weight=0.0,
                               icp_weight=0.0)
    images, _ = _batch()
    K_data = intrinsics_from_hfov(WIDTH, HEIGHT, UNKNOWN_CAMERA_HFOV_DEG).expand(2, 3, 3).clone()
    K_data[:, 0, 0] *= 1.25
    K_data[:, 1, 1] *= 1.25
    torch.manual_seed(0)
    depth_net, pose_net = build_models(learning.model)
    torch.nn.init.normal_(pose_net.intrinsics.linear.weight, std=1.0)  # the learned camera off its start
    torch.manual_seed(1)
    loss, terms, _, _ = forward_losses(depth_net, pose_net, images, K_data, learning, "fp32", only,
                                       K_reference=K_data[0], rotation_consistency=True)
    loss.backward()
    assert float(terms["intrinsics/fx"]) != pytest.approx(float(K_data[0, 0, 0]), rel=1e-3)
    head = pose_net.intrinsics.linear.weight.grad
    assert head is None or float(head.abs().sum()) == 0
    assert float(pose_net.pred.weight.grad.abs().sum()) > 0

    torch.manual_seed(0)
    depth_net, raw_net = build_models(metric.model)
    torch.manual_seed(1)
    depth_net(images.reshape(6, 3, HEIGHT, WIDTH))  # draws no random numbers; as forward_losses
    original, turned, angles = turned_snippets(images, K_data, 0.02)
    raw = raw_net(torch.cat([original, turned]))
    read = focal_relative(raw, K_data.repeat(2, 1, 1), start_focal(WIDTH))
    expected = rotation_consistency_loss(*read.chunk(2), angles, POSE_OUTPUT_SCALE)
    torch.testing.assert_close(terms["rotation_consistency"], expected.detach())
    unread = rotation_consistency_loss(*raw.detach().chunk(2), angles, POSE_OUTPUT_SCALE)
    assert abs(float(unread) - float(expected.detach())) > 1e-3 * float(expected.detach())  # the reading matters


def test_learning_needs_the_reference_intrinsics(corridor_root: Path) -> None:
    config = tiny_config(corridor_root, "model.learn_intrinsics=true")
    depth_net, pose_net = build_models(config.model)
    with pytest.raises(ValueError, match="K_reference"):
        forward_losses(depth_net, pose_net, *_batch(), config, "fp32")


def test_a_run_reports_its_learned_camera(corridor_root: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    run = tmp_path / "run"
    result = train(tiny_config(corridor_root, "model.learn_intrinsics=true", "train.max_steps=4"), run)
    record = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    learned = record["intrinsics"]
    assert set(learned) == {"fx", "fy", "cx", "cy", "hfov_deg", "vfov_deg"}
    assert record["val"]["intrinsics/fx"] == learned["fx"] and "loss/intrinsics/fx" not in record["val"]
    assert learned["hfov_deg"] == pytest.approx(float(np.degrees(2 * np.arctan(WIDTH / 2 / learned["fx"]))))
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert all("intrinsics/fx" in line for line in log)
    state = load_checkpoint(result.last_checkpoint)
    K = np.array(state["learned_intrinsics"])
    np.testing.assert_allclose(K, [[learned["fx"], 0, learned["cx"]], [0, learned["fy"], learned["cy"]], [0, 0, 1]])
    assert checkpoint_intrinsics(state)[1] == "learned"
    np.testing.assert_array_equal(checkpoint_intrinsics(state)[0], K)

    # `vid2depth intrinsics`: the same K at the training size, the exact pixel-centre rule at another.
    capsys.readouterr()  # what training printed
    assert main(["intrinsics", "--checkpoint", str(result.last_checkpoint), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["source"] == "learned" and (printed["height"], printed["width"]) == (HEIGHT, WIDTH)
    np.testing.assert_allclose(printed["K"], K)
    assert printed["hfov_deg"] == pytest.approx(learned["hfov_deg"], rel=1e-6)
    assert main(["intrinsics", "--checkpoint", str(result.last_checkpoint), "--size", "720x1280", "--json"]) == 0
    big = json.loads(capsys.readouterr().out)
    expected = scale_intrinsics(torch.from_numpy(K), 1280 / WIDTH, 720 / HEIGHT)
    np.testing.assert_allclose(big["K"], expected.numpy())
    assert main(["intrinsics", "--checkpoint", str(result.last_checkpoint)]) == 0
    text = capsys.readouterr().out
    assert "learned intrinsics" in text and f"{learned['hfov_deg']:.2f} degrees horizontal" in text

    # `infer` builds point clouds with the learned camera when the user gives none.
    passed = {}

    def capture(*args, **kwargs):
        passed.update(kwargs)
        raise ValueError("captured")  # the arguments are all this test needs

    monkeypatch.setattr(infer_module, "infer_to_files", capture)  # `vid2depth infer` imports it when it runs
    image = tmp_path / "frame.png"
    Image.fromarray(np.zeros((HEIGHT, WIDTH, 3), np.uint8)).save(image)
    assert main(["infer", str(image), "--checkpoint", str(result.last_checkpoint), "--out", str(tmp_path / "i"),
                 "--ply-frame", "0"]) == 2
    np.testing.assert_array_equal(passed["train_intrinsics"], K)


def test_intrinsics_of_a_checkpoint_that_did_not_learn(corridor_root: Path, tmp_path: Path, capsys) -> None:
    result = train(tiny_config(corridor_root, "train.max_steps=1"), tmp_path / "run")
    state = load_checkpoint(result.last_checkpoint)
    assert "learned_intrinsics" not in state
    capsys.readouterr()  # what training printed
    assert main(["intrinsics", "--checkpoint", str(result.last_checkpoint), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["source"] == "training data"
    np.testing.assert_allclose(printed["K"], corridor_intrinsics(HEIGHT, WIDTH), rtol=1e-6)
    assert main(["intrinsics", "--checkpoint", str(tmp_path / "missing.pt")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def _rotating_world(hfov_deg: float, size: int = 64) -> tuple[list[torch.Tensor], list[list[torch.Tensor]], int]:
    """Four 3-frame snippets of the park seen by a camera that turns 4 degrees a frame (yaw and
    pitch, in four different patterns) while stepping 0.3 m forward, rendered with the exact
    intrinsics of `hfov_deg`: the frames `(B, 3, H, W)` per frame index and the true
    disparities per frame and scale (sky at 300 m)."""
    K = intrinsics_from_hfov(size, size, hfov_deg).double().numpy()
    scene = make_scene("park", np.random.default_rng(0), 20.0)
    renderer = Renderer(size, size, K)
    turns = np.deg2rad(4.0)
    yaw = turns * np.array([[0, 1, 2], [0, -1, -2], [0, 1, 0], [0, 0.5, -0.5]])
    pitch = turns * np.array([[0, 0.5, 1], [0, -0.7, 0.3], [0, -1, -2], [0, 1, 1.5]])
    frames, disps = [[] for _ in range(3)], [[] for _ in range(3)]
    for b in range(len(yaw)):
        T = np.tile(np.eye(4), (3, 1, 1))
        T[:, :3, :3] = rotation_ry_rx_rz(yaw[b], pitch[b] - np.deg2rad(3.0), np.zeros(3))
        T[:, 1, 3], T[:, 2, 3] = -1.4, 2.0 + 2.0 * b + 0.3 * np.arange(3)
        for k in range(3):
            image, depth = renderer.render(scene, T[k])
            frames[k].append(torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float())
            disps[k].append(1 / torch.from_numpy(np.where(depth > 0, depth, 300.0)).float()[None])
    pyramid = []
    for k in range(3):
        disp = torch.stack(disps[k])  # (B, 1, H, W)
        pyramid.append([disp, torch.nn.functional.interpolate(disp, scale_factor=0.5, mode="area")])
    return [torch.stack(f) for f in frames], pyramid, len(yaw)


def test_the_photometric_loss_recovers_a_known_focal_length_from_rotation() -> None:
    # The head, batch-averaged as training does, and free motions learn from the photometric loss
    # with the true depth, starting at the nominal 60 degrees: 28 % short of the truth's focal
    # length (45 degrees). Rotation alone determines it (a wrong focal and a scaled translation
    # warp alike); benchmarks/learned_intrinsics.py measures the whole system learning it.
    size, hfov = 64, 45.0
    images, disps, batch = _rotating_world(hfov, size)
    truth = float(intrinsics_from_hfov(size, size, hfov)[0, 0])
    torch.manual_seed(0)
    head = IntrinsicsHead(4)
    features = torch.zeros(batch, 4, 1, 1)  # the bottleneck does not matter here, only the head's mapping
    egomotion = torch.zeros(batch, 2, 6, requires_grad=True)
    config = LossConfig(num_scales=2, icp_weight=0.0, smoothness_weight=0.0, use_ssim=False)
    optimizer = torch.optim.Adam([{"params": [egomotion], "lr": 0.01}, {"params": head.parameters(), "lr": 4.0}])
    for step in range(300):
        K = head(features, size, size).mean(dim=0)  # (3, 3)
        if step == 0:
            assert abs(float(K[0, 0]) / truth - 1) > 0.25
        loss, _, _ = compute_losses(images, disps, egomotion, K.expand(batch, 3, 3), config)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    # The fit after 300 steps, relative error of fx / fy, for worlds of 40, 42.5, 45 (this one),
    # 47.5 and 50 degrees (AMD EPYC Zen 3, AVX2; the head starts at zero, so only the world varies):
    # -0.049/-0.101, +0.020/+0.010, +0.001/-0.007, -0.016/-0.056, -0.028/-0.014, from starts 19-37 %
    # short. fy is the weaker (the frames' rows carry less of the rotation's flow than its columns);
    # the bounds sit 1.6x and 1.5x above the worst world's errors.
    assert float(K[0, 0]) == pytest.approx(truth, rel=0.08)
    assert float(K[1, 1]) == pytest.approx(truth, rel=0.15)


def test_with_refined_motions_the_camera_learns_from_the_refined_motions_alone(corridor_root: Path, monkeypatch) -> None:
    # With `loss.refine_motion` the losses warp with the refined motions. The learned camera's
    # gradient must then be the loss's at those motions, whatever the network predicted, and the
    # distance that pulls the network towards them must not reach the camera (through the
    # focal-relative scale a longer focal length would shrink every turn the network got wrong).
    # The refinement is replaced by fixed motions; two ego-motion networks that share the camera
    # but predict different motions give the camera the same gradient.
    config = tiny_config(corridor_root, "train.precision=fp32", "model.learn_intrinsics=true", "loss.refine_motion=2")
    assert config.model.motion_is_focal_relative and config.model.intrinsics_head == "global"
    images, K = _batch()
    fixed = torch.tensor([[0.01, -0.02, 0.3, 0.004, -0.008, 0.002], [0.0, 0.01, 0.25, -0.003, 0.006, 0.0]])
    monkeypatch.setattr("vid2depth.training.trainer.refined_motions", lambda *args: fixed.expand(2, 2, 6).clone())
    gradients = {}
    for weight in (0.0, 1.0):
        for seed in (0, 1):
            torch.manual_seed(0)
            depth_net, pose_net = build_models(config.model)
            with torch.no_grad():
                pose_net.intrinsics.camera.copy_(torch.tensor([0.2, 0.0, 0.05, -0.03]))  # off the start
            torch.manual_seed(seed)
            torch.nn.init.normal_(pose_net.pred.weight, std=0.05)  # another prediction
            loss_config = dataclasses.replace(config.loss, refine_motion_weight=weight, icp_weight=0.0)
            loss, terms, _, _ = forward_losses(depth_net, pose_net, images, K, config, "fp32", loss_config, K_reference=K[0])
            loss.backward()
            assert float(terms["motion_refinement"]) > 0.01
            assert float(pose_net.pred.weight.grad.abs().sum()) > 0  # the network learns from both
            gradients[weight, seed] = pose_net.intrinsics.camera.grad.clone()
    assert float(gradients[0.0, 0][0].abs()) > 1e-5  # the photometric terms reach the focal length
    for key, gradient in gradients.items():
        torch.testing.assert_close(gradient, gradients[0.0, 0], rtol=1e-4, atol=1e-7, msg=str(key))
