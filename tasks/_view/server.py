"""The page of ``aiflow view``, served by viser (``pip install aiflow[view]``).

Why viser: it serves a three.js scene *and* the GUI controls (sliders, buttons, dropdowns, uPlot charts) from one
Python process with a callback per control, so a slider can change the running controller directly and the page
needs no separate viewer or build step; its client ships prebuilt in the wheel. Rerun is a fine logger and viewer
of recorded streams, but its controls are the viewer's own: sending a slider value back to a running Python
process is not what it is made for.

Threads: :meth:`LiveView.run` is the control loop (the caller's thread). Before each control step it applies the
slider values queued by the page (viser calls the sliders' callbacks on its own thread; they only queue) and asks
:class:`~tasks._view.control.ViewControl` whether to step, wait or reset; at most ``update_hz`` times per second,
after a control step, it takes a :class:`~tasks._view.adapters.Snapshot` (a few small numpy copies) and draws it
(pose and line updates, plots; viser's server thread sends them). Drawing on the control thread costs about 1-3 ms
per frame; a separate drawing thread was tried first and slowed the controller more (10-30 % at 10 Hz on a 2-core
machine), as the two threads handed CPython's GIL back and forth. ``benchmarks/view_overhead.py`` measures it.

Colours: rollouts of the first mode (push / MPPI) in blue, of the second (pull) in orange, the darker the heavier
(weight relative to the heaviest of its mode); the plan in crimson; the object's path in the heaviest sample in
dark green; the goal in green. The lines are drawn above the robot and the object (their horizon is often
shorter than the robot's radius).
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import viser

from tasks._view.adapters import Snapshot, TaskView
from tasks._view.control import Pacer, ViewControl, write_config_file
from tasks._view.world import Shape, WorldScene

SPEEDS = {"0.1x": 0.1, "0.25x": 0.25, "0.5x": 0.5, "1x (real time)": 1.0, "2x": 2.0, "max": math.inf}
MODE_COLOURS = (((205, 215, 240), (10, 50, 220)), ((245, 220, 200), (230, 100, 0)))  # (light, heavy) per mode
PLAN_COLOUR, BEST_OBJECT_COLOUR, GOAL_COLOUR = (220, 20, 60), (0, 110, 40), (40, 190, 70)
SERIES_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")


def _yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def rollout_segments(snapshot: Snapshot, height: float = 0.16) -> tuple[np.ndarray, np.ndarray]:
    """Line segments ``(S T, 2, 3)`` of the drawn rollouts (planar paths at ``height``) and their colours
    ``(S T, 2, 3)`` uint8 (per mode a ramp from light to saturated by weight), in one vectorised pass."""
    paths = snapshot.rollouts  # (S, T + 1, 2) or 3-D points (S, T + 1, 3)
    count, points = paths.shape[0], paths.shape[1]
    if count == 0 or points < 2:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    xyz = paths if paths.shape[-1] == 3 else np.concatenate([paths, np.full((count, points, 1), height)], axis=-1)
    segments = np.stack([xyz[:, :-1], xyz[:, 1:]], axis=2).reshape(-1, 2, 3)
    ramps = np.asarray(MODE_COLOURS, float)  # (modes, 2, 3)
    mode = np.minimum(snapshot.rollout_modes, len(ramps) - 1)
    weight = np.clip(snapshot.rollout_weights, 0.0, 1.0) ** 0.5  # sqrt: light samples stay visible
    colours = ramps[mode, 0] + (ramps[mode, 1] - ramps[mode, 0]) * weight[:, None]  # (S, 3)
    colours = np.repeat(colours[:, None, None, :], points - 1, axis=1).repeat(2, axis=2).reshape(-1, 2, 3)
    return segments.astype(np.float32), colours.astype(np.uint8)


def _path_segments(path: np.ndarray, height: float) -> np.ndarray:
    xyz = path if path.shape[-1] == 3 else np.concatenate([path, np.full((len(path), 1), height)], axis=-1)
    if len(xyz) < 2:
        xyz = np.concatenate([xyz, xyz])
    return np.stack([xyz[:-1], xyz[1:]], axis=1).astype(np.float32)


def add_shape(scene, name: str, shape: Shape):
    """Add one :class:`~tasks._view.world.Shape` to ``scene`` as ``name`` (a capsule as a cylinder and two
    spheres under a frame; a plane as a thin box of its width and length, 8 m where Newton's is infinite)."""
    sx, sy, sz = shape.size
    common = dict(position=shape.position, wxyz=shape.wxyz)
    colour, opacity = shape.colour, shape.opacity
    if shape.kind == "box":
        return scene.add_box(name, colour, (2 * sx, 2 * sy, 2 * sz), opacity=opacity, **common)
    if shape.kind == "sphere":
        return scene.add_icosphere(name, sx, colour, opacity=opacity, **common)
    if shape.kind == "cylinder":
        return scene.add_cylinder(name, sx, 2 * sy, colour, opacity=opacity, **common)
    if shape.kind == "capsule":
        frame = scene.add_frame(name, show_axes=False, **common)
        scene.add_cylinder(f"{name}/body", sx, 2 * sy, colour, opacity=opacity)
        for end, z in (("top", sy), ("bottom", -sy)):
            scene.add_icosphere(f"{name}/{end}", sx, colour, opacity=opacity, position=(0.0, 0.0, z))
        return frame
    if shape.kind == "plane":
        width, length = (sx if sx > 0 else 8.0), (sy if sy > 0 else 8.0)
        return scene.add_box(name, (200, 200, 200) if sx <= 0 else colour, (width, length, 0.002),
                             opacity=0.5 if sx <= 0 else opacity, **common)  # fmt: skip
    return scene.add_mesh_simple(name, shape.vertices, shape.faces, color=colour, opacity=opacity, **common)


class _Plot:
    """A uPlot chart of named scalar series over time (the last ``history`` frames); rebuilt when a series
    appears."""

    def __init__(self, gui, title: str, prefix: str, history: int, log: bool = False, order: float | None = None):
        self.gui, self.title, self.prefix, self.history, self.log, self.order = gui, title, prefix, history, log, order
        self.keys: list[str] = []
        self.rows: list[list[float]] = []
        self.handle = None

    def _select(self, scalars: dict[str, float]) -> dict[str, float]:
        """The series of this plot: keys equal to one of the comma-separated ``prefix`` names, or under one that
        ends with ``/`` (shown without it when the plot has a single such prefix)."""
        names = self.prefix.split(",")
        strip = len(names) == 1 and names[0].endswith("/")
        selected = {}
        for key, value in scalars.items():
            for name in names:
                if key == name or (name.endswith("/") and key.startswith(name)):
                    selected[key[len(name) :] if strip else key] = value
        return selected

    def clear(self) -> None:
        """Forget the history (after a reset)."""
        self.rows = []

    def add(self, time_s: float, scalars: dict[str, float]) -> None:
        """Append one frame and redraw."""
        values = self._select(scalars)
        if not values:
            return
        keys = sorted(set(self.keys) | set(values), key=lambda k: (k not in self.keys, k))
        if keys != self.keys:
            self.keys = keys
            if self.handle is not None:
                self.handle.remove()
                self.handle = None
        row = [time_s] + [values.get(key, math.nan) for key in self.keys]
        self.rows = [r + [math.nan] * (len(row) - len(r)) for r in self.rows][-(self.history - 1) :] + [row]
        data = tuple(np.asarray(column, dtype=float) for column in zip(*self.rows, strict=True))
        if self.log:  # uPlot's log scale cannot show values <= 0
            data = (data[0], *(np.where(column > 0, column, np.nan) for column in data[1:]))
        if self.handle is None:
            series = ({"label": "t (s)"}, *({"label": key, "stroke": SERIES_COLOURS[i % len(SERIES_COLOURS)],
                                            "width": 1.5} for i, key in enumerate(self.keys)))  # fmt: skip
            scales = {"x": {"time": False}, "y": {"distr": 3 if self.log else 1}}
            self.handle = self.gui.add_uplot(data, series, title=self.title, scales=scales, aspect=1.6,
                                             order=self.order)  # fmt: skip
        else:
            self.handle.data = data


class LiveView:
    """Serve the page of ``adapter``'s trial on ``http://host:port`` and run its control loop (:meth:`run`).

    Parameters
    ----------
    adapter : the task's :class:`~tasks._view.adapters.TaskView` (one trial).
    host, port : where the page is served (``port=0``: a free port, see ``url``).
    speed : simulated seconds per wall-clock second (``math.inf``: as fast as the controller runs).
    paused : start paused (the Step button advances one control step).
    rollouts : sampled rollouts drawn per mode.
    update_hz : page updates per second (the control loop runs at its own rate).
    save_path : where the Save button writes the ``aiflow run --config`` file.
    history : frames kept in the plots.
    """

    def __init__(
        self,
        adapter: TaskView,
        host: str = "127.0.0.1",
        port: int = 8080,
        speed: float = 1.0,
        paused: bool = False,
        rollouts: int = 32,
        update_hz: float = 10.0,
        save_path: str | Path = "view.conf",
        history: int = 300,
    ):
        if isinstance(rollouts, bool) or not isinstance(rollouts, int) or rollouts < 1:
            raise ValueError(f"rollouts: expected an integer >= 1, got {rollouts!r}")
        if not (isinstance(update_hz, (int, float)) and math.isfinite(update_hz) and update_hz > 0):
            raise ValueError(f"update_hz: expected a number > 0, got {update_hz!r}")
        if isinstance(history, bool) or not isinstance(history, int) or history < 2:
            raise ValueError(f"history: expected an integer >= 2, got {history!r}")
        self.adapter, self.rollouts, self.period = adapter, rollouts, 1.0 / update_hz
        self.save_path = Path(save_path)
        self.control = ViewControl(paused=paused, speed=speed)
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.url = f"http://{host}:{self.server.get_port()}"
        self.frames_drawn = 0
        self.step_ms = math.nan
        self._draw_lock = threading.Lock()
        try:  # the server already serves its page: a failure or a Ctrl-C while the scene is built must stop it
            self._build_scene()
            self._build_gui(history)
            self._offer(adapter.snapshot(rollouts))
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ page
    def _build_scene(self) -> None:
        if isinstance(self.adapter.scene, WorldScene):
            self._build_world(self.adapter.scene)
            return
        self.bodies = None
        scene, geometry = self.server.scene, self.adapter.scene
        x0, x1, y0, y1 = geometry.limits
        scene.set_up_direction("+z")
        self.server.initial_camera.position = ((x0 + x1) / 2, y0 - 0.3 * (y1 - y0), 0.95 * max(x1 - x0, y1 - y0))
        self.server.initial_camera.look_at = ((x0 + x1) / 2, (y0 + y1) / 2, 0.0)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        scene.add_grid("/grid", width=x1 - x0, height=y1 - y0, position=((x0 + x1) / 2, (y0 + y1) / 2, 0.0),
                       cell_size=0.25, section_size=1.0)  # fmt: skip
        for i, (x, y, r) in enumerate(geometry.circles):
            scene.add_cylinder(f"/obstacles/circle{i}", radius=float(r), height=0.2, color=(125, 125, 125),
                               position=(float(x), float(y), 0.1))  # fmt: skip
        for i, (x, y, yaw, hx, hy) in enumerate(geometry.boxes):
            scene.add_box(f"/obstacles/box{i}", color=(125, 125, 125), dimensions=(2 * hx, 2 * hy, 0.2),
                          position=(float(x), float(y), 0.1), wxyz=_yaw_quaternion(float(yaw)))  # fmt: skip
        gx, gy, gyaw = (float(v) for v in geometry.goal[:3])
        hx, hy = geometry.object_size
        if geometry.object_shape == "box":
            scene.add_box("/goal", color=GOAL_COLOUR, dimensions=(2 * hx, 2 * hy, 0.01), opacity=0.6,
                          position=(gx, gy, 0.005), wxyz=_yaw_quaternion(gyaw))  # fmt: skip
        else:
            scene.add_cylinder("/goal", radius=hx, height=0.01, color=GOAL_COLOUR, opacity=0.6,
                               position=(gx, gy, 0.005))  # fmt: skip
        self.robot = scene.add_frame("/robot", show_axes=False)
        scene.add_cylinder("/robot/body", radius=geometry.robot_radius, height=0.12, color=(70, 70, 80),
                           position=(0.0, 0.0, 0.06))  # fmt: skip
        scene.add_box("/robot/heading", color=(240, 240, 240), dimensions=(geometry.robot_radius, 0.04, 0.01),
                      position=(geometry.robot_radius / 2, 0.0, 0.125))  # fmt: skip
        self.object = scene.add_frame("/object", show_axes=False)
        if geometry.object_shape == "box":
            scene.add_box("/object/body", color=(185, 120, 60), dimensions=(2 * hx, 2 * hy, 0.15),
                          position=(0.0, 0.0, 0.075))  # fmt: skip
        else:
            scene.add_icosphere("/object/body", radius=hx, color=(185, 120, 60), position=(0.0, 0.0, hx))
        self.obstacle = None
        if geometry.obstacle_radius > 0:
            self.obstacle = scene.add_cylinder("/dynamic_obstacle", radius=geometry.obstacle_radius, height=0.15,
                                               color=(250, 170, 30), position=(0.0, 0.0, 0.075))  # fmt: skip
        # the lines are updated in place (their points and colours), cheaper than a new node per frame
        empty, black = np.zeros((1, 2, 3), np.float32), np.zeros((1, 2, 3), np.uint8)
        self.rollout_lines = scene.add_line_segments("/rollouts", empty, colors=black, thickness=0.008)
        self.plan_line = scene.add_line_segments("/plan", empty, colors=PLAN_COLOUR, thickness=0.025)
        self.object_line = scene.add_line_segments("/best_object", empty, colors=BEST_OBJECT_COLOUR, thickness=0.015)

    def _build_world(self, geometry: WorldScene) -> None:
        """A 3-D task's scene: one frame per body with its shapes, the static shapes, the markers, the lines."""
        scene = self.server.scene
        scene.set_up_direction("+z")
        self.server.initial_camera.position = geometry.camera
        self.server.initial_camera.look_at = geometry.look_at
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        scene.add_grid("/grid", width=8.0, height=8.0, cell_size=0.25, section_size=1.0)
        self.robot = self.object = self.obstacle = None
        self.bodies = [scene.add_frame(f"/world/body{b}", show_axes=False) for b in range(geometry.bodies)]
        for i, shape in enumerate(geometry.shapes):
            parent = f"/world/body{shape.body}" if shape.body >= 0 else "/world/static"
            add_shape(scene, f"{parent}/shape{i}", shape)
        for i, shape in enumerate(geometry.markers):
            add_shape(scene, f"/markers/marker{i}", shape)
        empty, black = np.zeros((1, 2, 3), np.float32), np.zeros((1, 2, 3), np.uint8)
        self.rollout_lines = scene.add_line_segments("/rollouts", empty, colors=black, thickness=0.008)
        self.plan_line = scene.add_line_segments("/plan", empty, colors=PLAN_COLOUR, thickness=0.025)
        self.object_line = scene.add_line_segments("/best_object", empty, colors=BEST_OBJECT_COLOUR, thickness=0.015)

    def _build_gui(self, history: int) -> None:
        gui, control = self.server.gui, self.control
        gui.configure_theme(control_width="large")
        with gui.add_folder("Run"):
            self.status = gui.add_markdown("starting")
            self.pause_button = gui.add_button("Resume" if control.paused else "Pause")
            self.step_button = gui.add_button("Step")
            self.reset_button = gui.add_button("Reset")
            self.speeds = dict(SPEEDS)
            initial = next((label for label, speed in self.speeds.items() if speed == control.speed), None)
            if initial is None:  # a --speed that is not one of the choices
                initial = f"{control.speed:g}x"
                self.speeds[initial] = control.speed
            self.speed = gui.add_dropdown("speed", tuple(self.speeds), initial_value=initial)
            self.save_button = gui.add_button("Save config")
            self.saved = gui.add_markdown(f"saves to `{self.save_path}`")

        @self.pause_button.on_click
        def _(_event) -> None:
            if control.paused:
                control.resume()
            else:
                control.pause()
            self.pause_button.label = "Resume" if control.paused else "Pause"

        @self.step_button.on_click
        def _(_event) -> None:
            control.request_step()
            self.pause_button.label = "Resume"

        @self.reset_button.on_click
        def _(_event) -> None:
            control.request_reset()

        @self.speed.on_update
        def _(_event) -> None:
            control.set_speed(self.speeds[self.speed.value])

        @self.save_button.on_click
        def _(_event) -> None:
            path = self.save()
            self.saved.content = f"saved: `aiflow run {self.adapter.name} --config {path}`"

        self.sliders = {}
        for group, title in (("weights", "Cost weights"), ("exploration", "Noise and temperature bounds")):
            with gui.add_folder(title):
                for parameter in self.adapter.parameters.values():
                    if parameter.group != group:
                        continue
                    slider = gui.add_slider(parameter.name, parameter.minimum, parameter.maximum, parameter.step,
                                            self.adapter.values[parameter.name])  # fmt: skip
                    slider.on_update(lambda _event, name=parameter.name, s=slider: control.set_parameter(name, s.value))
                    self.sliders[parameter.name] = slider
        with gui.add_folder("Plots"):
            self.plots = [
                _Plot(gui, "cost terms of the best sample", "cost/", history),
                _Plot(gui, "eta (effective samples)", "eta,eta/", history),
                _Plot(gui, "beta (temperature)", "beta", history, log=True),
            ]
            if len(getattr(self.adapter, "skills", ())) > 1:
                self.plots.append(_Plot(gui, "mode shares of the global weight", "share/", history))
            if hasattr(self.adapter, "skills"):
                title = "planner: belief q(true), plan posterior q(a)"
                self.plots.append(_Plot(gui, title, "belief/,posterior/", history))

    # ------------------------------------------------------------------ publishing
    def _offer(self, snapshot: Snapshot) -> None:
        try:
            self.draw(snapshot)
        except Exception as error:  # a page problem must not end the control loop
            print(f"aiflow view: drawing failed: {error!r}")

    def draw(self, snapshot: Snapshot) -> None:
        """Send one frame to the page (scene poses, rollouts, plan, plots, status)."""
        with self._draw_lock, self.server.atomic():
            if self.bodies is not None and snapshot.bodies is not None:
                for frame, (x, y, z, qx, qy, qz, qw) in zip(self.bodies, snapshot.bodies.tolist(), strict=True):
                    frame.position, frame.wxyz = (x, y, z), (qw, qx, qy, qz)
            if self.robot is not None and snapshot.robot is not None:
                self.robot.position = (float(snapshot.robot[0]), float(snapshot.robot[1]), 0.0)
                self.robot.wxyz = _yaw_quaternion(float(snapshot.robot[2]))
            if self.object is not None and snapshot.object is not None:
                self.object.position = (float(snapshot.object[0]), float(snapshot.object[1]), 0.0)
                self.object.wxyz = _yaw_quaternion(float(snapshot.object[2]))
            if self.obstacle is not None and snapshot.obstacle is not None:
                self.obstacle.position = (float(snapshot.obstacle[0]), float(snapshot.obstacle[1]), 0.075)
            segments, colours = rollout_segments(snapshot)
            if len(segments):
                self.rollout_lines.points, self.rollout_lines.colors = segments, colours
            self.rollout_lines.visible = bool(len(segments))
            self.plan_line.points = _path_segments(snapshot.plan, 0.18)
            self.object_line.points = _path_segments(snapshot.best_object, 0.17)
        scalars = snapshot.scalars
        for plot in self.plots:
            plot.add(snapshot.time_s, scalars)
        state = "paused" if self.control.paused else "running"
        label = "Resume" if self.control.paused else "Pause"
        if self.pause_button.label != label:  # also after a Step, or a pause / resume from Python
            self.pause_button.label = label
        shares = ", ".join(f"{key[6:]} {value:.2f}" for key, value in scalars.items() if key.startswith("share/"))
        self.status.content = (
            f"**t = {snapshot.time_s:.2f} s** (step {snapshot.step}), {state}; trial: {snapshot.status}  \n"
            f"{self.step_ms:.1f} ms per control step (dt = {self.adapter.dt * 1e3:.0f} ms)"
            + (f"  \nmode shares: {shares}" if shares else "")
        )
        self.frames_drawn += 1

    def save(self) -> Path:
        """Write the current slider values as an ``aiflow run --config`` file to ``save_path``."""
        return write_config_file(self.save_path, self.adapter.name, self.adapter.config_values())

    # ------------------------------------------------------------------ control loop
    def run(
        self, max_steps: int | None = None, until: threading.Event | None = None, end_with_trial: bool = False
    ) -> int:
        """The control loop; returns the number of control steps taken, after ``max_steps`` of them, when
        ``until`` is set, on :meth:`close`, or (``end_with_trial``) when the trial ends; otherwise an ended trial
        waits for Reset."""
        adapter, control = self.adapter, self.control
        pacer, last_frame, taken, speed = Pacer(adapter.dt), 0.0, 0, control.speed
        while not control.stopped and not (until is not None and until.is_set()):
            if (max_steps is not None and taken >= max_steps) or (end_with_trial and adapter.finished):
                break
            pending = control.take_pending()
            if pending:
                adapter.apply(pending)
            # an ended trial takes no step (nor uses up a Step request) until Reset
            action = "wait" if adapter.finished and not control.reset_requested else control.next_action()
            if action == "reset":
                adapter.reset()
                for plot in self.plots:
                    plot.clear()
                pacer.restart()
                self._offer(adapter.snapshot(self.rollouts))
                continue
            if action == "wait":
                control.wait(0.05)
                pacer.restart()
                now = time.perf_counter()
                if now - last_frame >= 0.5:  # keep the status line and slider effects visible while paused
                    self._offer(adapter.snapshot(self.rollouts))
                    last_frame = now
                continue
            start = time.perf_counter()
            adapter.step()
            taken += 1
            elapsed = time.perf_counter() - start
            self.step_ms = elapsed * 1e3 if math.isnan(self.step_ms) else 0.9 * self.step_ms + 100 * elapsed
            now = time.perf_counter()
            if now - last_frame >= self.period or adapter.finished or control.paused:
                self._offer(adapter.snapshot(self.rollouts))
                last_frame = now
            if control.speed != speed:
                speed = control.speed
                pacer.restart()
            pacer.wait(speed, control)
        return taken

    def close(self) -> None:
        """Stop the loop and the server."""
        self.control.stop()
        self.server.stop()
