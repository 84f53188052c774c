"""`flowmp` command line: serve, generate, train, calibrate, plan, bench.

Each subcommand parses its arguments here, at the edge, and calls into `models` (or the
service) with explicit parameters."""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path


# `flowmp serve` flag -> Settings field; a flag left out leaves its FLOWMP_* variable (or the default) in charge
SERVE_FLAGS = {"host": "host", "port": "port", "checkpoints": "checkpoint_dir", "device": "device",
               "log_level": "log_level", "max_concurrency": "max_concurrency"}


def serve_settings(args: argparse.Namespace):
    """The service's settings: FLOWMP_* variables, overridden by the flags given on the command
    line (only those: pydantic-settings lets a keyword beat the environment even when it is None)."""
    from .settings import Settings

    given = {field: getattr(args, flag) for flag, field in SERVE_FLAGS.items() if getattr(args, flag) is not None}
    return Settings(**given)


def _cmd_serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .app import serve

    try:
        settings = serve_settings(args)
    except ValidationError as exc:  # a FLOWMP_* variable or a flag out of range: say which, no traceback
        print(f"flowmp serve: invalid settings:\n{exc}", file=sys.stderr)
        return 2
    serve(settings)
    return 0


def _single_threaded_math() -> None:
    """Expert generation runs one process per core: BLAS/OpenMP thread pools inside each
    worker only oversubscribe the cores (measured here: a 28 x 28 eigh inside CMA-ES took
    64 ms instead of 0.4 ms). Must run before numpy is imported."""
    import os

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _cmd_generate(args: argparse.Namespace) -> int:
    _single_threaded_math()
    from flowmp.models.experts import generate_dataset, summary
    from flowmp.models.robots import get_robot

    robot = get_robot(args.robot)
    out = Path(args.out or f"runs/datasets/{args.robot}-{args.scene}.npz")
    out.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    data = generate_dataset(robot, args.scene, contexts=args.contexts, per_context=args.per_context, seed=args.seed,
                            horizon=args.horizon, n_via=args.n_via, workers=args.workers, progress=not args.quiet,
                            ray=args.ray)
    data.metadata["command"] = "flowmp " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    data.metadata["generation_time_s"] = round(time.perf_counter() - started, 1)
    data.save(out)
    print(summary(data))
    print(f"wrote {out} ({data.metadata['generation_time_s']} s)")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    import torch

    from flowmp.models.card import FLOW_MATCHING, UNCALIBRATED, DatasetRecord, ModelCard, training_from_metrics
    from flowmp.models.experts import ExpertSet
    from flowmp.models.field.checkpoint import file_sha256, save_checkpoint
    from flowmp.models.field.path import get_path
    from flowmp.models.field.training import TrainConfig, prepare_data, train_field
    from flowmp.models.robots import get_robot

    torch.set_num_threads(args.threads) if args.threads else None
    data = ExpertSet.load(args.dataset)
    if args.horizon:
        data = data.at_horizon(args.horizon)  # the same expert splines at another horizon
    meta = data.metadata
    robot = get_robot(meta["robot"])
    config = TrainConfig(steps=args.steps, batch_size=args.batch_size, learning_rate=args.lr, seed=args.seed,
                         base_channels=args.base_channels, validate_every=args.validate_every, output=args.output)
    prepared = prepare_data(robot, data.q, data.qd, data.qdd, data.context, config)
    objective_fields = {"path": args.path, "objective": FLOW_MATCHING}
    if args.objective == "ddpm":
        from flowmp.models.baselines.diffusion import DDPMSchedule, ddpm_card_fields, train_ddpm

        schedule = DDPMSchedule()
        outcome = train_ddpm(robot, prepared, config, horizon=data.q.shape[1], progress=not args.quiet,
                             schedule=schedule)
        objective_fields = ddpm_card_fields(schedule)
    else:
        outcome = train_field(robot, prepared, get_path(args.path), config, horizon=data.q.shape[1],
                              progress=not args.quiet)
    scene = meta.get("scene")
    model_id = args.id or f"{robot.name}-{scene}"
    command = "flowmp " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    card = ModelCard(
        id=model_id, robot=robot.name, scene=scene, **objective_fields,
        normalisation=outcome.normalisation, network=outcome.network.config,
        dataset=DatasetRecord.from_metadata(Path(args.dataset).name, file_sha256(Path(args.dataset)), meta),
        training=training_from_metrics(outcome.metrics, command),
        recommended=UNCALIBRATED,  # until `flowmp calibrate` measures this model
    )
    path = save_checkpoint(Path(args.out), outcome.network, card)
    print(f"wrote {path}: best step {outcome.metrics['best_step']}, val loss {outcome.metrics['val_loss']}, "
          f"{outcome.metrics['time_s']} s")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from flowmp.models.calibration import calibrate_card

    report = calibrate_card(Path(args.card), queries=args.queries, seed=args.seed, progress=not args.quiet)
    print(json.dumps(report, indent=1))
    return 0


def _cmd_plan(args: argparse.Namespace) -> int:
    from flowmp.models.planner import plan
    from flowmp.models.registry import ModelRegistry
    from flowmp.service.schemas import PlanRequestIn, plan_response, to_plan_request

    body = PlanRequestIn.model_validate_json(Path(args.request).read_text())
    registry = ModelRegistry.from_directory(args.checkpoints, device=args.device)
    request = to_plan_request(body)
    model = registry.select(request.robot, request.scene, request.model)
    result = plan(model, request)
    response = plan_response(result, request_id="local")
    text = response.model_dump_json(indent=1) if args.full else json.dumps(
        {"status": response.status, "num_valid": response.num_valid, "num_sampled": response.num_sampled,
         "best": response.best, "timing_ms": response.timing_ms.model_dump(), "model": response.model.model_dump(),
         "best_trajectory": None if response.best is None else {
             k: getattr(response.trajectories[response.best], k)
             for k in ("duration", "min_clearance", "limit_ratio", "cost")}}, indent=1)
    print(text)
    return 0 if result.num_valid else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from flowmp.bench.service_benchmark import run_benchmark
    from flowmp.bench.paper_tables import run_tables

    started = time.perf_counter()
    out = Path(args.out)
    if args.latency_only:
        from flowmp.bench.latency_check import run_latency

        print(run_latency(out, args.queries or 30, args.seed, args.scenes).read_text())
        return 0
    if not args.tables_only:
        run_benchmark(quick=args.quick, out_dir=out, queries=args.queries, seed=args.seed,
                      scenes=args.scenes, paper_queries=args.paper_queries)
    if not args.no_tables:
        print(run_tables(out, args.quick, args.table_queries, args.seed, args.scenes, parts=tuple(args.table_parts)).read_text())
    print(f"flowmp bench finished in {(time.perf_counter() - started) / 60:.1f} min")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flowmp", description="FlowMP motion-planning service and tools")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("serve", help="start the HTTP service with the shipped (or given) checkpoints",
                       description="Every setting is also a FLOWMP_* environment variable (README.md); a flag "
                                   "given here wins over it.")
    p.add_argument("--host", default=None, help="default: FLOWMP_HOST or 127.0.0.1")
    p.add_argument("--port", type=int, default=None, help="default: FLOWMP_PORT or 8000")
    p.add_argument("--checkpoints", type=Path, default=None,
                   help="checkpoint folder (default: FLOWMP_CHECKPOINT_DIR or the shipped ones)")
    p.add_argument("--device", default=None, help="cpu | cuda (default: FLOWMP_DEVICE, else cuda when present)")
    p.add_argument("--log-level", default=None, help="default: FLOWMP_LOG_LEVEL or info")
    p.add_argument("--max-concurrency", type=int, default=None,
                   help="planner worker threads (default: FLOWMP_MAX_CONCURRENCY or 2)")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser("generate", help="generate an expert dataset with CMA-ES via-points")
    p.add_argument("--robot", required=True)
    p.add_argument("--scene", required=True,
                   help="a shipped scene name, or 'random' for random obstacle fields; for --robot panda a Panda "
                        "scene family (table_top, shelf, cage, spheres) or 'panda-random' (every family in turn), "
                        "one seeded instance per context")
    p.add_argument("--contexts", type=int, default=600)
    p.add_argument("--per-context", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=int, default=64)
    p.add_argument("--n-via", type=int, default=None)
    p.add_argument("--workers", type=int, default=None, help="forked local workers (default: all cores)")
    p.add_argument("--ray", default=None, metavar="auto|ADDRESS|local",
                   help="solve the contexts as Ray tasks instead: 'auto' joins this machine's Ray cluster, an "
                        "address joins that one, 'local' starts a private instance (needs the 'ray' extra)")
    p.add_argument("--out", default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_generate)

    p = sub.add_parser("train", help="train a motion field on a dataset; writes .safetensors + JSON card")
    p.add_argument("--dataset", required=True)
    p.add_argument("--out", default="models/checkpoints")
    p.add_argument("--id", default=None)
    p.add_argument("--path", default="linear", choices=("linear", "quadratic", "cubic"),
                   help="probability path of the position channel (ARCHITECTURE.md §3)")
    p.add_argument("--horizon", type=int, default=None,
                   help="train at this many waypoints (the dataset's splines resampled exactly; default: as stored)")
    p.add_argument("--objective", default="flow_matching", choices=("flow_matching", "ddpm"),
                   help="flow_matching: the motion field; ddpm: the MPD-style diffusion baseline (epsilon "
                        "prediction, 25 steps, exponential betas); its card is skipped by the service")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--base-channels", type=int, default=24)
    p.add_argument("--output", default="velocity", choices=("endpoint_spline", "velocity"),
                   help="network parameterisation of the field (see models/field/network.py)")
    p.add_argument("--validate-every", type=int, default=250)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("calibrate", help="measure solvers/steps/polish on held-out queries; write the card's recommendation")
    p.add_argument("card")
    p.add_argument("--queries", type=int, default=30)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("plan", help="run one plan request from a JSON file locally (no server)")
    p.add_argument("request")
    p.add_argument("--checkpoints", type=Path, default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--full", action="store_true", help="print the whole response")
    p.set_defaults(func=_cmd_plan)

    p = sub.add_parser("bench", help="run the benchmark; writes bench/RESULTS.md, CSV and PNG")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default="bench")
    p.add_argument("--queries", type=int, default=None)
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--scenes", nargs="*", default=None)
    p.add_argument("--paper-queries", type=int, default=None,
                   help="queries for the 30-step RK4 rows (default: all)")
    p.add_argument("--table-queries", type=int, default=None,
                   help="queries per scene for the paper tables (default 20, --quick 3)")
    p.add_argument("--tables-only", action="store_true", help="only the paper tables (bench/tables.md)")
    p.add_argument("--no-tables", action="store_true", help="only the service benchmark (bench/RESULTS.md)")
    p.add_argument("--latency-only", action="store_true",
                   help="only the FlowMP rows' latency and stage table (bench/LATENCY.md; --queries default 30)")
    p.add_argument("--table-parts", nargs="+", default=["main", "lengths", "nfe"], choices=("main", "lengths", "nfe"),
                   help="which parts of the paper tables to run; the others keep the previous run's rows")
    p.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
