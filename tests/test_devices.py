"""The whole machine by default: one device per core, lane blocks, bit-identical results.

Independent reference: the same runs on one device, unblocked, in the same process (the
path the sharded and blocked runs must reproduce bit for bit), and a fresh process where
jaxsim may not configure the devices.
"""

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsim
from jaxsim import _devices

P = jaxsim.Params.default()
G = jaxsim.Gains.default()
ONE = jax.devices()[:1]


def test_tests_run_on_one_device_per_core():
    # conftest imports jax but creates no array before jaxsim configures the host platform.
    assert len(jax.devices()) == _devices.physical_cores()


@pytest.mark.slow
@pytest.mark.parametrize("n", [1, 100])
def test_sharded_and_blocked_runs_equal_one_device_unblocked(n):
    """Padded batches, every lane block: the same bits as one device without blocks, for
    the trajectory and for the streamed metrics. n = 1: one lane padded to 16; 100: padded
    to 112 over both shards and, with blocks of 16, several blocks per shard (each case is
    its own compile, ~10-15 s; an unpadded batch of 16 lanes is the default layout of many
    other tests, test_sweep's two-device case among them)."""
    params = dataclasses.replace(P, B=jnp.linspace(0.0, 3e-3, n), K=jnp.linspace(7e5, 1.3e6, n))
    ref = jaxsim.paper_reference(t_reverse=0.5)
    kw = dict(t_final=1.0, save_every=5)
    plain = jaxsim.simulate(params, G, ref, devices=ONE, lane_block=0, **kw)
    for devices, block in ((None, None), (None, 16), (ONE, 16), (None, 0)):
        got = jaxsim.simulate(params, G, ref, devices=devices, lane_block=block, **kw)
        for field in ("x", "u", "mode", "controller_state", "diverged"):
            np.testing.assert_array_equal(getattr(got, field), getattr(plain, field), err_msg=f"{field} {block}")
    m_plain = jaxsim.evaluate(params, G, ref, devices=ONE, lane_block=0, **kw)
    m_default = jaxsim.evaluate(params, G, ref, **kw)
    for k in m_plain:
        np.testing.assert_array_equal(m_default[k], m_plain[k], err_msg=k)


def test_layout_pads_to_lane_multiples():
    assert _devices.layout(1, 2, 1024) == (1, 1, 16)
    assert _devices.layout(17, 2, 1024) == (2, 1, 16)
    assert _devices.layout(4096, 2, 1024) == (2, 2, 1024)
    assert _devices.layout(4100, 2, 1024) == (2, 3, 688)  # 257 groups of 16 -> 129 per shard
    shards, blocks, per = _devices.layout(65536, 2, 1024)
    assert (shards, blocks, per) == (2, 32, 1024)
    assert _devices.layout(100, 1, None) == (1, 1, 112)


@pytest.mark.slow
def test_gradients_through_the_sharded_path():
    params = dataclasses.replace(P, B=jnp.linspace(1e-4, 2e-3, 40))
    loss = lambda kp, dev, how: jnp.mean(jaxsim.evaluate(params, dataclasses.replace(G, kp=kp), t_final=0.5,
                                                         metrics=["rmse"], devices=dev, gradient=how)["rmse"])
    # Each lane's arithmetic is the same; the gradient of a parameter the lanes share is a
    # sum over lanes, which the shards add in another order: equal to rounding. The same
    # for the hand-written adjoint, whose backward pass runs inside the shards.
    grads = {(dev is None, how): jax.grad(loss)(G.kp, dev, how) for dev in (None, ONE) for how in ("autodiff", "adjoint")}
    for how in ("autodiff", "adjoint"):
        np.testing.assert_allclose(grads[True, how], grads[False, how], rtol=1e-14, atol=0)
    np.testing.assert_allclose(grads[True, "adjoint"], grads[True, "autodiff"], rtol=1e-10, atol=0)


def test_bad_options():
    with pytest.raises(ValueError, match="lane_block"):
        jaxsim.simulate(P, G, t_final=0.01, lane_block=10)
    with pytest.raises(ValueError, match="devices"):
        jaxsim.simulate(P, G, t_final=0.01, devices=[])


def _devices_in_fresh_process(env_extra, before=""):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXSIM_CPU_DEVICES", "JAX_NUM_CPU_DEVICES")}
    env.update(env_extra)
    code = before + "import jaxsim, jax; print(len(jax.devices()))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return int(out.stdout.split()[-1])


@pytest.mark.slow
def test_configuration_respects_the_user():
    cores = _devices.physical_cores()
    assert _devices_in_fresh_process({}) == cores
    assert _devices_in_fresh_process({"JAXSIM_CPU_DEVICES": "0"}) == 1
    assert _devices_in_fresh_process({"JAXSIM_CPU_DEVICES": "3"}) == 3
    assert _devices_in_fresh_process({"JAX_NUM_CPU_DEVICES": "1"}) == 1
    assert _devices_in_fresh_process({"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}) == 1
    # The user's own setting wins; so does a backend that already started.
    assert _devices_in_fresh_process({}, "import jax; jax.config.update('jax_num_cpu_devices', 1); ") == 1
    assert _devices_in_fresh_process({}, "import jax; jax.numpy.zeros(1); ") == 1
