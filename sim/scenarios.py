"""The scenario suite's runner: fly every scene over several seeds, with and without its obstacles, and report.

    python -m sim.scenarios run [--seeds N] [--seed-offset K] [--no-references] [--jobs J] [--out FILE.md]
                                [--realism NAME] [--config FILE.toml] [PATH ...]
    python -m sim.scenarios memory SCENE --point X Y [--seed N] [--from S] [--to S]   (sim/memory_probe.py)
    python -m sim.scenarios opening [--width W] [--config FILE.toml]                 (sim/opening_probe.py)

PATH: scene files or folders of them (default: every scenarios/*.toml). Each scene is flown over
seeds scene.seed + K + k, k < N (5 by default, K 0), through sim/flight.py, once with its obstacles and
once without (same seed, same disturbances: the reference time; not with --no-references). One progress line per flight;
then a table per scene (docs/scenarios.md says what each column means), written to FILE.md too.
--config flies the map and the avoidance of a daemon configuration file (its [camera], [occupancy]
and [avoidance]; the code defaults otherwise): a tuning tried on the suite before it is flown.

Exit codes: 0 all held; 1 a collision (obstacle, ceiling or floor), an error inside the product,
or a completion missed in a scene that expects one; 78 a scene file or the configuration is invalid
(one line per problem, naming the dotted field), like the daemon's.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import statistics
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from companiond.config import EX_CONFIG, Config
from companiond.config_files import ConfigError, load_config
from sim.flight import DRIFT_FREE, HARSH, IDEAL, FlightResult, Realism, fly_scene
from sim.memory_probe import format_sample, trace_memory
from sim.opening_probe import format_survey, survey
from sim.scene import Scene, SceneError, load_scene

REALISMS = {"default": Realism(), "ideal": IDEAL, "harsh": HARSH, "drift-free": DRIFT_FREE}
"""The harness's realisms by their --realism name (sim/flight.py)."""
DEFAULT_FOLDER = Path(__file__).resolve().parent.parent / "scenarios"
DEFAULT_SEEDS = 5


@dataclass(frozen=True, slots=True)
class Job:
    scene: Scene
    seed: int
    with_obstacles: bool
    realism: Realism
    config: Config | None = None


def scene_paths(paths: Iterable[str | Path]) -> list[Path]:
    """Scene files named, or found in the folders named (sorted *.toml); the default folder if none."""
    found: list[Path] = []
    for entry in [Path(p) for p in paths] or [DEFAULT_FOLDER]:
        found.extend(sorted(entry.glob("*.toml")) if entry.is_dir() else [entry])
    return found


def load_scenes(paths: Iterable[Path]) -> list[Scene]:
    """Every scene, or SceneError listing the problems of every bad file (and duplicate names) at once."""
    scenes: list[Scene] = []
    problems: list[str] = []
    for path in paths:
        try:
            scenes.append(load_scene(path))
        except SceneError as exc:
            problems.extend(f"{exc.source}: {line}" if not line.startswith(exc.source) else line
                            for line in exc.problems)
    names = [s.name for s in scenes]
    problems.extend(f"scene name {name!r} is used by more than one file" for name in sorted(set(names))
                    if names.count(name) > 1)
    if problems:
        raise SceneError("scenarios", problems)
    return scenes


def _fly(job: Job) -> FlightResult:
    return fly_scene(job.scene, job.seed, job.with_obstacles, config=job.config, realism=job.realism)


def fly_all(scenes: list[Scene], seeds: int, jobs: int = 1, progress: bool = False,
            realism: Realism | None = None, references: bool = True,
            config: Config | None = None, seed_offset: int = 0) -> list[FlightResult]:
    """Every flight of every scene (seeds seed + seed_offset + k, k < seeds; and its obstacle-free reference
    unless `references` is False), in `jobs` processes if > 1, with `config`'s map and avoidance (the
    defaults if None). Results come back in a fixed order, whatever order the workers finish in."""
    realism = realism if realism is not None else Realism()
    kinds = (True, False) if references else (True,)
    work = [Job(scene, scene.seed + seed_offset + k, with_obstacles, realism, config) for scene in scenes
            for k in range(seeds) for with_obstacles in kinds]
    results: list[FlightResult] = []
    started = time.perf_counter()
    if jobs > 1:
        with multiprocessing.get_context("spawn").Pool(jobs) as pool:
            for result in pool.imap_unordered(_fly, work):
                results.append(result)
                if progress:
                    _progress(result, len(results), len(work), started)
    else:
        for job in work:
            results.append(_fly(job))
            if progress:
                _progress(results[-1], len(results), len(work), started)
    order = {(j.scene.name, j.seed, j.with_obstacles): i for i, j in enumerate(work)}
    return sorted(results, key=lambda r: order[(r.scene, r.seed, r.with_obstacles)])


def _progress(r: FlightResult, done: int, total: int, started: float) -> None:
    kind = "obstacles" if r.with_obstacles else "free     "
    outcome = ("ERROR " + (r.error or "")) if r.error else (
        f"completed {r.time_s:5.1f} s" if r.completed else f"not completed ({r.waypoints_reached} wp)")
    print(f"[scenarios {done:3d}/{total} {time.perf_counter() - started:6.0f} s] {r.scene:24s} seed {r.seed:3d} "
          f"{kind} {outcome}, clearance {r.min_clearance_m:+.2f} m, stall {r.longest_stall_s:4.1f} s "
          f"({r.frames} frames in {r.wall_s:.1f} s)", flush=True)


@dataclass(frozen=True, slots=True)
class SceneSummary:
    scene: Scene
    flights: list[FlightResult]
    references: list[FlightResult]

    @property
    def collisions(self) -> int:
        return sum(f.collided or f.floor_contact for f in self.flights)

    @property
    def errors(self) -> int:
        return sum(f.error is not None for f in self.flights)

    @property
    def completed(self) -> int:
        return sum(f.completed for f in self.flights)

    @property
    def failed(self) -> bool:
        missed = self.scene.expect_complete and self.completed < len(self.flights)
        return bool(self.collisions or self.errors or missed)

    def time_ratio(self) -> float | None:
        """Median over the seeds completed both ways of time with obstacles / time without."""
        free = {r.seed: r.time_s for r in self.references}
        ratios = [f.time_s / t for f in self.flights if f.time_s is not None and (t := free.get(f.seed))]
        return statistics.median(ratios) if ratios else None


def summarise(scenes: list[Scene], results: list[FlightResult]) -> list[SceneSummary]:
    return [SceneSummary(s, [r for r in results if r.scene == s.name and r.with_obstacles],
                         [r for r in results if r.scene == s.name and not r.with_obstacles]) for s in scenes]


def table(summaries: list[SceneSummary]) -> str:
    """The report's Markdown table, one row per scene."""
    lines = ["| scene | expect | seeds | collisions | completed | time / free (median) | min clearance | "
             "min floor | longest stall | errors |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        n = len(s.flights)
        ratio = s.time_ratio()
        floors = [f.min_floor_m for f in s.flights if f.min_floor_m is not None]
        completed = f"{s.completed}/{n}" if s.scene.expect_complete else f"({s.completed}/{n})"
        lines.append(
            f"| {s.scene.name} | {'complete' if s.scene.expect_complete else 'trap'} | {n} | {s.collisions} | "
            f"{completed} | {'-' if ratio is None else f'{ratio:.2f}'} | "
            f"{min(f.min_clearance_m for f in s.flights):+.2f} m | "
            f"{f'{min(floors):.2f} m' if floors else '-'} | {max(f.longest_stall_s for f in s.flights):.1f} s | "
            f"{s.errors} |")
    return "\n".join(lines)


def failures(summaries: list[SceneSummary]) -> list[str]:
    """One line per failed flight: what went wrong, when and where (scene frame)."""
    lines = []
    for s in summaries:
        for f in s.flights:
            what = [w for w, bad in (("collision", f.collided), ("floor contact", f.floor_contact),
                                     (f"error: {f.error}", f.error is not None),
                                     ("not completed", s.scene.expect_complete and not f.completed)) if bad]
            if what:
                lines.append(f"- {s.scene.name} seed {f.seed}: {', '.join(what)}; {_where(f)}; "
                             f"{f.waypoints_reached}/{len(s.scene.operator.waypoints_m)} waypoints")
    return lines


CLOSE_CALL_M = 0.05
"""A flight that came this close to a box without touching it is listed under "Close calls": within the
estimate's drift of a few seconds, one the table's per-scene minimum does not tell apart from the rest."""


def _where(f: FlightResult) -> str:
    x, y, z = f.min_clearance_at_m
    return (f"min clearance {f.min_clearance_m:+.2f} m at t = {f.min_clearance_at_s:.1f} s, "
            f"({x:.2f}, {y:.2f}, {z:.2f}) m")


def close_calls(summaries: list[SceneSummary], within_m: float = CLOSE_CALL_M) -> list[str]:
    """One line per flight without contact whose clearance came below `within_m`, closest first."""
    close = sorted(((f.min_clearance_m, s.scene.name, f) for s in summaries for f in s.flights
                    if 0.0 <= f.min_clearance_m < within_m), key=lambda item: (item[0], item[1], item[2].seed))
    return [f"- {name} seed {f.seed}: {_where(f)}; {f.waypoints_reached} waypoint(s) reached" for _, name, f in close]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.scenarios", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="fly the scenes and print the table")
    run.add_argument("paths", nargs="*", help="scene files or folders (default: scenarios/)")
    run.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, help="seeds per scene (default 5)")
    run.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    run.add_argument("--out", type=Path, help="also write the report (Markdown) here")
    run.add_argument("--seed-offset", type=int, default=0,
                     help="fly seeds seed + OFFSET + k instead of seed + k: seeds beyond the suite's own (5 seeds "
                          "do not tell a contact rate of one in six from none; docs/occupancy.md)")
    run.add_argument("--no-references", action="store_true",
                     help="skip the obstacle-free flights (half the time; no time ratio)")
    memory = commands.add_parser("memory", help="fly one scene and print where the map remembers a point of it "
                                                 "(sim/memory_probe.py)")
    memory.add_argument("path", type=Path, help="the scene file")
    memory.add_argument("--seed", type=int, help="default: the scene's own")
    memory.add_argument("--point", type=float, nargs=2, required=True, metavar=("X", "Y"),
                        help="scene frame (x forward, y left), metres: an edge's corner, say")
    memory.add_argument("--from", dest="from_s", type=float, default=0.0, help="first sample, s")
    memory.add_argument("--to", dest="to_s", type=float, default=math.inf, help="last sample, s")
    memory.add_argument("--every", type=float, default=0.25, help="seconds between samples")
    opening = commands.add_parser("opening", help="fly the map alone, drift-free, straight at a door and print how "
                                                   "far inside its true edges it remembers them (sim/opening_probe.py)")
    opening.add_argument("--width", type=float, default=1.1, help="the door's width, m (default 1.1)")
    opening.add_argument("--config", type=Path, help="a daemon configuration file: its [camera], [occupancy] and "
                                                     "[avoidance] (default: the code defaults)")
    for sub in (run, memory):
        sub.add_argument("--realism", choices=tuple(REALISMS), default="default",
                         help="ideal: perfect estimates and camera, instant response (to tell method from "
                              "robustness); harsh: the default plus a velocity bias of constant sign (0.02-0.05 m/s); "
                              "drift-free: the default without the velocity estimate's correlated error (to tell a "
                              "rule's failure from memory moved by drift)")
        sub.add_argument("--config", type=Path, help="a daemon configuration file: fly its [camera], [occupancy] "
                                                     "and [avoidance] (default: the code defaults)")
    args = parser.parse_args(argv)
    if args.command == "memory":
        return _memory(args, parser)
    if args.command == "opening":
        return _opening(args, parser)
    if args.seeds < 1 or args.jobs < 1 or args.seed_offset < 0:
        parser.error("--seeds and --jobs must be at least 1, --seed-offset at least 0")
    loaded = _load(scene_paths(args.paths), args.config)
    if loaded is None:
        return EX_CONFIG
    scenes, config = loaded
    started = time.perf_counter()
    results = fly_all(scenes, args.seeds, args.jobs, progress=True, realism=REALISMS[args.realism],
                      references=not args.no_references, config=config, seed_offset=args.seed_offset)
    wall = time.perf_counter() - started
    summaries = summarise(scenes, results)
    flown = sum(r.flown_s for r in results)
    frame_ms = 1000.0 * sum(r.wall_s for r in results) / sum(r.frames for r in results)
    report = "\n".join([table(summaries), "",
                        f"{len(results)} flights ({len(scenes)} scenes x {args.seeds} seeds"
                        f"{f' from seed + {args.seed_offset}' if args.seed_offset else ''}, "
                        f"{'with obstacles only' if args.no_references else 'with and without obstacles'}, "
                        f"{args.realism} realism{f', {args.config}' if args.config else ''}), "
                        f"{flown:.0f} s simulated in {wall:.0f} s of wall "
                        f"time with {args.jobs} process(es); {frame_ms:.1f} ms per frame.",
                        *(["", "Failures:", *failures(summaries)] if any(s.failed for s in summaries) else []),
                        *(["", f"Close calls (no contact, clearance below {CLOSE_CALL_M:.2f} m):", *close]
                          if (close := close_calls(summaries)) else [])])
    print(report)
    if args.out is not None:
        args.out.write_text(report + "\n", encoding="utf-8")
    return 1 if any(s.failed for s in summaries) else 0


def _load(paths: list[Path], config_path: Path | None) -> tuple[list[Scene], Config | None] | None:
    """The scenes and the configuration file (None: the code defaults), or None after printing one line per
    problem to stderr, each naming its file (as `companiond check-config` does)."""
    try:
        scenes = load_scenes(paths)
    except SceneError as exc:
        print("\n".join(exc.problems), file=sys.stderr)
        return None
    ok, config = _load_config(config_path)
    return (scenes, config) if ok else None


def _load_config(config_path: Path | None) -> tuple[bool, Config | None]:
    """(True, the configuration file or None for the code defaults), or (False, None) after printing one line
    per problem to stderr, each naming the file."""
    try:
        return True, (load_config(config_path) if config_path is not None else None)
    except ConfigError as exc:
        print("\n".join(line if line.startswith(str(config_path)) else f"{config_path}: {line}"
                        for line in exc.problems), file=sys.stderr)
        return False, None


def _memory(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.every <= 0.0 or not args.to_s >= args.from_s:
        parser.error("--every must be positive and --to not before --from")
    loaded = _load([args.path], args.config)
    if loaded is None:
        return EX_CONFIG
    (scene,), config = loaded
    point = (args.point[0], args.point[1])
    seed = scene.seed if args.seed is None else args.seed
    _, result = trace_memory(scene, seed, point, args.from_s, args.to_s, args.every, REALISMS[args.realism], config,
                             on_sample=lambda sample: print(format_sample(sample, point), flush=True))
    x, y, z = result.min_clearance_at_m
    print(f"{scene.name} seed {seed}: {'completed' if result.completed else 'not completed'}, min clearance "
          f"{result.min_clearance_m:+.2f} m at t = {result.min_clearance_at_s:.1f} s, ({x:.2f}, {y:.2f}, {z:.2f}) m")
    return 0


def _opening(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if not 0.3 <= args.width <= 3.0:
        parser.error("--width must be within 0.3-3.0 m")
    ok, config = _load_config(args.config)
    if not ok:
        return EX_CONFIG
    print(format_survey(args.width, survey(args.width, config)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
