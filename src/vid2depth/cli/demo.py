"""`vid2depth demo`: synthetic data, training, evaluation against ground truth, a report."""

from __future__ import annotations

import argparse
from pathlib import Path

from vid2depth.cli import add_precision_flag


def register(subparsers) -> None:
    from vid2depth.demo.settings import DemoSettings, add_world_arguments

    defaults = DemoSettings()
    parser = subparsers.add_parser(
        "demo",
        help="train and evaluate on the embedded synthetic world, write an HTML report",
        description="Render a synthetic street dataset, train depth and ego-motion with every loss for a "
        "fixed number of steps, evaluate against the exact ground truth of held-out scenes, and write a report.",
    )
    parser.add_argument("--out", "--output", dest="out", type=Path, default=Path("demo_out"),
                        help="output folder (default: demo_out)")
    parser.add_argument("--steps", "--max-steps", dest="steps", type=int, default=None, metavar="N",
                        help=f"training steps per model, the same figures on any machine's speed and load; 0: the "
                        f"time budget alone (default: {defaults.max_steps}, about {defaults.expected_minutes():.0f} "
                        f"minutes in all on 2 CPU cores in fp32)")
    parser.add_argument("--budget", type=float, default=None, metavar="SECONDS",
                        help=f"time cap of each model's training in seconds; a model it stops before its steps is "
                        f"named in the report (default: {defaults.train_budget_s:.0f})")
    add_world_arguments(parser)
    parser.add_argument("--lr", type=float, default=None, help="Adam learning rate (default: 1e-3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the world, the weights and the data order (default: 0)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default: auto)")
    add_precision_flag(parser)
    parser.add_argument("--workers", type=int, default=2, help="processes rendering scenes (default: 2)")
    parser.add_argument("--moving-objects", type=int, default=0, metavar="N",
                        help="moving vehicles per street scene; the report scores moving and static pixels "
                        "apart, and --ablation then compares monodepth2's robust losses (default: 0)")
    parser.add_argument("--learn-intrinsics", action="store_true",
                        help="learn the camera's intrinsics with the networks instead of using the world's exact "
                        "ones (default: off, the paper's)")
    parser.add_argument("--motion-model", choices=("vehicle", "free"), default=defaults.motion_model,
                        help="ego-motion recipe of the street-trained models: vehicle, motions along a car's arcs "
                        "with the rotation read from the image's affine motion (docs/findings.md), or free, "
                        "the paper's network and losses (default: vehicle; --cross-domain and --finetune use free)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--ablation", action="store_true",
                      help="also train the paper's ablations (no ICP, no SSIM, no masks): four models")
    mode.add_argument("--cross-domain", action="store_true",
                      help="train on the hand-held park world, test on the street world")
    mode.add_argument("--finetune", action="store_true",
                      help="the paper's CS+K protocol: pre-train on the park world, fine-tune on the street world, "
                      "against street-only training for both budgets and for the fine-tuning budget: four models")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vid2depth.demo.pipeline import run_demo
    from vid2depth.demo.settings import DemoSettings, world_settings
    from vid2depth.fileio import check_writable

    check_writable(args.out, "--out")
    defaults = DemoSettings()
    settings = DemoSettings(
        out=args.out,
        train_budget_s=args.budget if args.budget is not None else defaults.train_budget_s,
        max_steps=defaults.max_steps if args.steps is None else (args.steps or None),
        **world_settings(args),
        lr=args.lr if args.lr is not None else defaults.lr,
        seed=args.seed,
        device=args.device,
        precision=args.precision,
        ablation=args.ablation,
        cross_domain=args.cross_domain,
        finetune=args.finetune,
        workers=args.workers,
        moving_objects=args.moving_objects,
        learn_intrinsics=args.learn_intrinsics,
        motion_model=args.motion_model,
    )
    run_demo(settings)
    return 0
