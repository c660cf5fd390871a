"""Watching episodes: top-down frames, videos, telemetry, episode plots, sumo-gui live and screenshots."""

from __future__ import annotations

import importlib.util
import os
import shutil

import imageio.v3 as iio
import numpy as np
import pandas as pd
import pytest

from marl_hss_sumo import render
from marl_hss_sumo.audit import make_policy
from marl_hss_sumo.env.merge_env import MergeEnv
from marl_hss_sumo.scenario import load_scenario

pytestmark = pytest.mark.sumo
HEADLESS_GUI = pytest.mark.skipif(
    not shutil.which("Xvfb") and not os.environ.get("DISPLAY"),
    reason="sumo-gui needs a display or Xvfb (apt-get install xvfb)",
)


def _episode(env: MergeEnv, seed: int, policy: str = "aggressive", options=None, frames=False):
    act, rng = make_policy(policy), np.random.default_rng(seed)
    env.reset(seed=seed, options=options)
    shown = [env.render()] if frames else []
    steps = 0
    while env.agents:
        env.step(act(env, rng))
        steps += 1
        if frames:
            shown.append(env.render())
    return steps, shown


def _car_pixels(frame: np.ndarray, state: int) -> np.ndarray:
    """(row, column) of every pixel drawn in a state's colour."""
    return np.argwhere(np.all(frame == np.array(render.STATE_COLOURS[state], np.uint8), axis=-1))


def test_rgb_array_frames_show_the_road_and_moving_cars():
    env = MergeEnv(load_scenario("moderate"), shield="hss", render_mode="rgb_array")
    try:
        steps, frames = _episode(env, seed=3, frames=True)
    finally:
        env.close()
    first, later = frames[0], frames[10]
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3 and len(frames) == steps + 1
    assert len(np.unique(first.reshape(-1, 3), axis=0)) > 5  # road, grass, markings, cars, text: not blank
    drawn = [np.vstack([_car_pixels(f, s) for s in range(len(render.STATE_COLOURS))]) for f in (first, later)]
    assert len(drawn[0]) > 50 and len(drawn[1]) > 50
    assert drawn[1][:, 1].mean() > drawn[0][:, 1].mean() + 20  # the cars moved to the right


def test_the_unshielded_crash_is_drawn_and_logged(tmp_path):
    env = MergeEnv(load_scenario("moderate"), shield="none")
    video, telemetry = tmp_path / "crash.gif", tmp_path / "crash.csv"
    try:
        steps, _ = _episode(env, seed=7, options={"video_file": str(video), "telemetry_file": str(telemetry)})
    finally:
        env.close()
    frames = iio.imread(video)
    rows = pd.read_csv(telemetry)
    assert len(frames) == steps + 1 == rows["time"].nunique()  # the reset's frame, then one per policy step
    assert list(rows.columns) == list(render.TELEMETRY_COLUMNS)  # pure-CAV traffic: no kind column
    assert rows["crash"].notna().sum() >= 1  # the aggressive unshielded merge crashes on this seed
    assert len(_car_pixels(frames[-1], render.CRASHED)) > 10  # and the last frame shows it
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically: no temporary file left


@pytest.mark.skipif(not importlib.util.find_spec("imageio_ffmpeg"), reason="needs the video extra")
def test_an_mp4_video_has_one_frame_per_policy_step(tmp_path):
    env = MergeEnv(load_scenario("light"), shield="hss")
    try:
        steps, _ = _episode(env, seed=1, options={"video_file": str(tmp_path / "episode.mp4")})
    finally:
        env.close()
    assert sum(1 for _ in iio.imiter(tmp_path / "episode.mp4")) == steps + 1


def test_a_bad_video_name_is_refused_before_the_episode():
    env = MergeEnv(load_scenario("light"), shield="hss")
    try:
        with pytest.raises(ValueError, match="use a .gif or .mp4"):
            env.reset(seed=0, options={"video_file": "episode.avi"})
    finally:
        env.close()


def test_plot_episode_writes_the_three_panels(tmp_path):
    from marl_hss_sumo.plots import episode_from_fcd, plot_episode

    env = MergeEnv(load_scenario("light"), shield="hss")
    fcd, telemetry = tmp_path / "episode.xml", tmp_path / "episode.csv"
    try:
        _episode(env, seed=2, options={"fcd_file": str(fcd), "telemetry_file": str(telemetry)})
    finally:
        env.close()
    from_fcd = episode_from_fcd(fcd)
    logged = pd.read_csv(telemetry)
    # the FCD's headways (the env's own neighbour search on the recorded positions) reproduce the env's log: its
    # minimum over the policy step's SUMO steps, read before each of them (the FCD rows at t - 3·dt ... t - dt)
    dt = env.dt
    compared = 0
    for row in logged[np.isfinite(logged["time_headway"])].itertuples():
        window = from_fcd[
            (from_fcd["agent"] == row.agent)
            & from_fcd["time"].between(row.time - 3.5 * dt, row.time - 0.5 * dt)
        ]
        if len(window) == 3 and np.isfinite(window["time_headway"]).all():
            assert window["time_headway"].min() == pytest.approx(row.time_headway, abs=1e-3)
            compared += 1
    assert compared > 50
    for frame, name in ((logged, "logged"), (from_fcd, "fcd")):
        written = plot_episode(frame, tmp_path / name)
        assert [p.suffix for p in written] == [".png", ".pdf"] and all(
            p.stat().st_size > 10_000 for p in written
        )


@HEADLESS_GUI
def test_replay_screenshot_shows_the_road(tmp_path):
    import subprocess
    import sys

    env = MergeEnv(load_scenario("light"), shield="hss")
    fcd = tmp_path / "episode.xml"
    try:
        _episode(env, seed=2, options={"fcd_file": str(fcd)})
    finally:
        env.close()
    shot = tmp_path / "shot.png"
    proc = subprocess.run(
        [sys.executable, "-m", "marl_hss_sumo.cli", "replay", str(fcd), "--screenshot", str(shot), "--at", "5"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    image = iio.imread(shot)
    assert image.shape[0] > 100 and image.shape[1] > 300
    colours = {tuple(c[:3]) for c in np.unique(image.reshape(-1, image.shape[-1]), axis=0)}
    assert len(colours) >= 3 and (255, 255, 0) in colours  # background, road, and the (yellow) cars


@HEADLESS_GUI
def test_human_mode_plays_sumo_gui_at_real_time_with_state_colours():
    import time

    from marl_hss_sumo.sumo.replay import display

    with display():
        env = MergeEnv(load_scenario("light"), shield="hss", render_mode="human")
        try:
            env.reset(seed=1)
            start = time.perf_counter()
            for _ in range(5):
                env.step({agent: 3 for agent in env.agents})
            elapsed = time.perf_counter() - start
            colours = {env.sim.api.vehicle.getColor(v)[:3] for v in env.sim.api.vehicle.getIDList()}
        finally:
            env.close()
    assert elapsed >= 5 * 3 * env.dt * 0.9  # paced to real time
    assert colours <= set(render.STATE_COLOURS)
