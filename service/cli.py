"""`flowmp` command line: serve, generate, train, distill, aggregate (service.cli_fields), calibrate, plan,
health, models, bench.

Each subcommand parses its arguments here, at the edge, and calls into `models` (or the
service) with explicit parameters. `plan`, `health` and `models` talk to a running server
over HTTP when given `--url` (httpx; the answers printed as JSON), `plan` runs in process
otherwise."""
from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from .cli_fields import add_field_commands, command_line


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
    data.metadata["command"] = command_line(args)
    data.metadata["generation_time_s"] = round(time.perf_counter() - started, 1)
    data.save(out)
    print(summary(data))
    print(f"wrote {out} ({data.metadata['generation_time_s']} s)")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from flowmp.models.calibration import calibrate_card

    report = calibrate_card(Path(args.card), queries=args.queries, seed=args.seed, progress=not args.quiet)
    print(json.dumps(report, indent=1))
    return 0


def _plan_in_process(args: argparse.Namespace, raw: dict) -> tuple[dict, list[dict], dict]:
    """The answer's JSON, the scene's and request's obstacles, and the robot's GET /robots entry."""
    from flowmp.models.planner import plan
    from flowmp.models.registry import ModelRegistry
    from flowmp.models.scenes import load_scene
    from flowmp.service.catalog import robots_response
    from flowmp.service.schemas import PlanRequestIn, plan_payload, to_plan_request

    body = PlanRequestIn.model_validate(raw)
    registry = ModelRegistry.from_directory(args.checkpoints, device=args.device)
    request = to_plan_request(body)
    model = registry.select(request.robot, request.scene, request.model)
    answer = json.loads(plan_payload(plan(model, request), request_id="local"))  # the service's JSON, NaN as null
    if not args.plot:  # the scene and the robot's catalogue entry are only for the figure
        return answer, [], {}
    scene = [o.to_dict() for o in load_scene(body.scene).obstacles] if body.scene else []
    robot = next(r for r in robots_response(registry).model_dump(mode="json")["robots"] if r["name"] == body.robot)
    return answer, scene, robot


def _plan_over_http(args: argparse.Namespace, raw: dict) -> tuple[dict, list[dict], dict]:
    with _http(args) as http:
        answer = _answer(http.post("/plan", json=raw))
        if not args.plot:  # the catalogue is only for the figure
            return answer, [], {}
        scene = []
        if raw.get("scene"):
            scenes = _answer(http.get("/scenes"))["scenes"]
            scene = next((s["obstacles"] for s in scenes if s["name"] == raw["scene"]), [])
        robot = next(r for r in _answer(http.get("/robots"))["robots"] if r["name"] == raw["robot"])
    return answer, scene, robot


class _HTTPFailure(Exception):
    """An error answer or no answer from the server: printed, exit status 2."""


@contextmanager
def _http(args: argparse.Namespace):
    """An httpx client for `--url`; no answer at all becomes an _HTTPFailure too."""
    import httpx

    try:
        with httpx.Client(base_url=args.url, timeout=args.timeout, headers={"accept": "application/json"}) as http:
            yield http
    except httpx.TransportError as exc:
        raise _HTTPFailure(f"cannot reach {args.url}: {type(exc).__name__}: {exc}") from exc


def _answer(response) -> dict:
    if response.status_code >= 400:
        raise _HTTPFailure(f"HTTP {response.status_code} from {response.request.url}: {response.text[:2000]}")
    return response.json()


def _summary(answer: dict) -> dict:
    best = answer.get("best")
    keys = ("duration", "min_clearance", "limit_ratio", "cost", "source")
    return {"status": answer["status"], "error_code": answer.get("error_code"), "num_valid": answer["num_valid"],
            "num_sampled": answer["num_sampled"], "best": best, "planning_time": answer.get("planning_time"),
            "timing_ms": answer["timing_ms"], "model": answer["model"],
            "best_trajectory": None if best is None else {k: answer["trajectories"][best][k] for k in keys},
            "rejected": sorted({r for t in answer["trajectories"] for r in t["rejected_by"]})}


def _input_errors(exc: Exception) -> list[str]:
    """Bad input to an in-process plan as the lines a 422 would name ("field: reason"), or []
    when `exc` is not about the input (then it is a failure of ours and propagates)."""
    from pydantic import ValidationError

    from flowmp.models.registry import NoModelError, UnknownModelError
    from flowmp.models.resolve import PlanInputError
    from flowmp.models.robots import UnknownRobotError
    from flowmp.models.scenes import UnknownSceneError

    if isinstance(exc, ValidationError):
        return [f"{'.'.join(str(p) for p in e['loc']) or 'body'}: {e['msg']}" for e in exc.errors()]
    if isinstance(exc, PlanInputError):
        return [str(exc)]
    if isinstance(exc, (NoModelError, UnknownModelError, UnknownRobotError, UnknownSceneError)):
        return [str(exc)]
    return []


def _cmd_plan(args: argparse.Namespace) -> int:
    try:
        raw = json.loads(Path(args.request).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        print(f"{args.request}: {exc}", file=sys.stderr)
        return 2
    if not isinstance(raw, dict):
        print(f"{args.request}: a plan request is a JSON object", file=sys.stderr)
        return 2
    try:
        answer, scene, robot = (_plan_over_http if args.url else _plan_in_process)(args, raw)
    except _HTTPFailure as exc:
        print(exc, file=sys.stderr)
        return 2
    except Exception as exc:
        lines = _input_errors(exc)
        if not lines:
            raise
        print("\n".join(f"{args.request}: {line}" for line in lines), file=sys.stderr)
        return 2
    print(json.dumps(answer if args.full else _summary(answer), indent=1))
    if args.plot:
        from .plot import plot_plan

        print(f"wrote {plot_plan(answer, raw, scene + list(raw.get('obstacles') or []), robot, args.plot)}",
              file=sys.stderr)
    return 0 if answer["num_valid"] else 1


def _cmd_get(path: str):
    def command(args: argparse.Namespace) -> int:
        try:
            with _http(args) as http:
                payload = _answer(http.get(path))
        except _HTTPFailure as exc:
            print(exc, file=sys.stderr)
            return 2
        if path == "/models" and not args.full:  # one line per card: id, robot, scene, recommendation
            payload = {"models": [{k: m.get(k) for k in ("id", "robot", "scene", "recommended")}
                                  for m in payload["models"]]}
        print(json.dumps(payload, indent=1))
        return 0 if path != "/health" or payload.get("status") == "ok" else 1
    return command


def _cmd_bench(args: argparse.Namespace) -> int:
    from flowmp.bench.service_benchmark import run_benchmark
    from flowmp.bench.paper_tables import run_tables

    started = time.perf_counter()
    out = Path(args.out)
    if args.panda:
        from flowmp.bench.panda_benchmark import run_panda_benchmark

        print(run_panda_benchmark(out, args.queries, args.scenes).read_text())
        print(f"flowmp bench --panda finished in {(time.perf_counter() - started) / 60:.1f} min")
        return 0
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


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("flowmp")
    except metadata.PackageNotFoundError:  # a bare source tree
        return "0+unknown"


def _url_option(p: argparse.ArgumentParser, required: bool) -> None:
    from .settings import Settings

    default = f"http://127.0.0.1:{Settings.model_fields['port'].default}"
    if required:
        p.add_argument("--url", default=default, help=f"the running server (default {default})")
    else:
        p.add_argument("--url", default=None, help=f"plan on this running server (e.g. {default}) instead of in "
                                                   "process")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for an answer")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flowmp", description="FlowMP motion-planning service and tools")
    parser.add_argument("--version", action="version", version=f"flowmp {_version()}")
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

    add_field_commands(sub)

    p = sub.add_parser("calibrate", help="measure solvers/steps/polish on held-out queries; write the card's recommendation")
    p.add_argument("card")
    p.add_argument("--queries", type=int, default=30)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("plan", help="one plan request from a JSON file: in process, or on a server with --url")
    p.add_argument("request", help="a POST /plan body, e.g. examples/requests/maze2d.json")
    _url_option(p, required=False)
    p.add_argument("--checkpoints", type=Path, default=None, help="in process: checkpoint folder (default: shipped)")
    p.add_argument("--device", default=None, help="in process: cpu | cuda")
    p.add_argument("--plot", type=Path, default=None, metavar="OUT.png",
                   help="draw the scene, every returned trajectory and the best one's profiles against the limits")
    p.add_argument("--full", action="store_true", help="print the whole response")
    p.set_defaults(func=_cmd_plan)

    p = sub.add_parser("health", help="GET /health of a running server (exit 1 unless ok)")
    _url_option(p, required=True)
    p.set_defaults(func=_cmd_get("/health"))

    p = sub.add_parser("models", help="GET /models of a running server: the loaded checkpoints")
    _url_option(p, required=True)
    p.add_argument("--full", action="store_true", help="the whole cards")
    p.set_defaults(func=_cmd_get("/models"))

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
    p.add_argument("--panda", action="store_true",
                   help="only the Panda: held-out picking queries per scene family and spheres3d, with and without "
                        "unseen objects (bench/PANDA.md, its section of RESULTS.md; --queries default 100, "
                        "--scenes picks families)")
    p.add_argument("--table-parts", nargs="+", default=["main", "lengths", "nfe"], choices=("main", "lengths", "nfe"),
                   help="which parts of the paper tables to run; the others keep the previous run's rows")
    p.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # the command a card records
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
