"""Command line: argument parsing only; builds objects from the configuration and runs them.

A user mistake (bad config, unknown robot, bad flag value) prints one line naming what was
wrong and exits with code 2, without a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

from vote_ctrl import __version__
from vote_ctrl.config import (
    DEFAULT_ROBOT,
    DEFAULT_TASK,
    ClockKind,
    Flag,
    ResolvedConfig,
    load_config,
)
from vote_ctrl.ensemble import ENSEMBLES
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.schema import SchemaError

# Headless rendering: MuJoCo picks its GL back end at import time (GLFW needs a display).
os.environ.setdefault("MUJOCO_GL", "egl")

Handler = Callable[[argparse.Namespace], int]
RANDOMIZED_PRESET = "randomized"
"""`collect --randomize`: config/randomized.toml."""


def _add_config_args(p: argparse.ArgumentParser, *, robot: bool = True) -> None:
    g = p.add_argument_group("configuration (lowest precedence first)")
    g.add_argument("--preset", metavar="NAME|FILE", help="config/<NAME>.toml or a TOML file")
    if robot:
        g.add_argument("--robot", metavar="NAME", help="robots/<NAME>/robot.toml")
    g.add_argument("--task", metavar="NAME", help="sim/tasks/<NAME>.toml")
    g.add_argument("--config", metavar="FILE", dest="config_file", help="a TOML file of yours")
    g.add_argument(
        "--set",
        metavar="SECTION.KEY=VALUE",
        action="append",
        default=[],
        dest="overrides",
        help="override one key (repeatable), e.g. --set ensemble.tau=0.3",
    )


def _resolve(args: argparse.Namespace) -> ResolvedConfig:
    return load_config(
        robot=getattr(args, "robot", None),
        task=getattr(args, "task", None),
        preset=args.preset,
        config_file=args.config_file,
        overrides=args.overrides,
        flags=getattr(args, "flags", ()),
    )


# -- config ------------------------------------------------------------------------------------


def _cmd_config_show(args: argparse.Namespace) -> int:
    resolved = _resolve(args)
    if args.json:
        print(json.dumps(resolved.config.to_dict(), indent=2))
    else:
        print("# resolved configuration; layers: " + " < ".join(resolved.layers))
        print(resolved.to_toml())
    return 0


def _cmd_config_keys(args: argparse.Namespace) -> int:
    from vote_ctrl.config import schema_doc

    print(schema_doc())
    return 0


# -- bench -------------------------------------------------------------------------------------


def _count(text: str) -> int:
    """A whole number >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value}")
    return value


def _port(text: str) -> int:
    """A TCP port, 0..65535 (0: any free one, where a command allows it)."""
    value = _count(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"a port lies in 0..65535, got {value}")
    return value


def _image_side(text: str) -> int:
    """An image side for ``--image-size``, px (8..640: what the renderers take)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a whole number of pixels, got {text!r}"
        ) from None
    if not 8 <= value <= 640:
        raise argparse.ArgumentTypeError(f"an image side must lie in 8..640 px, got {value}")
    return value


def _positive(kind: type) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"expected a value > 0, got {text!r}")
        return value

    return parse


def _print_bench(
    res: dict[str, Any], table: Callable[[dict[str, Any]], str], *, as_json: bool
) -> int:
    """The human table (to stderr with --json) and the one JSON object last on stdout."""
    if as_json:
        print(table(res), file=sys.stderr)
        print(json.dumps(res))
    else:
        print(table(res))
    return 0


def _cmd_bench_clock(args: argparse.Namespace) -> int:
    from vote_ctrl.bench.clock import format_table, run_clock_bench

    resolved = _resolve(args)
    res = run_clock_bench(
        args.hz,
        args.seconds,
        load=args.load,
        work_us=args.work_us,
        realtime=resolved.config.realtime,
    )
    return _print_bench(res, format_table, as_json=args.json)


def _cmd_bench_can(args: argparse.Namespace) -> int:
    from vote_ctrl.bench.can import format_table, run_can_bench

    res = run_can_bench(args.robot, args.rates, args.seconds, _resolve(args).config)
    return _print_bench(res, format_table, as_json=args.json)


def _cmd_bench_dxl(args: argparse.Namespace) -> int:
    from vote_ctrl.bench.dxl import format_table, run_dxl_bench

    res = run_dxl_bench(args.seconds, _resolve(args).config)
    return _print_bench(res, format_table, as_json=args.json)


def _rates(text: str) -> list[float]:
    try:
        rates = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated rates in Hz, got {text!r}"
        ) from None
    if not rates or any(not (0 < r <= 20000) for r in rates):
        raise argparse.ArgumentTypeError(f"rates must lie in (0, 20000] Hz, got {text!r}")
    return rates


def _cmd_bench_pipeline(args: argparse.Namespace) -> int:
    from vote_ctrl.bench.pipeline import format_table, run_pipeline_bench

    res = run_pipeline_bench(
        robot_name=args.robot,
        episodes=args.episodes,
        repeats=args.repeats,
        disable_gc=args.no_gc,
        progress=lambda msg: print(msg, file=sys.stderr),
    )
    return _print_bench(res, format_table, as_json=args.json)


def _cmd_bench_loop(args: argparse.Namespace) -> int:
    from vote_ctrl.bench.loop import format_table, run_loop_bench

    if args.policy:
        args.flags = [Flag("policy.name", args.policy, f"--policy {args.policy}")]
    res = run_loop_bench(
        _resolve(args),
        seconds=args.seconds,
        block_s=args.block_s,
        seed=args.seed,
        progress=lambda msg: print(msg, file=sys.stderr),
    )
    return _print_bench(res, format_table, as_json=args.json)


def _cmd_bench_remote(args: argparse.Namespace) -> int:
    from vote_ctrl.bench.remote import PROTOCOLS, format_table, run_remote_bench

    names = tuple(p.strip() for p in args.protocols.split(",") if p.strip())
    unknown = [n for n in names if n not in PROTOCOLS]
    if unknown or not names:
        raise VoteCtrlError(
            f"--protocols {args.protocols!r}: expected some of {', '.join(PROTOCOLS)}"
        )
    res = run_remote_bench(
        robot=args.robot, task=args.task, calls=args.calls, warmup=args.warmup, protocols=names
    )
    return _print_bench(res, format_table, as_json=args.json)


def _cmd_bench_policy(args: argparse.Namespace) -> int:
    from vote_ctrl.bench.policy import format_table, run_policy_bench

    res = run_policy_bench(
        configs=[c.strip() for c in args.configs.split(",") if c.strip()],
        timed_calls=args.calls,
        warmup=args.warmup,
        num_threads=args.threads,
        memory=not args.no_memory,
        train_steps=args.train_steps,
        progress=lambda msg: print(msg, file=sys.stderr),
    )
    return _print_bench(res, format_table, as_json=args.json)


# -- CAN arms: hw, emulate ---------------------------------------------------------------------


def _can_flags(args: argparse.Namespace) -> list[Flag]:
    """The typed values of --can and --interface (they beat the files; --set beats them)."""
    extra: list[Flag] = []
    if getattr(args, "can", None):
        extra.append(Flag("can.channel", args.can, f"--can {args.can}"))
    if getattr(args, "interface", None):
        extra.append(Flag("can.interface", args.interface, f"--interface {args.interface}"))
    if getattr(args, "port", None):
        extra.append(Flag("dynamixel.port", args.port, f"--port {args.port}"))
    return extra


def _cmd_hw(args: argparse.Namespace) -> int:
    from vote_ctrl.hw.app import HwOptions, check_command, hw_command

    args.flags = [*_can_flags(args), *_sim_flags(args)]
    if args.camera:
        args.flags.append(Flag("hw.policy_camera", args.camera, f"--camera {args.camera}"))
    args.overrides = [*_shift_overrides(args), *args.overrides]
    resolved = _resolve(args)
    if not resolved.config.run.robot:
        raise VoteCtrlError("hw needs --robot (piper, openarm or widowx)")
    opts = HwOptions(check=args.check, yes=args.yes, json=args.json, scene_port=args.scene_port)
    return check_command(resolved, opts) if args.check else hw_command(resolved, opts)


def _cmd_emulate(args: argparse.Namespace) -> int:
    from vote_ctrl.emulate.app import EmulateOptions, emulate_command

    args.flags = [*_can_flags(args), *_sim_flags(args)]
    args.overrides = [*_shift_overrides(args), *args.overrides]
    opts = EmulateOptions(
        faults=tuple(args.fault),
        scene_port=args.scene_port,
        duration_s=args.seconds,
        json=args.json,
    )
    return emulate_command(_resolve(args), opts)


def _can_parsers(sub: Any) -> None:
    from vote_ctrl.drivers.can.settings import CanInterface
    from vote_ctrl.emulate.scene_link import DEFAULT_PORT

    interfaces = typing.get_args(CanInterface)
    hw = sub.add_parser(
        "hw", help="run the stack on a real arm: CAN (PiPER, OpenArm) or DYNAMIXEL (WidowX)"
    )
    _add_config_args(hw)
    hw.add_argument("--can", metavar="CHANNEL", help="bus channel, e.g. can0 (can.channel)")
    hw.add_argument(
        "--port", metavar="PATH", help="DYNAMIXEL serial port, e.g. /dev/ttyUSB0 (dynamixel.port)"
    )
    hw.add_argument("--interface", choices=interfaces, help="python-can interface (can.interface)")
    hw.add_argument(
        "--policy",
        metavar="scripted|PATH|URL",
        help="scripted, a checkpoint, replay:FILE, ws://HOST:PORT (openpi) or "
        "http://HOST:PORT/act (OpenVLA) (policy.name)",
    )
    hw.add_argument(
        "--camera",
        metavar="SOURCE",
        help="the policy's main camera: opencv:/dev/video0, opencv:INDEX, opencv:FILE.mp4 or "
        "emulator (an emulated arm's scene) (hw.policy_camera)",
    )
    hw.add_argument("--seed", type=int, help=argparse.SUPPRESS)
    hw.add_argument(
        "--check", action="store_true", help="bring-up: read the joints, enable nothing"
    )
    hw.add_argument("--yes", action="store_true", help="do not ask before energizing the arm")
    hw.add_argument(
        "--scene-port", type=_port, default=DEFAULT_PORT, help="an emulator's scene service port"
    )
    _json_flag(hw)
    hw.set_defaults(handler=_cmd_hw)
    em = sub.add_parser(
        "emulate", help="an arm's firmware on a CAN bus or a DYNAMIXEL pty (MuJoCo physics)"
    )
    _add_config_args(em)
    em.add_argument("--interface", choices=interfaces, help="python-can interface (can.interface)")
    em.add_argument("--can", metavar="CHANNEL", help="bus channel, e.g. can0 (can.channel)")
    em.add_argument(
        "--port",
        metavar="PATH",
        help="DYNAMIXEL arms: a link to the emulator's pty is made here (dynamixel.port)",
    )
    em.add_argument("--seed", type=int, help="seed of the task's object placement (run.seed)")
    em.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND[:ARG][@T]",
        help="inject a fault (repeatable): drop:P delay:S silent:ID busoff@T overtemp:ID@T "
        "overcurrent:ID@T freeze:ID@T garbage:RATE stuck:ID@T; DYNAMIXEL servos also "
        "overload:ID@T voltage:ID@T watchdog:ID@T",
    )
    em.add_argument(
        "--scene-port", type=_port, default=DEFAULT_PORT, help="loopback port of the scene service"
    )
    em.add_argument("--seconds", type=_positive(float), help="stop after this many seconds")
    _json_flag(em)
    em.set_defaults(handler=_cmd_emulate)


# -- simulation --------------------------------------------------------------------------------


def _sim_flags(args: argparse.Namespace) -> list[Flag]:
    """The typed values of the sim/eval/collect/hw shortcut flags, each named as typed (they
    beat the files; --set beats them)."""
    extra: list[Flag] = []

    def add(key: str, attr: str, flag: str) -> None:
        value = getattr(args, attr, None)
        if value is not None and value != "":
            extra.append(Flag(key, value, f"{flag} {value}"))

    add("run.seed", "seed", "--seed")
    add("run.clock", "clock", "--clock")
    add("ensemble.kind", "ensemble", "--ensemble")
    add("sim.episodes", "episodes", "--episodes")
    if getattr(args, "latency_ms", None) is not None and args.command != "eval":
        from vote_ctrl.app.sweep import parse_latency

        spec = parse_latency(args.latency_ms)
        shown = f"--latency-ms {args.latency_ms}"
        extra += [Flag(f"latency.{k}", v, shown) for k, v in spec.keys.items()]
    if getattr(args, "execution", None) is not None and args.command != "eval":
        from vote_ctrl.app.sweep import parse_executions

        modes = parse_executions(args.execution)
        if len(modes) > 1:
            raise VoteCtrlError("--execution: sim runs one mode (eval sweeps several)")
        extra.append(Flag("execution.mode", modes[0], f"--execution {args.execution}"))
    add("policy.chunk", "chunk", "--chunk")
    add("policy.name", "policy", "--policy")
    return extra


def _shift_overrides(args: argparse.Namespace) -> list[str]:
    """The ``[scene]`` assignments of --shift (built from the validated shift, not user text)."""
    if not getattr(args, "shift", None):
        return []
    from vote_ctrl.sim.variation import shift_overrides

    return shift_overrides(args.shift)


def _cmd_sim(args: argparse.Namespace) -> int:
    from vote_ctrl.app.sim import SimOptions, sim_command

    args.flags = _sim_flags(args)
    args.overrides = [*_shift_overrides(args), *args.overrides]
    opts = SimOptions(
        video=Path(args.video) if args.video else None, json=args.json, quiet=args.quiet
    )
    return sim_command(_resolve(args), opts)


_EVAL_DEFAULT_ENSEMBLES = "none,temporal,adaptive,average,vote"
# The eval flags a sweep file replaces (its axes and its task), as typed.
_SWEEP_AXES = {
    "policy": "--policy",
    "ensembles": "--ensembles",
    "latency_ms": "--latency-ms",
    "execution": "--execution",
    "shift": "--shift",
    "episodes": "--episodes",
    "seed": "--seed",
    "robot": "--robot",
    "task": "--task",
}


def _cmd_eval_sweep(args: argparse.Namespace) -> int:
    """``eval --sweep FILE``: every cell of the file (:mod:`vote_ctrl.app.eval_sweep`)."""
    from vote_ctrl.app.eval_sweep import SweepOptions, sweep_command
    from vote_ctrl.app.sweep_file import load_sweep

    given = [flag for attr, flag in _SWEEP_AXES.items() if getattr(args, attr, None)]
    if given:
        raise VoteCtrlError(
            f"{given[0]}: not with --sweep (the sweep file {args.sweep} names the axes, the "
            "seeds, the robot and the task)"
        )
    sweep = load_sweep(Path(args.sweep))
    args.robot, args.task = sweep.file.robot, sweep.file.task or DEFAULT_TASK
    user = list(args.overrides)

    def resolve(shift: list[str]) -> ResolvedConfig:
        from vote_ctrl.sim.variation import shift_overrides

        args.flags = _sim_flags(args)
        args.overrides = [*shift_overrides(shift), *user]
        return _resolve(args)

    opts = SweepOptions(
        out=Path(args.out) if args.out else None,
        noise=args.noise,
        workers=args.workers,
        cluster=args.cluster,
        quiet=args.quiet,
        json=args.json,
    )
    return sweep_command(sweep, resolve, opts)


def _cmd_eval(args: argparse.Namespace) -> int:
    from vote_ctrl.app.evaluate import EvalOptions, eval_command

    if args.sweep is not None:
        return _cmd_eval_sweep(args)
    args.task = args.task or DEFAULT_TASK
    args.episodes = 20 if args.episodes is None else args.episodes
    args.flags = _sim_flags(args)
    args.overrides = [*_shift_overrides(args), *args.overrides]
    from vote_ctrl.app.sweep import parse_executions, parse_latencies

    ensembles = args.ensembles if args.ensembles is not None else _EVAL_DEFAULT_ENSEMBLES
    opts = EvalOptions(
        ensembles=[e.strip() for e in ensembles.split(",") if e.strip()],
        episodes=args.episodes,
        noise=args.noise,
        out=Path(args.out) if args.out else None,
        json=args.json,
        quiet=args.quiet,
        latencies=parse_latencies(args.latency_ms) if args.latency_ms is not None else None,
        executions=parse_executions(args.execution) if args.execution is not None else None,
        workers=args.workers,
        cluster=args.cluster,
    )
    return eval_command(_resolve(args), opts)


def _cmd_report(args: argparse.Namespace) -> int:
    from vote_ctrl.report import report_command

    out = Path(args.out) if args.out else None
    return report_command(Path(args.run_dir), episode=args.episode, out=out)


def _cmd_collect(args: argparse.Namespace) -> int:
    from vote_ctrl.app.collect import CollectOptions, collect_command

    if args.randomize:
        if args.preset and args.preset != RANDOMIZED_PRESET:
            raise VoteCtrlError(
                f"collect: --randomize is --preset {RANDOMIZED_PRESET}; it cannot be combined "
                f"with --preset {args.preset} (put its [scene] ranges in your own preset)"
            )
        args.preset = RANDOMIZED_PRESET
    args.flags = _sim_flags(args)
    args.overrides = [*_shift_overrides(args), *args.overrides]
    opts = CollectOptions(
        out=Path(args.out),
        episodes=args.episodes,
        image_size=(int(args.image_size[0]), int(args.image_size[1])),
        wrist=args.wrist,
        workers=args.workers,
        overwrite=args.overwrite,
    )
    return collect_command(_resolve(args), opts)


# -- train -------------------------------------------------------------------------------------


# Flags of `train` with names of their own (the field names otherwise, dashed).
_TRAIN_FLAG_NAMES = {
    "chunk_size": "--chunk",
    "num_layers": "--layers",
    "num_heads": "--heads",
    "wrist_patch_size": "--wrist-patch",
    "aux_key": "--aux-keys",
    "num_threads": "--threads",
}
_TRAIN_SKIP = {"dataset", "out_dir", "model", "use_proprio"}


def _train_fields() -> list[tuple[str, Any]]:
    """(name, pydantic field) of every TrainConfig and ModelConfig setting a flag may set."""
    from vote_ctrl.policy.vote.settings import DATA_FIELDS, ModelConfig, TrainConfig
    from vote_ctrl.schema import fields_of

    model = [(n, f) for n, f in fields_of(ModelConfig).items() if n not in DATA_FIELDS]
    run = [(n, f) for n, f in fields_of(TrainConfig).items() if n not in _TRAIN_SKIP]
    return model + run


def _add_train_args(tr: argparse.ArgumentParser) -> None:
    """One flag per setting, generated from the fields: type, choices, help and default
    (shown from the field; the flag's own default None means "the field's")."""
    import typing

    from vote_ctrl.schema import expected

    for name, info in _train_fields():
        tp = info.annotation
        while typing.get_origin(tp) is typing.Annotated:
            tp = typing.get_args(tp)[0]
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if typing.get_origin(tp) in (typing.Union, __import__("types").UnionType):
            tp = args[0]
        default = info.get_default(call_default_factory=True)
        what = expected(info.annotation, info.metadata)
        kw: dict[str, Any] = {
            "dest": name,
            "default": None,
            "help": f"{info.description} ({what}; default {default})",
        }
        if typing.get_origin(tp) is Literal:
            kw["choices"] = typing.get_args(tp)
        elif tp in (int, float, str):
            kw["type"] = tp
        else:  # pragma: no cover - a field type the CLI cannot read
            continue
        flag = _TRAIN_FLAG_NAMES.get(name, "--" + name.replace("_", "-"))
        tr.add_argument(flag, **kw)
    tr.add_argument(
        "--no-proprio",
        action="store_true",
        help="image and instruction only, as in the paper (no proprio token)",
    )


def _cmd_train(args: argparse.Namespace) -> int:
    import shlex

    from vote_ctrl.policy.vote.train import TextProgress, TrainConfig, resume_config, train

    command = "vote-ctrl " + shlex.join(sys.argv[1:])
    given = {
        name: getattr(args, name) for name, _ in _train_fields() if getattr(args, name) is not None
    }
    from vote_ctrl.paths import check_output_dir

    if args.resume and args.overwrite:
        raise VoteCtrlError("train: --resume continues DIR, --overwrite starts afresh: pick one")
    check_output_dir(
        args.out,
        "train --out",
        may_exist=args.resume or args.overwrite,
        hint="add --resume to continue it or --overwrite to start afresh",
    )
    if args.overwrite:  # what a fresh run writes; nothing else of the folder is touched
        import shutil

        for name in ("best", "last"):
            shutil.rmtree(Path(args.out) / name, ignore_errors=True)
        (Path(args.out) / "train_log.jsonl").unlink(missing_ok=True)
    if args.resume:
        cfg = resume_config(args.out)
        changeable = {
            "steps",
            "precision",
            "num_threads",
            "val_every",
            "save_every",
            "log_every",
            "device",
        }
        refused = sorted(set(given) - changeable)
        if refused or args.data or args.no_proprio:
            raise VoteCtrlError(
                f"train --resume continues the recorded run; only "
                f"{', '.join(sorted(changeable))} may change (got "
                f"{', '.join(refused) or '--data/--no-proprio'})"
            )
        import dataclasses

        cfg = dataclasses.replace(cfg, **given)
        result = train(cfg, progress=TextProgress(), resume=True, command=command)
    else:
        if args.data is None:
            raise VoteCtrlError("train: --data DIR is required (or --resume)")
        if given.get("aux_key") and not given.get("aux_weight"):
            print(
                "vote-ctrl train: warning: --aux-keys has no effect without --aux-weight W > 0",
                file=sys.stderr,
            )
        try:
            cfg = TrainConfig.from_flat(
                dataset=args.data,
                out_dir=args.out,
                **given,
                **({"use_proprio": False} if args.no_proprio else {}),
            )
        except ValueError as exc:
            raise VoteCtrlError(f"train: {exc}") from None
        result = train(cfg, progress=TextProgress(), command=command)
    best = f", best val L1 {result.best_val_l1:.4f}" if result.best_val_l1 is not None else ""
    if os.environ.get("RANK", "0") == "0":  # under torchrun: rank 0 speaks for the run
        print(
            f"trained {result.step} steps{best}; checkpoint: {result.best} (resume: {result.last})"
        )
    return 0


# -- parser ------------------------------------------------------------------------------------


def _config_parsers(sub: Any) -> None:
    cfg = sub.add_parser("config", help="show the resolved configuration")
    cfg_sub = cfg.add_subparsers(dest="config_command", metavar="ACTION")
    show = cfg_sub.add_parser(
        "show",
        help="print the configuration after merging every layer "
        "(with no layer: the documented defaults)",
    )
    _add_config_args(show)
    show.add_argument("--json", action="store_true", help="print JSON instead of TOML")
    show.set_defaults(handler=_cmd_config_show)
    keys = cfg_sub.add_parser("keys", help="list every configuration key with its meaning")
    keys.set_defaults(handler=_cmd_config_keys)
    cfg.set_defaults(handler=lambda a: _usage(cfg))


def _json_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="one JSON object last on stdout")


def _bench_parsers(sub: Any) -> None:
    bench = sub.add_parser("bench", help="benchmarks printing JSON (ratios side by side)")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="WHAT")
    clock = bench_sub.add_parser(
        "clock", help="WallClock deadline scheduler vs a naive time.sleep loop"
    )
    clock.add_argument("--hz", type=_positive(float), default=500.0, help="loop rate (500)")
    clock.add_argument(
        "--seconds", type=_positive(float), default=10.0, help="seconds per loop (10)"
    )
    clock.add_argument(
        "--load",
        choices=("thread", "process", "none"),
        default="thread",
        help="busy torch-matmul load beside the loop (thread)",
    )
    clock.add_argument(
        "--work-us", type=_positive(float), default=100.0, help="numpy work per tick, us (100)"
    )
    _json_flag(clock)
    _add_config_args(clock)
    clock.set_defaults(handler=_cmd_bench_clock)
    bcan = bench_sub.add_parser(
        "can", help="CAN driver vs the emulated arm in another process (udp_multicast)"
    )
    bcan.add_argument("--robot", default="openarm", help="openarm or piper (openarm)")
    bcan.add_argument(
        "--rates",
        type=_rates,
        default=[250.0, 500.0, 1000.0],
        help="servo rates, Hz (250,500,1000)",
    )
    bcan.add_argument("--seconds", type=_positive(float), default=3.0, help="seconds per rate (3)")
    _json_flag(bcan)
    bcan.set_defaults(handler=_cmd_bench_can, preset=None, config_file=None, overrides=[])
    bdxl = bench_sub.add_parser(
        "dxl",
        help="DYNAMIXEL driver vs the emulated WidowX bus in another process: the highest "
        "sustained tick rate against the wire limit at 1 and 4 Mbit/s",
    )
    bdxl.add_argument("--seconds", type=_positive(float), default=3.0, help="seconds per row (3)")
    _json_flag(bdxl)
    bdxl.set_defaults(handler=_cmd_bench_dxl, preset=None, config_file=None, overrides=[])
    pipe = bench_sub.add_parser(
        "pipeline", help="per-stage cost: EE, IK (mink, Pinocchio), Ruckig, filter (OSQP, daqp)"
    )
    pipe.add_argument("--robot", default=DEFAULT_ROBOT, help=f"robot ({DEFAULT_ROBOT})")
    pipe.add_argument(
        "--episodes",
        type=_positive(int),
        default=6,
        help="expert episodes recorded as the trajectory (6)",
    )
    pipe.add_argument(
        "--repeats", type=_positive(int), default=3, help="replays of the trajectory (3)"
    )
    pipe.add_argument("--no-gc", action="store_true", help="disable the garbage collector")
    _json_flag(pipe)
    pipe.set_defaults(handler=_cmd_bench_pipeline)
    lp = bench_sub.add_parser(
        "loop", help="the whole stack on the wall clock: policy thread vs worker process"
    )
    _add_config_args(lp)
    lp.add_argument(
        "--policy",
        metavar="default|scripted|CKPT",
        help="the policy (default: the shipped checkpoint of the robot and task)",
    )
    lp.add_argument(
        "--seconds", type=_positive(float), default=60.0, help="seconds of loop per mode (60)"
    )
    lp.add_argument(
        "--block-s",
        type=_positive(float),
        default=10.0,
        dest="block_s",
        help="seconds per block; the modes alternate block by block (10)",
    )
    lp.add_argument("--seed", type=int, default=0, help="seed of the first block's episode (0)")
    _json_flag(lp)
    lp.set_defaults(handler=_cmd_bench_loop, robot=DEFAULT_ROBOT)
    pol = bench_sub.add_parser(
        "policy", help="VOTE <ACT> chunk decoding vs the autoregressive baseline, same backbone"
    )
    pol.add_argument(
        "--configs",
        default="default,openvla_shaped",
        help="comma-separated: default, openvla_shaped",
    )
    pol.add_argument(
        "--calls", type=_positive(int), default=100, help="timed calls per variant (100)"
    )
    pol.add_argument("--warmup", type=_count, default=5, help="warm-up calls (5)")
    pol.add_argument("--threads", type=_positive(int), default=1, help="torch threads (1)")
    pol.add_argument(
        "--train-steps", type=int, default=10, help="training steps timed per head (0 = skip)"
    )
    pol.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    _json_flag(pol)
    pol.set_defaults(handler=_cmd_bench_policy)
    rem = bench_sub.add_parser(
        "remote", help="loopback round trip of the openpi and OpenVLA protocols vs in-process"
    )
    rem.add_argument("--robot", default=DEFAULT_ROBOT, help=f"robot ({DEFAULT_ROBOT})")
    rem.add_argument("--task", default=DEFAULT_TASK, help=f"task ({DEFAULT_TASK})")
    rem.add_argument(
        "--protocols",
        default="openpi,openvla,openvla_oft",
        help="comma-separated: openpi, openvla, openvla_oft (all)",
    )
    rem.add_argument("--calls", type=_positive(int), default=100, help="timed calls per row (100)")
    rem.add_argument("--warmup", type=_count, default=5, help="warm-up calls (5)")
    _json_flag(rem)
    rem.set_defaults(handler=_cmd_bench_remote)
    bench.set_defaults(handler=lambda a: _usage(bench))


def _episode_args(p: argparse.ArgumentParser, *, policy_help: str) -> None:
    """The shortcuts sim and eval share (each a --set of its key)."""
    _add_config_args(p)
    p.add_argument("--policy", metavar="scripted|PATH|URL", help=policy_help)
    p.add_argument("--seed", type=int, help="seed of the first episode (run.seed)")
    p.add_argument(
        "--latency-ms",
        dest="latency_ms",
        metavar="MS|MEDIAN:SIGMA",
        help="policy latency on the sim clock, ms: constant (300) or lognormal (300:0.3); eval "
        "takes a comma-separated list, one cell each (latency.*)",
    )
    p.add_argument(
        "--execution",
        metavar="async|sync|auto",
        help="async (the next chunk is computed while the arm moves), sync (stop and wait) or "
        "auto (sync once the delay passes execution.auto_async_max_fraction of the chunk); "
        "eval takes a list, one cell each (execution.mode)",
    )
    p.add_argument("--chunk", type=int, help="scripted expert chunk size (policy.chunk)")
    p.add_argument(
        "--shift",
        action="append",
        default=[],
        metavar="NAME|KEY=VALUE",
        help="run under one fixed scene shift (repeatable): a name of sim/shifts.toml (dim60, "
        "dim80, bright125, camera, distractors2, wide20) or scene.KEY = [VALUE, VALUE], e.g. "
        "light_scale=0.8, camera_shift_m=0.035, distractors=2, table_textures=checker",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _json_flag(p)


def _sim_parser(sub: Any) -> None:
    sim = sub.add_parser("sim", help="run the whole stack on a MuJoCo tabletop task")
    _episode_args(
        sim,
        policy_help="scripted expert, a checkpoint directory, or a policy server: "
        "ws://HOST:PORT (openpi) or http://HOST:PORT/act (OpenVLA; remote.variant) (default: "
        "the shipped checkpoint of the robot and task, else scripted)",
    )
    sim.add_argument(
        "--ensemble",
        choices=tuple(ENSEMBLES),
        help=f"ensemble ({', '.join(ENSEMBLES)}; ensemble.kind)",
    )
    sim.add_argument("--episodes", type=int, help="episodes (sim.episodes)")
    sim.add_argument(
        "--clock", choices=typing.get_args(ClockKind), help="virtual or real time (run.clock)"
    )
    sim.add_argument("--video", metavar="FILE.mp4", help="write an MP4 of the first episode")
    sim.set_defaults(handler=_cmd_sim, task=DEFAULT_TASK)  # its task file applies unnamed too


def _eval_parser(sub: Any) -> None:
    ev = sub.add_parser("eval", help="compare ensembles on the same seeds (success table)")
    _episode_args(ev, policy_help="as for sim; several, comma-separated, make several rows")
    default = _EVAL_DEFAULT_ENSEMBLES
    ev.add_argument(
        "--ensembles",
        help=f"comma-separated, from {', '.join(ENSEMBLES)} ({default}); "
        "vote:paper / vote:upstream pick the tie rule, :6d / :7d the dims",
    )
    ev.add_argument("--episodes", type=int, help="episodes per ensemble (20)")
    ev.add_argument(
        "--noise",
        metavar="MODEL",
        help="expert noise: none | gaussian[:SIGMA_M] | wrong_mode[:P] | mixed[:SIGMA_M:P]",
    )
    ev.add_argument(
        "--out",
        metavar="DIR",
        help="where to save table.md/table.json (default: the run directory)",
    )
    ev.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="N",
        help="worker processes, each running whole episodes (1: all in this one); the table "
        "and the records are those of --workers 1, merged in seed order",
    )
    ev.add_argument(
        "--cluster",
        metavar="auto|ray://HOST:PORT",
        help="run the episodes as Ray tasks: auto (a local cluster, or RAY_ADDRESS) or a "
        'cluster\'s address (pip install "vote-ctrl[ray]")',
    )
    ev.add_argument(
        "--sweep",
        metavar="FILE",
        help="a sweep file (TOML: policies, ensembles, executions, latencies_ms, shifts, "
        "episodes/seed or seeds, robot, task, noise): every cell into --out DIR/<cell>; a "
        "re-run skips the finished cells",
    )
    ev.set_defaults(handler=_cmd_eval)  # the task: --task, the sweep file's or the default


def _collect_parser(sub: Any) -> None:
    col = sub.add_parser("collect", help="record scripted-expert demonstrations in simulation")
    _add_config_args(col)
    col.add_argument(
        "--episodes", type=_positive(int), default=100, help="successful episodes to keep (100)"
    )
    col.add_argument("--out", metavar="DIR", required=True, help="dataset directory")
    col.add_argument("--seed", type=int, default=None, help="first episode seed (run.seed; 0)")
    col.add_argument("--chunk", type=int, default=None, help="expert chunk size (policy.chunk)")
    col.add_argument(
        "--image-size",
        type=_image_side,
        nargs=2,
        metavar=("H", "W"),
        default=(64, 64),
        help="camera image size of the dataset, height width (64 64)",
    )
    col.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    col.add_argument(
        "--wrist",
        action="store_true",
        help="also record the wrist camera (same size) for wrist-view policies",
    )
    col.add_argument(
        "--workers",
        type=_positive(int),
        default=1,
        help="parallel collector processes (1); seeds interleave, merged in order",
    )
    col.add_argument(
        "--randomize",
        action="store_true",
        help="draw every episode's scene from config/randomized.toml (the same as --preset "
        "randomized): lights, camera, colours, textures, distractors, wider placement",
    )
    col.set_defaults(handler=_cmd_collect, robot=DEFAULT_ROBOT, task=DEFAULT_TASK)


def _train_parser(sub: Any) -> None:
    tr = sub.add_parser("train", help="train a VOTE policy on recorded demonstrations")
    tr.add_argument(
        "--data",
        metavar="DIR",
        help="dataset written by `vote-ctrl collect`, or lerobot:DIR for a LeRobotDataset v3.0 "
        "(features observation.images.image, observation.state, action)",
    )
    tr.add_argument(
        "--out",
        metavar="DIR",
        required=True,
        help="training directory (checkpoints in DIR/best and DIR/last)",
    )
    _add_train_args(tr)
    tr.add_argument("--resume", action="store_true", help="continue DIR/last where it stopped")
    tr.add_argument(
        "--overwrite",
        action="store_true",
        help="start afresh in an existing training directory (its best/, last/ and log go)",
    )
    tr.set_defaults(handler=_cmd_train)


def _cmd_export(args: argparse.Namespace) -> int:
    from vote_ctrl.app.export import export_command

    return export_command(Path(args.src), Path(args.out), fmt=args.format, overwrite=args.overwrite)


def _export_parser(sub: Any) -> None:
    ex = sub.add_parser("export", help="write a collected dataset in another stack's format")
    ex.add_argument("src", metavar="SRC", help="dataset written by `vote-ctrl collect`")
    ex.add_argument(
        "--format", choices=("lerobot",), default="lerobot", help="LeRobotDataset v3.0 (lerobot)"
    )
    ex.add_argument("--out", metavar="DIR", required=True, help="the exported dataset's folder")
    ex.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    ex.set_defaults(handler=_cmd_export)


def _cmd_list(args: argparse.Namespace) -> int:
    from vote_ctrl.app.catalog import KINDS, listing

    if args.kind is not None:
        print(listing(args.kind))
        return 0
    print("\n\n".join(f"{kind}:\n{listing(kind)}" for kind in KINDS))
    return 0


# -- serve -------------------------------------------------------------------------------------


def _cmd_serve(args: argparse.Namespace) -> int:
    from vote_ctrl.serve.app import ServeOptions, serve_command

    if args.variant:
        args.flags = [Flag("remote.variant", args.variant, f"--variant {args.variant}")]
    opts = ServeOptions(
        policy=args.policy,
        protocol=args.protocol,
        host=args.host,
        port=args.port,
        token=args.token,
        max_request_mb=args.max_request_mb,
        json=args.json,
    )
    return serve_command(_resolve(args), opts)


def _serve_parser(sub: Any) -> None:
    sv = sub.add_parser(
        "serve", help="serve a policy to other stacks (openpi websocket or OpenVLA HTTP)"
    )
    _add_config_args(sv)
    sv.add_argument(
        "--policy",
        default="default",
        metavar="default|CKPT",
        help="the shipped policy of --robot/--task (default) or a checkpoint directory",
    )
    sv.add_argument(
        "--protocol", choices=("openpi", "openvla"), default="openpi", help="wire (openpi)"
    )
    sv.add_argument(
        "--variant",
        choices=("openvla", "oft"),
        help="openvla: one action per POST (openvla) or the chunk (oft) (remote.variant)",
    )
    sv.add_argument(
        "--host",
        default="127.0.0.1",
        help="bind address (127.0.0.1; any other prints a warning: set a token)",
    )
    sv.add_argument("--port", type=_port, default=8000, help="port (8000; 0 = any free one)")
    sv.add_argument(
        "--token",
        help="bearer token clients must send (default: $VOTE_CTRL_TOKEN, else none)",
    )
    sv.add_argument(
        "--max-request-mb",
        type=float,
        default=16.0,
        help="largest request accepted, MiB (16)",
    )
    _json_flag(sv)
    sv.set_defaults(handler=_cmd_serve)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vote-ctrl",
        description=(
            "Real-time execution stack for action-chunking VLA policies: asynchronous planner, "
            "VOTE ensemble voting per control tick, IK, Ruckig smoothing and an OSQP safety "
            "filter, on MuJoCo or a CAN-bus arm."
        ),
    )
    parser.add_argument("--version", action="version", version=f"vote-ctrl {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _config_parsers(sub)
    _bench_parsers(sub)
    _sim_parser(sub)
    _eval_parser(sub)
    rep = sub.add_parser("report", help="write PNG plots of a run directory")
    rep.add_argument("run_dir", metavar="RUN_DIR", help="a directory under runs/")
    rep.add_argument("--episode", type=_count, default=0, help="episode to plot (0)")
    rep.add_argument(
        "--out",
        metavar="DIR",
        help="write the plots here (default: the episode's folder of the run directory)",
    )
    rep.set_defaults(handler=_cmd_report)
    _collect_parser(sub)
    _train_parser(sub)
    _export_parser(sub)
    _can_parsers(sub)
    _serve_parser(sub)
    ls = sub.add_parser(
        "list", help="what can be named: robots, tasks, policies or sources, a line each"
    )
    ls.add_argument(
        "kind",
        nargs="?",
        choices=("robots", "tasks", "policies", "sources"),
        help="what to list (default: all four)",
    )
    ls.set_defaults(handler=_cmd_list)
    parser.set_defaults(handler=lambda a: _usage(parser))
    return parser


def _usage(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import logging

    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    handler: Handler = args.handler
    try:
        return handler(args)
    except BrokenPipeError:  # the reader went away (`vote-ctrl config keys | head`): not an error
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except VoteCtrlError as exc:
        print(f"vote-ctrl: error: {exc}", file=sys.stderr)
        return 2
    except SchemaError as exc:  # a value refused by a section, from a flag's own parsing
        print(f"vote-ctrl: error: {exc.key}: {exc.problem}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vote-ctrl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
