"""The SUMO commands of an episode, recorded on the real env and replayed through libsumo with nothing else (the
floor under the env's step), and the SUMO command line of a road with several copies."""

from __future__ import annotations

import time

from benchlib.episodes import run_env_episodes
from marl_hss_sumo.env import MergeEnv
from marl_hss_sumo.sumo.network import build_network
from marl_hss_sumo.sumo.simulation import Simulation


class CommandRecorder:
    """Records what a :class:`Simulation` sends SUMO (``("v", names, speeds)``, ``("y", name, distance)``,
    ``("step",)``, and ``("crash",)`` after a step with a crash) into ``episodes[seed]`` between :meth:`start`
    and :meth:`stop`. It wraps the simulation's methods: a benchmark's instrument, not part of the env."""

    def __init__(self, sim: Simulation) -> None:
        self.episodes: dict[int, list] = {}
        self.log: list | None = None
        set_speeds, move_lateral, step = sim.set_speeds, sim.move_lateral, sim.step

        def rec_set_speeds(names, speeds):
            if self.log is not None:
                self.log.append(("v", list(names), [float(v) for v in speeds]))
            return set_speeds(names, speeds)

        def rec_move_lateral(name, distance):
            if self.log is not None:
                self.log.append(("y", name, float(distance)))
            return move_lateral(name, distance)

        def rec_step(*args, **kwargs):
            if self.log is not None:
                self.log.append(("step",))
            events = step(*args, **kwargs)
            if events.crashes and self.log is not None:
                self.log.append(("crash",))
            return events

        sim.set_speeds, sim.move_lateral, sim.step = rec_set_speeds, rec_move_lateral, rec_step

    def start(self, seed: int) -> None:
        self.log = self.episodes[seed] = []

    def stop(self) -> None:
        self.log = None


def record_commands(
    scenario, seeds: list[int], shield: str = "hss", crashes: bool = False
) -> dict[int, list]:
    """The SUMO commands of one random-policy episode per seed. ``crashes`` False: refuse an episode that
    crashed (SUMO removes crashed cars, so a bare replay would command cars that are gone)."""
    env = MergeEnv(scenario, shield=shield)
    recorder = CommandRecorder(env.sim)
    run_env_episodes(env, seeds, recorder)
    env.close()
    for seed, log in recorder.episodes.items():
        if ("crash",) in log and not crashes:
            raise SystemExit(
                f"seed {seed} crashed with the shield {shield}: pick other seeds for the bare replay"
            )
    return recorder.episodes


def replay_bare(scenario, seeds: list[int], commands: dict[int, list]) -> dict[str, float]:
    """The recorded commands replayed through libsumo directly (setSpeed, changeSublane, simulationStep), after
    the env's own reset (the same insertion); seconds of the replay and SUMO steps."""
    env = MergeEnv(scenario, shield="none")  # only for its Simulation and its reset
    sim = env.sim
    step_s = 0.0
    sim_steps = 0
    for seed in seeds:
        env.reset(seed=seed)
        api = sim.api
        set_speed, change_sublane, simulation_step = (
            api.vehicle.setSpeed,
            api.vehicle.changeSublane,
            api.simulationStep,
        )
        ids = {name: sim.sumo_id(name) for name in sim.names}  # resolved before the clock starts
        log = [
            ("v", [ids[n] for n in e[1]], e[2])
            if e[0] == "v"
            else ("y", ids[e[1]], e[2])
            if e[0] == "y"
            else e
            for e in commands[seed]
        ]
        t0 = time.perf_counter()
        for entry in log:
            kind = entry[0]
            if kind == "v":
                for vid, v in zip(entry[1], entry[2], strict=True):
                    set_speed(vid, v)
            elif kind == "y":
                change_sublane(entry[1], entry[2])
            elif kind == "step":
                simulation_step()
                sim_steps += 1
        step_s += time.perf_counter() - t0
    env.close()
    return {"step_s": step_s, "sim_steps": sim_steps, "reset_s": 0.0, "episode_s": 0.0}


def copies_command(scenario, copies: int, gap: float = 0.0, seed: int = 0) -> tuple[Simulation, list[str]]:
    """A :class:`Simulation` of ``copies`` copies of the road (never started: for its insertion geometry) and
    the SUMO command line of the env's own settings and routes, on the package's several-copy network with copy
    i shifted ``gap``·i m sideways (0: the env's network, every copy on the same coordinates)."""
    sim = Simulation(scenario, copies=copies)
    command = sim.command(seed=seed)
    if gap:
        command[command.index("-n") + 1] = str(build_network(copies=copies, spacing=gap).net_file)
    return sim, command
