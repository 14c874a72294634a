"""``arthrosplat batch INPUTS --out ROOT``: every sequence of INPUTS reconstructed as one Ray task.

The reconstruct options are added by the same functions ``reconstruct`` uses, and forwarded to
each sequence's ``reconstruct`` call by :func:`reconstruct_options`, so the two commands cannot
drift apart. Only argparse is imported here; Ray loads in :func:`run`.
"""

from __future__ import annotations

import argparse

#: Options of ``reconstruct`` that ``batch`` sets per sequence (or, ``--force``, per call) instead of
#: forwarding; ``--resume`` is the default behaviour.
_NOT_FORWARDED = frozenset({"input", "out", "camera", "help", "resume", "force"})


def _add_reconstruct_options(parser: argparse.ArgumentParser) -> None:
    from arthrosplat.depth.cli import add_depth_arguments
    from arthrosplat.ingest.cli import add_ingest_arguments
    from arthrosplat.slam.cli import add_slam_arguments
    from arthrosplat.splat.cli import add_train_arguments

    add_ingest_arguments(parser)
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep finished stages and sequences (the default; cannot be combined with --force)",
    )
    add_slam_arguments(parser)
    add_depth_arguments(parser)
    add_train_arguments(parser)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "batch",
        help="many videos -> one reconstruction each, as Ray tasks on this machine or a Ray cluster",
        description=(
            "Reconstruct every sequence of INPUTS (a folder of videos or image folders, each with its camera.json "
            "beside or inside it, or a CSV/JSON manifest with name,input,camera[,gt]) into ROOT/NAME/, an ordinary "
            "run folder, one Ray task per sequence, with the same options and resume as `reconstruct`; then "
            "`evaluate` where a ground truth is known. A local Ray cluster is started unless --address names one. "
            "A rerun skips finished sequences and resumes interrupted ones. Writes ROOT/batch.json, batch.csv and "
            "batch.html; exits 0 when every sequence finished, 2 when any failed. See docs/batch.md."
        ),
    )
    _add_reconstruct_options(parser)
    for action in parser._actions:  # the ingest options speak of one INPUT and one RUN; here they mean more
        if action.dest == "input":
            action.metavar = "INPUTS"
            action.help = (
                "folder of videos or image folders (camera.json beside or inside each), or a CSV/JSON manifest"
            )
        elif action.dest == "out":
            action.metavar = "ROOT"
            action.help = (
                "batch folder: ROOT/NAME/ per sequence, ROOT/batch.{json,csv,html} (created if needed); an existing "
                "folder must be empty or a batch folder, and must not hold an input"
            )
        elif action.dest == "force_out":
            action.help = (
                "write into ROOT (and each ROOT/NAME) even if it is a non-empty folder of other files or holds an "
                "input; files arthrosplat did not write (a batch.json of yours too) are never replaced or deleted"
            )
        elif action.dest == "camera":
            action.help = (
                "camera.json for the sequences that have none of their own (beside or inside them, or in the manifest)"
            )
        elif action.dest == "force":
            action.help = "recompute every stage of every sequence, finished or not (discards training checkpoints)"
    cluster = parser.add_argument_group("batch options")
    cluster.add_argument(
        "--address",
        metavar="ADDR",
        help="join this Ray cluster (e.g. HEAD_IP:6379 or 'auto', after `ray start --head`); "
        "default: start a local one",
    )
    cluster.add_argument(
        "--cpus-per-task",
        type=float,
        default=1.0,
        metavar="N",
        help="CPUs Ray reserves per sequence; also its torch threads (default: %(default)s)",
    )
    cluster.add_argument(
        "--gpus-per-task",
        type=float,
        default=0.0,
        metavar="G",
        help="GPUs Ray reserves per sequence (fractions share one; default: %(default)s)",
    )
    cluster.add_argument(
        "--gt-root",
        metavar="DIR",
        help="ground truth: DIR/NAME/gt or DIR/NAME per sequence; `evaluate` runs after reconstruct",
    )
    parser.set_defaults(func=run)


def reconstruct_options(args: argparse.Namespace) -> list[str]:
    """The ``reconstruct`` command-line options that reproduce ``args`` (those not per sequence or call).

    Walks a parser built with the same functions as ``batch``'s and emits every option whose
    value differs from its default, as ``--name=value`` (so a negative value cannot pass for a flag).
    """
    probe = argparse.ArgumentParser(add_help=False)
    _add_reconstruct_options(probe)
    options: list[str] = []
    for action in probe._actions:
        if action.dest in _NOT_FORWARDED or not action.option_strings:
            continue
        value = getattr(args, action.dest)
        if _is_default(value, action.default):
            continue
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._StoreConstAction)):
            if value == action.const:
                options.append(action.option_strings[0])
        elif isinstance(action, argparse._StoreAction) and action.nargs is None:
            if value is not None:
                options.append(f"{action.option_strings[0]}={value}")
        else:
            raise TypeError(f"cannot forward {action.option_strings[0]} ({type(action).__name__}) to reconstruct")
    return options


def _is_default(value: object, default: object) -> bool:
    """``value`` is the option's default: equal, or an equal-valued default marker object (each
    parser gets its own instances of a marker class such as the splat options' default holders)."""
    if value == default:
        return True
    return type(value) is type(default) and hasattr(value, "__dict__") and vars(value) == vars(default)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from arthrosplat.batch.core import BatchOptions, run_batch
    from arthrosplat.batch.manifest import load_sequences
    from arthrosplat.errors import ArthrosplatError

    if args.resume and args.force:
        raise ArthrosplatError("--resume and --force contradict each other; give one")
    if args.cpus_per_task <= 0 or args.gpus_per_task < 0:
        raise ArthrosplatError("--cpus-per-task must be positive and --gpus-per-task not negative")
    sequences = load_sequences(args.input, args.gt_root)
    options = BatchOptions(
        reconstruct_options=reconstruct_options(args),
        camera=args.camera,
        force=args.force,
        address=args.address,
        cpus_per_task=args.cpus_per_task,
        gpus_per_task=args.gpus_per_task,
        force_out=args.force_out,
        sources=(Path(args.input),),
    )
    result = run_batch(sequences, Path(args.out), options)
    counts = result["counts"]
    print(
        f"batch: {counts['finished']} of {counts['total']} finished ({counts['skipped']} already), "
        f"{counts['failed']} failed -> {Path(args.out) / 'batch.json'}"
    )
    return 2 if counts["failed"] else 0
