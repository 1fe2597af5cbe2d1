"""Scenarios: obstacle shapes, their trajectories, start and goal (docs/scenarios.md).

A :class:`Scenario` holds ``N`` obstacle shapes and a list of *path sets*; each path set gives
one trajectory per obstacle, and every episode draws one path set uniformly at random. The
training scenario is one sphere (radius 1.5) whose path set is any one of the eight library
paths; the test scenario is four spheres (radius 1.0) over a fixed list of eight 4-path
subsets of the library, so results are comparable across methods and runs.

User scenarios are TOML or YAML files (see ``docs/scenarios.md``)::

    name = "crossing"
    goal = [10, 10, 5.5]

    [[obstacles]]
    shape = "sphere"
    radius = 1.0
    path = 3                                    # a library path ...

    [[obstacles]]
    shape = "cylinder"
    radius = 0.8
    half_height = 2.0
    path = { kind = "line", start = [10, 0, 5], velocity = [-0.5, 0.5, 0] }
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from skyshield.envs.paths import PATH_LIBRARY, HarmonicPath, stack_paths
from skyshield.envs.sensors import SensorModel
from skyshield.errors import ConfigError
from skyshield.io import read_mapping_file

T = TypeVar("T")

#: Shapes a scenario file may name, with the exponents (p̆, q̆, r̆) of eq A1 they use.
SHAPE_EXPONENTS: dict[str, tuple[float, float, float] | None] = {
    "sphere": (1.0, 1.0, 1.0),
    "ellipsoid": (1.0, 1.0, 1.0),
    "cylinder": (1.0, 1.0, 4.0),
    "box": (4.0, 4.0, 4.0),
    "superquadric": None,  # exponents given explicitly
}
MAX_EXPONENT = 10.0

#: The test scenario's fixed path subsets (library numbers); each path appears four times.
TEST_PATH_SETS: tuple[tuple[int, int, int, int], ...] = (
    (1, 2, 3, 4),
    (5, 6, 7, 8),
    (1, 3, 5, 7),
    (2, 4, 6, 8),
    (1, 4, 5, 8),
    (2, 3, 6, 7),
    (1, 2, 5, 6),
    (3, 4, 7, 8),
)


@dataclass(frozen=True)
class Obstacle:
    """The shape of one obstacle (eq A1) and its protection sphere.

    Attributes:
        axes: semi-axes (ă, b̆, c̆).
        exponents: exponents (p̆, q̆, r̆); ones for an ellipsoid, larger for flatter faces.
        protection_radius: radius R of the protection sphere used for the reward, the
            conflict metrics and the nearest-obstacle choice.
        shape: name of the shape, for display.
    """

    axes: tuple[float, float, float]
    exponents: tuple[float, float, float] = (1.0, 1.0, 1.0)
    protection_radius: float = 0.0
    shape: str = "sphere"

    @classmethod
    def sphere(cls, radius: float) -> Obstacle:
        return cls(axes=(radius, radius, radius), protection_radius=radius)


@dataclass(frozen=True)
class Scenario:
    """Everything that defines an episode's world.

    Attributes:
        name: scenario name.
        obstacles: the ``N`` obstacle shapes.
        path_sets: ``S`` path sets of ``N`` paths; an episode draws one uniformly.
        start: nominal start position; the episode start adds ``U(−start_noise, start_noise)³``.
        start_noise: half-width of the uniform start offset per axis.
        goal: goal position P_d.
        goal_tolerance: the goal counts as reached within this distance.
        max_steps: an episode is truncated after this many steps.
        sensors: realistic sensors, wind and report delays (:mod:`skyshield.envs.sensors`);
            None (the paper's): perfect position fix and intruder reports, no wind.
        encounters: an encounter model (:class:`~skyshield.envs.encounters.EncounterModel`)
            whose encounters the intruders fly instead of the path sets (a scenario file's
            ``[encounters]`` table; :meth:`EncounterModel.scenario`); None: the path sets.
    """

    name: str
    obstacles: tuple[Obstacle, ...]
    path_sets: tuple[tuple[HarmonicPath, ...], ...]
    start: tuple[float, float, float] = (0.0, 2.0, 5.0)
    start_noise: float = 1.0
    goal: tuple[float, float, float] = (10.0, 10.0, 5.5)
    goal_tolerance: float = 0.2
    max_steps: int = 500
    sensors: SensorModel | None = None
    encounters: Any = field(default=None, compare=False)
    _path_array: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.obstacles:
            raise ConfigError(f"scenario '{self.name}': needs at least one obstacle")
        for i, path_set in enumerate(self.path_sets):
            if len(path_set) != len(self.obstacles):
                raise ConfigError(
                    f"scenario '{self.name}': path_sets[{i}] has {len(path_set)} paths "
                    f"for {len(self.obstacles)} obstacles"
                )
        if not self.path_sets:
            raise ConfigError(f"scenario '{self.name}': needs at least one path set")
        arrays = np.stack([stack_paths(list(s)) for s in self.path_sets])
        object.__setattr__(self, "_path_array", arrays)

    @property
    def num_obstacles(self) -> int:
        return len(self.obstacles)

    @property
    def path_array(self) -> np.ndarray:
        """``(S, N, PATH_PARAM_SIZE)`` parameters of every path set."""
        return self._path_array

    @property
    def axes(self) -> np.ndarray:
        return np.array([o.axes for o in self.obstacles], dtype=np.float64)

    @property
    def exponents(self) -> np.ndarray:
        return np.array([o.exponents for o in self.obstacles], dtype=np.float64)

    @property
    def protection_radii(self) -> np.ndarray:
        return np.array([o.protection_radius for o in self.obstacles], dtype=np.float64)

    @property
    def nominal_goal_distance(self) -> float:
        """``|P_start_nominal − P_g|``, the scale of the distance reward (eq 6)."""
        return float(np.linalg.norm(np.subtract(self.start, self.goal)))


def training_scenario() -> Scenario:
    """One moving sphere of radius 1.5 on a library path drawn per episode."""
    return Scenario(
        name="train",
        obstacles=(Obstacle.sphere(1.5),),
        path_sets=tuple((PATH_LIBRARY[k],) for k in sorted(PATH_LIBRARY)),
    )


def test_scenario() -> Scenario:
    """Four moving spheres of radius 1.0 over the fixed ``TEST_PATH_SETS``."""
    return Scenario(
        name="test",
        obstacles=tuple(Obstacle.sphere(1.0) for _ in range(4)),
        path_sets=tuple(tuple(PATH_LIBRARY[k] for k in s) for s in TEST_PATH_SETS),
    )


def realistic_scenario() -> Scenario:
    """The test scenario's world with the realistic sensors of :class:`SensorModel`: GNSS
    noise fused with drifting odometry (with the integrity monitor), wind, intruder reports
    broadcast at 2 Hz with latency and losses, and an onboard short-range sensor."""
    return dataclasses.replace(test_scenario(), name="realistic", sensors=SensorModel())


BUILTIN_SCENARIOS = {
    "train": training_scenario,
    "test": test_scenario,
    "realistic": realistic_scenario,
}


def named_or_file(
    spec: str | Path, builtins: Mapping[str, Callable[[], T]], load: Callable[[Path], T], what: str
) -> T:
    """A built-in ``builtins[spec]()`` or ``load(path)`` of a TOML/YAML file; ConfigError
    naming ``what`` (``scenario``, ``encounter model``) otherwise."""
    text = str(spec)
    if text in builtins:
        return builtins[text]()
    path = Path(text)
    if path.suffix.lower() in {".toml", ".yaml", ".yml"}:
        return load(path)
    raise ConfigError(
        f"unknown {what} '{text}': expected one of {', '.join(builtins)} or a .toml/.yaml file"
    )


def get_scenario(spec: str | Path | Scenario) -> Scenario:
    """A scenario from a built-in name (``train``, ``test``, ``realistic``), a TOML/YAML
    file, or as is."""
    if isinstance(spec, Scenario):
        return spec
    return named_or_file(spec, BUILTIN_SCENARIOS, load_scenario, "scenario")


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; every problem names the file and the field."""
    path = Path(path)
    data = read_mapping_file(path, "scenario file")
    try:
        return scenario_from_dict(data, default_name=path.stem)
    except ConfigError as exc:
        raise ConfigError(f"scenario file '{path}': {exc}") from None


_TOP_KEYS = {
    "name",
    "start",
    "start_noise",
    "goal",
    "goal_tolerance",
    "max_steps",
    "obstacles",
    "path_sets",
    "sensors",
    "encounters",
}
_OBSTACLE_KEYS = {
    "shape",
    "radius",
    "axes",
    "half_height",
    "exponents",
    "protection_radius",
    "path",
}


#: Top-level tables of a scenario file that build the whole world from another model:
#: ``section: "module:function"``, the builder ``function(data, name) -> Scenario`` imported
#: when a file has the section (as Gymnasium's entry points are), so that reading a plain
#: scenario imports no encounter model.
WORLD_SECTIONS: dict[str, str] = {"encounters": "skyshield.envs.encounters:scenario_from_table"}


def scenario_from_dict(data: Any, default_name: str = "custom") -> Scenario:
    """Build a :class:`Scenario` from parsed TOML/YAML data, validating every field."""
    if not isinstance(data, dict):
        raise ConfigError("the top level must be a table of keys")
    _check_keys(data, _TOP_KEYS, "")
    defaults = Scenario.__dataclass_fields__
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ConfigError("name: must be a non-empty string")
    for section, builder in WORLD_SECTIONS.items():
        if section in data:
            import importlib

            module, function = builder.split(":")
            build: Callable[[dict, str], Scenario] = getattr(
                importlib.import_module(module), function
            )
            return build(data, name)
    raw_obstacles = data.get("obstacles")
    if not isinstance(raw_obstacles, list) or not raw_obstacles:
        raise ConfigError("obstacles: must be a non-empty list of obstacle tables")
    obstacles = tuple(_obstacle(o, f"obstacles[{i}]") for i, o in enumerate(raw_obstacles))

    own_paths = ["path" in o for o in raw_obstacles]
    if "path_sets" in data:
        if any(own_paths):
            raise ConfigError("give either path_sets or a path per obstacle, not both")
        raw_sets = data["path_sets"]
        if not isinstance(raw_sets, list) or not raw_sets:
            raise ConfigError("path_sets: must be a non-empty list of lists of paths")
        path_sets = []
        for i, raw in enumerate(raw_sets):
            if not isinstance(raw, list) or len(raw) != len(obstacles):
                raise ConfigError(
                    f"path_sets[{i}]: must be a list of {len(obstacles)} paths, one per obstacle"
                )
            path_sets.append(tuple(_path(p, f"path_sets[{i}][{j}]") for j, p in enumerate(raw)))
    else:
        if not all(own_paths):
            missing = own_paths.index(False)
            raise ConfigError(f"obstacles[{missing}].path: missing (or give path_sets)")
        path_sets = [
            tuple(_path(o["path"], f"obstacles[{i}].path") for i, o in enumerate(raw_obstacles))
        ]
    return Scenario(
        name=name,
        obstacles=obstacles,
        path_sets=tuple(path_sets),
        start=_vec3(data.get("start", defaults["start"].default), "start"),
        start_noise=_number(data.get("start_noise", 1.0), "start_noise", minimum=0.0),
        goal=_vec3(data.get("goal", defaults["goal"].default), "goal"),
        goal_tolerance=_number(data.get("goal_tolerance", 0.2), "goal_tolerance", positive=True),
        max_steps=_integer(data.get("max_steps", 500), "max_steps"),
        sensors=_sensors(data.get("sensors")),
    )


def _sensors(raw: Any) -> SensorModel | None:
    """The ``[sensors]`` table: the realistic defaults, overridden key by key; ``false`` or
    absent: perfect sensors."""
    from skyshield.envs.options import coerce_options

    if raw is None or raw is False:
        return None
    if raw is True:
        return SensorModel()
    return coerce_options(SensorModel, raw, "sensors")


def _obstacle(raw: Any, where: str) -> Obstacle:
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: must be a table")
    _check_keys(raw, _OBSTACLE_KEYS, where)
    shape = raw.get("shape", "sphere")
    if shape not in SHAPE_EXPONENTS:
        raise ConfigError(
            f"{where}.shape: unknown shape '{shape}', expected one of {', '.join(SHAPE_EXPONENTS)}"
        )
    if shape == "sphere":
        r = _number(_required(raw, "radius", where), f"{where}.radius", positive=True)
        axes = (r, r, r)
    elif shape == "cylinder":
        r = _number(_required(raw, "radius", where), f"{where}.radius", positive=True)
        h = _number(_required(raw, "half_height", where), f"{where}.half_height", positive=True)
        axes = (r, r, h)
    else:
        axes = _vec3(_required(raw, "axes", where), f"{where}.axes", positive=True)
    exponents = SHAPE_EXPONENTS[shape]
    if "exponents" in raw:
        exponents = _vec3(raw["exponents"], f"{where}.exponents", positive=True)
        if min(exponents) < 1.0 or max(exponents) > MAX_EXPONENT:
            raise ConfigError(
                f"{where}.exponents: each must be in [1, {MAX_EXPONENT:g}] (convex shapes)"
            )
    elif exponents is None:
        raise ConfigError(f"{where}.exponents: required for shape 'superquadric'")
    if all(e == 1.0 for e in exponents):
        default_radius = max(axes)
    else:  # the superquadric lies inside its bounding box; use the box's corner
        default_radius = math.sqrt(sum(a * a for a in axes))
    radius = _number(
        raw.get("protection_radius", default_radius), f"{where}.protection_radius", positive=True
    )
    return Obstacle(axes=axes, exponents=exponents, protection_radius=radius, shape=shape)


_PATH_KINDS = {
    "library": {"kind", "id"},
    "line": {"kind", "start", "velocity"},
    "static": {"kind", "centre"},
    "harmonic": {"kind", "centre", "velocity", "amplitude", "frequency", "phase", "reverse_at"},
}


def _path(raw: Any, where: str) -> HarmonicPath:
    if isinstance(raw, bool):
        raise ConfigError(f"{where}: must be a library path number or a path table")
    if isinstance(raw, int):
        raw = {"kind": "library", "id": raw}
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: must be a library path number or a path table")
    kind = raw.get("kind")
    if kind not in _PATH_KINDS:
        raise ConfigError(f"{where}.kind: must be one of {', '.join(_PATH_KINDS)}, got {kind!r}")
    _check_keys(raw, _PATH_KINDS[kind], where)
    if kind == "library":
        number = _required(raw, "id", where)
        if isinstance(number, bool) or number not in PATH_LIBRARY:
            raise ConfigError(
                f"{where}.id: unknown library path {number!r}, expected 1–{len(PATH_LIBRARY)}"
            )
        return PATH_LIBRARY[number]
    if kind == "line":
        return HarmonicPath.line(
            _vec3(_required(raw, "start", where), f"{where}.start"),
            _vec3(_required(raw, "velocity", where), f"{where}.velocity"),
        )
    if kind == "static":
        return HarmonicPath.static(_vec3(_required(raw, "centre", where), f"{where}.centre"))
    zero = (0.0, 0.0, 0.0)
    reverse_at = raw.get("reverse_at", math.inf)
    return HarmonicPath(
        centre=_vec3(_required(raw, "centre", where), f"{where}.centre"),
        velocity=_vec3(raw.get("velocity", zero), f"{where}.velocity"),
        amplitude=_vec3(raw.get("amplitude", zero), f"{where}.amplitude"),
        frequency=_vec3(raw.get("frequency", zero), f"{where}.frequency"),
        phase=_vec3(raw.get("phase", zero), f"{where}.phase"),
        reverse_at=(
            math.inf
            if reverse_at == math.inf
            else _number(reverse_at, f"{where}.reverse_at", minimum=0.0)
        ),
        name="harmonic",
    )


def _check_keys(table: dict, allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"{prefix}{unknown[0]}: unknown key (allowed: {', '.join(sorted(allowed))})"
        )


def _required(table: dict, key: str, where: str) -> Any:
    if key not in table:
        raise ConfigError(f"{where}.{key}: missing")
    return table[key]


def _number(
    value: Any,
    where: str,
    positive: bool = False,
    minimum: float | None = None,
    maximum: float = 1e6,
) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or abs(value) > maximum:
        raise ConfigError(f"{where}: must be finite and within ±{maximum:g}, got {value!r}")
    if positive and value <= 0.0:
        raise ConfigError(f"{where}: must be positive, got {value:g}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{where}: must be ≥ {minimum:g}, got {value:g}")
    return value


def _integer(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{where}: must be a positive integer, got {value!r}")
    return value


def _vec3(value: Any, where: str, positive: bool = False) -> tuple[float, float, float]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise ConfigError(f"{where}: must be a list of 3 numbers, got {value!r}")
    x, y, z = (_number(v, f"{where}[{i}]", positive=positive) for i, v in enumerate(value))
    return x, y, z
