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

import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dqnrobot import layout
from dqnrobot.config import Config
from dqnrobot.experiment import faults, store
from dqnrobot.experiment.envs import make_run_env
from dqnrobot.experiment.precision import pin_precision
from dqnrobot.experiment.probe import probe_score, run_probe
from dqnrobot.experiment.rollout import greedy_episode

#: Progress callback: receives a dict with ``seed, step, total_steps, test, num_tests,
#: last_reward, steps_per_s`` (and ``event``: "start", "step", "test" or "done").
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
    env: Any, learner: Any, start_index: int, reset_seed: int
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


def engine_record(learner: Any, requested: str) -> dict[str, Any]:
    """config.json's ``"engine"``: what computed the networks, the precision asked for and the
    one it ran at, and why that one."""
    from dqnrobot.agent.engine.select import resolve_precision

    resolution = resolve_precision(requested, learner.device.type)
    return {
        **learner.engine.describe(),
        "precision": learner.config.precision,
        "requested": requested,
        "why": resolution.why
        if resolution.precision == learner.config.precision
        else "the precision this run began with",
    }


def train_seed(
    config: Config,
    seed: int,
    run_dir: Path,
    progress: Progress | None = None,
    *,
    method: str | None = None,
    protocol: str | None = None,
) -> Path:
    """Train one seed into ``run_dir``; resume from its checkpoint.pt when there is one.

    Args:
        config: the resolved config (``dqnrobot.config.load_config``).
        seed: seeds Python, numpy and torch, the envs, the replay memory and the test starts.
        run_dir: ``<out>/<method>/seed-<k>``; created when missing.
        progress: called now and then with a dict of counters (see :data:`Progress`).
        method: the method name written to config.json (default: ``run_dir``'s parent folder).
        protocol: the protocol overlay's name written to config.json.

    Returns:
        ``run_dir``, which then holds every file of the results layout with DONE written last.

    Raises:
        DqnRobotError: another process trains this folder (its pid is named), the folder holds an
            unfinished run of another config, or its checkpoint is corrupt.
    """
    from dqnrobot.agent.learner import DQNLearner, resolve_device
    from dqnrobot.agent.replay import ReplayMemory
    from dqnrobot.agent.variants import BestTargetReuse, ProfitSharing
    from dqnrobot.env_state import restore, snapshot
    from dqnrobot.errors import DqnRobotError
    from dqnrobot.world.reversal import starts_needing_reversal
    from dqnrobot.world.track import load_track

    faults.guard_kernel_build()  # a kill during the kernels' build check must not hang reruns
    run_dir = Path(run_dir)
    method = method or run_dir.parent.name
    lock = store.RunLock(run_dir)
    lock.acquire()
    try:
        requested = config.precision
        # "auto": the precision this run began with, or this machine's choice for a new run
        config = pin_precision(config, run_dir, resolve_device(config.device).type)
        why = store.config_mismatch(run_dir, config.to_dict(), seed)
        if why:
            raise DqnRobotError(f"{why}; use --force to move it aside, or another --out")
        if layout.is_done(run_dir):
            return run_dir
        # --- seeding and the pieces of the algorithm (built before any file is touched) ----------
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)  # warm-up actions and epsilon-greedy
        test_rng = np.random.default_rng([seed, 1])  # which test start each test run uses
        learner = DQNLearner(config, seed)
        memory = ReplayMemory(config.replay_capacity, seed=seed)
        sharing = (
            ProfitSharing(config.ps_k, config.ps_alpha, config.ps_reward)
            if config.profit_sharing
            else None
        )
        reuse = BestTargetReuse(config.reuse_threshold) if config.best_target_reuse else None
        env = make_run_env(config, config.train_max_steps)
        track = load_track(config.track)
        n_test_starts = len(track.test_starts)  # 3 positions x 8 directions
        # method-g judges reuse on the probe's mean over the starts that can be survived forward
        needing_reversal = starts_needing_reversal(track) if config.reuse_measure == "probe" else ()
        logs = [layout.EVALS_CSV, layout.TRAIN_CSV, layout.TRAJECTORIES_CSV]
        if config.probe_starts:
            logs.append(layout.PROBE_CSV)

        # --- the run folder: fresh, or cut back to the last checkpoint ---------------------------
        run_dir.mkdir(parents=True, exist_ok=True)
        ckpt_path = run_dir / layout.CHECKPOINT_PT
        ckpt = store.load_checkpoint(ckpt_path) if ckpt_path.is_file() else None
        # The config the run was made with: its config.json, which config_mismatch has matched
        # with this one (a key added since the run began is absent there, at its default here).
        record = store.read_config_record(run_dir) if ckpt is not None else None
        identity = faults.run_identity(method, seed, (record or {}).get("config", config.to_dict()))
        if ckpt is None:
            faults.check_fresh(run_dir)  # a deleted checkpoint is no reason to start afresh
            # No checkpoint: whatever rows a killed first attempt left are thrown away.
            for name in logs:
                (run_dir / name).unlink(missing_ok=True)
            store.atomic_write_json(
                run_dir / layout.CONFIG_JSON,
                store.config_record(
                    config.to_dict(), method, seed, protocol, engine_record(learner, requested)
                ),
            )
        else:
            # This run's checkpoint, CSVs that hold its rows: checked before anything is cut.
            faults.check_resume(run_dir, ckpt, identity, ckpt["test"])
            # Rows written after the checkpoint are cut off; the loop writes them again, the same.
            for name, length in ckpt["csv_sizes"].items():
                store.truncate_to(run_dir / name, length)

        evals = store.CsvLog(run_dir / layout.EVALS_CSV, layout.EVALS_COLUMNS)
        train_log = store.CsvLog(run_dir / layout.TRAIN_CSV, layout.TRAIN_COLUMNS)
        traj_log = store.CsvLog(run_dir / layout.TRAJECTORIES_CSV, layout.TRAJECTORY_COLUMNS)
        probe_log = (
            store.CsvLog(run_dir / layout.PROBE_CSV, layout.PROBE_COLUMNS)
            if config.probe_starts
            else None
        )

        total_steps = config.total_steps
        step, test, episode, elapsed_before, last_reward = 0, 0, 0, 0.0, None
        ep_return, ep_steps, ep_loss, ep_maxq, ep_updates = 0.0, 0, 0.0, 0.0, 0
        if ckpt is None:
            obs, _ = env.reset(seed=seed, options={"start": "train"})
        else:
            learner.load_state_dict(ckpt["learner"])
            memory.load_state_dict(ckpt["memory"])
            if sharing is not None:
                sharing.load_state_dict(ckpt["sharing"])
            if reuse is not None:
                reuse.load_state_dict(ckpt["reuse"])
            restore(env, ckpt["env"])
            random.setstate(ckpt["rng"]["python"])
            np.random.set_state(ckpt["rng"]["numpy_legacy"])
            torch.set_rng_state(ckpt["rng"]["torch"])
            rng.bit_generator.state = ckpt["rng"]["numpy"]
            test_rng.bit_generator.state = ckpt["rng"]["test"]
            obs = ckpt["obs"]
            step, test, episode = ckpt["step"], ckpt["test"], ckpt["episode"]
            elapsed_before, last_reward = ckpt["elapsed"], ckpt["last_reward"]
            (ep_return, ep_steps, ep_loss, ep_maxq, ep_updates) = ckpt["episode_acc"]

        t0 = time.monotonic()
        step_at_t0 = step

        def report(event: str) -> None:
            if progress is None:
                return
            dt = time.monotonic() - t0
            progress(
                {
                    "event": event,
                    "seed": seed,
                    "step": step,
                    "total_steps": total_steps,
                    "test": test,
                    "num_tests": config.num_tests,
                    "last_reward": last_reward,
                    "steps_per_s": (step - step_at_t0) / dt if dt > 0 else 0.0,
                }
            )

        report("start")
        # --- the algorithm -----------------------------------------------------------------------
        while step < total_steps:
            if step < config.warmup_steps:
                action = int(rng.integers(4))  # warm-up: only collect experience, uniformly
            else:
                action = learner.act(obs, config.epsilon, rng)
            next_obs, reward, terminated, truncated, info = env.step(action)
            step += 1
            ep_return += float(reward)
            ep_steps += 1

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
            if step > config.warmup_steps and len(memory) >= config.batch_size:
                loss, max_q = learner.update(memory.sample(config.batch_size), memory)
                ep_loss += float(loss)
                ep_maxq += float(max_q)
                ep_updates += 1
            if step % config.target_update_interval == 0:
                learner.sync_target()

            obs = next_obs
            if terminated or truncated:
                train_log.append(
                    [
                        {
                            "episode": episode,
                            "step": step,
                            "steps": ep_steps,
                            "return": ep_return,
                            "collisions": int(bool(info["collided"])),
                            "mean_loss": mean_or_nan(ep_loss, ep_updates),
                            "mean_max_q": mean_or_nan(ep_maxq, ep_updates),
                            "wall_time": round(
                                elapsed_before + time.monotonic() - t0, layout.WALL_TIME_DECIMALS
                            ),
                        }
                    ]
                )
                episode += 1
                ep_return, ep_steps, ep_loss, ep_maxq, ep_updates = 0.0, 0, 0.0, 0.0, 0
                # After a collision the robot backs up to the center line and faces a random way
                # (§6.1.1); an episode cut at the step cap restarts at the training start.
                if not terminated:
                    obs, _ = env.reset(options={"start": "train"})
                elif config.collision_terminal:
                    obs, _ = env.reset(options={"start": "recover"})

            learning_steps = step - config.warmup_steps
            if learning_steps > 0 and learning_steps % config.test_interval == 0:
                test += 1
                start_index = int(test_rng.integers(n_test_starts))
                # A fresh test env each time (a few ms): a test then depends on nothing but
                # (seed, test number, target network), in a resumed run as in an uninterrupted one.
                test_env = make_run_env(config, config.test_max_steps)
                reward_sum, t_steps, collided, rows = run_test(
                    test_env, learner, start_index, _test_reset_seed(seed, test)
                )
                test_env.close()
                probe = []
                if probe_log is not None:
                    # Beyond the paper: the same target network from every test start.
                    probe = run_probe(config, learner, seed, test, n_test_starts)
                    probe_log.append([{"test": test, "step": step, **r} for r in probe])
                judged = (
                    probe_score(probe, needing_reversal)
                    if config.reuse_measure == "probe"
                    else reward_sum
                )
                fired = bool(reuse.observe(judged, learner.target)) if reuse else False
                last_reward = reward_sum
                traj_log.append([{"test": test, "start_index": start_index, **r} for r in rows])
                evals.append(
                    [
                        {
                            "test": test,
                            "step": step,
                            "reward": reward_sum,
                            "steps": t_steps,
                            "collided": collided,
                            "reuse_fired": fired,
                            "start_index": start_index,
                            "wall_time": elapsed_before + time.monotonic() - t0,
                        }
                    ]
                )
                if sharing is not None and 0 < config.ps_until_test <= test:
                    # method-f: Profit Sharing only in the early stage. Switched off, its next push
                    # releases what it still holds, rewards unchanged, and then passes through.
                    sharing.enabled = False
                env_state = snapshot(env)
                # Continue from the snapshot itself, as a resumed run does: the physics keeps
                # contact caches that no snapshot holds, so without this round trip an
                # uninterrupted run could resolve a later collision a hair differently.
                restore(env, env_state)
                store.save_checkpoint(
                    ckpt_path,
                    {
                        "run": identity,
                        "step": step,
                        "test": test,
                        "episode": episode,
                        "elapsed": elapsed_before + time.monotonic() - t0,
                        "last_reward": last_reward,
                        "episode_acc": (ep_return, ep_steps, ep_loss, ep_maxq, ep_updates),
                        "obs": obs,
                        "learner": learner.state_dict(),
                        "memory": memory.state_dict(),
                        "sharing": sharing.state_dict() if sharing is not None else None,
                        "reuse": reuse.state_dict() if reuse is not None else None,
                        "env": env_state,
                        "rng": {
                            "python": random.getstate(),
                            "numpy_legacy": np.random.get_state(),
                            "torch": torch.get_rng_state(),
                            "numpy": rng.bit_generator.state,
                            "test": test_rng.bit_generator.state,
                        },
                        "csv_sizes": {
                            layout.EVALS_CSV: evals.size(),
                            layout.TRAIN_CSV: train_log.size(),
                            layout.TRAJECTORIES_CSV: traj_log.size(),
                            **({layout.PROBE_CSV: probe_log.size()} if probe_log else {}),
                        },
                    },
                )
                report("test")
            elif step % PROGRESS_EVERY == 0:
                report("step")

        for log in (evals, train_log, traj_log, probe_log):
            if log is not None:
                log.close()
        env.close()
        best = reuse.best_state if reuse is not None else None
        # Every network in float32, for this machine (model.pt is never published) ...
        store.atomic_torch_save(
            run_dir / layout.MODEL_PT,
            {
                "online": learner.online.state_dict(),
                "target": learner.target.state_dict(),
                "best_target": best,
            },
        )
        # ... and the run's result, the final target network, in its published form.
        store.save_target_network(run_dir / layout.TARGET_PT, learner.target.state_dict())
        store.atomic_write_text(run_dir / layout.DONE, f"{time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
        report("done")
        return run_dir
    finally:
        lock.release()
