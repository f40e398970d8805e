"""The command line: parse, validate, call. No logic of its own lives here."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, ParamSpec, TypeVar

import typer

from dqnrobot.errors import DqnRobotError

app = typer.Typer(
    help="Replicate Sasaki, Horiuchi & Kato (2017): DQN drives a robot around a figure-8 road.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench_app = typer.Typer(help="Benchmarks that print numbers.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")

ResultsOpt = Annotated[Path, typer.Option("--results", help="Results directory.")]
# The options `run` and `study` share (both go through the runner's one pool).
JobsOpt = Annotated[
    int | None, typer.Option(help="Runs at a time (default: as many as fit the cores).")
]
ForceOpt = Annotated[
    bool, typer.Option(help="Train finished runs afresh (the old ones are moved aside).")
]
BackendOpt = Annotated[str, typer.Option(help="'process' (local pool) or 'ray'.")]
AddressOpt = Annotated[str | None, typer.Option(help="Ray cluster address (backend ray).")]
ProgressOpt = Annotated[bool, typer.Option(help="Show progress bars.")]
IgnoreMemoryOpt = Annotated[
    bool,
    typer.Option(
        "--ignore-memory",
        help="Train even where a run's estimated memory exceeds what is available "
        "(and --jobs runs at a time even where they would not all fit).",
    ),
]

_P = ParamSpec("_P")
_R = TypeVar("_R")


def _clean_errors(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """Turn a DqnRobotError into one line on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        try:
            return fn(*args, **kwargs)
        except DqnRobotError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            typer.echo("interrupted; run the same command again to resume", err=True)
            raise typer.Exit(130) from None

    return wrapper


@app.command()
@_clean_errors
def run(
    methods: Annotated[
        list[str],
        typer.Argument(help="Method names under experiments/ or TOML paths (one pool for all)."),
    ],
    seeds: Annotated[int, typer.Option(help="Train seeds 0..N-1.")] = 5,
    seed: Annotated[
        list[int] | None, typer.Option("--seed", help="Train only these seeds (repeatable).")
    ] = None,
    jobs: JobsOpt = None,
    out: Annotated[Path, typer.Option(help="Results directory.")] = Path("results"),
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Override a config key: KEY=VALUE.")
    ] = None,
    protocol: Annotated[
        str | None, typer.Option(help="Protocol overlay, e.g. 'quick' (experiments/quick.toml).")
    ] = None,
    force: ForceOpt = False,
    backend: BackendOpt = "process",
    address: AddressOpt = None,
    progress: ProgressOpt = True,
    tensorboard: Annotated[
        bool,
        typer.Option(
            help="Also write each run's live curves for TensorBoard into its folder "
            "(watch with `tensorboard --logdir OUT`); changes no bit of the runs."
        ),
    ] = False,
    ignore_memory: IgnoreMemoryOpt = False,
) -> None:
    """Train methods for several seeds; finished runs are skipped, unfinished ones resume."""
    from dqnrobot.experiment.runner import MAX_SEEDS, run_methods

    if seeds < 1:
        raise DqnRobotError(f"--seeds must be >= 1, got {seeds}")
    if seeds > MAX_SEEDS:  # before its list of seeds is made
        raise DqnRobotError(f"--seeds must be at most {MAX_SEEDS:,}, got {seeds:,}")
    if jobs is not None and jobs < 1:
        raise DqnRobotError(f"--jobs must be >= 1, got {jobs}")
    if backend not in ("process", "ray"):
        raise DqnRobotError(f"--backend must be 'process' or 'ray', got {backend!r}")
    seed_list = sorted(set(seed)) if seed else list(range(seeds))
    if any(s < 0 for s in seed_list):
        raise DqnRobotError("--seed must be >= 0")
    run_methods(
        methods,
        seeds=seed_list,
        jobs=jobs,
        out=out,
        overrides=list(set_ or []),
        protocol=protocol,
        force=force,
        backend=backend,
        address=address,
        progress=progress,
        tensorboard=tensorboard,
        check_memory=not ignore_memory,
    )


@app.command()
@_clean_errors
def evaluate(
    method: Annotated[str, typer.Argument(help="Method whose trained seeds to evaluate.")],
    track: Annotated[str, typer.Option(help="Course name or course file.")] = "concave",
    results: ResultsOpt = Path("results"),
) -> None:
    """Experiment 2: every trained seed, greedily, from every test start of a course."""
    from dqnrobot.experiment.evaluate import evaluate_method

    path = evaluate_method(method, track=track, results=results)
    typer.echo(f"wrote {path}")


@app.command()
@_clean_errors
def plot(results: ResultsOpt = Path("results")) -> None:
    """Draw every figure the runs in RESULTS allow into RESULTS/figures/."""
    from dqnrobot.analysis.figures import plot_all

    for path in plot_all(results):
        typer.echo(f"wrote {path}")


@app.command()
@_clean_errors
def report(
    results: Annotated[
        Path | None,
        typer.Option(
            "--results", help="Results directory (default results/, or the study's folder)."
        ),
    ] = None,
    study: Annotated[
        str | None,
        typer.Option(help="A study file or name: write STUDY.md of its cells instead."),
    ] = None,
) -> None:
    """Write RESULTS/REPORT.md: each claim of the paper, its statistic and a computed verdict;
    with --study, STUDY.md: every claim in every cell of the study."""
    if study is not None:
        from dqnrobot.analysis.study_report import write_study_report
        from dqnrobot.experiment.study import STUDIES_OUT, load_study

        parsed = load_study(study)
        out = results if results is not None else STUDIES_OUT / parsed.name
        typer.echo(f"wrote {write_study_report(parsed, out)}")
        return
    from dqnrobot.analysis.report import write_report

    typer.echo(f"wrote {write_report(results if results is not None else Path('results'))}")


@app.command()
@_clean_errors
def publish(
    results: Annotated[
        list[Path], typer.Argument(help="Results directories or study folders to publish.")
    ],
    files: Annotated[
        bool, typer.Option("--files", help="Print every file to commit, one per line.")
    ] = False,
) -> None:
    """Put the finished runs under RESULTS in the committed form (final network in bfloat16,
    per-step logs compressed); unfinished runs are left alone."""
    from dqnrobot.experiment.publish import publish as publish_results

    for folder in results:
        done = publish_results(folder)
        if files:
            for path in done.files:
                typer.echo(str(path))
        else:
            typer.echo(
                f"{folder}: {len(done.runs)} finished runs published, "
                f"{len(done.links)} linked to a run elsewhere, "
                f"{len(done.unfinished)} unfinished left as they are"
            )


@app.command("study")
@_clean_errors
def study_cmd(
    file: Annotated[
        str, typer.Argument(help="A study file, or a name under experiments/studies/.")
    ],
    out: Annotated[
        Path | None, typer.Option(help="Results directory (default results/studies/<name>).")
    ] = None,
    jobs: JobsOpt = None,
    force: ForceOpt = False,
    backend: BackendOpt = "process",
    address: AddressOpt = None,
    progress: ProgressOpt = True,
    cell: Annotated[
        list[str] | None, typer.Option("--cell", help="Only this cell (repeatable).")
    ] = None,
    seed: Annotated[
        list[int] | None, typer.Option("--seed", help="Only this seed (repeatable).")
    ] = None,
    list_cells: Annotated[
        bool, typer.Option("--list", help="Print the cells and their runs; train nothing.")
    ] = False,
    ignore_memory: IgnoreMemoryOpt = False,
) -> None:
    """Train a study's grid (cells x methods x seeds) in one pool; resumable like `run`."""
    from dqnrobot.experiment.study import STUDIES_OUT, load_study, run_study

    if jobs is not None and jobs < 1:
        raise DqnRobotError(f"--jobs must be >= 1, got {jobs}")
    parsed = load_study(file)
    if list_cells:
        n = 0
        for c in parsed.cells:
            typer.echo(f"{c.name}: {', '.join(c.methods)} x {len(parsed.seeds)} seeds")
            n += len(c.methods) * len(parsed.seeds)
        typer.echo(f"{len(parsed.cells)} cells, {n} runs, into {out or STUDIES_OUT / parsed.name}")
        return
    path = run_study(
        parsed,
        out,
        jobs,
        force,
        backend,
        address,
        progress,
        cells=cell,
        seeds=seed,
        check_memory=not ignore_memory,
    )
    typer.echo(f"study {parsed.name}: every run finished under {path}")


@app.command()
@_clean_errors
def video(
    method: Annotated[str, typer.Argument(help="Trained method.")],
    seed: Annotated[int, typer.Option(help="Which seed's network.")] = 0,
    track: Annotated[str, typer.Option(help="Course name or course file.")] = "figure8",
    results: ResultsOpt = Path("results"),
    out: Annotated[Path | None, typer.Option(help="Output MP4 path.")] = None,
) -> None:
    """An MP4 of one greedy episode: course, camera view and Q-values side by side."""
    from dqnrobot.analysis.video import write_video

    typer.echo(f"wrote {write_video(method, seed=seed, track=track, results=results, out=out)}")


@app.command("export")
@_clean_errors
def export_cmd(
    method: Annotated[str, typer.Argument(help="Trained method.")],
    seed: Annotated[int, typer.Option(help="Which seed's network.")] = 0,
    results: ResultsOpt = Path("results"),
    out: Annotated[
        Path | None,
        typer.Option(help="Output folder (default results/export/<method>-seed-<k>)."),
    ] = None,
    weights: Annotated[
        str,
        typer.Option(
            help="'target': target.pt, the published network; 'model': model.pt's float32 "
            "target network (the training machine only)."
        ),
    ] = "target",
    record: Annotated[
        list[int] | None,
        typer.Option(
            help="Also record a greedy episode from this test start into OUT/episode-<i>/ "
            "(frames and actions, for the robot driver's dry run; repeatable)."
        ),
    ] = None,
) -> None:
    """A finished run's final network as ONNX (policy.onnx) with its preprocessing, camera and
    action table (policy.json), for the robot-side driver (robot/, `dqnrobot-drive`)."""
    from dqnrobot.export import export_run, record_episode

    folder = out or Path("results") / "export" / f"{method}-seed-{seed}"
    run_dir = results / method / f"seed-{seed}"
    for path in export_run(run_dir, folder, weights):
        typer.echo(f"wrote {path}")
    for start in record or []:
        typer.echo(f"wrote {record_episode(run_dir, folder / f'episode-{start}', start, weights)}")


@app.command()
@_clean_errors
def world(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("results/world"),
) -> None:
    """Pictures to check first: both courses with their start poses, and sample camera images."""
    from dqnrobot.analysis.world_figures import write_world_figures

    for path in write_world_figures(out):
        typer.echo(f"wrote {path}")


@bench_app.command("env")
@_clean_errors
def bench_env(
    steps: Annotated[int, typer.Option(help="Environment steps to time.")] = 3000,
    world: Annotated[
        str, typer.Option(help="'pymunk' (ours), 'pybullet' (the 3D world) or 'both'.")
    ] = "both",
) -> None:
    """Environment steps per second (physics + sensors + camera) and renderer frames per second."""
    from dqnrobot.bench.env import bench_env as _bench

    _bench(steps=steps, world=world)


@bench_app.command("train")
@_clean_errors
def bench_train(
    json_path: Annotated[
        Path | None, typer.Option("--json", help="Also write the numbers here.")
    ] = None,
    quick: Annotated[
        bool, typer.Option(help="Fewer repetitions (a smoke run, under a minute).")
    ] = False,
) -> None:
    """This CPU's engines (the yardstick, plain fp32, the default "auto" and the other fast one)
    timed against each other, with this CPU's targets and the default's GFLOP/s; act, env and
    end-to-end training speed, replay memory size and peak memory. About 5 minutes."""
    from dqnrobot.bench.train import bench_train as _bench

    _bench(json_path=json_path, quick=quick)


@bench_app.command("verify")
@_clean_errors
def bench_verify() -> None:
    """Check each fast-path CPU kernel against the PyTorch operators, one line per kernel; exit
    status 1 when one this CPU can run differs (training then takes the operators)."""
    from dqnrobot.bench.verify import bench_verify as _verify

    if not _verify():
        raise typer.Exit(1)


@bench_app.command("orders")
@_clean_errors
def bench_orders(
    seed: Annotated[int, typer.Option(help="Seed of the probe batches.")] = 0,
    only: Annotated[
        list[str] | None,
        typer.Option("--only", help="Only this kernel family, e.g. 'conv2 forward' (repeatable)."),
    ] = None,
) -> None:
    """Find by experiment the order in which oneDNN sums each product the AMX kernels replace,
    one line per kernel family: the order that matches and each rejected order's mismatches;
    exit status 1 when a documented order does not match here (docs/choices/speed.md)."""
    from dqnrobot.agent.engine.orders import bench_orders as _orders

    if not _orders(seed=seed, only=only or ()):
        raise typer.Exit(1)


def main() -> None:  # pragma: no cover - console entry point
    app(sys.argv[1:])
