"""The demo's report: a metrics table, pictures, and one HTML page that shows them all."""

from __future__ import annotations

import html
import json
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vid2depth.eval.metrics import METRIC_NAMES  # noqa: E402

COLUMN_TITLES = {
    "abs_rel": "Abs Rel",
    "sq_rel": "Sq Rel",
    "rmse": "RMSE",
    "rmse_log": "RMSE log",
    "a1": "δ<1.25",
    "a2": "δ<1.25²",
    "a3": "δ<1.25³",
}
LOWER_IS_BETTER = ("abs_rel", "sq_rel", "rmse", "rmse_log")


def metrics_markdown(rows: Sequence[dict], label_columns: Sequence[str] = ("Method", "Cap")) -> str:
    """A table in the paper's layout. Each row: the label columns, then the seven metrics."""
    header = list(label_columns) + [COLUMN_TITLES[m] for m in METRIC_NAMES]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [str(row[c]) for c in label_columns] + [f"{row[m]:.3f}" for m in METRIC_NAMES]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plot_training_curves(run_dir: Path, path: Path) -> Path:
    """Training loss per step and validation depth error per evaluation, from the run's logs."""
    steps = _read_jsonl(Path(run_dir) / "train_log.jsonl")
    evals = _read_jsonl(Path(run_dir) / "metrics.jsonl")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    if steps:
        x = [s["step"] for s in steps]
        for key in ("total", "reconstruction", "ssim", "smoothness", "icp"):
            y = [s[key] for s in steps if key in s]
            if len(y) == len(x) and any(v for v in y):
                axes[0].plot(x, y, label=key, linewidth=1)
        axes[0].set_yscale("log")
        axes[0].legend(fontsize=8)
    axes[0].set_xlabel("step")
    axes[0].set_title("training loss")
    # metrics.jsonl: {"step": ..., "val": {"abs_rel": ..., "loss": ...}} per validation.
    points = [(e["step"], e["val"]["abs_rel"]) for e in evals if "abs_rel" in e.get("val", {})]
    if points:
        axes[1].plot(*zip(*points), marker="o", label="validation Abs Rel (median-scaled)")
        axes[1].legend(fontsize=8)
    axes[1].set_xlabel("step")
    axes[1].set_title("validation depth error (vs ground truth)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def depth_grid(
    images: np.ndarray, predictions: np.ndarray, ground_truth: np.ndarray, path: Path, max_depth: float = 80.0
) -> Path:
    """Rows of input / predicted depth (median-scaled) / ground-truth depth / |error| / gt.

    Args:
        images: `(K, H, W, 3)` uint8; predictions, ground_truth: `(K, H, W)` metres (gt 0 = invalid).
    """
    count = len(images)
    fig, axes = plt.subplots(count, 4, figsize=(14, 1.35 * count + 0.6), squeeze=False)
    titles = ("input", "predicted depth (median-scaled)", "ground-truth depth", "|error| / gt (0 to 0.5)")
    for k in range(count):
        gt = ground_truth[k]
        valid = (gt > 1e-3) & (gt < max_depth)
        pred = predictions[k] * (np.median(gt[valid]) / np.median(predictions[k][valid]) if valid.any() else 1.0)
        vmax = np.percentile(gt[valid], 95) if valid.any() else max_depth
        inv = dict(cmap="magma_r", vmin=0, vmax=vmax)
        error = np.where(valid, np.abs(pred - gt) / np.maximum(gt, 1e-3), np.nan)
        panels = (images[k], np.clip(pred, 0, max_depth), np.where(valid, gt, np.nan), error)
        for col, panel in enumerate(panels):
            ax = axes[k, col]
            if col == 0:
                ax.imshow(panel)
            elif col == 3:
                ax.imshow(panel, cmap="inferno", vmin=0, vmax=0.5)
            else:
                ax.imshow(panel, **inv)
            ax.set_xticks([])
            ax.set_yticks([])
            if k == 0:
                ax.set_title(titles[col], fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def write_html(report_dir: Path, title: str, intro: str, tables: Sequence[tuple[str, str]], images: Sequence[tuple[str, str]]) -> Path:
    """One self-contained page: tables as preformatted Markdown, images by relative path."""
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>{html.escape(title)}</title>",
        "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}"
        "img{max-width:100%;border:1px solid #ddd}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f"<p>{html.escape(intro)}</p>",
    ]
    for heading, markdown in tables:
        parts.append(f"<h2>{html.escape(heading)}</h2>")
        parts.append(_markdown_table_to_html(markdown))
    for heading, relative in images:
        parts.append(f"<h2>{html.escape(heading)}</h2><img src='{html.escape(relative)}' alt='{html.escape(heading)}'>")
    parts.append("</body></html>")
    path = Path(report_dir) / "index.html"
    path.write_text("\n".join(parts))
    return path


def _markdown_table_to_html(markdown: str) -> str:
    rows = [line.strip().strip("|").split("|") for line in markdown.strip().splitlines() if line.strip()]
    if len(rows) < 2:
        return f"<pre>{html.escape(markdown)}</pre>"
    head, body = rows[0], rows[2:]
    out = ["<table><tr>" + "".join(f"<th>{html.escape(c.strip())}</th>" for c in head) + "</tr>"]
    for row in body:
        out.append("<tr>" + "".join(f"<td>{html.escape(c.strip())}</td>" for c in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)
