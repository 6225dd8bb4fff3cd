"""What the live view (``aiflow view``) costs the controller: time per control step with and without it.

For each task (``omni-push`` box_B at K = 300, T = 8; ``push-pull`` corner-corner multimodal at K = 200 per mode)
one trial is stepped ``--steps`` times as fast as it runs, in three ways, interleaved over ``--repeats`` rounds in
one process (the same seed, so the same trajectory):

* ``bare``: the task's stepping loop alone (:class:`tasks._push.PushEpisodes`,
  :class:`tasks._push_pull.PushPullEpisodes`);
* ``view``: the same loop driven by :class:`tasks._view.server.LiveView` (pending sliders, pause / step checks,
  a snapshot every ``1 / --update-hz`` s handed to the publisher thread, which builds and sends the messages);
* ``view+browser`` (with ``--browser``): as ``view`` with a headless Chromium showing the page, so every frame is
  really sent and drawn (on a machine without a GPU the browser renders WebGL in software on the same cores).

It prints the median wall-clock time per step, the median CPU time of the control thread per step
(``time.thread_time``: what other processes on a shared machine do not inflate), the CPU time of the whole process
per step (``time.process_time``: the control thread plus the publisher and viser's server threads) and the overhead
of the view: the median over the rounds of the ratio of its wall-clock time per step to the bare loop's in the same
round (paired, so that the drift of a shared machine cancels).

Usage: ``python benchmarks/view_overhead.py [--steps 100] [--repeats 3] [--update-hz 10] [--browser]``.
"""

from __future__ import annotations

import argparse
import math
import shutil
import statistics
import time

import torch

from tasks import omni_push, push_pull
from tasks._view import adapters

TASKS = {
    "omni-push": (omni_push, dict(trials=1, cases="box_B", num_samples=300, max_time_s=600.0, max_speed=0.2)),
    "push-pull": (push_pull, dict(trials=1, configurations="corner-corner", skills="multimodal", max_time_s=600.0)),
}
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader"]  # fmt: skip


def bare(module, config, steps: int, warmup: int) -> tuple[float, float, float, int]:
    """(wall s, thread CPU s, process CPU s, steps) of ``steps`` control steps of the stepping loop alone."""
    episodes = adapters.for_task(module, config)._build()
    for _ in range(warmup):
        episodes.step()
    wall, cpu, process, taken = time.perf_counter(), time.thread_time(), time.process_time(), 0
    while taken < steps and episodes.step():
        taken += 1
    return time.perf_counter() - wall, time.thread_time() - cpu, time.process_time() - process, taken


def viewed(module, config, steps: int, warmup: int, update_hz: float, browser=None) -> tuple[float, float, float, int]:
    """(wall s, thread CPU s, process CPU s, steps) of ``steps`` control steps driven by the live view (a page open if
    ``browser``)."""
    from tasks._view.server import LiveView

    adapter = adapters.for_task(module, config)
    for _ in range(warmup):
        adapter.step()
    view = LiveView(adapter, port=0, speed=math.inf, update_hz=update_hz, save_path="/dev/null")
    page = None
    try:
        if browser is not None:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(view.url)
            page.wait_for_selector("canvas", timeout=60_000)
            time.sleep(2.0)  # the page's first frames
        wall, cpu, process = time.perf_counter(), time.thread_time(), time.process_time()
        taken = view.run(max_steps=steps, end_with_trial=True)
        return time.perf_counter() - wall, time.thread_time() - cpu, time.process_time() - process, taken
    finally:
        if page is not None:
            page.close()
        view.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--update-hz", type=float, default=10.0)
    parser.add_argument("--browser", action="store_true", help="also time it with a headless Chromium on the page")
    parser.add_argument("--tasks", default=",".join(TASKS))
    args = parser.parse_args()
    torch.set_num_threads(1)
    playwright = browser = None
    if args.browser:
        from playwright.sync_api import sync_playwright

        executable = shutil.which("chromium") or shutil.which("chromium-browser")
        playwright = sync_playwright().start()
        browser = playwright.chromium.launch(executable_path=executable, args=FLAGS, headless=True)
    ways = ["bare", "view"] + (["view+browser"] if browser else [])
    rows = []
    try:
        for name in args.tasks.split(","):
            module, fields = TASKS[name]
            config = module.Config(**fields)
            samples = {way: ([], [], [], []) for way in ways}  # wall, thread CPU, process CPU, ratio to bare
            for _ in range(args.repeats):
                for way in ways:
                    if way == "bare":
                        wall, cpu, process, taken = bare(module, config, args.steps, args.warmup)
                    else:
                        page_browser = browser if way == "view+browser" else None
                        wall, cpu, process, taken = viewed(module, config, args.steps, args.warmup, args.update_hz,
                                                           page_browser)  # fmt: skip
                    samples[way][0].append(wall / taken * 1e3)
                    samples[way][1].append(cpu / taken * 1e3)
                    samples[way][2].append(process / taken * 1e3)
                    samples[way][3].append(samples[way][0][-1] / samples["bare"][0][-1])
            for way in ways:
                wall, cpu, process, ratio = (statistics.median(values) for values in samples[way])
                rows.append((name, way, wall, cpu, process, 100 * (ratio - 1)))
    finally:
        if browser is not None:
            browser.close()
            playwright.stop()
    print(f"\nlive view overhead: {args.steps} steps x {args.repeats} rounds, page updates at {args.update_hz:g} Hz")
    print(f"{'task':<10} {'way':<13} {'wall ms/step':>12} {'thread cpu':>11} {'process cpu':>12} {'overhead':>9}")
    for name, way, wall, cpu, process, overhead in rows:
        print(f"{name:<10} {way:<13} {wall:>12.2f} {cpu:>11.2f} {process:>12.2f} {overhead:>8.1f}%")


if __name__ == "__main__":
    main()
