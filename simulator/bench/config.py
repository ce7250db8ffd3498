"""What ``magician-bench`` runs: the suites, the planner settings a run fixes, the sweeps, and the
list of runs with the keys that make the bench resumable."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Optional

from magician.schemas import DEFAULT_OCCUPANCY_WEIGHTS, STRATEGY_NAMES, PlannerOptions, PlanParams, default_discount
from magician.schemas.messages import PLANNING_SCALE

COMPOUND_SCENES = ("compound_courtyard", "compound_arcade", "compound_village")
"""The hard tier's outdoor compounds (``scenes/procedural_compound.py``), flown over on an 8 m grid."""
DRONE_INTERIOR_SCENES = ("hall", "church")
"""The hard tier's drone interiors (``scenes/procedural_hall.py``): indoor scenes explored by a drone."""
OUTDOOR_SCENES = ("castle", "fortress", "cathedral", "bridge", "lattice_tower", "amphitheatre", "statue", *COMPOUND_SCENES)
INDOOR_SCENES = ("indoor_simple", "indoor_normal", "indoor_hard", "indoor_insane", *DRONE_INTERIOR_SCENES)
STRATEGIES = STRATEGY_NAMES
SUITE_STRATEGIES = ("magician", "greedy", "frontier", "random")
"""What a suite runs unless it says otherwise: the four strategies every recorded suite has run. The
baselines added with issue 14 (``scone``, ``fisher``) run on request (``--strategies``), so the
suites' cost and the runs they resume stay what they were."""
RESULTS_FILE = "results.jsonl"


class BenchError(RuntimeError):
    """The bench cannot go on (its daemon does not start, a scene does not load); nothing is lost:
    the runs written so far stay in ``results.jsonl``."""


class BenchConfigError(ValueError):
    """Bad arguments: unknown scene, strategy or sweep parameter, a value out of range."""


_PLAN = PlanParams()


@dataclass(frozen=True)
class PlannerSettings:
    """The planner knobs a run fixes, always resolved to numbers (the planner's defaults where not
    given), so that a run keyed with a default and one keyed with the same value spelt out are the
    same run."""

    horizon: int = _PLAN.horizon
    beam_width: int = _PLAN.beam_width
    execute_steps: int = _PLAN.execute_steps
    planning_scale: float = PLANNING_SCALE
    proxy_density: float = PlannerOptions().proxy_density
    occupancy: str = PlannerOptions().occupancy
    discount: Optional[float] = None  # None: the robot's (default_discount), resolved per scene by on_robot
    occupancy_weights: Optional[str] = None  # a 'learned' model's weights by name; None: the shipped default
    gain_stall_plans: Optional[int] = None  # None: the planner's, resolved by on_robot (0 where it does nothing)

    def __post_init__(self) -> None:
        # Validated once, here, with the wire contract's own limits.
        from pydantic import ValidationError

        try:
            PlanParams(horizon=self.horizon, beam_width=self.beam_width, execute_steps=self.execute_steps,
                       discount=self.discount, **({} if self.gain_stall_plans is None else
                                                  {"gain_stall_plans": self.gain_stall_plans}))
            PlannerOptions(proxy_density=self.proxy_density, occupancy=self.occupancy,
                           occupancy_weights=self.occupancy_weights)
        except ValidationError as exc:
            raise BenchConfigError(f"invalid planner settings {self.as_dict()}: {exc.errors()[0]['msg']}") from None
        if not 0.0 < self.planning_scale <= 1.0:
            raise BenchConfigError(f"planning_scale must be in (0, 1], got {self.planning_scale}")

    def replace(self, **changes) -> "PlannerSettings":
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        return {
            "horizon": int(self.horizon), "beam_width": int(self.beam_width), "execute_steps": int(self.execute_steps),
            "planning_scale": float(self.planning_scale), "proxy_density": float(self.proxy_density),
            # Added later: spelt out only when not the default, so that the keys of runs recorded
            # before these settings existed stay the keys of the same runs (the bench resumes them).
        } | canonical_settings({"occupancy": self.occupancy, "occupancy_weights": self.weights_name,
                                **({} if self.discount is None else {"discount": float(self.discount)}),
                                **({} if self.gain_stall_plans is None else
                                   {"gain_stall_plans": int(self.gain_stall_plans)})})

    @property
    def weights_name(self) -> Optional[str]:
        """The learned model's weights by name, the default spelt out (a row of other weights, the
        shipped default of an earlier version included, is never taken for this run); None for the
        other models."""
        if self.occupancy != "learned":
            return None
        return self.occupancy_weights or DEFAULT_OCCUPANCY_WEIGHTS

    def on_robot(self, kind: str) -> "PlannerSettings":
        """These settings for a robot of action-space ``kind``: the discount resolved to the default
        of that robot with this occupancy model where none was given (what the planner would pick),
        so a run's key says what ran."""
        return self if self.discount is not None else self.replace(discount=default_discount(kind, self.occupancy))

    def for_strategy(self, strategy: str) -> "PlannerSettings":
        """These settings with ``gain_stall_plans`` resolved where none was given: the planner's
        for magician with a model other than geometric, else 0, since only magician falls back on
        the geometric shell and the geometric model never on itself (those rows keep the keys they
        had before the setting existed)."""
        if self.gain_stall_plans is not None:
            return self
        falls_back = strategy == "magician" and self.occupancy != "geometric"
        return self.replace(gain_stall_plans=PlanParams().gain_stall_plans if falls_back else 0)


LEGACY_DISCOUNT = 0.7
"""The discount every run had before it depended on the robot (issue 12): rows recorded then do not
spell it out."""
LATE_SETTINGS = {"occupancy": PlannerOptions().occupancy, "discount": LEGACY_DISCOUNT, "occupancy_weights": None,
                 "gain_stall_plans": 0}
"""Settings added after runs were first recorded, with the value such rows ran at: a settings dict
spells them out only when they differ from it (see ``PlannerSettings.as_dict``)."""


def setting_of(settings: dict, name: str):
    """``settings[name]``, or the value a row recorded without it ran at."""
    return settings[name] if name in settings else LATE_SETTINGS[name]


def canonical_settings(settings: dict) -> dict:
    """``settings`` with the late settings left out where they have their default value."""
    return {k: v for k, v in settings.items() if not (k in LATE_SETTINGS and v == LATE_SETTINGS[k])}


@dataclass(frozen=True)
class SweepParameter:
    """A planner setting ``--sweep NAME=V1,V2`` may vary, and the strategies it means something
    for (greedy is N_b = N_d = 1 by definition; frontier and random have no gain to tune)."""

    name: str
    type: type
    strategies: tuple[str, ...]
    help: str


SWEEPS = {
    p.name: p
    for p in (
        SweepParameter("horizon", int, ("magician",), "look-ahead N_d (supplementary Table 8: 10,15,20,25,30,50)"),
        SweepParameter("proxy_density", float, ("magician", "greedy", "scone", "fisher"),
                       "proxy points relative to the planner's default (Table 9: 0.5,1,2,4)"),
        SweepParameter("beam_width", int, ("magician",), "beam width N_b (paper Fig. 7: 1..10)"),
        SweepParameter("planning_scale", float, ("magician", "greedy", "fisher"),
                       "planning render resolution relative to the sensor's (default 0.125)"),
        SweepParameter("execute_steps", int, ("magician",), "moves executed per plan N_f (paper Fig. 8)"),
        SweepParameter("occupancy", str, ("magician", "greedy", "frontier", "scone", "fisher"),
                       "occupancy model: geometric, shell_fill, learned (issue 11)"),
        SweepParameter("occupancy_weights", str, ("magician", "greedy", "frontier", "scone", "fisher"),
                       "weights of the learned model, by name (with --occupancy learned; extra ones from "
                       "--occupancy-weights DIR)"),
        SweepParameter("discount", float, ("magician",), "discount gamma of the accumulated gain (0.7, 0.85, 1.0)"),
        SweepParameter("gain_stall_plans", int, ("magician",),
                       "low-gain plans in a row before a non-geometric model falls back on the shell (0: never)"),
    )
}


@dataclass(frozen=True)
class Suite:
    """A named set of runs: scenes x strategies x the first ``starts`` start poses, ``steps`` moves
    each, at ``planner`` settings; novel views are ``novel_views`` rounds of ``novel_candidates``
    random poses (supplementary B.1 uses 15 x 100)."""

    name: str
    description: str
    scenes: tuple[str, ...]
    strategies: tuple[str, ...] = SUITE_STRATEGIES
    starts: int = 5
    steps: int = 100
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    novel_views: int = 15
    novel_candidates: int = 100


SUITES = {
    "default": Suite(
        name="default",
        description="the paper's protocol: 6 outdoor scenes (castle, cathedral, bridge, lattice_tower, "
        "amphitheatre, statue) and 3 indoor floors (simple, normal, hard; planar robot), 5 starts, 100 steps, "
        "all four strategies at the planner's defaults (N_b = N_d = 10, N_f = 1), 15 x 100 novel views",
        scenes=("castle", "cathedral", "bridge", "lattice_tower", "amphitheatre", "statue",
                "indoor_simple", "indoor_normal", "indoor_hard"),
    ),
    "quick": Suite(
        name="quick",
        description="a smoke test of the whole pipeline (CI runs it): statue and indoor_simple, 1 start, 8 steps, "
        "all four strategies at the planner's defaults; only the novel views are lightened (5 rounds of 20 "
        "candidates instead of 15 x 100: on the indoor floor the full selection alone takes a minute)",
        scenes=("statue", "indoor_simple"),
        starts=1,
        steps=8,
        novel_views=5,
        novel_candidates=20,
    ),
    "hard": Suite(
        name="hard",
        description="scenes greedy does not saturate: 3 outdoor compounds over 100 m across (compound_courtyard and "
        "compound_arcade flown over on an 8 m grid with a 35 m sensor; open:compound_village, the village written "
        "once as a non-watertight OBJ under the cache folder and loaded like a user's mesh file, with its auto "
        "spec), 2 drone interiors (hall, church: a grid inside, a 25 m sensor) and 2 multi-room floors "
        "(indoor_hard, indoor_insane; planar robot), 3 starts, 100 steps, magician, greedy and random at the "
        "planner's defaults (not frontier: its search over the compounds' 48k-pose grids takes ~6 s a step), "
        "15 x 100 novel views; under an hour on 2 cores",
        scenes=("compound_courtyard", "compound_arcade", "open:compound_village", "hall", "church",
                "indoor_hard", "indoor_insane"),
        strategies=("magician", "greedy", "random"),
        starts=3,
        steps=100,
    ),
}


@dataclass(frozen=True)
class Run:
    """One episode of the bench. ``sweep`` labels a run a sweep asked for (``(name, value)``); it
    does not enter the key: a sweep value equal to the base setting *is* the base run."""

    scene: str
    strategy: str
    start: int
    steps: int
    seed: int
    settings: PlannerSettings
    sweep: tuple[tuple[str, float], ...] = ()

    def settings_on(self, scene) -> PlannerSettings:
        """The settings this run has on ``scene``: the robot's discount and the strategy's shell
        fallback where none was given."""
        return self.settings.on_robot(scene.spec.action_space().kind).for_strategy(self.strategy)

    def key(self, scene) -> str:
        """The key of this run on ``scene`` (its loaded :class:`~magician.simulator.scenes.mesh.Scene`).

        A planar robot with the cylinder body (issue 12) adds ``"body"``: runs recorded with the
        sphere body keep their keys and are not taken for runs of the cylinder. One whose moves are
        not the old 30-degree turns without turn-and-drive moves adds ``"turn_deg"`` and ``"arcs"``
        (the scene's hash is its mesh's, blind to the spec)."""
        settings = self.settings_on(scene).as_dict()
        if scene.spec.robot == "planar":
            planar = scene.spec.planar
            if planar.body != "sphere":
                settings["body"] = planar.body
            if (planar.turn_deg, planar.arcs) != (LEGACY_TURN_DEG, False):
                settings["turn_deg"], settings["arcs"] = planar.turn_deg, planar.arcs
        return run_key(scene.name, scene.hash, self.strategy, self.start, self.steps, self.seed, settings)

    def label(self) -> str:
        swept = "".join(f" {name}={value:g}" if isinstance(value, (int, float)) else f" {name}={value}"
                        for name, value in self.sweep)
        return f"{self.scene}/{self.strategy}/start{self.start}{swept}"


LEGACY_TURN_DEG = 30.0
"""The planar robots' turn before turn-and-drive moves and 60-degree turns (issue 12): runs of it keep
their keys."""


def run_key(scene: str, scene_hash: str, strategy: str, start: int, steps: int, seed: int, settings: dict) -> str:
    """The identity of a run's result, as a canonical JSON string (stored in each row)."""
    return json.dumps([scene, scene_hash, strategy, int(start), int(steps), int(seed),
                       {k: settings[k] for k in sorted(settings)}], separators=(",", ":"))


def parse_sweep(text: str) -> tuple[str, list]:
    """``NAME=V1,V2,...`` -> (name, typed values), e.g. ``horizon=10,15,20``."""
    name, sep, values = text.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or not values.strip():
        raise BenchConfigError(f"--sweep wants NAME=V1,V2,... (e.g. horizon=10,15,20), got {text!r}")
    if name not in SWEEPS:
        raise BenchConfigError(f"cannot sweep {name!r}: choose one of {', '.join(SWEEPS)}")
    kind = SWEEPS[name].type
    try:
        parsed = [kind(v) for v in values.split(",") if v.strip()]
    except ValueError:
        raise BenchConfigError(f"--sweep {name}: values must be {kind.__name__}s, got {values!r}") from None
    return name, list(dict.fromkeys(parsed))


def plan_runs(suite: Suite, seed: int, sweeps: dict[str, list]) -> list[Run]:
    """Every run of the suite: the base grid first, start-major (each pass over the starts fills
    every scene's row of the table, and the first pass gives a wall-time estimate across scenes),
    then each sweep's extra runs, deduplicated by settings."""
    grid = [(start, scene, strategy) for start in range(suite.starts) for scene in suite.scenes for strategy in suite.strategies]
    runs = [Run(scene, strategy, start, suite.steps, seed, suite.planner) for start, scene, strategy in grid]
    seen = {(r.scene, r.strategy, r.start, r.settings) for r in runs}
    for name, values in sweeps.items():
        for value in values:
            settings = suite.planner.replace(**{name: value})
            for start, scene, strategy in grid:
                if strategy not in SWEEPS[name].strategies or (scene, strategy, start, settings) in seen:
                    continue
                seen.add((scene, strategy, start, settings))
                runs.append(Run(scene, strategy, start, suite.steps, seed, settings, sweep=((name, value),)))
    return runs
