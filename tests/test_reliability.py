"""Bad input, tried as a hostile user would (docs/reliability.md lists every case).

Each constructor and metric refuses bad concrete input with a ValueError that names the
argument and its unit, while the same functions still trace under jit / vmap (where
their arguments are placeholders and nothing is checked); ``tune`` refuses bad options
before it traces anything; the command line reports a user error as one line on stderr
with a meaningful exit status, never as a traceback.
"""

import contextlib
import io
import math
import os
import signal
import subprocess
import sys
import time
import types
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from conftest import CLI_WITH_SIGINT  # noqa: E402

import jaxsim  # noqa: E402
from jaxsim import cli  # noqa: E402
from jaxsim import _tuning  # noqa: E402

NAN, INF = math.nan, math.inf
ROOT = Path(__file__).resolve().parents[1]

# --------------------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------------------

SIGNAL_CASES = [
    # (id, call, the message must match)
    ("steps 2 times 3 values", lambda: jaxsim.steps([0.0, 1.0], [1.0, 2.0, 3.0]),
     r"steps: times \[s\] and values \[rad\] must have the same length, got 2 times and 3 values"),
    ("steps unsorted", lambda: jaxsim.steps([0.0, 2.0, 1.0], [1.0, 2.0, 3.0]),
     r"steps: times \[s\] must be strictly increasing"),
    ("steps repeated time", lambda: jaxsim.steps([0.0, 1.0, 1.0], [1.0, 2.0, 3.0]),
     r"steps: times \[s\] must be strictly increasing"),
    ("steps first time not 0", lambda: jaxsim.steps([1.0, 2.0], [1.0, 0.0]), r"steps: the first time \[s\] must be 0"),
    ("steps NaN time", lambda: jaxsim.steps([0.0, NAN], [1.0, 0.0]), r"steps: times \[s\] must be finite"),
    ("steps inf value", lambda: jaxsim.steps([0.0, 1.0], [1.0, INF]), r"steps: values \[rad\] must be finite"),
    ("steps empty", lambda: jaxsim.steps([], []), r"steps: needs at least one segment"),
    ("steps scalar", lambda: jaxsim.steps(0.0, 1.0), r"steps: times \[s\] and values \[rad\] must be sequences"),
    ("steps text", lambda: jaxsim.steps(["a"], [1.0]), r"steps: times \[s\] must be numbers"),
    ("step negative t_step", lambda: jaxsim.step(1.0, t_step=-0.5), r"step: t_step \[s\] must be >= 0"),
    ("step NaN level", lambda: jaxsim.step(NAN), r"step: level \[rad\] must be finite"),
    ("step inf initial", lambda: jaxsim.step(1.0, initial=-INF), r"step: initial \[rad\] must be finite"),
    ("paper t_reverse 0", lambda: jaxsim.paper_reference(1.0, t_reverse=0.0),
     r"paper_reference: t_reverse \[s\] must be > 0"),
    ("paper NaN level", lambda: jaxsim.paper_reference(NAN), r"paper_reference: level \[rad\] must be finite"),
    ("square_wave period 0", lambda: jaxsim.square_wave(period=0.0), r"square_wave: period \[s\] must be > 0"),
    ("square_wave period < 0", lambda: jaxsim.square_wave(period=-2.0), r"square_wave: period \[s\] must be > 0"),
    ("square_wave period inf", lambda: jaxsim.square_wave(period=INF), r"square_wave: period \[s\] must be finite"),
    ("square_wave NaN amplitude", lambda: jaxsim.square_wave(amplitude=NAN),
     r"square_wave: amplitude \[rad\] must be finite"),
    ("sine frequency < 0", lambda: jaxsim.sine(frequency=-0.1), r"sine: frequency \[Hz\] must be >= 0"),
    ("sine NaN phase", lambda: jaxsim.sine(phase=NAN), r"sine: phase \[rad\] must be finite"),
    ("sine inf offset", lambda: jaxsim.sine(offset=INF), r"sine: offset \[rad\] must be finite"),
    ("samples dt 0", lambda: jaxsim.samples(np.zeros(10), 0.0), r"samples: dt \[s\] must be > 0"),
    ("samples dt NaN", lambda: jaxsim.samples(np.zeros(10), NAN), r"samples: dt \[s\] must be finite"),
    ("samples NaN value", lambda: jaxsim.samples([0.0, NAN], 1e-3), r"samples: values \[rad\] must be finite"),
    ("samples empty", lambda: jaxsim.samples([], 1e-3), r"samples: values \[rad\] must be a non-empty sequence"),
]


@pytest.mark.parametrize("call, match", [c[1:] for c in SIGNAL_CASES], ids=[c[0] for c in SIGNAL_CASES])
def test_signal_constructors_refuse_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_signal_constructors_accept_edge_values_and_still_trace():
    """The checks look at concrete values only: the same constructors under jit and vmap
    (traced arguments), and pytrees rebuilt with placeholder leaves, still work."""
    assert float(jaxsim.step(1.0)(0.0)) == 1.0  # t_step = 0 (the default) is a step at 0
    assert float(jaxsim.sine(frequency=0.0, offset=0.3)(5.0)) == 0.3
    assert float(jaxsim.steps([0.0], [0.7])(3.0)) == 0.7
    batched = jaxsim.steps([[0.0, 1.0], [0.0, 2.0]], [[1.0, 0.0], [2.0, 0.0]])  # a batch of two staircases
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda r: r(1.5))(batched)), [0.0, 2.0])

    level = jax.jit(lambda a, tr: jaxsim.paper_reference(a, tr)(0.5))(2.0, 1.0)
    assert float(level) == 2.0
    periods = jnp.asarray([1.0, 4.0])
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda p: jaxsim.square_wave(1.0, p)(0.75))(periods)),
                                  [-1.0, 1.0])
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda f: jaxsim.sine(1.0, f)(0.25))(jnp.asarray([0.0, 1.0]))),
                               [0.0, 1.0], atol=1e-12)
    for ref in (jaxsim.steps([0.0, 1.0], [1.0, 0.0]), jaxsim.square_wave(), jaxsim.sine(),
                jaxsim.samples(np.zeros(4), 0.1)):
        # JAX unflattens with placeholder leaves (here: None) under vmap and jacobian.
        placeholder = jax.tree_util.tree_map(lambda _: None, ref)
        assert type(placeholder) is type(ref)
        grad = jax.grad(lambda r: jnp.sum(jnp.asarray(r(0.05))))(ref)
        assert type(grad) is type(ref)


# --------------------------------------------------------------------------------------
# stepinfo, stepinfo_python_control, segment_stepinfo
# --------------------------------------------------------------------------------------

T = np.linspace(0.0, 5.0, 51)
Y = 1.0 - np.exp(-2.0 * T)

STEPINFO_CASES = [
    ("decreasing t", dict(t=T[::-1]), r"t \[s\] must be strictly increasing, got t\[0\] = 5 then t\[1\] = 4.9"),
    ("repeated t", dict(t=np.concatenate([[0.0], T[:-1]])), r"t \[s\] must be strictly increasing"),
    ("NaN in t", dict(t=np.where(T == 1.0, NAN, T)), r"t \[s\] must be finite"),
    ("reversed rise limits", dict(rise_limits=(0.9, 0.1)), r"rise_limits \(lo, hi\) must satisfy 0 <= lo < hi <= 1"),
    ("equal rise limits", dict(rise_limits=(0.5, 0.5)), r"rise_limits"),
    ("rise limit > 1", dict(rise_limits=(0.1, 1.5)), r"rise_limits"),
    ("rise limit < 0", dict(rise_limits=(-0.1, 0.9)), r"rise_limits"),
    ("rise limit NaN", dict(rise_limits=(NAN, 0.9)), r"rise_limits"),
    ("one rise limit", dict(rise_limits=(0.1,)), r"rise_limits must be a pair"),
    ("negative threshold", dict(settling_threshold=-0.02), r"settling_threshold is a fraction of the step in \(0, 1\)"),
    ("zero threshold", dict(settling_threshold=0.0), r"settling_threshold"),
    ("threshold 1", dict(settling_threshold=1.0), r"settling_threshold"),
    ("NaN threshold", dict(settling_threshold=NAN), r"settling_threshold"),
]


def _call(fn, case):
    kw = dict(case)
    t = kw.pop("t", T)
    if fn is jaxsim.segment_stepinfo:
        return fn(t, Y, np.ones_like(Y), (float(T[0]),), **kw)
    return fn(t, Y, **kw)


@pytest.mark.parametrize("fn", [jaxsim.stepinfo, jaxsim.stepinfo_python_control, jaxsim.segment_stepinfo],
                         ids=["stepinfo", "python_control", "segment"])
@pytest.mark.parametrize("case, match", [c[1:] for c in STEPINFO_CASES], ids=[c[0] for c in STEPINFO_CASES])
def test_step_metrics_refuse_bad_input(fn, case, match):
    name = {jaxsim.stepinfo: "stepinfo", jaxsim.stepinfo_python_control: "stepinfo_python_control",
            jaxsim.segment_stepinfo: "segment_stepinfo"}[fn]
    with pytest.raises(ValueError, match=f"^{name}: {match}"):
        _call(fn, case)


def test_decreasing_t_was_a_negative_rise_time():
    """What the issue saw: reversed data gave a negative RiseTime instead of an error."""
    with pytest.raises(ValueError, match="strictly increasing"):
        jaxsim.stepinfo(T[::-1], Y[::-1])
    assert float(jaxsim.stepinfo(T, Y).rise_time) > 0


def test_stepinfo_refuses_nonfinite_levels_and_bad_segments():
    with pytest.raises(ValueError, match=r"stepinfo: yinit \[units of y\] must be finite"):
        jaxsim.stepinfo(T, Y, yinit=NAN)
    with pytest.raises(ValueError, match=r"stepinfo: yfinal \[units of y\] must be finite"):
        jaxsim.stepinfo(T, Y, yfinal=INF)
    with pytest.raises(ValueError, match=r"segment_stepinfo: segment_starts \[s\] must be finite and strictly"):
        jaxsim.segment_stepinfo(T, Y, np.ones_like(Y), (0.0, 3.0, 2.0))
    with pytest.raises(ValueError, match=r"segment_stepinfo: segment_starts \[s\]"):
        jaxsim.segment_stepinfo(T, Y, np.ones_like(Y), (0.0, NAN))
    # python-control's documented unstable-system case stays allowed: NaN, not an error.
    assert np.isnan(float(jaxsim.stepinfo_python_control(T, Y, yfinal=INF).rise_time))
    # A response with NaN samples is data (a diverged run): NaN metrics, not an error.
    assert np.isnan(float(jaxsim.stepinfo(T, np.full_like(Y, NAN)).settling_time))


def test_step_metrics_still_trace_with_traced_options():
    """Traced thresholds and limits are not checked (their values are not known) and give
    the eager numbers under jit and vmap."""
    eager = jaxsim.stepinfo(T, Y, settling_threshold=0.05, rise_limits=(0.2, 0.8))
    traced = jax.jit(lambda st, lo, hi: jaxsim.stepinfo(T, Y, settling_threshold=st, rise_limits=(lo, hi)))(
        0.05, 0.2, 0.8)
    for k in jaxsim.STEP_FIELDS:
        np.testing.assert_allclose(float(getattr(traced, k)), float(getattr(eager, k)), rtol=1e-12, err_msg=k)
    st = jnp.asarray([0.02, 0.05])
    batched = jax.vmap(lambda s: jaxsim.stepinfo_python_control(T, Y, settling_threshold=s))(st)
    assert float(batched.settling_time[1]) == float(jaxsim.stepinfo_python_control(T, Y, settling_threshold=0.05)
                                                    .settling_time)
    seg = jax.jit(lambda t, y: jaxsim.segment_stepinfo(t, y, jnp.ones_like(y), (0.0,)))(T, Y)
    assert float(seg.rise_time[0]) == pytest.approx(float(jaxsim.stepinfo(T, Y, yfinal=1.0).rise_time), rel=1e-12)


# --------------------------------------------------------------------------------------
# tune, tune_gradient_free: options checked before any tracing
# --------------------------------------------------------------------------------------

TUNE_CASES = [
    ("learning_rate NaN", dict(learning_rate=NAN), r"tune: learning_rate \[theta/step\] must be a finite number"),
    ("learning_rate inf", dict(learning_rate=INF), r"learning_rate .* must be a finite number"),
    ("learning_rate 0", dict(learning_rate=0.0), r"learning_rate \[theta/step\] must be > 0"),
    ("learning_rate < 0", dict(learning_rate=-0.1), r"learning_rate .* must be > 0"),
    ("learning_rate text", dict(learning_rate="fast"), r"learning_rate .* must be a number"),
    ("steps < 0", dict(steps=-1), r"tune: steps must be an int >= 0"),
    ("steps float", dict(steps=2.5), r"steps must be an int"),
    ("divergence_penalty NaN", dict(divergence_penalty=NAN), r"divergence_penalty \[rad\] must be a finite"),
    ("divergence_penalty 0", dict(divergence_penalty=0.0), r"divergence_penalty \[rad\] must be > 0"),
    ("overshoot_weight < 0", dict(overshoot_weight=-1.0), r"overshoot_weight \[-\] must be >= 0"),
    ("effort_weight inf", dict(effort_weight=INF), r"effort_weight \[rad/V\^2\] must be a finite"),
    ("voltage_weight NaN", dict(voltage_weight=NAN), r"voltage_weight .* must be a finite"),
    ("voltage_limit 0", dict(voltage_limit=0.0), r"voltage_limit \[V\] must be > 0"),
    ("cvar_alpha 1", dict(risk="cvar", cvar_alpha=1.0), r"cvar_alpha \[-\] must be in \[0, 1\)"),
    ("cvar_alpha NaN", dict(cvar_alpha=NAN), r"cvar_alpha"),
    ("risk", dict(risk="median"), r"tune: risk must be one of"),
    ("gradient", dict(gradient="sideways"), r"tune: gradient mode must be one of"),
    ("verbose < 0", dict(verbose=-1), r"verbose must be an int >= 0"),
    ("voltage_weight without a limit", dict(voltage_weight=1.0), r"tune: voltage_weight > 0 needs a voltage_limit \[V\]"),
]

GRADIENT_FREE_CASES = [
    ("initial_step NaN", dict(initial_step=NAN), r"tune_gradient_free: initial_step \[theta\] must be a finite"),
    ("initial_step 0", dict(initial_step=0.0), r"initial_step \[theta\] must be > 0"),
    ("max_evals 0", dict(max_evals=0), r"max_evals must be an int >= 1"),
    ("max_evals float", dict(max_evals=10.5), r"max_evals must be an int"),
    ("max_evals bool", dict(max_evals=True), r"max_evals must be an int"),
    ("seed < 0", dict(seed=-1), r"seed must be an int >= 0"),
    ("divergence_penalty inf", dict(divergence_penalty=INF), r"tune_gradient_free: divergence_penalty"),
    ("weights", dict(overshoot_weight=NAN), r"tune_gradient_free: overshoot_weight"),
    ("method", dict(method="annealing"), r"tune_gradient_free: method must be"),
]


@pytest.fixture
def no_simulation(monkeypatch):
    """Make any simulation (hence any tracing) a test failure."""
    def traced(*args, **kwargs):
        raise AssertionError("simulate was reached: the options were not checked first")

    monkeypatch.setattr(_tuning, "simulate", traced)


@pytest.mark.parametrize("kwargs, match", [c[1:] for c in TUNE_CASES], ids=[c[0] for c in TUNE_CASES])
def test_tune_refuses_bad_options_before_tracing(no_simulation, kwargs, match):
    with pytest.raises(ValueError, match=match):
        jaxsim.tune(jaxsim.Params.default(), steps=kwargs.pop("steps", 1), t_final=0.01, dt=1e-3, **kwargs)


@pytest.mark.parametrize("kwargs, match", [c[1:] for c in GRADIENT_FREE_CASES], ids=[c[0] for c in GRADIENT_FREE_CASES])
def test_tune_gradient_free_refuses_bad_options_before_tracing(no_simulation, kwargs, match):
    with pytest.raises(ValueError, match=match):
        jaxsim.tune_gradient_free(jaxsim.Params.default(), max_evals=kwargs.pop("max_evals", 2), t_final=0.01,
                                  dt=1e-3, **kwargs)


def test_tune_accepts_an_optax_schedule(no_simulation):
    """A schedule is a callable learning rate: not a number to check; the run then starts
    (and reaches the simulation)."""
    with pytest.raises(AssertionError, match="simulate was reached"):
        jaxsim.tune(jaxsim.Params.default(), steps=1, learning_rate=lambda k: 0.01, t_final=0.01, dt=1e-3)


# --------------------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------------------

def _jaxsim(*args, **kwargs):
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", "jaxsim.cli", *args], capture_output=True, text=True,
                          cwd=kwargs.get("cwd"), env=env, timeout=120)


_CACHED_PROGRAM = """
import sys, jax
jax.config.update("jax_enable_x64", True)
import jaxsim
used = jaxsim.enable_compilation_cache()
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # cache even this small program
m = jaxsim.evaluate(jaxsim.Params.default(), jaxsim.Gains.default(), metrics=["rmse"], t_final=0.05)
print(used, repr(float(m["rmse"])))
"""


@pytest.mark.slow
def test_compiled_programs_cache_between_processes(tmp_path, monkeypatch):
    """JAXSIM_CACHE_DIR=<folder>: a first process writes its compiled programs there, a
    second identical one reads them and gets the same numbers; =off turns it off (nothing
    created, not even under XDG_CACHE_HOME); the command line switches it on before its
    command runs."""
    cache = tmp_path / "cache"

    def run():
        env = dict(os.environ, JAX_PLATFORMS="cpu", JAXSIM_CACHE_DIR=str(cache))
        proc = subprocess.run([sys.executable, "-c", _CACHED_PROGRAM], capture_output=True, text=True, env=env,
                              timeout=120)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout.split()

    first = run()
    assert first[0] == str(cache)
    written = sorted(p.name for p in cache.iterdir())
    assert written, "nothing cached"
    assert run() == first  # the same numbers from the loaded programs
    assert sorted(p.name for p in cache.iterdir()) == written  # read, not compiled again
    xdg = tmp_path / "xdg"
    monkeypatch.setenv("XDG_CACHE_HOME", str(xdg))
    monkeypatch.setenv("JAXSIM_CACHE_DIR", "off")
    assert jaxsim.enable_compilation_cache() is None and not xdg.exists()
    monkeypatch.delenv("JAXSIM_CACHE_DIR")
    assert jaxsim._cache.default_cache_dir() == str(xdg / "jaxsim" / "xla")
    # The command line calls it before the command (here one that stops on its options).
    calls = []
    monkeypatch.setattr(jaxsim._cache, "enable_compilation_cache", lambda: calls.append(1))
    assert cli.main(["simulate", "--dt", "-1"]) == 2 and calls == [1]


def _cli_cases(tmp):
    a_file = tmp / "a_file"
    a_file.write_text("not a folder\n")
    bad_toml = tmp / "bad.toml"
    bad_toml.write_text("name = 'x'\n[reference\nkind = 'paper'\n")
    read_only = tmp / "read_only"
    read_only.mkdir()
    read_only.chmod(0o555)
    out = str(tmp / "out")
    cases = [
        # (id, args, exit status, stderr must contain)
        ("simulate --dt -1", ["simulate", "--dt", "-1", "--out", out], 2, "--dt must be > 0 [s], got -1.0"),
        ("simulate --dt abc", ["simulate", "--dt", "abc"], 2, "argument --dt: invalid float value: 'abc'"),
        ("simulate --dt nan", ["simulate", "--dt", "nan"], 2, "--dt must be a finite number [s]"),
        ("simulate --t-final not whole", ["simulate", "--t-final", "1", "--dt", "0.3"], 2, "whole number of steps"),
        ("simulate --t-final 0", ["simulate", "--t-final", "0"], 2, "--t-final must be > 0 [s]"),
        ("simulate --backlash < 0", ["simulate", "--backlash=-1e-4"], 2, "--backlash must be >= 0 [m]"),
        # A negative number in exponent notation after a space (argparse read it as an option).
        ("simulate --backlash -1e-3", ["simulate", "--backlash", "-1e-3"], 2, "--backlash must be >= 0 [m], got -0.001"),
        ("simulate unknown option", ["simulate", "--nope"], 2, "unrecognized arguments: --nope"),
        ("unknown command", ["simulat"], 2, "invalid choice: 'simulat'"),
        ("tune --steps -3", ["tune", "--steps", "-3"], 2, "--steps must be an integer >= 0, got -3"),
        ("tune --lr nan", ["tune", "--lr", "nan"], 2, "--lr must be a finite number"),
        ("tune --lr 0", ["tune", "--lr", "0"], 2, "--lr must be > 0"),
        ("tune --plants 0", ["tune", "--plants", "0"], 2, "--plants must be an integer >= 1"),
        ("tune --backlash HI < LO", ["tune", "--backlash", "4e-4", "2.5e-5"], 2, "--backlash needs LO <= HI [m]"),
        ("tune --backlash 0", ["tune", "--backlash", "0", "1e-4"], 2, "--backlash LO must be > 0 [m]"),
        ("tune --alpha 1", ["tune", "--alpha", "1"], 2, "--alpha is a CVaR confidence level in [0, 1)"),
        ("tune --mask", ["tune", "--mask", "kq0"], 2, "--mask 'kq0': gain mask: unknown entry"),
        ("tune --steps 1.5", ["tune", "--steps", "1.5"], 2, "argument --steps: invalid int value"),
        ("--out is a file", ["simulate", "--out", str(a_file)], 1, "it is a file, not a folder"),
        ("--out below a file", ["tune", "--out", str(a_file / "sub")], 1, "Not a directory"),
        ("sweep file not found", ["sweep", str(tmp / "missing.toml"), "--out", out], 1, "No such file or directory"),
        ("sweep bad TOML", ["sweep", str(bad_toml), "--out", out], 1, "jaxsim sweep: error:"),
    ]
    if os.geteuid() != 0:  # root writes anywhere: the permission case needs a normal user
        cases.append(("--out read-only", ["simulate", "--out", str(read_only / "out")], 1, "Permission denied"))
    return cases


# The cases named in the issue run as real processes (each pays the jax import, ~2 s);
# the rest call cli.main in this process, which is the same code path bar the interpreter.
IN_SUBPROCESS = {"simulate --dt -1", "simulate --dt abc", "tune --steps -3", "--out below a file",
                 "--out read-only", "sweep file not found", "sweep bad TOML", "unknown command"}


@pytest.fixture(scope="module")
def cli_results(tmp_path_factory):
    """Every CLI case: (case, exit status, stderr)."""
    tmp = tmp_path_factory.mktemp("cli")
    cases = _cli_cases(tmp)
    procs = [c for c in cases if c[0] in IN_SUBPROCESS]
    with ThreadPoolExecutor(max_workers=2) as pool:
        done = dict(zip([c[0] for c in procs], pool.map(lambda c: _jaxsim(*c[1]), procs)))
    results = {name: (c, done[name].returncode, done[name].stderr) for c in procs for name in [c[0]]}
    for c in cases:
        if c[0] not in IN_SUBPROCESS:
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                status = cli.main(list(c[1]))
            results[c[0]] = (c, status, err.getvalue())
    return results


@pytest.mark.slow
def test_cli_user_errors_are_one_line(cli_results):
    """Exit 2 for usage errors, 1 for the rest; stderr is exactly `jaxsim <command>:
    error: <message>`, one line, no traceback."""
    failures = []
    for name, ((_, args, status, needle), got, stderr) in cli_results.items():
        lines = stderr.splitlines()
        command = args[0] if args[0] in cli.COMMANDS else None
        prefix = f"jaxsim {command}: error: " if command else "jaxsim: error: "
        ok = (got == status and len(lines) == 1 and "Traceback" not in stderr
              and lines[0].startswith(prefix) and needle in lines[0])
        if not ok:
            failures.append(f"{name}: exit {got} (want {status}), stderr {stderr!r}")
    assert not failures, "\n".join(failures)
    assert IN_SUBPROCESS - {"--out read-only"} <= set(cli_results)


def test_cli_debug_shows_the_traceback():
    res = _jaxsim("--debug", "simulate", "--dt", "-1")
    assert res.returncode != 0
    assert "Traceback" in res.stderr and "UsageError: --dt must be > 0 [s]" in res.stderr
    with pytest.raises(cli.UsageError, match=r"--dt must be > 0 \[s\]"):
        cli.main(["simulate", "--dt", "-1", "--debug"])


def test_cli_ctrl_c_is_one_line_and_exit_130(tmp_path):
    """A real SIGINT while `jaxsim simulate` compiles: one line, status 130."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([*CLI_WITH_SIGINT, "simulate", "--no-plot", "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        first = proc.stdout.readline()  # printed just before the first compile
        assert first.startswith("jaxsim simulate:")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    assert err.splitlines() == ["jaxsim simulate: interrupted"]


def _fake_command(monkeypatch, run, **hooks):
    module = types.ModuleType("jaxsim_fake_command")
    module.add_arguments = lambda parser: parser.add_argument("--out", default="x")
    module.run = run
    for k, v in hooks.items():
        setattr(module, k, v)
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(cli.COMMANDS, "fake", (module.__name__, "a test command"))


def test_cli_interrupt_hooks(monkeypatch, capsys):
    """The hooks a command (the sweep) uses to say what an interrupt kept."""
    def plain(args):
        raise KeyboardInterrupt

    def with_message(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise cli.Interrupted("3/10 chunks kept; rerun the same command to resume") from None

    _fake_command(monkeypatch, plain)
    assert cli.main(["fake"]) == 130
    assert capsys.readouterr().err == "jaxsim fake: interrupted\n"
    _fake_command(monkeypatch, with_message)
    assert cli.main(["fake"]) == 130
    assert capsys.readouterr().err == "jaxsim fake: interrupted: 3/10 chunks kept; rerun the same command to resume\n"
    _fake_command(monkeypatch, plain, interrupt_message=lambda args: f"state kept in {args.out}")
    assert cli.main(["fake", "--out", "here"]) == 130
    assert capsys.readouterr().err == "jaxsim fake: interrupted: state kept in here\n"
    with pytest.raises(KeyboardInterrupt):
        cli.main(["fake", "--debug"])


def test_cli_error_classes(monkeypatch, capsys):
    """ValueError and OSError are user errors (exit 1, one line); a bug keeps its traceback."""
    def value_error(args):
        raise ValueError("a bad value\nover two lines")

    def os_error(args):
        raise PermissionError(13, "Permission denied", "out/metrics.json")

    def bug(args):
        raise ZeroDivisionError("a bug")

    _fake_command(monkeypatch, value_error)
    assert cli.main(["fake"]) == 1
    assert capsys.readouterr().err == "jaxsim fake: error: a bad value over two lines\n"
    _fake_command(monkeypatch, os_error)
    assert cli.main(["fake"]) == 1
    assert capsys.readouterr().err == "jaxsim fake: error: Permission denied: 'out/metrics.json'\n"
    _fake_command(monkeypatch, bug)
    with pytest.raises(ZeroDivisionError):
        cli.main(["fake"])


def test_reliability_doc_names_existing_tests():
    """docs/reliability.md cites tests by name: each one exists."""
    import re

    text = (ROOT / "docs" / "reliability.md").read_text()
    cited = set(re.findall(r"`(tests/test_\w+\.py)::(\w+)", text))
    assert cited
    for path, name in cited:
        assert re.search(rf"^def {name}\(", (ROOT / path).read_text(), re.M), f"{path}::{name} not found"


def test_a_ctrl_c_swallowed_by_a_finaliser_still_interrupts():
    """A SIGINT whose KeyboardInterrupt lands in a gc callback or a __del__ is only printed
    by Python ("Exception ignored ..."), and the run goes on; under keep_interrupts (the CLI
    and run_sweep) it is raised again in the main thread."""
    from jaxsim._interrupts import keep_interrupts

    class Finaliser:
        def __del__(self):
            raise KeyboardInterrupt  # what a Ctrl-C arriving inside a finaliser looks like

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with keep_interrupts():
                obj = Finaliser()
                del obj
                for _ in range(200):  # the interrupt surfaces at the next bytecode boundary
                    time.sleep(0.001)
        # Without the guard the same interrupt is lost (the control case).
        seen = []
        hook, sys.unraisablehook = sys.unraisablehook, lambda u: seen.append(u.exc_type)
        try:
            obj = Finaliser()
            del obj
            time.sleep(0.01)
        finally:
            sys.unraisablehook = hook
        assert seen == [KeyboardInterrupt]
    finally:
        signal.signal(signal.SIGINT, previous)
