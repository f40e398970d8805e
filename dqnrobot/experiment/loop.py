"""One seed's training run: the paper's Fig. 2 with the protocol of §6.1.1 and the modifications of
§5, top to bottom in :func:`train_seed` (in the manner of CleanRL's ``dqn.py``).

Step counting: ``step`` is the number of environment steps taken so far, warm-up included. Steps
1..warmup_steps only collect experience (uniform random actions); from step warmup_steps + 1 on,
every step also does one minibatch update. The target network is cloned every
``target_update_interval`` steps counted from step 1; a test run follows every ``test_interval``
steps after the warm-up. When a clone and a test fall on the same step the clone comes first, so
the test measures the freshly updated target network (§5.1: "the performance of DQN using the
updated target network").
"""

from __future__ import annotations

import contextlib
import random
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch

from dqnrobot import layout
from dqnrobot.agent.engine.select import resolve_precision
from dqnrobot.agent.learner import DQNLearner, resolve_device
from dqnrobot.agent.replay import ReplayMemory
from dqnrobot.agent.variants import BestTargetReuse, ProfitSharing
from dqnrobot.config import Config
from dqnrobot.env_state import restore, snapshot
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment import faults
from dqnrobot.experiment.envs import make_run_env
from dqnrobot.experiment.files import (
    CsvLog,
    RunLock,
    atomic_write_json,
    atomic_write_text,
    truncate_to,
)
from dqnrobot.experiment.machines import record_machine
from dqnrobot.experiment.precision import pin_precision
from dqnrobot.experiment.probe import probe_score, run_probe
from dqnrobot.experiment.record import (
    config_mismatch,
    config_record,
    read_config_record,
    run_identity,
)
from dqnrobot.experiment.rollout import greedy_episode
from dqnrobot.experiment.saved_state import (
    atomic_torch_save,
    load_checkpoint,
    save_checkpoint,
    save_target_network,
)
from dqnrobot.world.reversal import starts_needing_reversal
from dqnrobot.world.track import load_track

if TYPE_CHECKING:
    from dqnrobot.experiment.live import LiveCurves

#: Progress callback: receives a dict with ``seed, step, total_steps, test, num_tests,
#: last_reward, steps_per_s`` (and ``event``: "start", "step", "test" or "done"; a "start" also
#: ``other_machine``: None, or the line saying that a resume runs on another machine).
Progress = Callable[[dict[str, Any]], None]

#: How often (in environment steps) the progress callback hears of the step counter.
PROGRESS_EVERY = 50


def mean_or_nan(total: float, count: int) -> float:
    """An episode's mean loss or max Q over its updates, as the train log keeps it (float32
    digits); NaN (an empty cell) for an episode of the warm-up, which made no update."""
    return layout.as_float32(total / count) if count else float("nan")


def _test_reset_seed(seed: int, test: int) -> int:
    # Each test run resets its env with its own seed, so a test depends only on (seed, test
    # number, network) and the test env needs no snapshot in the checkpoint.
    return (seed * 1_000_003 + test) % 2**31


def run_test(
    env: gym.Env, learner: DQNLearner, start_index: int, reset_seed: int
) -> tuple[float, int, bool, list[dict[str, Any]]]:
    """One greedy test run w.r.t. the TARGET network (SPEC §2), from test start ``start_index``,
    until a collision or the env's step cap.

    Args:
        env: the test env (``make_env(..., max_steps=test_max_steps)``).
        learner: the DQNLearner whose ``target`` network drives.
        start_index: which of the course's test poses (0..23) to start from.
        reset_seed: the seed of this test's ``reset``.

    Returns:
        (accumulated reward, steps, collided, one trajectory row per step: the pose, minimum sensor
        reading and Q_target values of the state where the action was chosen, then the action and
        its reward / collision).
    """
    ep = greedy_episode(
        env, lambda obs: learner.q_values(obs, net="target"), start_index, reset_seed
    )
    return ep.reward, ep.steps, ep.collided, ep.rows


def engine_record(learner: DQNLearner, requested: str) -> dict[str, Any]:
    """config.json's ``"engine"``: what computed the networks, the precision asked for and the
    one it ran at, and why that one.

    Args:
        learner: the run's learner (its engine and its config's pinned precision).
        requested: the precision the command asked for (``"auto"`` or a precision's name).
    """
    resolution = resolve_precision(requested, learner.device.type)
    return {
        **learner.engine.describe(),
        "precision": learner.config.precision,
        "requested": requested,
        "why": resolution.why
        if resolution.precision == learner.config.precision
        else "the precision this run began with",
    }


# --- what a checkpoint holds -------------------------------------------------------------------


class _Pieces(NamedTuple):
    """The algorithm's pieces that carry state from one step to the next."""

    learner: DQNLearner
    memory: ReplayMemory
    sharing: ProfitSharing | None
    reuse: BestTargetReuse | None
    env: gym.Env  #: the training env
    rng: np.random.Generator  #: warm-up actions and epsilon-greedy
    test_rng: np.random.Generator  #: which test start each test run uses


def _seed_and_build(config: Config, seed: int) -> _Pieces:
    """Seed Python, numpy and torch, then build the pieces (the bits depend on this order)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    test_rng = np.random.default_rng([seed, 1])
    learner = DQNLearner(config, seed)
    memory = ReplayMemory(config.replay_capacity, seed=seed)
    sharing = (
        ProfitSharing(config.ps_k, config.ps_alpha, config.ps_reward)
        if config.profit_sharing
        else None
    )
    reuse = BestTargetReuse(config.reuse_threshold) if config.best_target_reuse else None
    env = make_run_env(config, config.train_max_steps)
    return _Pieces(learner, memory, sharing, reuse, env, rng, test_rng)


@dataclass
class _Counters:
    """Where a run stands, besides its pieces' own states."""

    step: int = 0  #: environment steps taken, warm-up included
    test: int = 0  #: test runs made
    episode: int = 0  #: learning episodes ended
    elapsed_before: float = 0.0  #: seconds trained by the processes before this one
    last_reward: float | None = None  #: the last test run's reward
    # The episode under way: its return and steps, its updates' summed loss and max Q.
    ep_return: float = 0.0
    ep_steps: int = 0
    ep_loss: float = 0.0
    ep_maxq: float = 0.0
    ep_updates: int = 0

    def end_episode(self) -> None:
        """Count the episode that just ended and start the next one's sums from zero."""
        self.episode += 1
        self.ep_return, self.ep_steps, self.ep_loss, self.ep_maxq = 0.0, 0, 0.0, 0.0
        self.ep_updates = 0


def _checkpoint_state(
    identity: dict[str, Any],
    pieces: _Pieces,
    run: _Counters,
    obs: np.ndarray,
    elapsed: float,
    logs: dict[str, CsvLog],
) -> dict[str, Any]:
    """Everything a resume needs to go on as if never stopped (:func:`_restore_state` reads it).

    Args:
        identity: :func:`dqnrobot.experiment.record.run_identity` of the run.
        pieces: the algorithm's pieces.
        run: the counters.
        obs: the training env's current observation.
        elapsed: seconds trained so far, by this process and those before it.
        logs: the CSV logs, whose lengths now the resume cuts them back to.
    """
    env_state = snapshot(pieces.env)
    # Continue from the snapshot itself, as a resumed run does: the physics keeps contact caches
    # that no snapshot holds, so without this round trip an uninterrupted run could resolve a
    # later collision a hair differently.
    restore(pieces.env, env_state)
    return {
        "run": identity,
        "step": run.step,
        "test": run.test,
        "episode": run.episode,
        "elapsed": elapsed,
        "last_reward": run.last_reward,
        "episode_acc": (run.ep_return, run.ep_steps, run.ep_loss, run.ep_maxq, run.ep_updates),
        "obs": obs,
        "learner": pieces.learner.state_dict(),
        "memory": pieces.memory.state_dict(),
        "sharing": pieces.sharing.state_dict() if pieces.sharing is not None else None,
        "reuse": pieces.reuse.state_dict() if pieces.reuse is not None else None,
        "env": env_state,
        "rng": {
            "python": random.getstate(),
            "numpy_legacy": np.random.get_state(),
            "torch": torch.get_rng_state(),
            "numpy": pieces.rng.bit_generator.state,
            "test": pieces.test_rng.bit_generator.state,
        },
        "csv_sizes": {name: log.size() for name, log in logs.items()},
    }


def _restore_state(ckpt: dict[str, Any], pieces: _Pieces) -> tuple[np.ndarray, _Counters]:
    """Put the pieces and the random generators back as :func:`_checkpoint_state` found them.

    Returns:
        (the training env's observation, the counters).
    """
    pieces.learner.load_state_dict(ckpt["learner"])
    pieces.memory.load_state_dict(ckpt["memory"])
    if pieces.sharing is not None:
        pieces.sharing.load_state_dict(ckpt["sharing"])
    if pieces.reuse is not None:
        pieces.reuse.load_state_dict(ckpt["reuse"])
    restore(pieces.env, ckpt["env"])
    random.setstate(ckpt["rng"]["python"])
    np.random.set_state(ckpt["rng"]["numpy_legacy"])
    torch.set_rng_state(ckpt["rng"]["torch"])
    pieces.rng.bit_generator.state = ckpt["rng"]["numpy"]
    pieces.test_rng.bit_generator.state = ckpt["rng"]["test"]
    run = _Counters(
        ckpt["step"],
        ckpt["test"],
        ckpt["episode"],
        ckpt["elapsed"],
        ckpt["last_reward"],
        *ckpt["episode_acc"],  # ep_return, ep_steps, ep_loss, ep_maxq, ep_updates
    )
    return ckpt["obs"], run


def _log_columns(config: Config) -> dict[str, tuple[str, ...]]:
    """The run's CSV logs: file name -> columns (probe.csv only where the config probes)."""
    logs = {
        layout.EVALS_CSV: layout.EVALS_COLUMNS,
        layout.TRAIN_CSV: layout.TRAIN_COLUMNS,
        layout.TRAJECTORIES_CSV: layout.TRAJECTORY_COLUMNS,
    }
    if config.probe_starts:
        logs[layout.PROBE_CSV] = layout.PROBE_COLUMNS
    return logs


# --- the run -----------------------------------------------------------------------------------


def _open_run_folder(
    run_dir: Path,
    config: Config,
    seed: int,
    method: str,
    protocol: str | None,
    learner: DQNLearner,
    requested: str,
    log_names: Iterable[str],
) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """Make ``run_dir`` ready to train in: for a fresh run, no logs and a new config.json; for a
    resumed one, its checkpoint, checked, and the logs cut back to the lengths it records.

    Args:
        run_dir: the run folder; created when missing.
        config: the run's config, its precision pinned.
        seed: the run's seed.
        method: the method name written to config.json.
        protocol: the protocol overlay's name written to config.json.
        learner: the run's learner (config.json's ``"engine"``, see :func:`engine_record`).
        requested: the precision the command asked for.
        log_names: the file names of the run's CSV logs.

    Returns:
        (the loaded checkpoint, or None for a fresh run; the run's identity, which each checkpoint
        records).

    Raises:
        DqnRobotError: the checkpoint is corrupt, or another run's, or a log lost rows it
            records, or a checkpoint was deleted from a run that had one.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / layout.CHECKPOINT_PT
    ckpt = load_checkpoint(ckpt_path) if ckpt_path.is_file() else None
    # The config the run was made with: its config.json, which config_mismatch has matched with
    # this one (a key added since the run began is absent there, at its default here).
    made_with = read_config_record(run_dir) if ckpt is not None else None
    identity = run_identity(method, seed, (made_with or {}).get("config", config.to_dict()))
    if ckpt is None:
        faults.check_fresh(run_dir)  # a deleted checkpoint is no reason to start afresh
        # No checkpoint: whatever rows a killed first attempt left are thrown away.
        for name in [*log_names, layout.EVENTS_FILE, layout.MACHINES_CSV]:
            (run_dir / name).unlink(missing_ok=True)
        engine = engine_record(learner, requested)
        atomic_write_json(
            run_dir / layout.CONFIG_JSON,
            config_record(config.to_dict(), method, seed, protocol, engine),
        )
    else:
        # This run's checkpoint, CSVs that hold its rows: checked before anything is cut.
        faults.check_resume(run_dir, ckpt, identity, ckpt["test"])
        # Rows written after the checkpoint are cut off; the loop writes them again, the same.
        for name, length in ckpt["csv_sizes"].items():
            truncate_to(run_dir / name, length)
        # So are the live curves' points (with or without --tensorboard this time); live.py
        # (and tensorboard's protobufs, ~0.3 s) is imported only where there are curves.
        if (run_dir / layout.EVENTS_FILE).exists():
            from dqnrobot.experiment.live import cut_back

            cut_back(run_dir / layout.EVENTS_FILE, ckpt["step"])
    return ckpt, identity


@dataclass
class _Session:
    """What one process's part of a run works with, besides the counters: the pieces, the
    files, the clock and the optional live curves (made by :func:`_session`)."""

    config: Config  #: the run's config, its precision pinned
    seed: int
    run_dir: Path
    pieces: _Pieces
    identity: dict[str, Any]  #: the run's identity, which each checkpoint records
    logs: dict[str, CsvLog]  #: the CSV logs by file name
    n_test_starts: int  #: the course's test starts (3 positions x 8 directions)
    needing_reversal: tuple[int, ...]  #: the starts the probe's mean leaves out
    progress: Progress | None
    live: LiveCurves | None  #: the TensorBoard curves (``--tensorboard``), or None
    elapsed_before: float  #: seconds trained by the processes before this one
    step_at_start: int  #: the step this process began at
    other_machine: str | None  #: a resume on another machine: what differs (machines.py)
    t0: float = field(default_factory=time.monotonic)

    def elapsed(self) -> float:
        """Seconds trained so far, by this process and those before it."""
        return self.elapsed_before + time.monotonic() - self.t0

    def report(self, event: str, run: _Counters) -> None:
        """Tell the progress callback where the run stands (see :data:`Progress`)."""
        if self.progress is None:
            return
        dt = time.monotonic() - self.t0
        self.progress(
            {
                "event": event,
                "seed": self.seed,
                "step": run.step,
                "total_steps": self.config.total_steps,
                "test": run.test,
                "num_tests": self.config.num_tests,
                "last_reward": run.last_reward,
                "steps_per_s": (run.step - self.step_at_start) / dt if dt > 0 else 0.0,
                **({"other_machine": self.other_machine} if event == "start" else {}),
            }
        )

    def close(self) -> None:
        """Close the files this process writes to."""
        for log in self.logs.values():
            log.close()
        if self.live is not None:
            self.live.close()


@contextlib.contextmanager
def _session(
    config: Config,
    seed: int,
    run_dir: Path,
    method: str,
    protocol: str | None,
    progress: Progress | None,
    tensorboard: bool,
) -> Iterator[tuple[_Session, _Counters, np.ndarray] | None]:
    """Check the run folder against the config, seed and build the pieces, and make the folder
    ready: a fresh run, or one resumed from its checkpoint. The caller holds the run's lock.
    On the way out, the session's files are closed, whatever happened.

    Args:
        config: the config :func:`train_seed` was given.
        seed: the run's seed.
        run_dir: the run folder.
        method: the method name written to config.json.
        protocol: the protocol overlay's name written to config.json.
        progress: the progress callback, or None.
        tensorboard: write the live curves.

    Yields:
        (the session, the counters, the training env's observation), or None when the folder
        holds this run finished.

    Raises:
        DqnRobotError: the folder holds a run of another config, or a damaged one.
    """
    requested = config.precision
    # "auto": the precision this run began with, or this machine's choice for a new run
    config = pin_precision(config, run_dir, resolve_device(config.device).type)
    why = config_mismatch(run_dir, config.to_dict(), seed)
    if why:
        raise DqnRobotError(f"{why}; use --force to move it aside, or another --out")
    if layout.is_done(run_dir):
        yield None
        return
    # The pieces of the algorithm, seeded, are built before any file is touched.
    pieces = _seed_and_build(config, seed)
    track = load_track(config.track)
    # method-g judges reuse on the probe's mean over the starts that can be survived forward;
    # the live curves show that mean for every probing run.
    probe_mean = config.reuse_measure == "probe" or (tensorboard and config.probe_starts)
    needing_reversal = starts_needing_reversal(track) if probe_mean else ()
    log_columns = _log_columns(config)
    ckpt, identity = _open_run_folder(
        run_dir, config, seed, method, protocol, pieces.learner, requested, log_columns
    )
    logs = {name: CsvLog(run_dir / name, columns) for name, columns in log_columns.items()}
    if ckpt is None:
        obs, _ = pieces.env.reset(seed=seed, options={"start": "train"})
        run = _Counters()
    else:
        obs, run = _restore_state(ckpt, pieces)
    other_machine = record_machine(run_dir, run.step, pieces.learner.engine.describe())
    live = None
    if tensorboard:
        from dqnrobot.experiment.live import LiveCurves

        live = LiveCurves(run_dir, run.step, config.warmup_steps, config.epsilon)
    session = _Session(
        config,
        seed,
        run_dir,
        pieces,
        identity,
        logs,
        len(track.test_starts),
        needing_reversal,
        progress,
        live,
        elapsed_before=run.elapsed_before,
        step_at_start=run.step,
        other_machine=other_machine,
    )
    try:
        yield session, run, obs
    finally:
        session.close()


def _log_episode(s: _Session, run: _Counters, collided: bool) -> None:
    """train.csv's row of the learning episode that just ended (and its live points)."""
    s.logs[layout.TRAIN_CSV].append(
        [
            {
                "episode": run.episode,
                "step": run.step,
                "steps": run.ep_steps,
                "return": run.ep_return,
                "collisions": int(collided),
                "mean_loss": mean_or_nan(run.ep_loss, run.ep_updates),
                "mean_max_q": mean_or_nan(run.ep_maxq, run.ep_updates),
                "wall_time": round(s.elapsed(), layout.WALL_TIME_DECIMALS),
            }
        ]
    )
    if s.live is not None:
        s.live.episode(run.step, run.ep_return, run.ep_steps, int(collided))


def _test_and_checkpoint(s: _Session, run: _Counters, obs: np.ndarray) -> None:
    """A test run (§6.1.1) of the target network, the probe beside it, best-target reuse
    (§5.1), their rows in the logs, then the checkpoint a resume starts from.

    Args:
        s: the session.
        run: the counters; ``run.test`` is this test's number.
        obs: the training env's observation, for the checkpoint.
    """
    config, pieces, logs = s.config, s.pieces, s.logs
    learner, reuse = pieces.learner, pieces.reuse
    start_index = int(pieces.test_rng.integers(s.n_test_starts))
    # A fresh test env each time (a few ms): a test then depends on nothing but (seed, test
    # number, target network), in a resumed run as in an uninterrupted one.
    test_env = make_run_env(config, config.test_max_steps)
    reward_sum, t_steps, collided, rows = run_test(
        test_env, learner, start_index, _test_reset_seed(s.seed, run.test)
    )
    test_env.close()
    probe = []
    if layout.PROBE_CSV in logs:
        # Beyond the paper: the same target network from every test start.
        probe = run_probe(config, learner, s.seed, run.test, s.n_test_starts)
        logs[layout.PROBE_CSV].append([{"test": run.test, "step": run.step, **r} for r in probe])
    if config.reuse_measure == "probe":
        judged = probe_score(probe, s.needing_reversal)
    else:
        judged = reward_sum
    fired = bool(reuse.observe(judged, learner.target)) if reuse else False
    run.last_reward = reward_sum
    logs[layout.TRAJECTORIES_CSV].append(
        [{"test": run.test, "start_index": start_index, **r} for r in rows]
    )
    row = {
        "test": run.test,
        "step": run.step,
        "reward": reward_sum,
        "steps": t_steps,
        "collided": collided,
        "reuse_fired": fired,
        "start_index": start_index,
        "wall_time": s.elapsed(),
    }
    logs[layout.EVALS_CSV].append([row])
    if pieces.sharing is not None and 0 < config.ps_until_test <= run.test:
        # method-f: Profit Sharing only in the early stage. Switched off, its next push releases
        # what it still holds, rewards unchanged, and then passes through.
        pieces.sharing.enabled = False
    if s.live is not None:
        # On disk before the checkpoint: a resume continues the curves from here.
        s.live.test(run.step, _live_test_values(row, probe, s.needing_reversal))
    state = _checkpoint_state(s.identity, pieces, run, obs, s.elapsed(), logs)
    save_checkpoint(s.run_dir / layout.CHECKPOINT_PT, state)
    if s.live is not None:
        s.live.restart_clock()


def _live_test_values(
    row: dict[str, Any], probe: list[dict[str, Any]], needing_reversal: tuple[int, ...]
) -> dict[str, float]:
    """A test's live scalars: evals.csv's numbers and, with the probe, its two means."""
    values = {k: float(row[k]) for k in ("reward", "steps", "collided", "reuse_fired")}
    if probe:
        values["probe_mean"] = probe_score(probe, needing_reversal)
        values["probe_mean_all"] = float(np.mean([r["reward"] for r in probe]))
    return values


def _finish(s: _Session) -> None:
    """Write the run's networks, then DONE: the run counts as finished from here on."""
    learner, reuse = s.pieces.learner, s.pieces.reuse
    s.close()
    s.pieces.env.close()
    # Every network in float32, for this machine (model.pt is never published) ...
    atomic_torch_save(
        s.run_dir / layout.MODEL_PT,
        {
            "online": learner.online.state_dict(),
            "target": learner.target.state_dict(),
            "best_target": reuse.best_state if reuse is not None else None,
        },
    )
    # ... and the run's result, the final target network, in its published form.
    save_target_network(s.run_dir / layout.TARGET_PT, learner.target.state_dict())
    atomic_write_text(s.run_dir / layout.DONE, f"{time.strftime('%Y-%m-%dT%H:%M:%S')}\n")


def train_seed(
    config: Config,
    seed: int,
    run_dir: Path,
    progress: Progress | None = None,
    *,
    method: str | None = None,
    protocol: str | None = None,
    tensorboard: bool = False,
) -> Path:
    """Train one seed into ``run_dir``; resume from its checkpoint.pt when there is one.

    Args:
        config: the resolved config (``dqnrobot.config.load_config``).
        seed: seeds Python, numpy and torch, the envs, the replay memory and the test starts.
        run_dir: ``<out>/<method>/seed-<k>``; created when missing.
        progress: called now and then with a dict of counters (see :data:`Progress`).
        method: the method name written to config.json (default: ``run_dir``'s parent folder).
        protocol: the protocol overlay's name written to config.json.
        tensorboard: also write the run's live curves for TensorBoard into ``run_dir``
            (:mod:`dqnrobot.experiment.live`); a run option, not a config key: it changes no
            bit of the run.

    Returns:
        ``run_dir``, which then holds every file of the results layout with DONE written last.

    Raises:
        DqnRobotError: another process trains this folder (its pid is named), the folder holds an
            unfinished run of another config, or its checkpoint is corrupt.
    """
    run_dir = Path(run_dir)
    method = method or run_dir.parent.name
    with (
        RunLock(run_dir),
        _session(config, seed, run_dir, method, protocol, progress, tensorboard) as opened,
    ):
        if opened is None:
            return run_dir  # finished already
        s, run, obs = opened
        config = s.config
        learner, memory, sharing, _, env, rng, _ = s.pieces
        live = s.live
        s.report("start", run)
        # --- the algorithm: Fig. 2 with the protocol of §6.1.1 -----------------------------------
        while run.step < config.total_steps:
            if run.step < config.warmup_steps:
                action = int(rng.integers(4))  # warm-up: only collect experience, uniformly
            else:
                action = learner.act(obs, config.epsilon, rng)
            next_obs, reward, terminated, truncated, info = env.step(action)
            run.step += 1
            run.ep_return += float(reward)
            run.ep_steps += 1

            stored_next, stored_terminal = next_obs, bool(terminated)
            if terminated and not config.collision_terminal:
                # The episode goes on through the recovery (§6.1.1): the target bootstraps from
                # the state the robot restarts in, as §3's loss, with no terminal case, reads.
                # The state slides on as in any step: its newest frame is the first one after
                # the recovery, the one before it the last frame before the collision.
                restarted, _ = env.reset(options={"start": "recover"})
                next_obs = np.concatenate([obs[1:], restarted[-1:]])
                stored_next, stored_terminal = next_obs, False
            transition = (obs, action, float(reward), stored_next, stored_terminal, bool(truncated))
            # Profit Sharing holds the last K transitions back and rewrites their rewards when the
            # collision penalty arrives (§5.2); an episode's end releases all it holds, so nothing
            # is shared across a reset. Without it each transition goes straight in.
            ready = sharing.push(transition) if sharing is not None else [transition]
            for t in ready:
                memory.add(*t)

            # Profit Sharing may still hold the last few transitions back, so the memory can be
            # a little short of a minibatch right after a warm-up as small as the batch.
            if run.step > config.warmup_steps and len(memory) >= config.batch_size:
                loss, max_q = learner.update(memory.sample(config.batch_size), memory)
                run.ep_loss += float(loss)
                run.ep_maxq += float(max_q)
                run.ep_updates += 1
                if live is not None:
                    live.update(float(loss), float(max_q))
            if run.step % config.target_update_interval == 0:
                learner.sync_target()

            obs = next_obs
            if terminated or truncated:
                _log_episode(s, run, bool(info["collided"]))
                run.end_episode()
                # After a collision the robot backs up to the center line and faces a random way
                # (§6.1.1); an episode cut at the step cap restarts at the training start.
                if not terminated:
                    obs, _ = env.reset(options={"start": "train"})
                elif config.collision_terminal:
                    obs, _ = env.reset(options={"start": "recover"})
            if live is not None:
                live.step(run.step)

            learning_steps = run.step - config.warmup_steps
            if learning_steps > 0 and learning_steps % config.test_interval == 0:
                run.test += 1
                _test_and_checkpoint(s, run, obs)
                s.report("test", run)
            elif run.step % PROGRESS_EVERY == 0:
                s.report("step", run)
        _finish(s)
        s.report("done", run)
        return run_dir
