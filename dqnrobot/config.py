"""Defaults + a method file (+ protocol overlay + ``--set``) -> one validated, frozen config.

Resolution order, later wins:
  ``experiments/paper.toml`` <- the method's ``extends`` chain <- ``--protocol`` overlay
  <- ``--set KEY=VALUE``.
Every key must exist in ``paper.toml``; an unknown key is an error that suggests the closest name.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dqnrobot.errors import DqnRobotError

#: Where method and protocol files live: ``./experiments`` when run from a checkout, else the
#: package's own copy (``dqnrobot/experiments``: in a checkout a link to the top-level folder,
#: in an installed wheel the files themselves).
EXPERIMENTS_DIRS = (
    Path.cwd() / "experiments",
    Path(__file__).parent / "experiments",
    Path(__file__).resolve().parents[1] / "experiments",  # a checkout without the link
)


@dataclass(frozen=True)
class Config:
    """Every setting of one training run; ``experiments/paper.toml`` holds the paper's values."""

    track: str  #: training course name or path to a course file
    camera: str  #: "body" (methods b–d) or "nobody" (method a)
    center_line: bool  #: paint the white center line on the floor (false: a plain gray road)
    camera_preset: str  #: "ours" or "webots": sets the camera keys below (see CAMERA_PRESETS)
    camera_hfov_deg: float  #: horizontal field of view (degrees)
    camera_horizon_row: float  #: the horizon's image row (0 = top edge; 15 = a level camera)
    body_camera_height: float  #: "body" mount: lens height above the floor (m)
    body_camera_forward: float  #: "body" mount: lens ahead of the body's centre (m; < 0 behind)
    nobody_camera_height: float  #: "nobody" mount: lens height above the floor (m)
    nobody_camera_forward: float  #: "nobody" mount: lens ahead of the body's centre (m)
    camera_noise: float  #: SD of Gaussian pixel noise, share of the full range (Webots' noise)
    actuator_noise: float  #: SD of the random factor on each action's distance and angle
    far_distance: float  #: +10 when every sensor reads at least this (m)
    collision_terminal: bool  #: a collision ends the episode for the target (false: bootstrap)
    restart_heading: str  #: after a collision face "road" (a road direction), "four" or "random"
    world: str  #: the simulator: "pymunk" (ours, 2D) or "pybullet" (the 3D cross-check)
    wheel_slip: float  #: Webots' slipNoise: wheel speeds x (1 + U(-s, s)) per 32 ms; 0 = exact
    wall_contact: str  #: a wall touched: "slide" along it, or "stop" (Webots' kinematics mode)
    train_max_steps: int  #: learning episodes without a collision end here (truncated)
    warmup_steps: int  #: steps that only collect experience (paper: 10,000)
    test_interval: int  #: learning steps between test runs (paper: 5,000)
    num_tests: int  #: test runs in a whole run
    test_max_steps: int  #: step cap of one test run
    replay_capacity: int  #: transitions in the replay memory (paper: 100,000)
    batch_size: int  #: minibatch size (paper: 32)
    epsilon: float  #: epsilon of epsilon-greedy while learning (paper: 0.2)
    target_update_interval: int  #: C, steps between target clones (paper: 5,000)
    gamma: float  #: discount factor
    learning_rate: float  #: RMSProp learning rate
    rmsprop_alpha: float  #: RMSProp smoothing constant
    rmsprop_eps: float  #: RMSProp epsilon
    rmsprop_momentum: float  #: RMSProp momentum (torch.optim.RMSprop's; 0 = none)
    rmsprop_centered: bool  #: centred RMSProp (Graves 2013; torch.optim.RMSprop's centered)
    loss: str  #: "mse" or "huber"
    double_dqn: bool  #: Double DQN targets (beyond the paper)
    best_target_reuse: bool  #: reuse the best target network (§5.1)
    reuse_threshold: float  #: reuse when a test reward < threshold x best (paper: 0.3)
    profit_sharing: bool  #: Profit Sharing of the collision penalty (§5.2)
    ps_k: int  #: K, transitions rewritten back (paper: 5)
    ps_alpha: float  #: damping factor alpha (paper: 0.7)
    ps_reward: float  #: the reward that triggers sharing (paper: the -20 collision penalty)
    ps_until_test: int  #: switch Profit Sharing off after this test; 0 = never (method-f)
    probe_starts: bool  #: at every test also drive from every test start (probe.csv)
    reuse_measure: str  #: best-target reuse judges "test" (the paper's one start) or "probe"
    device: str  #: "cpu", "cuda" or "auto"
    precision: str  #: "auto", "bf16", "fp32-fast" or "fp32" (agent/engine/select.py)

    @property
    def total_steps(self) -> int:
        """Learning steps of the whole run: the warm-up plus one test interval per test."""
        return self.warmup_steps + self.num_tests * self.test_interval

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: Config's fields and their annotations: strings here (``from __future__ import annotations``),
#: a type where a field's annotation is evaluated; ``_coerce`` takes either.
FIELDS: dict[str, Any] = {f.name: f.type for f in dataclasses.fields(Config)}
_TYPES = {"str": str, "int": int, "float": float, "bool": bool}
CHOICES = {
    "camera": ("body", "nobody"),
    "camera_preset": ("ours", "webots"),
    "restart_heading": ("road", "four", "random"),
    "world": ("pymunk", "pybullet"),  # world/base.py's WORLDS
    "wall_contact": ("slide", "stop"),  # world/base.py's WALL_CONTACTS
    "reuse_measure": ("test", "probe"),
    "loss": ("mse", "huber"),
    "device": ("cpu", "cuda", "auto"),
    "precision": ("auto", "bf16", "fp32-fast", "fp32"),  # agent/engine/select.py's PRECISIONS
}


#: Named camera set-ups: a layer (method, protocol, study level, ``--set``) that sets
#: ``camera_preset`` gets these keys first, then its own, so one key can still be changed on top.
#: "ours": today's camera (docs/choices/camera.md): 60° wide, the horizon 3 rows below the top
#: (a level camera with a lens shift, like a 15.5° tilt), 14 cm up; the two mounts 4 cm apart.
#: "webots": a Webots ``Camera`` node's defaults (Webots reference manual, Camera: fieldOfView
#: 0.7854 rad = 45°, no tilt unless the robot's designer adds one, square pixels, noise 0), level,
#: so the horizon sits on the middle row; mounted the way a small robot's camera is: (b) on a
#: short post at the back of the top disc, looking over the body (its front rim shows as a strip
#: at the bottom), (a) at the front rim, where no ray meets the body.
CAMERA_PRESETS: dict[str, dict[str, float]] = {
    "ours": {
        "camera_hfov_deg": 60.0,
        "camera_horizon_row": 3.0,
        "body_camera_height": 0.14,
        "body_camera_forward": 0.04,
        "nobody_camera_height": 0.14,
        "nobody_camera_forward": 0.08,
    },
    "webots": {
        "camera_hfov_deg": 45.0,
        "camera_horizon_row": 15.0,
        "body_camera_height": 0.145,
        "body_camera_forward": -0.06,
        "nobody_camera_height": 0.14,
        "nobody_camera_forward": 0.08,
    },
}


#: The keys of the first config (the project's first paper.toml): every run has them.
FIRST_KEYS = frozenset(
    [
        "track",
        "camera",
        "train_max_steps",
        "warmup_steps",
        "test_interval",
        "num_tests",
        "test_max_steps",
        "replay_capacity",
        "batch_size",
        "epsilon",
        "target_update_interval",
        "gamma",
        "learning_rate",
        "rmsprop_alpha",
        "rmsprop_eps",
        "loss",
        "double_dqn",
        "best_target_reuse",
        "reuse_threshold",
        "profit_sharing",
        "ps_k",
        "ps_alpha",
        "ps_reward",
        "ps_until_test",
        "device",
        "precision",
    ]
)

#: What each later key meant before it existed: a run whose config.json lacks the key was made
#: before it and ran with this value (the key's default when it was added, the behaviour the
#: code had before). The one table for this: the env builds an old run's world from it
#: (``env.world_options``) and record.py matches an old run's config with it. A new key goes
#: in here with the behaviour before it, whatever its default (tests/test_worlds.py checks that
#: every key is in FIRST_KEYS or here).
BEFORE_THE_KEY: dict[str, Any] = {
    "center_line": True,
    "camera_preset": "ours",
    **CAMERA_PRESETS["ours"],
    "camera_noise": 0.0,
    "actuator_noise": 0.0,
    "far_distance": 0.12,
    "collision_terminal": True,
    "restart_heading": "road",
    "rmsprop_momentum": 0.0,
    "rmsprop_centered": False,
    "probe_starts": False,
    "reuse_measure": "test",
    "world": "pymunk",
    "wheel_slip": 0.0,
    "wall_contact": "slide",
}


def config_as_run(config: Any) -> dict[str, Any]:
    """A run's config with every key it lacks (it predates the key) set as it ran:
    :data:`BEFORE_THE_KEY`'s value.

    Args:
        config: the ``config`` object of a run's config.json (a mapping), or a Config.
    """
    c = config.to_dict() if isinstance(config, Config) else dict(config)
    return {**{k: v for k, v in BEFORE_THE_KEY.items() if k not in c}, **c}


def apply_layer(values: dict[str, Any], layer: dict[str, Any], where: str) -> None:
    """Write one layer's keys into ``values`` (checked and coerced); a ``camera_preset`` in the
    layer first writes its preset's camera keys, so the layer's own keys win over the preset."""
    for key in layer:
        if key not in FIELDS:
            raise _unknown_key(key, where)
    if "camera_preset" in layer:
        preset = layer["camera_preset"]
        if not isinstance(preset, str) or preset not in CAMERA_PRESETS:
            raise DqnRobotError(
                f"camera_preset = {preset!r} in {where}; choose one of {', '.join(CAMERA_PRESETS)}"
            )
        values.update(CAMERA_PRESETS[preset])
    for key, value in layer.items():
        values[key] = _coerce(key, value, where)


def experiments_dir() -> Path:
    for d in EXPERIMENTS_DIRS:
        if (d / "paper.toml").is_file():
            return d
    raise DqnRobotError("cannot find experiments/paper.toml (run from the project folder)")


def known_methods() -> list[str]:
    """Method names under ``experiments/`` (files with an ``extends`` key)."""
    d = experiments_dir()
    return sorted(p.stem for p in d.glob("*.toml") if "extends" in _read_toml(p))


def known_protocols() -> list[str]:
    d = experiments_dir()
    return sorted(p.stem for p in d.glob("*.toml") if "extends" not in _read_toml(p))


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise DqnRobotError(f"malformed TOML in {path}: {e}") from None
    except UnicodeDecodeError:
        raise DqnRobotError(f"{path} is not UTF-8 text (TOML files are)") from None
    except OSError as e:
        raise DqnRobotError(f"cannot read {path}: {e.strerror}") from None


def _is_file(path: Path) -> bool:
    """``path.is_file()``, False for a name the OS refuses (too long, a NUL byte)."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def _resolve_file(name_or_path: str, kind: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.parent != Path("."):
        if not _is_file(p):
            raise DqnRobotError(f"{kind} file not found: {p}")
        return p
    candidate = experiments_dir() / f"{name_or_path}.toml"
    if _is_file(candidate):
        return candidate
    known = known_methods() if kind == "method" else known_protocols()
    raise DqnRobotError(f"unknown {kind} {name_or_path!r}; known: {', '.join(known)}")


def _method_layers(path: Path, seen: tuple[Path, ...] = ()) -> list[tuple[Path, dict[str, Any]]]:
    """The method file and every file it extends, base first."""
    if path.resolve() in seen:
        raise DqnRobotError(f"'extends' loops back to {path}")
    data = dict(_read_toml(path))
    parent = data.pop("extends", None)
    if parent is None:
        return [(path, data)]
    if not isinstance(parent, str):
        raise DqnRobotError(f"{path}: 'extends' must be a method name, got {parent!r}")
    base = experiments_dir() / f"{parent}.toml" if "/" not in parent else Path(parent)
    if not _is_file(base):
        raise DqnRobotError(f"{path}: extends unknown method {parent!r}")
    return [*_method_layers(base, (*seen, path.resolve())), (path, data)]


def _unknown_key(key: str, where: str) -> DqnRobotError:
    close = difflib.get_close_matches(key, FIELDS, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return DqnRobotError(f"unknown config key {key!r} in {where}{hint}")


def _coerce(key: str, value: Any, where: str) -> Any:
    want = _TYPES[FIELDS[key]] if isinstance(FIELDS[key], str) else FIELDS[key]
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if want is int and isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, want) or (want is int and isinstance(value, bool)):
        raise DqnRobotError(
            f"{key} must be {want.__name__}, got {value!r} ({type(value).__name__}) in {where}"
        )
    return value


def parse_set(item: str) -> tuple[str, Any]:
    """``KEY=VALUE`` -> (key, value); the value is read as TOML (``1e-4``, ``true``, ``"body"``),
    falling back to a bare string (``camera=nobody``)."""
    if "=" not in item:
        raise DqnRobotError(f"--set expects KEY=VALUE, got {item!r}")
    key, raw = (s.strip() for s in item.split("=", 1))
    if key not in FIELDS:
        raise _unknown_key(key, "--set")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, _coerce(key, value, "--set")


def validate(c: Config) -> Config:
    """Range checks that no type can express. Raises DqnRobotError naming the key."""

    def bad(key: str, rule: str) -> DqnRobotError:
        return DqnRobotError(f"{key} = {getattr(c, key)!r} is out of range: {rule}")

    for key in (
        "warmup_steps",
        "test_interval",
        "num_tests",
        "test_max_steps",
        "replay_capacity",
        "batch_size",
        "target_update_interval",
        "train_max_steps",
    ):
        if getattr(c, key) < 1:
            raise bad(key, "must be >= 1")
    for key, choices in CHOICES.items():
        if getattr(c, key) not in choices:
            raise DqnRobotError(f"{key} = {getattr(c, key)!r}; choose one of {', '.join(choices)}")
    if not 0.0 <= c.epsilon <= 1.0:
        raise bad("epsilon", "must be in [0, 1]")
    if not 0.0 <= c.gamma < 1.0:
        raise bad("gamma", "must be in [0, 1)")
    if c.learning_rate <= 0:
        raise bad("learning_rate", "must be > 0")
    if not 0.0 < c.rmsprop_alpha < 1.0:
        raise bad("rmsprop_alpha", "must be in (0, 1)")
    if c.rmsprop_eps <= 0:
        raise bad("rmsprop_eps", "must be > 0")
    if not 0.0 <= c.reuse_threshold <= 1.0:
        raise bad("reuse_threshold", "must be in [0, 1]")
    if not 0.0 < c.ps_alpha < 1.0:
        raise bad("ps_alpha", "must be in (0, 1)")
    if c.ps_k < 1:
        raise bad("ps_k", "must be >= 1")
    if c.rmsprop_momentum < 0 or c.rmsprop_momentum >= 1:
        raise bad("rmsprop_momentum", "must be in [0, 1)")
    if not 0.0 < c.camera_hfov_deg < 170.0:
        raise bad("camera_hfov_deg", "must be in (0, 170) degrees")
    if not 0.0 <= c.camera_horizon_row < 30.0:
        raise bad("camera_horizon_row", "must be in [0, 30) (rows from the image's top edge)")
    for mount in ("body", "nobody"):
        key = f"{mount}_camera_height"
        if not 0.0 < getattr(c, key) < 0.15:
            # the renderer draws no wall tops: a lens above the 15 cm walls would see past them
            raise bad(key, "must be in (0, 0.15) m: above the floor, below the walls' top")
        key = f"{mount}_camera_forward"
        if abs(getattr(c, key)) > 0.08:
            raise bad(key, "must be within the body's radius, [-0.08, 0.08] m")
    if not 0.0 <= c.camera_noise <= 1.0:
        raise bad("camera_noise", "must be in [0, 1] (a share of the full pixel range)")
    if not 0.0 <= c.actuator_noise <= 0.5:
        raise bad("actuator_noise", "must be in [0, 0.5]")
    if not 0.0 <= c.wheel_slip <= 0.5:
        raise bad("wheel_slip", "must be in [0, 0.5] (Webots' default slipNoise: 0.1)")
    if not 0.01 <= c.far_distance <= 0.70:
        raise bad("far_distance", "must be within the sensors' range, [0.01, 0.70] m")
    if c.reuse_measure == "probe" and not c.probe_starts:
        raise bad("reuse_measure", "'probe' needs probe_starts = true")
    if c.ps_until_test < 0:
        raise bad("ps_until_test", "must be >= 0 (0 = never switch off)")
    if c.batch_size > c.warmup_steps:
        raise bad("batch_size", f"must not exceed warmup_steps ({c.warmup_steps})")
    if c.batch_size > c.replay_capacity:
        raise bad("batch_size", f"must not exceed replay_capacity ({c.replay_capacity})")
    if c.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise DqnRobotError("device = 'cuda' but no CUDA GPU is available here")
    return c


def paper_defaults() -> dict[str, Any]:
    """The keys and values of ``experiments/paper.toml`` (every default)."""
    return _read_toml(experiments_dir() / "paper.toml")


def load_config(
    method: str,
    protocol: str | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    layers: list[tuple[str, dict[str, Any]]] | tuple[()] = (),
) -> Config:
    """Resolve a method (name under ``experiments/`` or a path) into a validated Config.

    Args:
        method: a method name such as ``"method-d"`` or a path to a TOML file with ``extends``.
        protocol: an overlay without ``extends`` (``"quick"`` or a path), applied after the method.
        overrides: ``KEY=VALUE`` strings, applied last.
        layers: ``(where, {key: value})`` pairs applied after the protocol, before the
            overrides (a study's keys and its cell's levels); ``where`` names them in errors.
    """
    defaults_path = experiments_dir() / "paper.toml"
    values = _read_toml(defaults_path)
    for key in values:
        if key not in FIELDS:
            raise _unknown_key(key, str(defaults_path))
    missing = set(FIELDS) - set(values)
    if missing:
        raise DqnRobotError(f"{defaults_path} lacks keys: {', '.join(sorted(missing))}")

    method_layers = _method_layers(_resolve_file(method, "method"))
    if protocol is not None:
        ppath = _resolve_file(protocol, "protocol")
        pdata = _read_toml(ppath)
        if "extends" in pdata:
            raise DqnRobotError(f"{ppath} is a method (it has 'extends'), not a protocol overlay")
        method_layers.append((ppath, pdata))
    for path, data in [*method_layers, *layers]:
        apply_layer(values, data, str(path))
    for item in overrides:
        key, value = parse_set(item)
        apply_layer(values, {key: value}, "--set")
    values = {k: _coerce(k, v, "config") for k, v in values.items()}
    return validate(Config(**values))


def method_name(method: str) -> str:
    """The results-folder name of a method argument: ``method-d`` or the stem of a path."""
    return Path(method).stem
