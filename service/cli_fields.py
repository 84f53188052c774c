"""The `flowmp` commands that make a motion field: `train` (models.field.training), `distill`
(models.distill) and `aggregate` (models.aggregate). Parsed here, at the edge; the work is in
`models`."""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path


def command_line(args: argparse.Namespace) -> str:
    """The command line a card or dataset records: what main() was given."""
    return "flowmp " + " ".join(shlex.quote(a) for a in args.argv)


def _cmd_train(args: argparse.Namespace) -> int:
    import torch

    from flowmp.models.card import FLOW_MATCHING, UNCALIBRATED, DatasetRecord, ModelCard, training_from_metrics
    from flowmp.models.experts import ExpertSet
    from flowmp.models.field.checkpoint import file_sha256, save_checkpoint
    from flowmp.models.field.path import get_path
    from flowmp.models.experts.panda import PANDA_RANDOM
    from flowmp.models.field.training import TrainConfig, prepare_data, train_field
    from flowmp.models.registry import RANDOM_SCENE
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
    if scene == PANDA_RANDOM:  # every family in turn: the Panda's scene-agnostic prior
        scene = RANDOM_SCENE
    model_id = args.id or f"{robot.name}-{scene}"
    command = command_line(args)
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


def _cmd_distill(args: argparse.Namespace) -> int:
    import torch

    from dataclasses import replace

    from flowmp.models.distill import STUDENT_TRAINING, DistillConfig, check_teacher, distill, student_card
    from flowmp.models.field.checkpoint import load_checkpoint, save_checkpoint
    from flowmp.models.requests import Solver

    torch.set_num_threads(args.threads) if args.threads else None
    teacher = load_checkpoint(Path(args.card))
    model_id = args.id or teacher.id
    try:
        if (Path(args.out) / f"{model_id}.json").resolve() == Path(args.card).resolve():
            raise ValueError(f"the student would overwrite its teacher {args.card}: give --id or --out")
        check_teacher(teacher)
        given = {"steps": args.steps, "batch_size": args.batch_size, "learning_rate": args.lr,
                 "validate_every": args.validate_every, "anchor_fraction": args.anchor_fraction}
        training = replace(STUDENT_TRAINING, **{k: v for k, v in given.items() if v is not None})
        sampling = {"contexts": args.contexts, "per_context": args.per_context, "seed": args.seed,
                    "teacher_steps": args.teacher_steps,
                    "teacher_solver": Solver(args.teacher_solver) if args.teacher_solver else None}
        config = DistillConfig(training=training, **{k: v for k, v in sampling.items() if v is not None})
    except ValueError as exc:
        print(f"flowmp distill: {exc}", file=sys.stderr)
        return 2
    outcome = distill(teacher, config, progress=not args.quiet)
    card = student_card(teacher.card, outcome, model_id, command_line(args))
    path = save_checkpoint(Path(args.out), outcome.training.network, card)
    metrics = outcome.training.metrics
    print(f"wrote {path}: {outcome.record.pairs} teacher pairs, best step {metrics['best_step']}, "
          f"val loss {metrics['val_loss']}, {outcome.record.time_s} s; next: flowmp calibrate {path}")
    return 0


def _cmd_aggregate(args: argparse.Namespace) -> int:
    import torch

    from dataclasses import replace

    from flowmp.models.aggregate import (FINE_TUNING, AggregateConfig, NothingToAggregate, aggregate,
                                         aggregated_card, check_dataset)
    from flowmp.models.card import DatasetRecord
    from flowmp.models.experts import ExpertSet
    from flowmp.models.field.checkpoint import CheckpointError, file_sha256, load_checkpoint, save_checkpoint

    torch.set_num_threads(args.threads) if args.threads else None
    out = Path(args.out)
    try:  # every setting and input is checked before the requests' minutes of planning
        base = load_checkpoint(Path(args.card))
        model_id = args.id or base.id
        if (out / f"{model_id}.json").resolve() == Path(args.card).resolve():
            raise ValueError(f"the fine-tuned field would overwrite {args.card}: give --id or --out")
        if base.card.objective != "flow_matching":
            raise ValueError(f"{args.card} is a {base.card.objective} card: only a motion field is fine-tuned")
        data_path = Path(args.data_out or Path(args.dataset).with_name(f"{model_id}-aggregated.npz"))
        if data_path.resolve() == Path(args.dataset).resolve():
            raise ValueError("--data-out would overwrite the expert data (--dataset)")
        expert = ExpertSet.load(args.dataset)
        check_dataset(base, expert)
        given = {"steps": args.steps, "learning_rate": args.lr, "validate_every": args.validate_every}
        training = replace(FINE_TUNING, **{k: v for k, v in given.items() if v is not None})
        options = {"queries": args.queries, "seed": args.seed, "per_query": args.per_query, "repeats": args.repeats,
                   "unseen_every": args.unseen_every}
        config = AggregateConfig(training=training, **{k: v for k, v in options.items() if v is not None})
        if min(config.queries, config.per_query, config.repeats, config.training.steps,
               config.training.validate_every) < 1 or config.unseen_every < 0:
            raise ValueError("--queries, --per-query, --repeats, --steps and --validate-every must be >= 1, "
                             "--unseen-every >= 0")
    except (ValueError, OSError, KeyError, CheckpointError) as exc:
        print(f"flowmp aggregate: {exc}", file=sys.stderr)
        return 2
    try:
        outcome = aggregate(base, expert, config, progress=not args.quiet)
    except NothingToAggregate as exc:
        print(f"flowmp aggregate: {exc}", file=sys.stderr)
        return 1
    command = command_line(args)
    outcome.data.metadata["command"] = command
    outcome.data.save(data_path)
    dataset = DatasetRecord.from_metadata(data_path.name, file_sha256(data_path), outcome.data.metadata)
    card = aggregated_card(base.card, outcome, model_id, command, dataset)
    path = save_checkpoint(out, outcome.training.network, card)
    r = outcome.record
    print(f"wrote {data_path} (+{r.added} fallback trajectories x {r.repeats} for {r.solved} of the {r.failed} "
          f"requests of {r.queries} the field failed alone) and {path}: best step "
          f"{outcome.training.metrics['best_step']}, {r.time_s} s; next: flowmp calibrate {path}")
    return 0


def add_field_commands(sub) -> None:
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

    p = sub.add_parser("distill", help="distil a trained field into a few-step student (reflow on the teacher's samples)")
    p.add_argument("card", help="the teacher's card, e.g. models/checkpoints/teachers/point_mass_2d-dense2d.json")
    p.add_argument("--out", default="models/checkpoints")
    p.add_argument("--id", default=None, help="the student's model id (default: the teacher's)")
    p.add_argument("--contexts", type=int, default=None, help="start/goal queries drawn in the card's scene (4000)")
    p.add_argument("--per-context", type=int, default=None, help="teacher samples per query (8)")
    p.add_argument("--teacher-solver", default=None, choices=("euler", "midpoint", "rk4"),
                   help="default: the teacher card's recommendation")
    p.add_argument("--teacher-steps", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="the student's training steps (default 4000)")
    p.add_argument("--batch-size", type=int, default=None, help="default 128")
    p.add_argument("--lr", type=float, default=None, help="default 1e-4 (a fine-tune of the teacher)")
    p.add_argument("--anchor-fraction", type=float, default=None,
                   help="share of training flow times at the few-step solvers' times 0 and 0.5 (default 0.5)")
    p.add_argument("--validate-every", type=int, default=None, help="default 500")
    p.add_argument("--seed", type=int, default=None, help="the queries', the noise's and the training's (0)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_distill)

    p = sub.add_parser("aggregate", help="fine-tune a field on its expert data plus the fallback's solutions "
                                         "of the requests it fails alone (dataset aggregation)")
    p.add_argument("card", help="the field's card, e.g. models/checkpoints/point_mass_2d-maze2d.json")
    p.add_argument("--dataset", required=True, help="the expert data it was trained on (its card's dataset.file)")
    p.add_argument("--out", default="models/checkpoints")
    p.add_argument("--id", default=None, help="the fine-tuned field's model id (default: the card's)")
    p.add_argument("--data-out", default=None, help="the aggregated dataset (default: beside --dataset)")
    p.add_argument("--queries", type=int, default=None, help="requests the field plans alone (2000)")
    p.add_argument("--seed", type=int, default=None, help="the requests' seed (4242)")
    p.add_argument("--per-query", type=int, default=None, help="fallback trajectories kept per failed request (4)")
    p.add_argument("--repeats", type=int, default=None, help="copies of each in the training data (2)")
    p.add_argument("--unseen-every", type=int, default=None,
                   help="every n-th request has 2-4 obstacles the field never saw (2; 0: the scene's alone)")
    p.add_argument("--steps", type=int, default=None, help="fine-tuning steps (4000)")
    p.add_argument("--lr", type=float, default=None, help="default 1e-4")
    p.add_argument("--validate-every", type=int, default=None, help="default 500")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_aggregate)
