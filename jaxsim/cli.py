"""Command-line entry point: ``jaxsim <command> [options]``.

Commands:
    simulate    one closed-loop run on the default preset: prints metrics, writes a plot
    sweep       a Monte Carlo / grid sweep from a TOML definition
    tune        tune the PID gains by gradient descent over a batch of backlash sizes
    identify    estimate the backlash B (and other Params fields) from a measured run (CSV)

The paper reproduction and the other studies are scripts in ``studies/``.

Each command lives in its own module and is imported only when called, so ``jaxsim -h``
is instant. A command module has ``add_arguments(parser)`` and ``run(args)``.

Errors. A user error prints one line, ``jaxsim <command>: error: <message>``, on stderr
and exits non-zero, without a traceback:

* exit 2, a usage error: what argparse rejects (an unknown option, ``--dt abc``) and a
  ``UsageError`` a command raises for an option value it rejects (``--dt -1``). Commands
  check their options before computing anything.
* exit 1: any other ``ValueError`` (a TOML decode error is one) or ``OSError`` (file not
  found, permission denied, not a directory, ...).

Anything else is a bug and keeps its traceback. ``--debug``, before or after the command,
shows the full traceback of user errors too.

Ctrl-C prints ``jaxsim <command>: interrupted`` and exits 130. A command can say more
(what was kept, how to resume) through one of two hooks, both usable without touching
this file:

* raise ``Interrupted(message)`` (a ``KeyboardInterrupt``) from its own handler, e.g.
  ``except KeyboardInterrupt: raise Interrupted("3/10 chunks kept; rerun the same
  command to resume") from None``;
* or define ``interrupt_message(args) -> str | None`` in its module, called after the
  interrupt (so it can read the state the run left on disk).

The line is then ``jaxsim <command>: interrupted: <message>``.

Compiled programs are kept on disk between runs (``jaxsim._cache``: ``$JAXSIM_CACHE_DIR``,
default ``~/.cache/jaxsim/xla``; ``JAXSIM_CACHE_DIR=off`` turns it off), so a rerun of the
same command skips most of its compile time.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import re
import sys
import tempfile

from ._interrupts import keep_interrupts

# command -> (module, one-line help). Each module has ``add_arguments(parser)`` and ``run(args)``.
COMMANDS = {
    "simulate": ("jaxsim._cli_simulate", "one closed-loop run on the default preset (metrics + plot)"),
    "sweep": ("jaxsim._cli_sweep", "run a sweep defined in a TOML file"),
    "tune": ("jaxsim._cli_tune", "tune the PID gains by gradient descent (optax) over a batch of plants"),
    "identify": ("jaxsim._cli_identify", "estimate the backlash B (and other Params fields) from a measured run (CSV)"),
}

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for Ctrl-C

_DEBUG_HELP = "show the full traceback of errors (also accepted after the command)"


class UsageError(ValueError):
    """A rejected command-line option value; reported like argparse's own errors (exit 2)."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C with the command's own account of it (see the module docstring).

    Args:
        message: one line, e.g. "3/10 chunks kept; rerun the same command to resume".
    """

    def __init__(self, message: str = ""):
        super().__init__(message)
        self.message = message


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # argparse reads "-1e-3" as an option (its negative-number pattern has no exponent),
        # so "--backlash -1e-3" failed as "expected one argument" instead of reaching the
        # option's own check; numbers in any float notation are values here.
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|nan)$", re.I)

    # argparse prints its usage block and exits from inside parse_args; raising instead
    # lets main() print the one line every other error gets.
    def error(self, message):
        raise UsageError(message)


# --------------------------------------------------------------------------------------
# Option checks the commands share (before any compute)
# --------------------------------------------------------------------------------------


def check_number(option: str, value, unit: str, *, positive: bool = False, nonnegative: bool = False) -> None:
    """A finite option value, > 0 or >= 0 when asked; else a ``UsageError`` naming it."""
    if value is None or not math.isfinite(value):
        raise UsageError(f"{option} must be a finite number [{unit}], got {value!r}")
    if positive and not value > 0:
        raise UsageError(f"{option} must be > 0 [{unit}], got {value!r}")
    if nonnegative and not value >= 0:
        raise UsageError(f"{option} must be >= 0 [{unit}], got {value!r}")


def check_int(option: str, value: int, minimum: int) -> None:
    if value < minimum:
        raise UsageError(f"{option} must be an integer >= {minimum}, got {value!r}")


def check_horizon(t_final: float, dt: float) -> None:
    """``--t-final`` and ``--dt`` [s]: finite, > 0, and a whole number of steps (as simulate)."""
    check_number("--dt", dt, "s", positive=True)
    check_number("--t-final", t_final, "s", positive=True)
    n = round(t_final / dt)
    if n < 1 or abs(n * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise UsageError(f"--t-final {t_final:g} s is not a whole number of steps --dt {dt:g} s "
                         f"({t_final / dt:g} steps)")


# The file jaxsim leaves in each output folder it creates (or finds empty): the folder is
# then jaxsim's, and a later command may write its outputs there (a rerun replaces its own).
OUT_MARKER = ".jaxsim-out"


def add_force_argument(parser, outputs: tuple[str, ...]) -> None:
    """``--force``: write into an --out folder jaxsim did not make, replacing ``outputs``."""
    parser.add_argument("--force", action="store_true",
                        help=f"write into an --out folder that jaxsim did not make (not empty, no {OUT_MARKER}), "
                             f"replacing {', '.join(outputs)} there")


def prepare_out_dir(path: str, option: str = "--out", *, command: str = "", outputs: tuple[str, ...] = (),
                    force: bool = False) -> None:
    """Create the output folder, or take one jaxsim made, and prove it writable now.

    A folder is jaxsim's when this call creates it, finds it empty, or finds ``OUT_MARKER``
    in it (written here in the first two cases). Any other folder is the user's: refused
    before any compute, nothing in it touched, unless ``force``, which writes ``outputs``
    (the file names the command writes) there and replaces those alone.

    Raises:
        UsageError: no folder named, or a folder of the user's without ``force``.
        OSError: a file in the way, or a folder that cannot be written.
    """
    if not path:
        raise UsageError(f"{option} must name a folder")
    if os.path.exists(path) and not os.path.isdir(path):
        raise OSError(f"cannot write to {option} {path!r}: it is a file, not a folder")
    marker = os.path.join(path, OUT_MARKER)
    ours = not os.path.exists(path) or not os.listdir(path)
    created, up = [], os.path.abspath(path)  # the folders makedirs will create are jaxsim's too
    while not os.path.exists(up):
        created.append(up)
        up = os.path.dirname(up)
    if not ours and not os.path.isfile(marker) and not force:
        there = [name for name in outputs if os.path.exists(os.path.join(path, name))]
        what = f"it holds {', '.join(there)}" if there else "it is not empty"
        raise UsageError(f"{option} {path!r} is not a folder jaxsim made ({what}, no {OUT_MARKER}): nothing "
                         f"written; name a new or empty folder, or add --force to write "
                         f"{', '.join(outputs) or 'the outputs'} there")
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
        for folder in (created or [path]) if ours else []:
            with open(os.path.join(folder, OUT_MARKER), "w") as fh:
                fh.write(f"jaxsim {command}: this folder holds jaxsim's outputs; jaxsim commands may "
                         f"write theirs here\n")
    except OSError as err:
        reason = err.strerror or str(err)
        raise OSError(err.errno, f"cannot write to {option} {path!r}: {reason}") from None


def write_json(path: str, obj) -> None:
    """``obj`` as strict JSON: non-finite numbers (a diverged run's NaN metrics) as null,
    which every JSON parser reads (NaN and Infinity are not JSON)."""
    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    with open(path, "w") as fh:
        json.dump(clean(obj), fh, indent=1, allow_nan=False)


# --------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------


def _one_line(err: BaseException) -> str:
    text = str(err)
    if isinstance(err, OSError) and err.strerror:
        # "Permission denied: 'out/metrics.json'" rather than "[Errno 13] Permission ...".
        text = err.strerror
        if err.filename is not None:
            text += f": {err.filename!r}" + (f" -> {err.filename2!r}" if err.filename2 is not None else "")
    text = " ".join(text.split())  # one line, whatever the message's own layout
    return text or type(err).__name__


def _build_parser(command):
    parser = _Parser(prog="jaxsim", description=__doc__.split("\n\n")[0])
    parser.add_argument("--debug", action="store_true", help=_DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    module = None
    for name, (module_name, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        if name == command:  # import only the module of the command actually called
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            p.add_argument("--debug", action="store_true", help=_DEBUG_HELP)
    return parser, module


def main(argv: list[str] | None = None) -> int:
    """Run ``jaxsim`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # --debug is taken out before parsing, so it works on either side of the command.
    cut = argv.index("--") if "--" in argv else len(argv)
    debug = "--debug" in argv[:cut]
    argv = [a for a in argv[:cut] if a != "--debug"] + argv[cut:]
    command = next((a for a in argv if not a.startswith("-")), None)
    where = f"jaxsim {command}" if command in COMMANDS else "jaxsim"
    module, args = None, None
    try:
        parser, module = _build_parser(command)
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return EXIT_USAGE
        # Compiled programs kept on disk: a rerun loads them (JAXSIM_CACHE_DIR=off: none; _cache).
        from ._cache import enable_compilation_cache

        enable_compilation_cache()
        with keep_interrupts():  # a Ctrl-C that lands in a gc callback still stops the command
            return int(module.run(args) or 0)
    except KeyboardInterrupt as err:
        if debug:
            raise
        message = getattr(err, "message", "") or ""
        hook = getattr(module, "interrupt_message", None)
        if not message and hook is not None and args is not None:
            try:
                message = hook(args) or ""
            except Exception:  # the hook must never hide the interrupt itself
                message = ""
        line = f"{where}: interrupted" + (f": {' '.join(str(message).split())}" if message else "")
        print(line, file=sys.stderr)
        return EXIT_INTERRUPTED
    except UsageError as err:
        if debug:
            raise
        print(f"{where}: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except (ValueError, OSError) as err:
        if debug:
            raise
        print(f"{where}: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    # Run the imported module's main, not this __main__ copy: the commands raise
    # jaxsim.cli.UsageError, which is a different class from __main__.UsageError.
    from jaxsim.cli import main as _main

    sys.exit(_main())
