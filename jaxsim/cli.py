"""Command-line entry point: ``jaxsim <command> [options]``.

Commands:
    simulate    one closed-loop run on the default preset: prints metrics, writes a plot
    sweep       a Monte Carlo / grid sweep from a TOML definition
    tune        tune the PID gains by gradient descent over a batch of backlash sizes

The paper reproduction and the other studies are scripts in ``studies/``.

Each command lives in its own module and is imported only when called, so ``jaxsim -h``
is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help). Each module has ``add_arguments(parser)`` and ``run(args)``.
COMMANDS = {
    "simulate": ("jaxsim._cli_simulate", "one closed-loop run on the default preset (metrics + plot)"),
    "sweep": ("jaxsim._cli_sweep", "run a sweep defined in a TOML file"),
    "tune": ("jaxsim._cli_tune", "tune the PID gains by gradient descent (optax) over a batch of plants"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="jaxsim", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = {}
    argv = sys.argv[1:] if argv is None else argv
    wanted = next((a for a in argv if not a.startswith("-")), None)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        if name == wanted:  # import only the module of the command actually called
            modules[name] = importlib.import_module(module)
            modules[name].add_arguments(p)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return int(modules[args.command].run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
