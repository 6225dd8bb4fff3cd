"""The page of ``aiflow view`` in headless Chromium: the scene and the rollouts are drawn, a weight slider changes
the running controller, Pause stops the state.

Needs the ``view`` extra (viser), playwright's Python package and a Chromium binary (Debian's ``chromium``;
``make test`` installs it where it can); skipped with the reason otherwise.
"""

import os
import shutil
import threading
import time

import numpy as np
import pytest

viser = pytest.importorskip("viser", reason="needs the view extra: pip install 'aiflow[view]'")
playwright_api = pytest.importorskip("playwright.sync_api", reason="needs playwright (the view extra)")

from tasks import omni_push  # noqa: E402
from tasks._view import adapters  # noqa: E402
from tasks._view.server import MODE_COLOURS, PLAN_COLOUR, LiveView  # noqa: E402

CHROMIUM = os.environ.get("AIFLOW_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader"]  # fmt: skip

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium binary (apt-get install chromium)")


def _wait_for(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _colour_pixels(png: bytes, colour, tolerance: int = 40) -> int:
    from io import BytesIO

    from PIL import Image

    pixels = np.asarray(Image.open(BytesIO(png)).convert("RGB")).astype(int)
    return int((np.abs(pixels - np.asarray(colour)).max(-1) <= tolerance).sum())


def _serve(module, config, tmp_path):
    """The live view of ``module`` with ``config`` at a quarter of real time, served from a thread until closed."""
    view = LiveView(adapters.for_task(module, config), port=0, speed=0.25, rollouts=16, update_hz=10,
                    save_path=tmp_path / "view.conf")  # fmt: skip
    loop = threading.Thread(target=view.run, daemon=True)
    loop.start()
    yield view
    view.close()
    loop.join(timeout=10)


@pytest.fixture
def live_view(tmp_path):
    # a long horizon draws long rollouts; few samples keep it quick; a slow robot at a quarter of real time does not
    # reach the goal (which ends the trial) before the test is done
    config = omni_push.Config(trials=1, num_samples=32, horizon=20, cases="box_A", max_time_s=120.0, max_speed=0.1)
    yield from _serve(omni_push, config, tmp_path)


def test_the_page_draws_the_run_takes_a_slider_and_pauses(live_view, tmp_path):
    with playwright_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(live_view.url)
            page.wait_for_selector("canvas", timeout=60_000)
            _wait_for(lambda: live_view.frames_drawn > 5 and live_view.adapter.steps > 5, 60, "the first frames")

            # the scene and the rollouts: the robot's status line, the plan's crimson and the rollouts' blue
            page.get_by_text("per control step").first.wait_for(timeout=30_000)
            canvas = page.locator("canvas").first
            time.sleep(1.0)
            # a clip of the page, not the element's screenshot: that one waits for the always-redrawn canvas to be
            # "stable", which a loaded machine may never grant within the timeout
            shot = page.screenshot(clip=canvas.bounding_box(), timeout=60_000)
            assert _colour_pixels(shot, MODE_COLOURS[0][1], 60) > 20, "no rollouts drawn"
            assert _colour_pixels(shot, PLAN_COLOUR, 50) > 10, "no plan drawn"

            # a weight slider changes the running controller
            label = page.locator("label", has_text="w_Op").first
            slider = page.locator(f"[id='{label.get_attribute('for')}'] [role=slider]")
            before = float(live_view.adapter.controller.model.cost.weights["object_to_goal"].detach())
            slider.focus()
            for _ in range(10):
                slider.press("ArrowRight")
            _wait_for(lambda: live_view.adapter.values["w_Op"] > before + 1e-6, 20, "the slider value")
            _wait_for(
                lambda: (
                    float(live_view.adapter.controller.model.cost.weights["object_to_goal"].detach())
                    == pytest.approx(live_view.adapter.values["w_Op"])
                ),
                20,
                "the controller's weight",
            )

            # Pause stops the state (of a trial still running)
            assert not live_view.adapter.finished
            page.get_by_role("button", name="Pause").click()
            _wait_for(lambda: live_view.control.paused, 20, "the pause")
            time.sleep(0.5)
            steps, robot = live_view.adapter.steps, live_view.adapter.episodes.state["robot_pos"].clone()
            time.sleep(1.5)
            assert live_view.adapter.steps == steps
            assert (live_view.adapter.episodes.state["robot_pos"] == robot).all()
            page.get_by_role("button", name="Step", exact=True).click()
            _wait_for(lambda: live_view.adapter.steps == steps + 1, 20, "one step")
        finally:
            browser.close()


@pytest.fixture
def cartpole_view(tmp_path):
    from tasks import cartpole_swingup

    # few samples and a quarter of real time: the 5 s trial outlasts the test
    yield from _serve(cartpole_swingup, cartpole_swingup.Config(num_samples=16, horizon=30), tmp_path)


def test_a_3d_task_draws_its_newton_world_and_takes_a_slider(cartpole_view):
    with playwright_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(cartpole_view.url)
            page.wait_for_selector("canvas", timeout=60_000)
            _wait_for(
                lambda: cartpole_view.frames_drawn > 5 and cartpole_view.adapter.steps > 5, 60, "the first frames"
            )
            page.get_by_text("per control step").first.wait_for(timeout=30_000)
            canvas = page.locator("canvas").first
            time.sleep(1.0)
            shot = page.screenshot(clip=canvas.bounding_box(), timeout=60_000)
            # the URDF's pole colour (0.1, 0.1, 0.3), the tip paths of the samples and the plan
            assert _colour_pixels(shot, (26, 26, 77), 40) > 50, "no poles drawn"
            assert _colour_pixels(shot, MODE_COLOURS[0][1], 60) > 20, "no rollouts drawn"
            assert _colour_pixels(shot, PLAN_COLOUR, 50) > 10, "no plan drawn"

            label = page.locator("label", has_text="upright_weight").first
            slider = page.locator(f"[id='{label.get_attribute('for')}'] [role=slider]")
            before = cartpole_view.adapter.values["upright_weight"]
            slider.focus()
            for _ in range(10):
                slider.press("ArrowRight")
            cost = cartpole_view.adapter.controller.model.cost
            _wait_for(lambda: cartpole_view.adapter.values["upright_weight"] > before + 1e-6, 20, "the slider value")
            _wait_for(
                lambda: (
                    float(cost.weights["body_quat:pole1"].detach())
                    == pytest.approx(cartpole_view.adapter.values["upright_weight"])
                ),
                20,
                "the controller's weight",
            )
        finally:
            browser.close()


@pytest.fixture
def pick_view(tmp_path):
    from tasks import whole_body_pick

    # few samples and a quarter of real time: the 20 s run outlasts the test
    yield from _serve(whole_body_pick, whole_body_pick.Config(num_samples=16, rollout_threads=1), tmp_path)


def test_whole_body_pick_draws_its_arm_world_and_takes_a_weight_slider(pick_view):
    with playwright_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(pick_view.url)
            page.wait_for_selector("canvas", timeout=60_000)
            # the frames (bodies, hand paths, plan) are checked without a browser in test_view_newton_tasks.py; a
            # colour count would not tell them apart: the page's axes gizmo is the rollouts' blue
            _wait_for(lambda: pick_view.frames_drawn > 5 and pick_view.adapter.steps > 5, 60, "the first frames")
            page.get_by_text("reaching for the cube").first.wait_for(timeout=30_000)

            label = page.locator("label", has_text="w_Op").first
            slider = page.locator(f"[id='{label.get_attribute('for')}'] [role=slider]")
            before = pick_view.adapter.values["w_Op"]
            slider.focus()
            for _ in range(10):
                slider.press("ArrowRight")
            cost = pick_view.adapter.controller.model.cost
            _wait_for(lambda: pick_view.adapter.values["w_Op"] > before + 1e-6, 20, "the slider value")
            _wait_for(
                lambda: (
                    float(cost.weights["object_to_goal"].detach()) == pytest.approx(pick_view.adapter.values["w_Op"])
                ),
                20,
                "the controller's weight",
            )
        finally:
            browser.close()
