"""Is an episode's SUMO trajectory the same when K copies of the on-ramp share one simulation? A batched env plays
several episodes in one SUMO, so each episode's trajectory must not depend on K or on its neighbours.

    python scripts/dev/check_copies_independence.py [--copies 4] [--seeds 0 1 2 3] [--stagger 11] [--gap 0]
                                                    [--shield hss|none]

Records the SUMO commands (setSpeed, changeSublane, steps) of one random-policy episode per seed on the real env
(shielded, or with ``--shield none`` unshielded, so that episodes end in SUMO's collisions), then replays them open
loop, so that only SUMO can make a difference:

  reference  each seed alone, on the one-copy network (the env's road)
  shared     all seeds at once in one simulation of a ``--copies`` network (the package's network copier, as the
             env builds it: copy i on edges and junctions of its own, shifted ``--gap``·i m sideways; 0 puts the
             copies on the same coordinates, as in the env), seed i on copy i, its episode starting ``--stagger``·i
             steps late (the copies reset at different times, as episodes of different lengths would)

After every SUMO step it reads each car's lane position, lateral lane position, speed, angle and world position
and compares every shared episode with its reference, bit for bit (else the largest difference). The lane
position, lateral lane position and speed are SUMO's dynamics: they must be identical. The angle and the world
position are computed from the lane shapes: a copy shifted sideways may differ there in the last bits (its
shapes are other decimal numbers); with ``--gap 0`` they must be identical too. Exit status 1 otherwise.
The other half of a batched env, the policy's forward over several episodes' rows, is ``scripts/bench.py actor``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # scripts/: benchlib
from benchlib.copies import GAP_Y  # noqa: E402
from benchlib.replay import copies_command, record_commands  # noqa: E402

from marl_hss_sumo.scenario import draw_spawns, load_scenario  # noqa: E402
from marl_hss_sumo.sumo.locate import import_backend  # noqa: E402
from marl_hss_sumo.sumo.network import copy_id  # noqa: E402
from marl_hss_sumo.sumo.simulation import VTYPE_ID, Simulation  # noqa: E402

QUANTITIES = ("lane position", "lateral lane position", "speed", "angle", "x", "y")
FROM_SHAPES = ("angle", "x", "y")  # what SUMO computes from the (shifted) lane shapes, not its dynamics


class Episode:
    """One recorded episode replayed on copy ``copy`` from SUMO step ``start``: insertion as ``Simulation.reset``,
    then the commands, one ``("step",)`` at a time."""

    def __init__(
        self, scenario, sim: Simulation, seed: int, log: list, copy: int, start: int, gap: float = 0.0
    ):
        self.spawns = [(f"cav_{j}", s) for j, s in enumerate(draw_spawns(scenario.traffic, seed))]
        self.place, self.half, self.copy, self.start = sim._place, scenario.vehicle.length / 2, copy, start
        self.ids = {name: copy_id(name, copy) for name, _ in self.spawns}
        self.log, self.cursor, self.trace, self.gap = log, 0, [], gap

    def insert(self, sumo) -> None:
        for name, spawn in self.spawns:
            route, lane, pos = self.place(spawn.on_ramp, spawn.x + self.half)
            vid = self.ids[name]
            sumo.vehicle.add(vid, copy_id(route, self.copy), typeID=VTYPE_ID, depart="now", departLane=str(lane),
                             departPos=f"{pos:.6f}", departSpeed="0")  # fmt: skip
            sumo.vehicle.setSpeedMode(vid, 0)
            sumo.vehicle.setLaneChangeMode(vid, 0)
            sumo.vehicle.setSpeed(vid, spawn.speed)

    def inserted(self, sumo) -> None:
        for name, spawn in self.spawns:
            sumo.vehicle.setPreviousSpeed(self.ids[name], spawn.speed)

    def commands_until_step(self, sumo) -> bool:
        """Send the commands before the episode's next SUMO step; False once the log is done."""
        while self.cursor < len(self.log):
            entry = self.log[self.cursor]
            self.cursor += 1
            if entry[0] == "v":
                for name, v in zip(entry[1], entry[2], strict=True):
                    sumo.vehicle.setSpeed(self.ids[name], v)
            elif entry[0] == "y":
                sumo.vehicle.changeSublane(self.ids[entry[1]], entry[2])
            elif entry[0] == "step":
                return True
        return False

    def read(self, sumo) -> None:
        row = []
        present = set(sumo.vehicle.getIDList())
        for name, _ in self.spawns:
            vid = self.ids[name]
            if vid not in present:
                row.append([np.nan] * len(QUANTITIES))
                continue
            x, y = sumo.vehicle.getPosition(vid)
            row.append([sumo.vehicle.getLanePosition(vid), sumo.vehicle.getLateralLanePosition(vid),
                        sumo.vehicle.getSpeed(vid), sumo.vehicle.getAngle(vid), x, y + self.gap * self.copy])  # fmt: skip
        self.trace.append(row)


def replay(scenario, k: int, episodes: list[Episode], gap: float = 0.0) -> None:
    """All ``episodes`` in one simulation of a ``k``-copy network, each from its own start step."""
    _, command = copies_command(scenario, k, gap)
    sumo = import_backend("libsumo")
    sumo.start(command)
    try:
        running, step = [], 0
        pending = sorted(episodes, key=lambda e: e.start)
        while pending or running:
            starting = [e for e in pending if e.start == step]
            for e in starting:
                e.insert(sumo)
                pending.remove(e)
            running = [e for e in running if e.commands_until_step(sumo)]
            sumo.simulationStep()
            for e in starting:
                e.inserted(sumo)
            for e in running:
                e.read(sumo)
            running += starting
            step += 1
    finally:
        sumo.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=None, help="one per copy (default 0..copies-1)"
    )
    parser.add_argument("--stagger", type=int, default=11, help="SUMO steps between the copies' starts")
    parser.add_argument("--shield", choices=("hss", "none"), default="hss")
    parser.add_argument(
        "--gap",
        type=float,
        default=0.0,
        help=f"m between copies (default 0: on top of each other; {GAP_Y:g}: apart)",
    )
    args = parser.parse_args(argv)
    seeds = args.seeds or list(range(args.copies))
    if len(seeds) != args.copies:
        raise SystemExit(f"--seeds: give one seed per copy ({args.copies}), not {len(seeds)}")
    scenario = load_scenario("moderate")
    commands = record_commands(scenario, seeds, shield=args.shield, crashes=True)
    crashes = sum(("crash",) in log for log in commands.values())
    sim = Simulation(scenario)  # for its insertion geometry; never started
    references = []
    for seed in seeds:
        reference = Episode(scenario, sim, seed, commands[seed], copy=0, start=0)
        replay(scenario, 1, [reference])
        references.append(reference)
    shared = [
        Episode(scenario, sim, seed, commands[seed], copy=i, start=args.stagger * i, gap=args.gap)
        for i, seed in enumerate(seeds)
    ]
    replay(scenario, args.copies, shared, args.gap)
    print(f"{args.copies} copies {args.gap:g} m apart in one SUMO, starts {args.stagger} steps apart, against each "
          f"seed alone on copy 0; shield {args.shield}, {crashes} of {len(seeds)} episodes end in a crash")  # fmt: skip
    print("| copy | seed | cars | SUMO steps | " + " | ".join(QUANTITIES) + " |")
    print("|---|---|---|---|" + "---|" * len(QUANTITIES))
    identical = True
    for i, (seed, ref, got) in enumerate(zip(seeds, references, shared, strict=True)):
        a, b = np.asarray(ref.trace), np.asarray(got.trace)
        if a.shape != b.shape:
            raise SystemExit(f"copy {i}: {b.shape[0]} steps shared against {a.shape[0]} alone")
        cells = []
        for q in range(len(QUANTITIES)):
            same = np.array_equal(a[..., q], b[..., q], equal_nan=True)
            identical &= same or (args.gap != 0 and QUANTITIES[q] in FROM_SHAPES)
            cells.append("identical" if same else f"max |Δ| {np.nanmax(np.abs(a[..., q] - b[..., q])):.2e}")
        print(f"| {i} | {seed} | {a.shape[1]} | {a.shape[0]} | " + " | ".join(cells) + " |")
    if not identical:
        raise SystemExit("the shared episodes differ from the lone ones")
    print(f"{'every quantity' if args.gap == 0 else 'lane positions, lateral lane positions and speeds'}: "
          "identical in every copy")  # fmt: skip


if __name__ == "__main__":
    main()
