"""Unusual and bad input to the simulation entry points and the files the command line writes.

Bad concrete input is refused with a ValueError naming the argument before anything is
traced; unusual but valid input (lists as leaves, a jump at t_final, smooth references,
a step of size zero) gives the same metrics through ``summarize(simulate(...))`` as
through ``evaluate``. float64, horizons of 0.05-0.3 s.
"""

import dataclasses
import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsim
from jaxsim._cli_identify import _gains, read_csv
from jaxsim._cli_tune import write_history
from jaxsim.cli import write_json

P = jaxsim.Params.default()
G = jaxsim.Gains.default()
SHORT = dict(t_final=0.05, metrics=["rmse"])


@pytest.fixture
def no_simulation(monkeypatch):
    """The checks must refuse before anything runs: running at all is a failure here."""
    import jaxsim._simulate as S

    def ran(*args, **kwargs):
        raise AssertionError("a simulation ran before the input was refused")

    monkeypatch.setattr(S, "run", ran)
    import jaxsim._evaluate as E

    monkeypatch.setattr(E, "run", ran)


@pytest.mark.parametrize("case, call, match", [
    ("empty batch", lambda: jaxsim.evaluate(dataclasses.replace(P, B=jnp.zeros((0,))), G, **SHORT),
     r"the batch is empty \(batch shape \(0,\)\)"),
    ("integer params", lambda: jaxsim.evaluate(jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.int32), P), G,
                                               **SHORT), "params must hold floating-point values"),
    ("batched reference", lambda: jaxsim.evaluate(P, G, jaxsim.step(level=jnp.array([0.5, 1.0])), **SHORT),
     r"one reference drives every run of a call, so its values take no batch axis \(got batch shape \(2,\)\)"),
    ("infinite kp", lambda: jaxsim.evaluate(P, dataclasses.replace(G, kp=G.kp.at[0].set(jnp.inf)), **SHORT),
     "Gains.kp must be finite"),
    ("controller_period inf", lambda: jaxsim.evaluate(P, G, controller_period=float("inf"), **SHORT),
     "controller_period must be a finite number > 0"),
    ("controller_period nan", lambda: jaxsim.simulate(P, G, t_final=0.05, controller_period=float("nan")),
     "controller_period must be a finite number > 0"),
    ("divergence_threshold text", lambda: jaxsim.evaluate(P, G, divergence_threshold="x", **SHORT),
     "divergence_threshold must be a number > 0"),
    ("NaN controller_state0", lambda: jaxsim.evaluate(P, G, controller_state0=[np.nan, 0.0], **SHORT),
     "controller_state0 contains NaN or inf"),
    ("repeated segment start", lambda: jaxsim.evaluate(P, G, t_final=0.05, segment_starts=[0.0, 0.0]),
     r"segment_starts \[s\] must be finite and strictly increasing"),
    ("NaN segment start", lambda: jaxsim.evaluate(P, G, t_final=0.05, segment_starts=[float("nan")]),
     r"segment_starts \[s\] must be finite and strictly increasing"),
    ("batched params to pidtune", lambda: jaxsim.pidtune_modes(dataclasses.replace(P, B=jnp.array([1e-4, 2e-4]))),
     r"params must be one plant \(scalar leaves\), but Params.B has shape \(2,\)"),
    ("NaN params to pidtune", lambda: jaxsim.pidtune_modes(dataclasses.replace(P, m=jnp.nan)), "Params.m is NaN"),
])
def test_bad_input_is_refused_before_any_run(no_simulation, case, call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_integer_dtypes_are_refused_where_params_and_gains_are_built():
    for build in (lambda: jaxsim.Params.default(dtype="int32"), lambda: jaxsim.Gains.default(dtype="int64"),
                  lambda: jaxsim.Gains.from_flat({"kp0": 1.0}, dtype="int32")):
        with pytest.raises(ValueError, match=r"dtype must be a floating dtype \(float32 or float64\), got int"):
            build()


def test_lists_as_leaves_are_arrays_of_the_run_dtype():
    arrays = jaxsim.evaluate(dataclasses.replace(P, B=jnp.array([1e-4, 2e-4])), G, **SHORT)["rmse"]
    lists = jaxsim.evaluate(dataclasses.replace(P, B=[1e-4, 2e-4]), G, **SHORT)["rmse"]
    np.testing.assert_array_equal(np.asarray(lists), np.asarray(arrays))
    gains = jaxsim.Gains(kp=[list(map(float, G.kp))], ki=list(map(float, G.ki)), kd=tuple(map(float, G.kd)),
                         N=G.N, Tt=G.Tt, B_hat=G.B_hat, preload=G.preload, k_bi=G.k_bi)
    np.testing.assert_array_equal(np.asarray(jaxsim.evaluate(P, gains, **SHORT)["rmse"]),
                                  np.asarray(jaxsim.evaluate(P, G, **SHORT)["rmse"])[None])
    # float32 parameters stay float32 with a list among them (not promoted to float64).
    p32 = dataclasses.replace(jaxsim.Params.default(dtype="float32"), B=[1e-4, 2e-4])
    assert jaxsim.evaluate(p32, jaxsim.Gains.default(dtype="float32"), **SHORT)["rmse"].dtype == jnp.float32


def _same_metrics(traj_metrics, streamed):
    assert set(traj_metrics) == set(streamed)
    for k, v in streamed.items():
        np.testing.assert_allclose(np.asarray(traj_metrics[k], float), np.asarray(v, float), rtol=1e-9, atol=1e-12,
                                   err_msg=k)


@pytest.mark.parametrize("reference, options, starts", [
    # A jump between saved samples (0.105 s, samples every 10 ms) starts its segment at
    # the jump, as evaluate times it; the jump at t_final = 0.3 s starts none.
    pytest.param(jaxsim.steps([0.0, 0.105, 0.3], [1.0, 0.5, 0.0]), dict(t_final=0.3, save_every=10), (0.0, 0.105),
                 marks=pytest.mark.slow),
    (jaxsim.sine(0.2, 0.5), dict(t_final=0.1), ()),  # smooth: no segment (no longer one per sample)
], ids=["staircase", "sine"])
def test_summarize_takes_the_segments_of_the_run(reference, options, starts):
    traj = jaxsim.simulate(P, G, reference, **options)
    assert traj.segment_starts == starts
    _same_metrics(jaxsim.summarize(traj), jaxsim.evaluate(P, G, reference, **options))


@pytest.mark.slow
def test_summarize_of_a_traced_reference_finds_the_segments_in_ref():
    ref = jaxsim.step(level=1.0, t_step=0.2)
    traj = jax.jit(lambda r: jaxsim.simulate(P, G, r, t_final=0.2))(ref)
    assert traj.segment_starts is None  # unknown inside jit: found from traj.ref
    # The jump at the last sample starts no segment there either.
    assert "seg1_peak" not in jaxsim.summarize(traj) and "seg0_peak" in jaxsim.summarize(traj)


def test_a_step_of_size_zero_is_not_judged_unsettled():
    for ref in (jaxsim.step(level=0.0), jaxsim.step(level=1.0, t_step=5.0)):  # regulation; a step after t_final
        m = jaxsim.evaluate(P, G, ref, t_final=0.05)
        assert float(m["rmse"]) == 0.0 and np.isnan(m["seg0_settling_time"]) and np.isnan(m["seg0_overshoot"])
        assert not bool(m["not_settled"]) and not bool(m["failed"])
    # A step the run has no time to settle is still unsettled.
    m = jaxsim.evaluate(P, G, jaxsim.step(level=1.0), t_final=0.05)
    assert np.isfinite(m["seg0_overshoot"]) and bool(m["not_settled"]) and bool(m["failed"])


def test_cli_files_are_strict_json_and_plain_csv(tmp_path):
    path = tmp_path / "gains.json"
    write_json(str(path), {"gains": {"kp0": 2.5, "B_hat": float("nan")}, "loss_rad": np.float64("inf")})

    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    data = json.loads(path.read_text(), parse_constant=refuse)  # NaN / Infinity are not JSON
    assert data == {"gains": {"kp0": 2.5, "B_hat": None}, "loss_rad": None}
    gains = _gains(str(path))  # identify --gains reads null B_hat back as NaN (the plant's backlash)
    assert float(gains.kp[0]) == 2.5 and np.isnan(float(gains.B_hat))

    history = types.SimpleNamespace(loss=np.array([0.25, 0.125]), rmse_mean=np.array([0.5, 0.25]),
                                    grad_norm=np.array([1.0, np.nan]), n_diverged=np.array([0, 1]),
                                    wall_time=np.array([0.5, 1.25]))
    write_history(str(tmp_path / "history.csv"), history)
    table = np.genfromtxt(tmp_path / "history.csv", delimiter=",", names=True)
    np.testing.assert_array_equal(table["loss_rad"], [0.25, 0.125])
    np.testing.assert_array_equal(table["n_diverged"], [0, 1])
    assert np.isnan(table["grad_norm"][1])


@pytest.mark.parametrize("content, match", [
    ('{"kp0": null}', "kp0 must be a number, got null"),
    ('{"kp0": "abc"}', 'kp0 must be a number, got "abc"'),
    ('{"kp0": true}', "kp0 must be a number, got true"),
    ('{"gains": {"kq0": 1.0}}', "unknown field 'kq0'"),
])
def test_identify_gains_file_checks_each_value(tmp_path, content, match):
    path = tmp_path / "g.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=match):
        _gains(str(path))


def test_identify_csv_with_a_byte_order_mark_or_no_rows(tmp_path):
    text = "t,theta1,theta_p,ref\n0,0,0,1\n0.001,0.1,0.2,1\n"
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode())  # a spreadsheet's UTF-8 export
    np.testing.assert_array_equal(read_csv(str(bom))["theta_p"], [0.0, 0.2])
    header = tmp_path / "header.csv"
    header.write_text(text.splitlines()[0] + "\n")
    with pytest.raises(ValueError, match="a header row and no data"):
        read_csv(str(header))


def test_sweep_result_where_refuses_a_value_no_row_holds():
    from jaxsim._sweep_store import SweepResult

    res = SweepResult({"sample": np.arange(2), "controller": np.array(["switched", "drive_only"]),
                       "rmse": np.array([1.0, 2.0])}, meta={})
    np.testing.assert_array_equal(res.where(controller="switched"), [True, False])
    with pytest.raises(ValueError, match="no row has controller = 'swiched'; its values: 'drive_only', 'switched'"):
        res.where(controller="swiched")
    with pytest.raises(KeyError, match="no column 'controler'"):
        res.where(controler="switched")


@pytest.mark.parametrize("option, match", [
    (["--jacobian-temperature", "foo"], "--jacobian-temperature must be a number > 0 \\[rad\\] or 'hard', got 'foo'"),
    (["--jacobian-temperature", "-1"], "--jacobian-temperature must be a number > 0 \\[rad\\] or 'hard', got '-1'"),
    (["--starts", "abc"], "--starts must be comma-separated numbers \\[m\\], got 'abc'"),
    (["--param", "B=abc"], "--param 'B=abc': 'abc' is not a number"),
])
def test_identify_option_values_are_usage_errors(tmp_path, capsys, option, match):
    """Exit 2 (a bad option value), before the data file is read (it does not exist here)."""
    import re

    from jaxsim import cli

    assert cli.main(["identify", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "out"), *option]) == 2
    assert re.fullmatch(f"jaxsim identify: error: {match}\n", capsys.readouterr().err)


# --------------------------------------------------------------------------------------
# Output folders: a command writes only into a folder jaxsim made, or with --force
# --------------------------------------------------------------------------------------

_IDENTIFY_CSV = "t,theta1,theta_p,ref\n0.0,0.0,0.0,1.0\n0.001,0.0,0.0,1.0\n0.002,0.0,0.0,1.0\n"


@pytest.mark.parametrize("command, mine", [
    (["simulate", "--no-plot"], "metrics.json"),
    (["simulate", "--no-plot"], "simulate.png"),
    (["tune", "--steps", "1"], "gains.json"),
    (["tune", "--steps", "1"], "history.csv"),
    (["identify", "DATA"], "identify.json"),
], ids=lambda v: v if isinstance(v, str) else v[0])
def test_commands_refuse_a_folder_of_the_users(tmp_path, capsys, command, mine):
    """A folder jaxsim did not make (not empty, no marker) is refused before any compute,
    its files untouched, with one line that names what it holds and --force."""
    data = tmp_path / "run.csv"
    data.write_text(_IDENTIFY_CSV)
    out = tmp_path / "results"
    out.mkdir()
    (out / mine).write_text("the user's own\n")
    argv = [str(data) if a == "DATA" else a for a in command]
    assert jaxsim.cli.main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"it holds {mine}" in err and "--force" in err, err
    assert sorted(p.name for p in out.iterdir()) == [mine]
    assert (out / mine).read_text() == "the user's own\n"


def test_folders_jaxsim_made_are_marked_and_taken_again(tmp_path):
    """New and empty folders (and the parents made with them) get the marker; a marked
    folder is taken by any command; --force writes into the user's folder without
    marking it, so the next command without --force is refused again."""
    from jaxsim.cli import OUT_MARKER, UsageError, prepare_out_dir

    nested = tmp_path / "a" / "b"
    prepare_out_dir(str(nested), command="tune", outputs=("gains.json",))
    assert (tmp_path / "a" / OUT_MARKER).is_file() and (nested / OUT_MARKER).is_file()
    (nested / "gains.json").write_text("{}")
    prepare_out_dir(str(nested), command="simulate", outputs=("metrics.json",))  # marked: taken
    prepare_out_dir(str(tmp_path / "a"), command="simulate", outputs=("metrics.json",))
    empty = tmp_path / "empty"
    empty.mkdir()
    prepare_out_dir(str(empty), command="identify", outputs=("identify.json",))
    assert (empty / OUT_MARKER).is_file()
    users = tmp_path / "users"
    users.mkdir()
    (users / "notes.txt").write_text("mine")
    with pytest.raises(UsageError, match="is not empty, no .jaxsim-out"):
        prepare_out_dir(str(users), command="simulate", outputs=("metrics.json",))
    prepare_out_dir(str(users), command="simulate", outputs=("metrics.json",), force=True)
    assert sorted(p.name for p in users.iterdir()) == ["notes.txt"]
    with pytest.raises(UsageError, match="--force"):
        prepare_out_dir(str(users), command="simulate", outputs=("metrics.json",))


def test_simulate_force_replaces_only_its_own_files(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "metrics.json").write_text("old")
    (out / "notes.txt").write_text("keep")
    assert jaxsim.cli.main(["simulate", "--no-plot", "--t-final", "0.05", "--out", str(out), "--force"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"switched", "drive_only"}
    assert np.isfinite(metrics["switched"]["rmse"]) and (out / "notes.txt").read_text() == "keep"


@pytest.mark.parametrize("call, match", [
    (lambda: jaxsim.Params.default(m="heavy"), r"Params: m \[kg\] must be a number or an array of numbers, got 'heavy'"),
    (lambda: jaxsim.Gains.from_arrays(["a", "b", "c"], [1.0] * 3, [0.1] * 3),
     r"Gains: kp \[V/rad\] must be a number or an array of numbers"),
    (lambda: jaxsim.Gains.from_arrays([1.0] * 3, [1.0] * 3, [0.1] * 3, Tt="slow"), r"Gains: Tt \[s\] must be a number"),
    (lambda: jaxsim.evaluate(jaxsim.Params.default(), jaxsim.Gains.default(), t_final=0.5, metrics="rmse"),
     r"metrics is a list of metric names, e\.g\. \['rmse'\], got the string 'rmse'"),
    (lambda: jaxsim.evaluate(jaxsim.Params.default(), jaxsim.Gains.default(), t_final=0.5, segment_starts=[0.0, 5.0]),
     r"segment_starts \[s\] must lie before t_final = 0\.5 s"),
], ids=["params-field", "gains-field", "gains-controller-field", "metrics-string", "segment-after-t_final"])
def test_bad_values_name_the_argument_its_unit_and_the_rule(no_simulation, call, match):
    """Refused before any compute (evaluate's segment_starts were accepted, with NaN
    metrics and failed = 0; a string of metrics was read letter by letter)."""
    with pytest.raises(ValueError, match=match):
        call()


def test_wrong_types_and_misspelt_options_are_named(no_simulation):
    """simulate(P.to_dict(), G) was an AttributeError, evaluate(t_fnal=...) named the
    internal prepare(), voltage_limit='x' did not name the argument."""
    P, G = jaxsim.Params.default(), jaxsim.Gains.default()
    with pytest.raises(ValueError, match=r"params must be a jaxsim.Params, got dict \(jaxsim.Params.from_dict"):
        jaxsim.simulate(P.to_dict(), G, t_final=0.1)
    with pytest.raises(ValueError, match="gains must be a jaxsim.Gains, got"):
        jaxsim.evaluate(P, G.kp, t_final=0.1)
    with pytest.raises(TypeError, match=r"evaluate\(\) got an unexpected keyword argument 't_fnal'; did you mean 't_final'"):
        jaxsim.evaluate(P, G, t_fnal=0.5)
    with pytest.raises(ValueError, match=r"voltage_limit must be a number >= 0 \[V\] \(inf: none\), got 'x'"):
        jaxsim.evaluate(P, G, t_final=0.1, voltage_limit="x")


def test_the_unrelated_jaxsim_distribution_is_named_in_one_warning(monkeypatch):
    import importlib.metadata as md

    def absent(name):
        raise md.PackageNotFoundError(name)

    monkeypatch.setattr(jaxsim._metadata, "distribution", absent)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jaxsim._warn_if_unrelated_jaxsim_installed()  # only this package: silent
    monkeypatch.setattr(jaxsim._metadata, "distribution", lambda name: types.SimpleNamespace(version="0.4.2"))
    with pytest.warns(RuntimeWarning, match=r"the unrelated 'jaxsim' distribution \(version 0.4.2\)"):
        jaxsim._warn_if_unrelated_jaxsim_installed()


@pytest.mark.slow
def test_the_wheel_carries_the_license_the_type_marker_and_the_metadata(tmp_path):
    """pip wheel . (an isolated build, as pip install does): the LICENSE, py.typed, the
    version floors and the classifiers are in the wheel a user installs."""
    import subprocess
    import sys
    import zipfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(tmp_path), str(root)],
                   check=True, capture_output=True, text=True)
    wheel, = tmp_path.glob("jaxsim_backlash-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        meta = zf.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "jaxsim/py.typed" in names and "jaxsim/_simulate.py" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), names
    assert not any(n.startswith(("tests/", "studies/", "benchmarks/", "results/")) for n in names)
    assert "License-Expression: MIT" in meta and "Requires-Python: >=3.11" in meta
    assert "Classifier: Typing :: Typed" in meta and "Requires-Dist: jax>=0.8.0" in meta
