"""The ``softarm`` command line (docs/conventions.md section 4).

Each subcommand lives in ``warp_softarm/commands/<name>.py`` and exposes
``add_arguments(parser)`` and ``run(args, timer) -> (result: dict, arrays: dict)``; this module
adds the shared flags (--out, --json, --device), times the command, writes the result files and
maps errors to exit codes: 0 done, 2 bad input, 1 failure.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
import traceback
from pathlib import Path

from warp_softarm.errors import InputError, SoftArmError

COMMANDS = {
    "reach": "static optimal reachability (paper Tests 1-4)",
    "grasp": "static optimal grasping (paper Tests 5-8)",
    "simulate": "simulate the dynamics from a TOML config",
    "control": "dynamic optimal control with adjoint gradients (paper Sec. 3.2)",
    "mpc": "closed-loop model predictive control against a disturbed plant",
    "study": "batched parameter studies (reachability maps, sweeps)",
    "paper": "reproduce everything the paper shows, plus a reachability map",
    "view": "open a Rerun recording in the viewer",
}
NO_OUT = {"view"}


class Timer:
    """Accumulates compute time (kernels and solvers, compilation excluded) for result.json."""

    def __init__(self):
        self.compute_seconds = 0.0
        self._start = None

    def __enter__(self):
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.compute_seconds += time.perf_counter() - self._start
        return False


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows defaults in --help, except None/False and where the help already states one."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False) or action.default is argparse.SUPPRESS:
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # exit code 2 with the argparse message, no traceback
        self.print_usage(sys.stderr)
        sys.stderr.write(f"softarm: error: {message}\n")
        sys.exit(2)


def shared_parser() -> argparse.ArgumentParser:
    """The flags every command takes."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--out", type=Path, default=None, help="output folder (result.json, arrays.npz, figures)")
    p.add_argument("--json", action="store_true", help="also print result.json to stdout")
    p.add_argument("--device", default="cpu", help="Warp device: cpu (default) or cuda[:i]")
    p.add_argument("--no-figures", action="store_true", help="skip the matplotlib figures")
    p.add_argument("--no-recording", action="store_true", help="skip the Rerun recording (.rrd in DIR)")
    return p


def model_parser() -> argparse.ArgumentParser:
    """The flags every model command takes (all but view)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--discretization", choices=("consistent", "paper"), default=None,
                   help="discretization of the arm: consistent (dual cells, second order) or paper (the paper's "
                        "literal model, first order); default: the config's, else consistent")
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="softarm", description=__doc__.splitlines()[0],
                     formatter_class=HelpFormatter)
    from warp_softarm import __version__

    parser.add_argument("--version", action="version", version=f"warp_softarm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND",
                                parser_class=lambda **kw: _Parser(**{"formatter_class": HelpFormatter, **kw}))
    shared = shared_parser()
    model = model_parser()
    for name, help_text in COMMANDS.items():
        try:
            module = importlib.import_module(f".commands.{name}", __package__)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.endswith(f"commands.{name}"):
                continue  # command not built yet
            raise
        parents = [shared] if name in NO_OUT else [shared, model]
        p = sub.add_parser(name, help=help_text, description=help_text, parents=parents,
                           formatter_class=HelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    wall_start = time.perf_counter()
    try:
        if args.command not in NO_OUT and args.out is None:
            raise InputError("--out", None, "an output folder is required")
        if args.device != "cpu":
            _check_device(args.device)
        timer = Timer()
        outcome = args._module.run(args, timer)
        if outcome is None:
            return 0
        result, arrays = outcome
        result = dict(result)
        result["wall_seconds"] = time.perf_counter() - wall_start
        result.setdefault("compute_seconds", timer.compute_seconds)
        from warp_softarm.results import write_results

        write_results(args.out, result, arrays)
        if args.json:
            print((args.out / "result.json").read_text(), end="")
        failed = result.get("failure")
        if failed:
            print(f"softarm {args.command}: {failed}", file=sys.stderr)
            return 1
        return 0
    except KeyboardInterrupt:
        print("softarm: interrupted; finished results are kept", file=sys.stderr)
        return 130
    except SoftArmError as exc:
        print(f"softarm {args.command}: {exc}", file=sys.stderr)
        return exc.exit_code
    except Exception:  # a bug: keep the traceback, exit 1
        traceback.print_exc()
        return 1


def _check_device(device: str) -> None:
    from warp_softarm.runtime import init_warp

    wp = init_warp(device)
    try:
        wp.get_device(device)
    except Exception:
        raise InputError("--device", device, f"not available (devices: {[str(d) for d in wp.get_devices()]})") from None


def entry() -> int:
    """The ``softarm`` console script."""
    return main()


if __name__ == "__main__":
    sys.exit(entry())
