"""Sweep reliability: what a hostile user tried, and what happens now.

Every case here once gave silent wrong numbers, lost data or a traceback: an invalid
base value run anyway, ``relative = "false"`` read as true, a resume across a package
change, ``--out`` over a user's files, two sweeps writing one directory, a chunk that
no longer verifies, ``--max-chunks -1`` ignored. docs/reliability.md ("Sweeps") lists
them with the test that proves each.

One tiny scenario (0.2 s step response, one controller, 32 samples: two chunks of 16)
serves every test that computes, so this process compiles one chunk function.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import io
import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import CLI_WITH_SIGINT

import jaxsim
from jaxsim import _params, _sweep_run, _sweep_spec, _sweep_store, cli
from jaxsim import sweep as sw

ROOT = Path(__file__).resolve().parents[1]

SPEC = sw.Sweep(dimensions=(sw.random("m", sw.uniform(0.8, 1.2), relative=True),), n=32, seed=5, t_final=0.2,
                reference={"kind": "step"}, name="rel")
TOML = """\
name = "rel"
n = 32
seed = 5
[simulation]
t_final = 0.2
[reference]
kind = "step"
[[random]]
field = "m"
dist = "uniform"
low = 0.8
high = 1.2
relative = true
"""
"""The TOML form of SPEC."""


def _assert_same(r1: sw.SweepResult, r2: sw.SweepResult) -> None:
    assert r1.names == r2.names
    for k in r1.names:
        a, b = r1[k], r2[k]
        assert a.dtype == b.dtype and a.shape == b.shape, k
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), k


def _write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


def _cli(*args: str) -> tuple[int, str, str]:
    """``jaxsim ARGS`` in this process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = cli.main(list(args))
    return status, out.getvalue(), err.getvalue()


def _one_error_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("jaxsim sweep: error: "), err
    return lines[0]


@pytest.fixture
def no_compute(monkeypatch):
    """Any chunk compute fails the test: the checks must come first."""
    def refuse(*args, **kwargs):
        raise AssertionError("compute started")

    monkeypatch.setattr(_sweep_run, "_compiled", refuse)


@pytest.fixture(scope="module")
def plain(tmp_path_factory) -> sw.SweepResult:
    out = tmp_path_factory.mktemp("plain") / "plain"
    return sw.run_sweep(SPEC, str(out), chunk_size=16, progress=False)


def test_toml_form_is_the_same_sweep(tmp_path):
    assert sw.load_toml(_write(tmp_path / "s.toml", TOML)).fingerprint() == SPEC.fingerprint()


# --------------------------------------------------------------------------------------
# 1. Silent wrong numbers
# --------------------------------------------------------------------------------------

GRID_KP0 = '[[grid]]\nfield = "kp0"\nvalues = [20.0, 25.8666941]\n'
GRID_B = '[[grid]]\nfield = "B"\nvalues = [0.0, 1e-4]\n'
INVALID_BASE = [
    ("[base]\nm = -0.09\n" + GRID_KP0, "[base] m must be > 0 [kg], got -0.09"),
    ("[base]\nR_d = nan\n" + GRID_KP0, "[base] R_d is NaN [ohm]"),
    ("[gains]\nkp = [nan, 5790.66511, 25.8666941]\n" + GRID_B, "[gains] kp (mode 0) is NaN [V/rad]"),
    ("[gains]\nN = 0.0\n" + GRID_B, "[gains] N must be > 0 [rad/s], got 0.0"),
    ("[base]\nV_max_d = -24.0\n" + GRID_KP0, "[base] V_max_d must be > 0 [V]"),
]


@pytest.mark.parametrize("body,message", INVALID_BASE, ids=[m for _, m in INVALID_BASE])
def test_invalid_base_is_refused_whatever_is_swept(body, message, tmp_path, no_compute):
    """Only gains (or B) are swept, so the base was never checked: these ran, printing an
    RMSE or 100 % diverged. Now: exit 1, one line naming the file and the key, nothing
    computed, nothing written."""
    config = _write(tmp_path / "bad.toml", 'name = "bad"\n[simulation]\nt_final = 0.2\n' + body)
    out = tmp_path / "out"
    status, _, err = _cli("sweep", config, "--out", str(out), "--no-progress")
    line = _one_error_line(err)
    assert status == 1 and f"{config}: {message}" in line, line
    assert not out.exists()


def test_every_sample_row_is_checked(tmp_path, no_compute):
    """A uniform over [-1e308, 1e308] passes the range checks but draws inf gains (the
    span overflows): a row-level check names the sample; a base check covers the API."""
    spec = sw.Sweep(dimensions=(sw.random("kp0", sw.uniform(-1e308, 1e308)),), n=16, t_final=0.2)
    with pytest.raises(ValueError, match=r"sample 0 \(switched, grid point 0, draw 0; 16 bad row\(s\) in all\): "
                                         r"kp0 must be finite \[V/rad\], got inf \(set by dimension 0"):
        sw.run_sweep(spec, str(tmp_path / "out"), progress=False)
    bad_base = sw.Sweep(dimensions=(sw.grid("kp0", [20.0]),), base={"m": -0.09}, t_final=0.2)
    with pytest.raises(ValueError, match=r"\[base\] m must be > 0 \[kg\], got -0.09"):
        sw.run_sweep(bad_base, str(tmp_path / "out"), progress=False)
    assert not (tmp_path / "out").exists()


STRICT = [
    # (replace this, with this, the message must hold)
    ("relative = true", 'relative = "false"',
     "[[random]] #1 relative must be true or false, got the string 'false'"),
    ("t_final = 0.2", 't_final = "one"', "[simulation] t_final must be a number, got the string 'one'"),
    ("n = 32", "n = 32.0", "top-level n must be an integer, got the float 32.0"),
    ("seed = 5", 'seed = "5"', "top-level seed must be an integer, got the string '5'"),
    ("t_final = 0.2", "t_final = 0.2\nmetrics_every = 2.0",
     "[simulation] metrics_every must be an integer, got the float 2.0"),
    ("low = 0.8", "low = true", "[[random]] #1 low must be a number, got the boolean true"),
    ('name = "rel"', 'name = "rel"\ncontrollers = "switched"',
     "top-level controllers must be a non-empty list of strings, got the string 'switched'"),
    ('kind = "step"', 'kind = "step"\nt_step = "0.1"',
     "[reference] t_step must be a number or a list of numbers, got the string '0.1'"),
    ("[simulation]\nt_final = 0.2\n", "simulation = 3\n", "[simulation] must be a table, got the integer 3"),
    ("[simulation]\n", "[base]\nm = \"0.09\"\n[simulation]\n",
     "[base] m must be a number [kg], got the string '0.09'"),
    ("[simulation]\n", "[gains]\nkp = 25.0\n[simulation]\n",
     "[gains] kp must be 3 numbers [V/rad] (modes 0, 1, 2), got the float 25.0"),
    ('[[random]]\nfield = "m"', '[[grid]]\nfield = "B"\nvalues = ["1e-4"]\n[[random]]\nfield = "m"',
     "[[grid]] #1 values[0] must be a number, got the string '1e-4'"),
    ('[[random]]\nfield = "m"', '[[grid]]\nfield = "B"\nlinspace = [0.0, 1e-3, 3.0]\n[[random]]\nfield = "m"',
     "[[grid]] #1 linspace must be [start, stop, count] (two numbers and an integer count >= 1)"),
    ("t_final = 0.2", "t_finall = 0.2", "[simulation]: unknown key(s) ['t_finall'] (did you mean 't_final'?)"),
    ('kind = "step"', 'kind = "step"\nt_stepp = 0.1', "[reference] unknown key 't_stepp' for kind 'step' "
                                                       "(did you mean 't_step'?)"),
]


@pytest.mark.parametrize("old,new,message", STRICT, ids=[m[:50] for _, _, m in STRICT])
def test_toml_types_are_strict(old, new, message, tmp_path):
    """`relative = "false"` was read as true (the string is truthy), a string number gave
    "could not convert string to float: 'one'" naming nothing, 32.0 passed for a count.
    Now each is refused, naming the file, the table and the key."""
    assert old in TOML
    config = _write(tmp_path / "typed.toml", TOML.replace(old, new, 1))
    with pytest.raises(ValueError) as info:
        sw.load_toml(config)
    assert str(info.value).startswith(f"{config}: ") and message in str(info.value), str(info.value)


def test_python_api_types_are_strict():
    with pytest.raises(ValueError, match="relative must be true or false, got the string 'false'"):
        sw.random("m", sw.uniform(0.8, 1.2), relative="false")
    with pytest.raises(ValueError, match="shared must be true or false, got the integer 1"):
        sw.random(["K1d", "K2d"], sw.uniform(0.8, 1.2), shared=1)
    with pytest.raises(ValueError, match="values must be numbers, got the list \\['1e-4'\\]"):
        sw.grid("B", ["1e-4"])
    for changes, message in [(dict(n=True), "n must be an integer >= 1, got the boolean true"),
                             (dict(seed=-1), "seed must be an integer >= 0"),
                             (dict(t_final="1"), r"\[simulation\] t_final must be a number"),
                             (dict(base={"m": "0.09"}), r"\[base\] m must be a number \[kg\]"),
                             (dict(controllers="switched"), "controllers must be a list")]:
        spec = dataclasses.replace(SPEC, **changes)
        with pytest.raises(ValueError, match=message):
            sw.sample_table(spec)


def _refuse_compute(*args, **kwargs):
    raise AssertionError("compute started")


@pytest.mark.slow
def test_resume_refuses_changed_inputs_and_says_what_changed(plain, tmp_path, monkeypatch):
    """A resume across a package change mixed two models in one result. The fingerprint
    now covers the resolved parameters, gains, reference, options, trajectories_every
    and the versions; a change is refused with what changed, and the directory still
    completes under the original inputs."""
    out = str(tmp_path / "d")
    assert sw.run_sweep(SPEC, out, chunk_size=16, max_chunks=1, progress=False) is None
    old_version = jaxsim.__version__
    edited = tuple((n, "0" * 12 if n == "_plant.py" else d) for n, d in _sweep_spec.source_digests())
    refused = [
        (dataclasses.replace(SPEC, base={"m": 0.1}), None, {}, "base m: 0.09 -> 0.1"),
        (dataclasses.replace(SPEC, dt=5e-4), None, {}, "simulation dt: 0.001 -> 0.0005"),
        (dataclasses.replace(SPEC, reference={"kind": "step", "level": 0.5}), None, {}, "reference level: 1.0 -> 0.5"),
        (SPEC, 10, {}, "trajectories_every: none -> 10"),
        # The package changed: a new version, or the same version with another preset.
        (SPEC, None, {(jaxsim, "__version__"): "0.2.0"}, f"package version {old_version} -> 0.2.0"),
        (SPEC, None, {(_params, "_PARAM_TABLE"): tuple((r[0], r[1], r[2], 0.1 if r[0] == "m" else r[3], r[4])
                                                       for r in _params._PARAM_TABLE)}, "base m: 0.09 -> 0.1"),
        # The same version, the model's code edited (an editable install): the file is named.
        (SPEC, None, {(_sweep_spec, "source_digests"): lambda: edited}, "source _plant.py: "),
    ]
    for spec, every, patches, change in refused:
        with monkeypatch.context() as m:
            m.setattr(_sweep_run, "_compiled", _refuse_compute)
            for (module, name), value in patches.items():
                m.setattr(module, name, value)
            with pytest.raises(ValueError, match="holds a different sweep") as info:
                sw.run_sweep(spec, out, progress=False, trajectories_every=every)
        assert change in str(info.value), str(info.value)
    # An explicit default is the same resolved reference: the same sweep.
    same = dataclasses.replace(SPEC, reference={"kind": "step", "t_step": 0.0})
    assert same.fingerprint() == SPEC.fingerprint()
    assert sw.sweep_status(out)["done"] == 1  # nothing refused touched the chunks
    _assert_same(plain, sw.run_sweep(same, out, progress=False))


# --------------------------------------------------------------------------------------
# 2. Lost data
# --------------------------------------------------------------------------------------


def test_foreign_directories_are_refused_untouched(tmp_path, no_compute):
    """`--out` into a user's folder overwrote its results.csv. A directory is jaxsim's only
    if it holds jaxsim's sweep.json; any other non-empty one is refused, untouched."""
    config = _write(tmp_path / "s.toml", TOML)
    user = tmp_path / "user"
    user.mkdir()
    (user / "results.csv").write_text("my data\n")
    other = tmp_path / "other"
    other.mkdir()
    (other / "sweep.json").write_text('{"hello": 1}')
    for d, message in [(user, "is not empty (results.csv) and is not a jaxsim sweep directory"),
                       (other, "holds a sweep.json that jaxsim did not write")]:
        before = sorted(os.listdir(d))
        status, _, err = _cli("sweep", config, "--out", str(d), "--no-progress")
        assert status == 1 and message in _one_error_line(err), err
        assert sorted(os.listdir(d)) == before  # no lock file, no sweep.json, nothing
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            sw.run_sweep(SPEC, str(d), progress=False)
        assert sorted(os.listdir(d)) == before
    assert (user / "results.csv").read_text() == "my data\n"


def test_unwritable_out_is_one_line(tmp_path, no_compute):
    config = _write(tmp_path / "s.toml", TOML)
    a_file = tmp_path / "file"
    a_file.write_text("x")
    cases = [(a_file, "it is a file, not a folder"), (a_file / "sub", "Not a directory")]
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        cases.append((ro / "out", "Permission denied"))
    for out, message in cases:
        status, _, err = _cli("sweep", config, "--out", str(out), "--no-progress")
        assert status == 1 and message in _one_error_line(err), err


def test_an_empty_directory_is_accepted(plain, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    _assert_same(plain, sw.run_sweep(SPEC, str(empty), chunk_size=16, progress=False))
    assert sorted(os.listdir(empty)) == ["chunks", "results.csv", "results.npz", "sweep.json", "sweep.lock"]


def test_two_sweeps_started_together_one_is_refused(tmp_path, monkeypatch):
    """Two different sweeps started at the same moment on one new directory were both
    accepted (one overwrote the other; both reported success). A slow metadata write
    widens the window between "no sweep.json yet" and writing it: now the directory is
    created and its sweep.json written under the lock, so exactly one run is accepted."""
    write_metadata = _sweep_store.metadata

    def slow_metadata(*args, **kwargs):
        time.sleep(0.3)
        return write_metadata(*args, **kwargs)

    monkeypatch.setattr(_sweep_store, "metadata", slow_metadata)
    specs = [SPEC, dataclasses.replace(SPEC, seed=6)]
    for attempt in range(2):
        out = str(tmp_path / f"race{attempt}")
        barrier = threading.Barrier(2)
        outcome: dict[int, object] = {}

        def start(k):
            barrier.wait()
            try:
                outcome[k] = sw.run_sweep(specs[k], out, chunk_size=16, progress=False)
            except Exception as err:  # noqa: BLE001 - the refusal is what is tested
                outcome[k] = err

        threads = [threading.Thread(target=start, args=(k,)) for k in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        won = [k for k in range(2) if isinstance(outcome[k], sw.SweepResult)]
        assert len(won) == 1, outcome
        lost = outcome[1 - won[0]]
        assert isinstance(lost, ValueError) and ("in use by another jaxsim sweep" in str(lost)
                                                 or "holds a different sweep" in str(lost)), lost
        meta = json.loads((Path(out) / "sweep.json").read_text())
        assert meta["fingerprint"] == specs[won[0]].fingerprint()
        np.testing.assert_array_equal(sw.load_results(out)["m"], sw.sample_table(specs[won[0]])["m"])


def _rewrite_chunk(path: Path, change) -> None:
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    change(data)
    with open(path, "wb") as fh:
        np.savez(fh, **data)


def test_bad_chunks_are_recomputed_with_a_notice(plain, tmp_path, capfd):
    """A chunk that does not verify, or belongs to another sweep, was used as it was. Now
    each is recomputed with a notice on stderr, and the result is the plain run's."""
    out = tmp_path / "d"
    sw.run_sweep(SPEC, str(out), chunk_size=16, progress=False)
    other = tmp_path / "other"
    sw.run_sweep(dataclasses.replace(SPEC, seed=6), str(other), chunk_size=16, progress=False)
    chunks = out / "chunks"

    def bump(data):
        data["rmse"] = data["rmse"] + 1.0  # a changed number; the stored checksum stays

    rounds = [
        {0: ("tamper", "does not verify (SHA-256 checksum mismatch"),
         1: ("foreign", "belongs to another sweep")},
        {0: ("junk", "is unreadable"), 1: ("unsigned", "carries no fingerprint or checksum")},
    ]
    for damage in rounds:
        for j, (how, _) in damage.items():
            path = chunks / f"chunk_{j:06d}.npz"
            if how == "tamper":
                _rewrite_chunk(path, bump)
            elif how == "foreign":
                path.write_bytes((other / "chunks" / path.name).read_bytes())
            elif how == "junk":
                path.write_bytes(b"not a zip file")
            else:  # the arrays as an older jaxsim wrote them: no fingerprint, no checksum
                _rewrite_chunk(path, lambda d: [d.pop(k) for k in ("_fingerprint", "_sha256")])
        capfd.readouterr()
        seen = []
        got = sw.run_sweep(SPEC, str(out), progress=False, on_chunk=lambda j, a: seen.append(j))
        err = capfd.readouterr().err
        assert seen == [0, 1], err
        for j, (_, why) in damage.items():
            assert f"jaxsim sweep: notice: {chunks / f'chunk_{j:06d}.npz'} {why}" in err and "recomputing it" in err, err
        _assert_same(plain, got)
        assert sw.load_results(str(out))["rmse"].tolist() == plain["rmse"].tolist()


def test_merge_refuses_foreign_running_or_damaged_shards(plain, tmp_path, capfd):
    shards = [tmp_path / f"s{i}" for i in range(2)]
    for i, d in enumerate(shards):
        assert sw.run_sweep(SPEC, str(d), chunk_size=16, shard=f"{i}/2", progress=False) is None
    foreign = tmp_path / "foreign"
    sw.run_sweep(dataclasses.replace(SPEC, seed=6), str(foreign), chunk_size=16, shard="1/2", progress=False)
    merged = tmp_path / "merged"
    with pytest.raises(ValueError, match="holds a different sweep.*seed: 6 -> 5"):
        sw.merge_shards(SPEC, str(merged), [shards[0], foreign])
    # Trajectories the shards did not store (a t of 21 samples beside no x) are refused too.
    with pytest.raises(ValueError, match="trajectories_every: none -> 20"):
        sw.merge_shards(SPEC, str(merged), shards, trajectories_every=20)
    # A shard still running (its lock held) is not merged half-done.
    fd = os.open(shards[1] / "sweep.lock", os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ValueError, match="is still being written by a running sweep"):
            sw.merge_shards(SPEC, str(merged), shards)
    finally:
        os.close(fd)
    assert not merged.exists()
    # A damaged chunk in a shard is never merged, never silently dropped.
    _rewrite_chunk(shards[1] / "chunks" / "chunk_000001.npz", lambda d: d.update(rmse=d["rmse"] * 2))
    capfd.readouterr()
    with pytest.raises(ValueError, match="cannot merge: 1 of 2 chunks missing"):
        sw.merge_shards(SPEC, str(merged), shards)
    assert "chunk_000001.npz does not verify" in capfd.readouterr().err
    # Rerunning that shard recomputes the chunk; then the merge is the plain run.
    assert sw.run_sweep(SPEC, str(shards[1]), shard="1/2", progress=False) is None
    _assert_same(plain, sw.merge_shards(SPEC, str(merged), shards))


# --------------------------------------------------------------------------------------
# 3. Errors, options, Ctrl-C
# --------------------------------------------------------------------------------------


def test_cli_definition_errors_are_one_line(tmp_path, no_compute):
    good = _write(tmp_path / "good.toml", TOML)
    out = str(tmp_path / "out")
    cases = [
        (str(tmp_path / "missing.toml"), f"No such file or directory: '{tmp_path / 'missing.toml'}'"),
        (str(tmp_path), "Is a directory"),
        (_write(tmp_path / "syntax.toml", "n = = 3\n"), f"{tmp_path / 'syntax.toml'}: invalid TOML:"),
        (_write(tmp_path / "unknown.toml", "grids = []\n" + TOML),
         f"{tmp_path / 'unknown.toml'}: top-level: unknown key(s) ['grids'] (did you mean 'grid'?)"),
        (_write(tmp_path / "typed.toml", TOML.replace("relative = true", 'relative = "false"')),
         f"{tmp_path / 'typed.toml'}: [[random]] #1 relative must be true or false"),
        (_write(tmp_path / "field.toml", TOML.replace('field = "m"', 'field = "mass"')),
         f"{tmp_path / 'field.toml'}: [[random]] #1: unknown sweep field 'mass'"),
    ]
    for config, message in cases:
        status, _, err = _cli("sweep", config, "--out", out, "--no-progress")
        assert status == 1 and message in _one_error_line(err), (config, err)
    assert not os.path.exists(out)
    assert _cli("sweep", good, "--out", out, "--dry-run")[0] == 0 and not os.path.exists(out)


OPTIONS = [
    (["--max-chunks", "-1"], "--max-chunks must be an integer >= 1, got -1"),
    (["--max-chunks", "0"], "--max-chunks must be an integer >= 1, got 0"),
    (["--chunk-size", "10"], "--chunk-size must be a positive multiple of 16, got 10"),
    (["--chunk-size", "0"], "--chunk-size must be a positive multiple of 16, got 0"),
    (["--memory-budget-mb", "0"], "--memory-budget-mb must be > 0 [MiB], got 0.0"),
    (["--memory-budget-mb", "nan"], "--memory-budget-mb must be a finite number [MiB]"),
    (["--cpu-devices", "0"], "--cpu-devices must be an integer >= 1, got 0"),
    (["--shard", "3/2"], "--shard: shard index must satisfy 0 <= I < N, got 3/2"),
    (["--shard", "1/0"], "--shard: shard index must satisfy 0 <= I < N, got 1/0"),
    (["--shard", "one/two"], "--shard: shard must look like I/N"),
    (["--shard=-1/2"], "--shard: shard must look like I/N"),
    (["--trajectories-every", "0"], "--trajectories-every must be an integer >= 1, got 0"),
    (["--trajectories-every", "7"], "--trajectories-every must be a multiple of metrics_every (1) dividing the 200 "
                                    "steps, got 7"),
    (["--dask", "0"], "--dask must be an integer >= 1, got 0"),
    (["--dask", "2", "--max-chunks", "1"], "--max-chunks applies to a local run, not to --dask/--scheduler"),
    (["--merge", "a", "--shard", "0/2"], "--merge and --shard cannot be combined"),
    (["--max-chunks", "x"], "argument --max-chunks: invalid int value: 'x'"),
]


@pytest.mark.parametrize("options,message", OPTIONS, ids=[" ".join(o) for o, _ in OPTIONS])
def test_cli_options_are_checked_before_compute(options, message, tmp_path, no_compute):
    """`--max-chunks -1` silently did nothing; `--cpu-devices 0` was ignored. Each bad
    value is now a usage error (exit 2, one line) before anything is computed or written."""
    config = _write(tmp_path / "s.toml", TOML)
    out = tmp_path / "out"
    status, _, err = _cli("sweep", config, "--out", str(out), "--no-progress", *options)
    assert status == 2 and message in _one_error_line(err), err
    assert not out.exists()


def test_run_options_are_checked_before_compute(tmp_path, no_compute):
    out = str(tmp_path / "out")
    bad = [dict(max_chunks=-1), dict(max_chunks=0), dict(max_chunks=1.5), dict(max_chunks=True),
           dict(chunk_size=10), dict(chunk_size=True), dict(memory_budget=0), dict(memory_budget=float("nan")),
           dict(shard="3/2"), dict(shard=(0.5, 2)), dict(shard="1/2/3"), dict(trajectories_every=7),
           dict(trajectories_every=True)]
    for kwargs in bad:
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            sw.run_sweep(SPEC, out, progress=False, **kwargs)
    with pytest.raises(ValueError, match="n_shards must be an integer >= 1"):
        sw.run_dask(SPEC, out, n_shards=0)
    assert not os.path.exists(out)


def test_ctrl_c_keeps_whole_chunks_and_releases_the_lock(plain, tmp_path, monkeypatch):
    """Ctrl-C in `jaxsim sweep`: one line saying what was kept, exit 130, the lock released
    (this process could not take it again otherwise), and the rerun completes."""
    config = _write(tmp_path / "s.toml", TOML)
    out = tmp_path / "d"
    compute = _sweep_run.compute_chunk
    calls = []

    def interrupted_second_chunk(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return compute(*args, **kwargs)

    monkeypatch.setattr(_sweep_run, "compute_chunk", interrupted_second_chunk)
    status, _, err = _cli("sweep", config, "--out", str(out), "--chunk-size", "16", "--no-progress")
    assert status == 130
    assert err == "jaxsim sweep: interrupted: 1/2 chunks kept; rerun the same command to resume\n"
    assert sorted(os.listdir(out / "chunks")) == ["chunk_000000.npz"]  # whole chunks only, no temporary file
    fd = os.open(out / "sweep.lock", os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises if the run still held it
    finally:
        os.close(fd)
    status, text, _ = _cli("sweep", config, "--out", str(out), "--no-progress")
    assert status == 0 and "32 samples" in text
    _assert_same(plain, sw.load_results(str(out)))


@pytest.mark.slow
def test_lock_between_processes_and_a_real_sigint(tmp_path, monkeypatch):
    """A second run on a directory another process is computing is refused at once (not
    queued, not accepted); a real SIGINT then stops the first with exit 130 and one line
    whose count matches the chunk files left; the resumed directory equals a plain run."""
    config = _write(tmp_path / "big.toml", TOML.replace("n = 32", "n = 256"))  # 16 chunks of 16
    out = tmp_path / "d"
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    proc = subprocess.Popen([*CLI_WITH_SIGINT, "sweep", config, "--out", str(out),
                             "--chunk-size", "16", "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 120
        while not (out / "sweep.json").exists():  # written under the lock, before the first compile
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        with monkeypatch.context() as m:
            m.setattr(_sweep_run, "_compiled", lambda *a, **k: pytest.fail("the second run computed"))
            t0 = time.monotonic()
            status, _, err = _cli("sweep", config, "--out", str(out), "--no-progress")
            waited = time.monotonic() - t0
        line = _one_error_line(err)
        assert status == 1 and "is in use by another jaxsim sweep" in line and f"pid {proc.pid} " in line, line
        assert waited < 10, waited  # refused, not queued behind the first run
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    kept = len(list((out / "chunks").glob("chunk_*.npz"))) if (out / "chunks").exists() else 0
    assert proc.returncode == 130, err
    assert err.splitlines() == [f"jaxsim sweep: interrupted: {kept}/16 chunks kept; rerun the same command to resume"]
    assert kept < 16
    status, _, _ = _cli("sweep", config, "--out", str(out), "--no-progress")
    assert status == 0
    big = dataclasses.replace(SPEC, n=256)
    _assert_same(sw.run_sweep(big, chunk_size=16, progress=False), sw.load_results(str(out)))
