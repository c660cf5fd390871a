"""Watching episodes: a top-down frame renderer that needs no display, the live sumo-gui view, episode recordings,
and the colours they share. :class:`Viewer` is a ``MergeEnv``'s (``render()``, reset option ``video_file``).

:class:`TopDown` draws the road (main lane, acceleration lane, the converging ramp) and the cars in world
coordinates with Pillow: x at ``px_per_m``, y exaggerated ``y_stretch`` times so that a 4 m lane is legible on a
road 1420 m long, and an overlay with the time, mean speed, min time headway and the interventions so far.
``MergeEnv(render_mode="rgb_array").render()`` returns its frames; ``"human"`` shows the same states live in
sumo-gui with :data:`STATE_COLOURS`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw

from marl_hss_sumo import atomic
from marl_hss_sumo.sumo import network as road
from marl_hss_sumo.sumo.simulation import LANE_NAMES

if TYPE_CHECKING:
    from marl_hss_sumo.env.view import EpisodeView
    from marl_hss_sumo.sumo.simulation import RoadGeometry

# a car's state in one policy step, most important first (a crashed car that also intervened is drawn crashed)
# HUMAN: a human-driven car (an HDV, SUMO drives it), in its own colour and outline, with no state of the shield's
CRASHED, REFUSED, CHANGING, INTERVENED, NORMAL, HUMAN = range(6)
STATE_NAMES = ("crashed", "refused/aborted", "changing lanes", "shield intervening", "free", "human-driven")
SHORT_STATE_NAMES = ("crashed", "refused", "changing", "shield", "free", "human")  # legends of narrow frames
STATE_COLOURS = (
    (220, 30, 30),
    (200, 0, 200),
    (40, 110, 240),
    (255, 150, 0),
    (30, 170, 70),
    (140, 140, 140),
)  # RGB
ASPHALT, MARKING, GRASS, TEXT = (70, 70, 76), (235, 235, 235), (226, 236, 220), (20, 20, 20)


@dataclass(frozen=True)
class FrameState:
    """What one frame shows (arrays: one entry per car drawn; world coordinates of the front bumper)."""

    time: float
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    state: np.ndarray
    labels: list[str]
    """The cars' names."""
    slots: np.ndarray
    """The view's row of each car; -1 for a background car (HDV), drawn after the agents."""
    mean_speed: float
    min_time_headway: float
    interventions: int


class TopDown:
    """Renders :class:`FrameState` as ``H×W×3 uint8`` frames of the road between ``x_range`` (world x, m)."""

    def __init__(
        self,
        ramp_x: np.ndarray,
        ramp_y: np.ndarray,
        x_range: tuple[float, float] = (0.0, 720.0),
        px_per_m: float = 2.0,
        y_stretch: float = 2.5,
        car_width: float = 2.0,
    ) -> None:
        self.x0, self.x1 = x_range
        self.sx, self.sy = px_per_m, px_per_m * y_stretch
        self.car_width = car_width
        self.y_top, y_bottom = 2.0, -16.0  # world y shown: the main road's edge to below the ramp
        self.overlay = 22
        self.width = int(round((self.x1 - self.x0) * self.sx))
        self.height = int(round((self.y_top - y_bottom) * self.sy)) + self.overlay
        self._background = self._draw_road(np.asarray(ramp_x), np.asarray(ramp_y))

    def _px(self, x, y):
        return (np.asarray(x) - self.x0) * self.sx, self.overlay + (self.y_top - np.asarray(y)) * self.sy

    def _band(self, draw: ImageDraw.ImageDraw, x0: float, x1: float, y_low: float, y_high: float) -> None:
        (a, b), (top, bottom) = self._px([x0, x1], [y_high, y_low])
        draw.rectangle([a, top, b, bottom], fill=ASPHALT)

    def _draw_road(self, ramp_x: np.ndarray, ramp_y: np.ndarray) -> Image.Image:
        image = Image.new("RGB", (self.width, self.height), GRASS)
        draw = ImageDraw.Draw(image)
        half = road.LANE_WIDTH / 2
        self._band(draw, 0.0, road.ROAD_END_X, road.MAIN_LANE_Y - half, road.MAIN_LANE_Y + half)
        self._band(
            draw, road.MERGE_START_X, road.MERGE_END_X, road.ACCEL_LANE_Y - half, road.ACCEL_LANE_Y + half
        )
        self._band(draw, 0.0, road.RAMP_STRAIGHT_END_X, ramp_y[0] - half, ramp_y[0] + half)
        # the converging ramp: its centre line widened to a lane on both sides, as one polygon
        direction = np.gradient(np.stack([ramp_x, ramp_y]), axis=1)
        normal = np.stack([-direction[1], direction[0]]) / np.hypot(*direction)
        left, right = np.stack([ramp_x, ramp_y]) + half * normal, np.stack([ramp_x, ramp_y]) - half * normal
        outline = np.concatenate([left, right[:, ::-1]], axis=1)
        px, py = self._px(outline[0], outline[1])
        draw.polygon(list(zip(px.tolist(), py.tolist(), strict=True)), fill=ASPHALT)
        # the lane border between the acceleration lane and the main road, dashed; the dead end, solid
        start, border = self._px(road.MERGE_START_X, road.MAIN_LANE_Y - half)
        end, _ = self._px(road.MERGE_END_X, 0.0)
        for dash in np.arange(float(start), float(end), 12.0):
            draw.line(
                [dash, float(border), min(dash + 6.0, float(end)), float(border)], fill=MARKING, width=1
            )
        _, top = self._px(0.0, road.ACCEL_LANE_Y + half)
        _, bottom = self._px(0.0, road.ACCEL_LANE_Y - half)
        draw.line([float(end), float(top), float(end), float(bottom)], fill=STATE_COLOURS[CRASHED], width=2)
        return image

    def render(self, frame: FrameState) -> np.ndarray:
        image = self._background.copy()
        draw = ImageDraw.Draw(image)
        # a car is a rectangle from its rear to its front bumper, turned by its heading (exaggerated in y)
        half_w = self.car_width / 2
        for x, y, heading, length, state, label in zip(
            frame.x.tolist(), frame.y.tolist(), frame.heading.tolist(), frame.length.tolist(),
            frame.state.tolist(), frame.labels, strict=True,
        ):  # fmt: skip
            along = np.array([np.cos(heading), np.sin(heading)])
            side = np.array([-along[1], along[0]])
            front = np.array([x, y])
            corners = [front + side * half_w, front - side * half_w]
            corners += [front - along * length - side * half_w, front - along * length + side * half_w]
            px, py = self._px([c[0] for c in corners], [c[1] for c in corners])
            draw.polygon(
                list(zip(px.tolist(), py.tolist(), strict=True)), fill=STATE_COLOURS[state],
                outline=MARKING if state == HUMAN else TEXT,
            )  # fmt: skip
            if self.sx >= 1.0 and label:
                text = ("h" if state == HUMAN else "") + label.rsplit("_", 1)[-1]  # h0: hdv_0
                draw.text((float(px[0]) - 8, float(py.min()) - 11), text, fill=TEXT)
        th = "-" if not np.isfinite(frame.min_time_headway) else f"{frame.min_time_headway:.2f} s"
        draw.rectangle([0, 0, self.width, self.overlay - 2], fill=(255, 255, 255))
        overlay = (
            f"t = {frame.time:5.1f} s   mean speed {frame.mean_speed:5.1f} m/s   min TH {th}   "
            f"interventions {frame.interventions}"
        )
        draw.text((6, 5), overlay, fill=TEXT)
        shown = (NORMAL, INTERVENED, CHANGING, REFUSED, CRASHED)
        shown = (HUMAN, *shown) if (frame.state == HUMAN).any() else shown
        names = [STATE_NAMES[state] for state in shown]
        # a narrow frame: the legend shortens its names rather than cover the overlay's text
        if 6 + draw.textlength(overlay) + 12 > self.width - 6 - sum(25 + draw.textlength(n) for n in names):
            names = [SHORT_STATE_NAMES[state] for state in shown]
        legend_x = self.width - 6
        for state, name in zip(shown, names, strict=True):
            legend_x -= 12 + draw.textlength(name) + 13
            draw.rectangle([legend_x, 6, legend_x + 10, 15], fill=STATE_COLOURS[state])
            draw.text((legend_x + 13, 5), name, fill=TEXT)
        return np.asarray(image, dtype=np.uint8)


TELEMETRY_COLUMNS = ("time", "agent", "x", "y", "lane", "speed", "time_headway", "intervened", "infeasible",
                     "lane_change_aborted", "lane_change_refused", "changing_lanes", "crash")  # fmt: skip
KIND_COLUMN = "kind"
"""The telemetry's last column in mixed traffic only: ``cav`` (an agent) or ``hdv`` (a human driver, whose row has
no shield events: its counters are 0 and its time headway is the one it has at the step)."""


class EpisodeRecorder:
    """One episode's frames (``video``: .gif, or .mp4 with the ``video`` extra) and per-step telemetry (``telemetry``:
    CSV, one row per agent and policy step; ``mixed``: also one per human driver on the road, and the
    :data:`KIND_COLUMN`), each written atomically when the episode ends."""

    def __init__(
        self, video: str | Path | None, telemetry: str | Path | None, fps: float, mixed: bool = False
    ) -> None:
        self.video = Path(video) if video else None
        self.telemetry = Path(telemetry) if telemetry else None
        self.fps = fps
        self.columns = [*TELEMETRY_COLUMNS, KIND_COLUMN] if mixed else list(TELEMETRY_COLUMNS)
        if self.video is not None and self.video.suffix.lower() not in (".gif", ".mp4"):
            raise ValueError(f"video file {self.video}: use a .gif or .mp4 name")
        self.frames: list[np.ndarray] = []
        self.rows: list[tuple] = []

    def add(self, frame: np.ndarray | None, rows: list[tuple]) -> None:
        if self.video is not None and frame is not None:
            self.frames.append(frame)
        self.rows += rows

    def finish(self) -> None:
        if self.video is not None and self.frames:
            write_video(self.frames, self.video, self.fps)
        if self.telemetry is not None:
            import pandas as pd

            text = pd.DataFrame(self.rows, columns=self.columns).to_csv(index=False)
            atomic.write_text(self.telemetry, text)
        self.frames, self.rows, self.video, self.telemetry = [], [], None, None


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> None:
    """Frames as a GIF (Pillow) or MP4 (ffmpeg, the ``video`` extra), atomically."""
    import imageio.v3 as iio

    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError(
                f"{path}: MP4 needs ffmpeg: pip install 'marl-hss-sumo[video]', or write a .gif"
            ) from None
        with atomic.replacing(path) as tmp:
            iio.imwrite(tmp, np.stack(frames), fps=fps, codec="libx264", extension=".mp4")
    else:
        with atomic.replacing(path) as tmp:
            iio.imwrite(tmp, np.stack(frames), duration=1000.0 / fps, loop=0, extension=".gif")


def frame_state(view: EpisodeView, geometry: RoadGeometry) -> FrameState:
    """What a frame of ``view`` shows: every car still on the road or crashed in the last step, in world
    coordinates (``geometry``: the simulation's :class:`~marl_hss_sumo.sumo.simulation.RoadGeometry`), with its state
    in the last policy step."""
    slots = view.on_road_or_crashed()
    cars, counts = view.cars, view.counts
    state = np.full(len(slots), NORMAL)
    state[counts["intervened"][slots] > 0] = INTERVENED
    state[view.changing_lane()[slots]] = CHANGING
    state[(counts["refused"][slots] + counts["aborted"][slots]) > 0] = REFUSED
    state[np.isin(slots, [view.slot(a) for a in view.crashed])] = CRASHED
    x, lane, alive = cars["x"][slots], cars["lane"][slots], cars["alive"][slots]
    mean_speed = float(cars["speed"][slots][alive].mean()) if alive.any() else 0.0  # the agents'
    y, heading, length, labels = cars["y"][slots], cars["heading"][slots], cars["length"][slots], None
    background = view.background_cars
    if background is not None and len(background):  # the human drivers, after the agents
        x, lane = np.concatenate([x, background["x"]]), np.concatenate([lane, background["lane"]])
        y, heading = np.concatenate([y, background["y"]]), np.concatenate([heading, background["heading"]])
        length = np.concatenate([length, background["length"]])
        state = np.concatenate([state, np.full(len(background), HUMAN)])
        labels = [view.agents[s] for s in slots] + list(view.background)
        slots = np.concatenate([slots, np.full(len(background), -1, np.int64)])
    return FrameState(
        time=view.time, x=x, y=geometry.world_lateral(x, y, lane), heading=heading, length=length, state=state,
        labels=labels if labels is not None else [view.agents[s] for s in slots], slots=slots,
        mean_speed=mean_speed, min_time_headway=view.min_time_headway, interventions=int(view.totals["intervened"]),
    )  # fmt: skip


class Viewer:
    """A ``MergeEnv``'s views: its frames, its live sumo-gui, its recordings. It reads the env's per-slot records;
    the env calls :meth:`record_step` after each reset and step."""

    def __init__(self, env) -> None:
        self.env = env
        self.top_down: TopDown | None = None
        self.recorder: EpisodeRecorder | None = None
        self.wall_start = 0.0

    def frame_state(self) -> FrameState:
        """Every car of the episode still on the road or crashed in the last step, in world coordinates, with its
        state in the last policy step."""
        return frame_state(self.env.view(), self.env.sim.geometry)

    def frame(self) -> np.ndarray:
        if self.top_down is None:
            self.top_down = TopDown(self.env.sim.geometry.ramp_x, self.env.sim.geometry.ramp_y)
        return self.top_down.render(self.frame_state())

    def show_live(self) -> None:
        """sumo-gui: colour the cars by state, follow one, and keep to real time."""
        env, sim = self.env, self.env.sim
        frame = self.frame_state()
        for name, state in zip(frame.labels, frame.state.tolist(), strict=True):
            if name in sim.names and state != HUMAN:  # an HDV keeps its vType's colour (the same)
                sim.api.vehicle.setColor(sim.sumo_id(name), (*STATE_COLOURS[state], 255))
        follow = env.follow or (env.agents[0] if env.agents else None)
        if follow in sim.names:
            sim.api.gui.trackVehicle("View #0", sim.sumo_id(follow))
        if env.view().policy_steps == 0:
            sim.api.gui.setZoom("View #0", 600.0)  # about 200 m of road around the followed car
            self.wall_start = time.perf_counter()
        ahead = (
            self.wall_start + frame.time - time.perf_counter()
        )  # the SUMO time has passed on the wall clock
        if ahead > 0:
            time.sleep(ahead)

    def start_recording(self, video: str | Path | None, telemetry: str | Path | None) -> None:
        mixed = self.env.scenario.traffic.hdv.enabled  # a pure-CAV scenario's telemetry keeps its columns
        self.recorder = EpisodeRecorder(video, telemetry, self.env.metadata["render_fps"], mixed)

    def record_step(self) -> None:
        """This step's frame and telemetry rows into the recording, if one was asked for; written at the end."""
        if self.recorder is None:
            return
        view = self.env.view()
        frame = frame_state(view, self.env.sim.geometry)
        cars, counts, changing, crashed = view.cars, view.counts, view.changing_lane(), set(view.crashed)
        mixed = self.recorder.columns[-1] == KIND_COLUMN
        hdv = 0 if view.background_cars is None else len(view.background_cars)
        rows = []
        for i, (name, slot) in enumerate(zip(frame.labels, frame.slots.tolist(), strict=True)):
            if slot < 0:  # a background car (an HDV, after the agents): its kinematics, no shield events
                if mixed:
                    car = view.background_cars[i - (len(frame.slots) - hdv)]
                    th = float(car["headway_gap"]) / max(float(car["speed"]), 0.1)
                    rows.append((
                        frame.time, name, float(frame.x[i]), float(frame.y[i]), LANE_NAMES[int(car["lane"])],
                        float(car["speed"]), th if view.policy_steps else math.nan, 0, 0, 0, 0, False, "", "hdv",
                    ))  # fmt: skip
                continue
            count = counts[slot]
            rows.append((
                frame.time, name, float(frame.x[i]), float(frame.y[i]), LANE_NAMES[int(cars["lane"][slot])],
                float(cars["speed"][slot]), float(count["min_th"]) if view.policy_steps else math.nan,
                int(count["intervened"]), int(count["infeasible"]), int(count["aborted"]), int(count["refused"]),
                bool(changing[slot]), view.crash_kinds[slot] if name in crashed else "",
            ) + (("cav",) if mixed else ()))  # fmt: skip
        self.recorder.add(self.frame() if self.recorder.video else None, rows)
        if not view.active:
            self.finish_recording()

    def finish_recording(self) -> None:
        if self.recorder is not None:
            self.recorder.finish()
        self.recorder = None
