"""The page in a real browser: headless Chromium (the system's ``chromium``, driven by playwright) uploads a
prompt image and a second view of it (the more-views gallery, both preprocessed views shown), clicks Generate
and the viewer shows the model made from both; a corrupt upload then shows one line naming the file and clears
the viewer. Every request that does not go to the
loopback server is refused and recorded: the page must work without the internet.

Set ``TRELLIS2_DEMO_SCREENSHOT=docs/images/demo.png`` to keep the screenshot (the README's picture).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from demo_harness import FAST_STEPS, HOST, demo_process
from trellis2.pipelines.tiny import make_tiny_pipeline

pytest.importorskip("gradio")
playwright_api = pytest.importorskip("playwright.sync_api")

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--ignore-gpu-blocklist", "--disable-background-networking", "--no-first-run"]
CLEAR_RGB = np.array([0.92, 0.92, 0.92]) * 255  # the viewer's clear colour (trellis2/app/ui.py)
GENERATE_TIMEOUT_S = 600
RENDER_TIMEOUT_S = 240


@pytest.fixture(scope="module")
def prompt_image(shared_dir) -> Path:
    path = shared_dir / "assets" / "images" / "prompt_a.webp"
    if not path.is_file():
        pytest.skip(f"prompt image not found at {path}")
    return path


@pytest.fixture(scope="module")
def second_view(prompt_image, tmp_path_factory) -> Path:
    """The prompt seen from its other side (mirrored): a second view of the same object."""
    path = tmp_path_factory.mktemp("views") / "prompt_a_back.png"
    Image.open(prompt_image).transpose(Image.Transpose.FLIP_LEFT_RIGHT).save(path)
    return path


@pytest.fixture(scope="module")
def chromium() -> Path:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not found (apt-get install chromium)")
    return CHROMIUM


@pytest.fixture(scope="module")
def solid_pipeline_dir(tmp_path_factory) -> Path:
    # more of each subdivision kept than the test default, so the random shapes are visible blobs, not dust
    return make_tiny_pipeline(tmp_path_factory.mktemp("demo_pipeline_solid"), seed=0, steps=FAST_STEPS,
                              subdivision_keep=0.9)


def _model_fraction(png: bytes) -> float:
    """The share of viewer pixels that are not the clear colour, once the viewer has drawn its scene (its
    commonest colour is the clear colour); 0 before that (a blank or not yet drawn canvas)."""
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int64).reshape(-1, 3)
    colours, counts = np.unique(rgb, axis=0, return_counts=True)
    if np.abs(colours[counts.argmax()] - CLEAR_RGB).max() > 3:
        return 0.0
    return float((np.abs(rgb - CLEAR_RGB).sum(-1) > 40).mean())


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_upload_generate_and_see_the_model(solid_pipeline_dir, prompt_image, second_view, chromium, tmp_path):
    refused: list[str] = []

    def only_loopback(route):
        url = route.request.url
        if url.startswith((f"http://{HOST}:", "data:", "blob:")):
            route.continue_()
        else:
            refused.append(url)
            route.abort()

    with demo_process(solid_pipeline_dir, tmp_path, "--texture-size", "512",
                                                "--decimation-target", "100000") as demo, \
            playwright_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(chromium), headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.route("**/*", only_loopback)
            page.goto(demo.url, wait_until="load", timeout=120_000)
            page.locator("#input-image input[type=file]").set_input_files(str(prompt_image))
            page.wait_for_selector("#preprocessed img", timeout=120_000)  # the preprocessed preview
            page.get_by_text("More views of the same object (optional)").first.click()
            page.locator("#more-views input[type=file]").set_input_files(str(second_view))
            # the second view uploaded, then preprocessed (an image served by the demo, not the empty gallery's icon)
            page.wait_for_selector("#more-views img[src*='/file=']", timeout=120_000)
            page.wait_for_selector("#preprocessed-views img[src*='/file=']", timeout=120_000)
            page.get_by_label("multidiffusion", exact=True).check()
            page.get_by_label("512", exact=True).check()
            page.click("#generate")
            page.wait_for_selector("#download:not([disabled])", timeout=GENERATE_TIMEOUT_S * 1000)
            info_path = next(demo.sessions_dir.rglob("trellis2_*.json"))
            info = json.loads(info_path.read_text())
            canvas = page.locator("#viewer canvas")
            canvas.wait_for(timeout=60_000)
            deadline, fraction = time.monotonic() + RENDER_TIMEOUT_S, 0.0
            while time.monotonic() < deadline:
                fraction = _model_fraction(canvas.screenshot())
                if 0.01 < fraction < 0.9:
                    break
                time.sleep(1.0)
            time.sleep(2.0)  # let the viewer settle before the picture
            shot = tmp_path / "demo.png"
            page.screenshot(path=str(shot), full_page=True)
            # a file that is not an image: one line naming it, and the earlier model leaves the viewer
            broken = tmp_path / "broken.png"
            broken.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
            clear = page.locator("#input-image").get_by_label("Clear")
            if clear.count():
                clear.first.click()
            page.locator("#input-image input[type=file]").set_input_files(str(broken))
            page.get_by_text("broken.png: not a readable image").first.wait_for(timeout=60_000)
            page.wait_for_selector("#download[disabled]", timeout=60_000)
            page.locator("#viewer canvas").wait_for(state="detached", timeout=60_000)
        finally:
            browser.close()
    print(f"demo answered after {demo.start_s:.1f} s; model covers {fraction:.1%} of the viewer")
    assert not refused, f"the page tried to reach the internet: {refused}"
    assert info["views"] == 2 and set(info["multi_image"].values()) == {"multidiffusion"}, info
    assert 0.01 < fraction < 0.9, f"the viewer shows no model ({fraction:.2%} of its pixels differ from the clear colour)"
    keep = os.environ.get("TRELLIS2_DEMO_SCREENSHOT")
    if keep:
        Path(keep).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, keep)
