"""The demo's report page in a real browser (headless Chromium): every picture loads, no link is broken."""

from __future__ import annotations

import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from vid2depth.cli import main

TINY = ["--budget", "2", "--scenes", "1", "--frames", "8", "--height", "32", "--width", "96",
        "--width-mult", "0.125", "--workers", "1", "--device", "cpu"]  # fmt: skip
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# Run after the page's load event; writes each picture's state into the DOM that --dump-dom prints.
IMAGE_CHECK = """<script>window.addEventListener('load', () => {
  const out = document.createElement('pre'); out.id = 'image-check';
  out.textContent = [...document.images].map(i => i.getAttribute('src') + '=' + (i.complete && i.naturalWidth > 0)).join('\\n');
  document.body.appendChild(out);
});</script>"""


class _References(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []
        self.image_states: list[str] = []
        self._in_check = False

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag in ("a", "link") and attrs.get("href"):
            self.links.append(attrs["href"])
        if tag == "img" and attrs.get("src"):
            self.links.append(attrs["src"])
        self._in_check = tag == "pre" and attrs.get("id") == "image-check"

    def handle_data(self, data):
        if self._in_check:
            self.image_states += [line for line in data.splitlines() if line.strip()]

    def handle_endtag(self, tag):
        self._in_check = False


def _chromium(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile{len(list(tmp_path.glob('profile*')))}"
    profile.mkdir()
    return subprocess.run(["chromium", *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                          capture_output=True, text=True, timeout=120, check=True)


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_report_page_in_headless_chromium(tmp_path):
    if shutil.which("chromium") is None:
        pytest.skip("chromium is not installed: `make install-test` installs Debian's package as root "
                    "(apt-get install chromium), which was not possible on this machine")
    assert main(["demo", "--out", str(tmp_path / "demo"), *TINY]) == 0
    report = tmp_path / "demo" / "report"
    page = report / "index.html"

    shot = tmp_path / "shot.png"
    _chromium(tmp_path, f"--screenshot={shot}", "--window-size=1200,2400", page.as_uri())
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape == (2400, 1200, 3)
    assert pixels.std() > 10  # not a blank or error page

    # A copy of the page beside it (same relative paths) with the check script added.
    probe = report / "_browser_check.html"
    probe.write_text(page.read_text().replace("</body>", IMAGE_CHECK + "</body>"))
    try:
        dom = _chromium(tmp_path, "--dump-dom", probe.as_uri()).stdout
    finally:
        probe.unlink()
    refs = _References()
    refs.feed(dom)
    # The check itself can fail: a page beside it with a picture that is not there.
    control = report / "_control.html"
    control.write_text("<html><body><img src='missing.png'>" + IMAGE_CHECK + "</body></html>")
    try:
        control_refs = _References()
        control_refs.feed(_chromium(tmp_path, "--dump-dom", control.as_uri()).stdout)
    finally:
        control.unlink()
    assert control_refs.image_states == ["missing.png=false"]
    expected = {line.split("=")[0] for line in refs.image_states}
    assert {"depth_grid.png", "training_curves.png", "trajectory.png"} <= expected
    assert all(line.endswith("=true") for line in refs.image_states), refs.image_states
    local = [href for href in refs.links if "://" not in href and not href.startswith(("#", "data:", "mailto:"))]
    broken = [href for href in local if not (report / href.split("#")[0]).is_file()]
    assert not broken and all(not href.startswith("http") for href in refs.links), (broken, refs.links)
