"""Tests run in float64 (reference checks): x64 is on before any array is created.

Two tiers. ``python -m pytest -q -n auto`` runs the default tier: every module, each with
real numerical checks, in about three minutes on two cores. ``--full`` adds the long
numerical checks (the ``slow`` marker: longer horizons, more cases, the command-line and
study fan-outs), as CI runs them. A test named on the command line (``path::test``) runs
whatever its tier; so do the tests an explicit ``-m`` expression selects.

Under xdist the tests of one file run on one worker (``--dist loadfile`` unless another
``--dist`` is given): module fixtures (the reproduction, the sweeps, the command-line
fan-out) run once, and a file's tests share its compiled programs.
"""

import importlib
import os
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

ROOT = Path(__file__).resolve().parents[1]

# XLA's persistent compilation cache, in a folder of the checkout (git ignores it): the
# suite's workers and the processes its tests start (the command line, the studies) share
# the programs they compile within one run, and a second run loads them. JAXSIM_TEST_CACHE
# =off compiles everything afresh (tests/test_reliability.py checks the cache in a folder
# of its own either way).
_TEST_CACHE = os.environ.get("JAXSIM_TEST_CACHE", str(ROOT / ".jax_cache" / "tests"))
os.environ["JAXSIM_CACHE_DIR"] = _TEST_CACHE
import jaxsim  # noqa: E402  (after x64, so that the package sees the suite's dtype)

jaxsim.enable_compilation_cache()

def load_study(name: str):
    """Import ``studies/<name>.py`` as a module (pytest puts ``studies/`` on the path)."""
    return importlib.import_module(name)


# The CLI as `python -m jaxsim.cli ...`, with Python's KeyboardInterrupt handler for SIGINT
# installed even when the suite runs from a background job: a shell starts those with
# SIGINT ignored, and Python keeps an inherited "ignore" (the Ctrl-C tests send a SIGINT).
CLI_WITH_SIGINT = [sys.executable, "-c", "import runpy, signal, sys; "
                   "signal.signal(signal.SIGINT, signal.default_int_handler); "
                   "sys.argv[0] = 'jaxsim.cli'; runpy.run_module('jaxsim.cli', run_name='__main__')"]


# ---------------------------------------------------------------------------------------
# `--compile-report`: how many programs each test file compiles, and the seconds it spends
# tracing, lowering and compiling them (jax.monitoring's compile events, counted in this
# process; the command-line tests' subprocesses are not counted). Under xdist each worker
# sends its table to the controller, which prints the ten heaviest files.

_COMPILE_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
}
_compile_table: dict = {}
_compile_names: dict = {}  # program name -> [count, XLA compile seconds]
_current_file = ["(collection)"]


def pytest_addoption(parser):
    parser.addoption("--full", action="store_true", default=False,
                     help="run the full tier: the default tier and the long numerical checks (marker 'slow')")
    parser.addoption("--compile-report", action="store_true", default=False,
                     help="count compiled programs and compile seconds per test file; "
                          "print the ten heaviest at the end")


def _on_cache_hit(event, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _row()["cached"] += 1


def _row():
    return _compile_table.setdefault(_current_file[0], {"programs": 0, "cached": 0, "trace": 0.0, "lower": 0.0,
                                                        "compile": 0.0})


def _on_compile_event(event, duration, fun_name="?", **_):
    kind = _COMPILE_EVENTS.get(event)
    if kind is None:
        return
    if kind == "compile":
        by_name = _compile_names.setdefault(fun_name, [0, 0.0])
        by_name[0] += 1
        by_name[1] += duration
    row = _row()
    row[kind] += duration
    if kind == "compile":
        row["programs"] += 1


def pytest_configure(config):
    if config.pluginmanager.hasplugin("xdist") and getattr(config.option, "dist", "no") == "load" \
            and not any(a == "--dist" or a.startswith("--dist=") for a in config.invocation_params.args):
        config.option.dist = "loadfile"  # -n's default scheduling, made per file (see the docstring)
    if config.getoption("--compile-report"):
        jax.monitoring.register_event_duration_secs_listener(_on_compile_event)
        jax.monitoring.register_event_listener(_on_cache_hit)
        if config.pluginmanager.hasplugin("xdist"):
            config.pluginmanager.register(_CompileReportFromWorkers(), "jaxsim-compile-report")


def pytest_collection_modifyitems(config, items):
    """The default tier: leave out the ``slow`` tests unless --full, -m or a named test asks."""
    if config.getoption("--full") or config.getoption("markexpr") or any("::" in a for a in config.args):
        return
    keep = [item for item in items if item.get_closest_marker("slow") is None]
    if len(keep) < len(items):
        config.hook.pytest_deselected(items=[item for item in items if item.get_closest_marker("slow") is not None])
        items[:] = keep


def pytest_runtest_setup(item):
    _current_file[0] = item.location[0]


def pytest_sessionfinish(session):
    if hasattr(session.config, "workeroutput"):  # an xdist worker: hand the table over
        session.config.workeroutput["jaxsim_compiles"] = _compile_table
        session.config.workeroutput["jaxsim_compile_names"] = _compile_names


class _CompileReportFromWorkers:
    """The controller's side under xdist: add each worker's table to this process's."""

    @staticmethod
    def pytest_testnodedown(node, error):
        _add_worker_tables(getattr(node, "workeroutput", {}))


def _add_worker_tables(output):
    for name, row in output.get("jaxsim_compiles", {}).items():
        total = _compile_table.setdefault(name, dict.fromkeys(row, 0))
        for key, value in row.items():
            total[key] += value
    for name, (count, seconds) in output.get("jaxsim_compile_names", {}).items():
        total = _compile_names.setdefault(name, [0, 0.0])
        total[0] += count
        total[1] += seconds


def pytest_terminal_summary(terminalreporter, config):
    if not config.getoption("--compile-report") or not _compile_table:
        return
    rows = sorted(_compile_table.items(),
                  key=lambda kv: -(kv[1]["trace"] + kv[1]["lower"] + kv[1]["compile"]))
    write = terminalreporter.write_line
    terminalreporter.section("compiled programs per test file (in-process)")
    write(f"{'file':44s} {'programs':>8s} {'cached':>6s} {'trace s':>8s} {'lower s':>8s} {'compile s':>9s} {'total s':>8s}")
    for name, r in rows[:10]:
        total = r["trace"] + r["lower"] + r["compile"]
        write(f"{name:44s} {r['programs']:8d} {r['cached']:6d} {r['trace']:8.1f} {r['lower']:8.1f} {r['compile']:9.1f} {total:8.1f}")
    programs = sum(r["programs"] for r in _compile_table.values())
    seconds = sum(r["trace"] + r["lower"] + r["compile"] for r in _compile_table.values())
    cached = sum(r["cached"] for r in _compile_table.values())
    write(f"{'all ' + str(len(rows)) + ' files':44s} {programs:8d} {cached:6d} {'':8s} {'':8s} {'':9s} {seconds:8.1f}")
    write("")
    write(f"{'program (XLA compiles)':44s} {'count':>8s} {'compile s':>9s}")
    for name, (count, seconds) in sorted(_compile_names.items(), key=lambda kv: -kv[1][1])[:10]:
        write(f"{name[:44]:44s} {count:8d} {seconds:9.1f}")
