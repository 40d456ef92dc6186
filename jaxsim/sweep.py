"""Sweeps and Monte Carlo studies: thousands of closed-loop runs, reduced to per-sample metrics.

Define which fields of ``Params`` / ``Gains`` vary (grids, explicit values, seeded
distributions), run them in memory-bounded chunks sharded over the local devices, and get
one row per sample with its metrics. With an output directory the sweep is resumable
(atomic, checksummed chunk files), can be split into shards for several machines, or run
as Dask tasks. The directory is locked while a run writes it, resumes only the same
sweep (``fingerprint_inputs``: resolved parameters, gains, reference, options, package
version), and a directory jaxsim did not create is never written into.

Example::

    import jax; jax.config.update("jax_enable_x64", True)
    from jaxsim import sweep as sw

    spec = sw.Sweep(
        dimensions=(sw.grid("B", [0.0, 1e-3, 2e-3]),
                    sw.random(["m", "l"], sw.uniform(0.8, 1.2), relative=True)),
        n=64, seed=1, controllers=("switched", "drive_only"))
    res = sw.run_sweep(spec, "out/my_sweep")      # resumable; None until complete
    res["rmse"], res["failed"]       # numpy columns (res.to_pandas() if pandas is installed)

Command line: ``jaxsim sweep CONFIG.toml --out DIR`` (see ``studies/configs``).

Metrics per sample (on the grid of every ``metrics_every``-th step, t = 0 included) are
exactly those of ``jaxsim.summarize``, with the names, units and definitions of
``jaxsim.METRICS``: RMSE and error bounds, MATLAB-style step metrics per reference
segment (``seg{k}_<field>``), mode switches, gap entries and time, peak voltages and
currents, energies and efforts, and the flags ``diverged``, ``lost``, ``not_settled`` and
``failed`` (exclusive causes; failed runs are kept and counted, never dropped).
"""

from ._risk import risk_summary as risk_summary
from ._risk import wilson_interval as wilson_interval
from ._sweep_run import DEFAULT_MEMORY_BUDGET as DEFAULT_MEMORY_BUDGET
from ._sweep_run import LANES as LANES
from ._sweep_run import auto_chunk_size as auto_chunk_size
from ._sweep_run import bytes_per_sample as bytes_per_sample
from ._sweep_run import compute_chunk as compute_chunk
from ._sweep_run import metric_names as metric_names
from ._sweep_run import run_dask as run_dask
from ._sweep_run import run_sweep as run_sweep
from ._sweep_spec import FIELDS as FIELDS
from ._sweep_spec import PHYSICAL_FIELDS as PHYSICAL_FIELDS
from ._sweep_spec import Grid as Grid
from ._sweep_spec import LogNormal as LogNormal
from ._sweep_spec import Normal as Normal
from ._sweep_spec import Random as Random
from ._sweep_spec import Sweep as Sweep
from ._sweep_spec import Uniform as Uniform
from ._sweep_spec import Values as Values
from ._sweep_spec import base_values as base_values
from ._sweep_spec import chunk_plan as chunk_plan
from ._sweep_spec import fingerprint_inputs as fingerprint_inputs
from ._sweep_spec import from_toml_dict as from_toml_dict
from ._sweep_spec import grid as grid
from ._sweep_spec import load_toml as load_toml
from ._sweep_spec import lognormal as lognormal
from ._sweep_spec import normal as normal
from ._sweep_spec import random as random
from ._sweep_spec import sample_table as sample_table
from ._sweep_spec import segment_starts as segment_starts
from ._sweep_spec import uniform as uniform
from ._sweep_spec import validate as validate
from ._sweep_spec import values as values
from ._sweep_store import SweepResult as SweepResult
from ._sweep_store import load_results as load_results
from ._sweep_store import merge_shards as merge_shards
from ._sweep_store import sweep_status as sweep_status
