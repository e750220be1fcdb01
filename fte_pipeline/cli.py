"""``fte``: one subcommand per pipeline stage plus service/report commands.

Every stage option (the fields of the stage's config dataclass, defaults in
``stages/<stage>.yaml``) is a flag: ``fte expand --k 32 --noise-scales 1.0 1.5``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import typing
from pathlib import Path
from typing import Any

import yaml

from fte_pipeline import __version__
from fte_pipeline.runner.registry import COMMANDS, STAGES, load_command, load_stage


def _add_config_flags(parser: argparse.ArgumentParser, config_cls: type) -> list[str]:
    hints = typing.get_type_hints(config_cls)
    names = []
    group = parser.add_argument_group("stage options (defaults from stages/*.yaml)")
    for f in dataclasses.fields(config_cls):
        tp = hints[f.name]
        origin = typing.get_origin(tp)
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None  # type: ignore[misc]
        )
        help_text = f"{f.metadata.get('help', '')} (default: {default!r})"
        kwargs: dict[str, Any] = {"dest": f"opt_{f.name}", "default": None, "help": help_text}
        if tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif origin in (list, tuple):
            kwargs["nargs"] = "+"
        group.add_argument(flag, **kwargs)
        names.append(f.name)
    return names


#: exceptions that mean "the user asked for something impossible" (missing or empty inputs, unknown names, bad
#: option values, an unfinished upstream stage, a run held by another writer); anything else is a bug and keeps
#: its traceback.
USER_ERRORS = (OSError, KeyError, ValueError, RuntimeError, yaml.YAMLError)


def _message(exc: BaseException) -> str:
    """One line: the exception's message (a KeyError's without the repr quotes)."""
    text = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    return " ".join(text.split()) or type(exc).__name__


def _common_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", default="demo", help="run name; outputs go to <runs-root>/<run>/<stage>/")
    parser.add_argument("--runs-root", default="runs",
                        help="folder or object-store URI (s3://bucket/prefix, gs://...) holding all runs (default: runs)")
    parser.add_argument("--config", type=Path, help="YAML of stage options (overridden by flags)")
    parser.add_argument("--force", action="store_true", help="redo every shard even if inputs and config are unchanged")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    parser.add_argument("--executor", choices=("local", "ray"), default="local",
                        help="local processes or a Ray cluster ($RAY_ADDRESS, else a local Ray instance)")
    parser.add_argument("--actors", type=int, default=0,
                        help="ray: run model stages (expand, filter, score, cot) on this many actors that keep their "
                             "model loaded between shards (default 0: plain Ray tasks)")
    parser.add_argument("--cpus-per-actor", type=float, default=1.0, help="ray: CPUs each actor reserves (default 1)")
    parser.add_argument("--gpus-per-actor", type=float, default=0.0,
                        help="ray: GPUs each actor reserves, fractions share a GPU (default 0; use with --device cuda)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    parser.add_argument("--device", default="cpu", help="torch device for model stages: cpu or cuda")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ...")


def _main_help() -> str:
    lines = [f"fte {__version__}: Feasible Trajectory Expansion data engine", "", "stages (in pipeline order):"]
    lines += [f"  {name:<14} {desc}" for name, (_, desc) in STAGES.items()]
    lines += ["", "other commands:"]
    lines += [f"  {name:<14} {desc}" for name, (_, desc) in COMMANDS.items()]
    lines += ["", "`fte <command> --help` documents every option."]
    return "\n".join(lines)


def _summary(manifest: dict[str, Any]) -> str:
    shards = manifest["shards"].values()
    skipped = sum(1 for s in shards if s.get("skipped"))
    return (
        f"{manifest['stage']}: {manifest['status']} - {manifest['num_rows']} rows in {len(manifest['shards'])} shards "
        f"({skipped} unchanged, skipped), {manifest['num_failures']} skipped items, {manifest['seconds']:.1f} s"
    )


def run_stage_cli(stage_name: str, argv: list[str]) -> int:
    from fte_pipeline.runner.executor import ActorOptions, run_stage
    from fte_pipeline.runner.storage import is_uri, join_uri

    stage_cls = load_stage(stage_name)
    description = stage_cls.description or STAGES.get(stage_name, ("", ""))[1]
    parser = argparse.ArgumentParser(prog=f"fte {stage_name}", description=description)
    _common_flags(parser)
    names = _add_config_flags(parser, stage_cls.config_cls)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    options = {n: getattr(args, f"opt_{n}") for n in names if getattr(args, f"opt_{n}") is not None}
    try:
        file_options = yaml.safe_load(args.config.read_text()) if args.config else None
        manifest = run_stage(
            stage_name,
            join_uri(args.runs_root, args.run) if is_uri(args.runs_root) else Path(args.runs_root) / args.run,
            options,
            file_options,
            force=args.force,
            workers=args.workers,
            executor=args.executor,
            seed=args.seed,
            device=args.device,
            show_progress=not args.no_progress,
            actors=ActorOptions(args.actors, args.cpus_per_actor, args.gpus_per_actor),
        )
    except USER_ERRORS as exc:  # bad paths, options or run state: one line, no traceback (DEBUG shows it)
        logging.getLogger("fte").debug("traceback", exc_info=True)
        print(f"fte {stage_name}: error: {_message(exc)}", file=sys.stderr)
        return 2
    print(_summary(manifest))
    for key in ("summary",):
        if key in manifest:
            print(json.dumps(manifest[key], indent=2, sort_keys=True))
    return 0 if manifest["status"] == "complete" else 1


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_main_help())
        return 0
    if argv[0] == "--version":
        print(__version__)
        return 0
    command, rest = argv[0], argv[1:]
    if command in STAGES or ":" in command:  # a registered stage or a plugin ``module:Class``
        return run_stage_cli(command, rest)
    if command in COMMANDS:
        return int(load_command(command)(rest) or 0)
    print(f"fte: unknown command {command!r}\n\n{_main_help()}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
