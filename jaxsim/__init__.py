"""jaxsim: a differentiable, batched JAX simulator of a geared inverted pendulum with
gear backlash, driven by a drive / anti-drive pair of DC motors under a switched-mode PID.

The data path: parameters -> contact modes -> plant -> controller -> integrator ->
simulate -> metrics -> (pidtune, tuning, sweeps, plotting). Everything is a pure function
over frozen pytrees; docs/architecture.md says which module owns what.
"""

from importlib import metadata as _metadata

# One JAX device per CPU core, before JAX's backends start (jaxsim creates no arrays at
# import); skipped when the user decided otherwise (see jaxsim._devices).
from ._devices import configure_cpu_devices as _configure_cpu_devices

_configure_cpu_devices()

# Parameters and gains
from ._params import DEFAULT_GAINS_DESIGN as DEFAULT_GAINS_DESIGN
from ._params import DEFAULT_GAINS_SOURCE as DEFAULT_GAINS_SOURCE
from ._params import GAIN_FIELDS as GAIN_FIELDS
from ._params import PARAM_FIELDS as PARAM_FIELDS
from ._params import PARAM_UNITS as PARAM_UNITS
from ._params import Gains as Gains
from ._params import Params as Params

# Contact modes (Algorithm 1), plant, controller (Algorithm 2)
from ._modes import MODE_NAMES as MODE_NAMES
from ._modes import contact_mode as contact_mode
from ._modes import mesh_deflections as mesh_deflections
from ._plant import CONTACT_LAWS as CONTACT_LAWS
from ._plant import energy as energy
from ._plant import mesh_torque as mesh_torque
from ._plant import plant_rhs as plant_rhs
from ._control import ANTI_WINDUP as ANTI_WINDUP
from ._control import CONTROLLERS as CONTROLLERS
from ._control import controller_output as controller_output
from ._control import pid_commands as pid_commands

# Signals: references r(t) [rad] and disturbances d(t) [N m]; the sensor model
from ._sensor import Sensor as Sensor
from ._signals import PiecewiseConstant as PiecewiseConstant
from ._signals import RandomSines as RandomSines
from ._signals import Samples as Samples
from ._signals import Sine as Sine
from ._signals import SquareWave as SquareWave
from ._signals import paper_reference as paper_reference
from ._signals import random_disturbance as random_disturbance
from ._signals import samples as samples
from ._signals import sine as sine
from ._signals import square_wave as square_wave
from ._signals import step as step
from ._signals import steps as steps

# Simulation
from ._integrate import INTEGRATORS as INTEGRATORS
from ._integrate import METHODS as METHODS
from ._simulate import DEFAULT_DT as DEFAULT_DT
from ._simulate import DEFAULT_T_FINAL as DEFAULT_T_FINAL
from ._simulate import Trajectory as Trajectory
from ._simulate import simulate as simulate

# Metrics: one vocabulary (METRICS) for summarize, sweeps, tuning and reports
from ._metrics import STEP_FIELDS as STEP_FIELDS
from ._metrics import StepInfo as StepInfo
from ._metrics import control_energy as control_energy
from ._metrics import count_switches as count_switches
from ._metrics import cvar as cvar
from ._metrics import effort as effort
from ._metrics import rmse_arrays as rmse_arrays
from ._metrics import segment_starts_from_ref as segment_starts_from_ref
from ._metrics import segment_stepinfo as segment_stepinfo
from ._metrics import stepinfo as stepinfo
from ._metrics import stepinfo_python_control as stepinfo_python_control
from ._summary import FAILURE_ERROR as FAILURE_ERROR
from ._summary import METRICS as METRICS
from ._summary import STEP_UNITS as STEP_UNITS
from ._summary import metric_names as metric_names
from ._summary import metric_unit as metric_unit
from ._summary import reference_segments as reference_segments
from ._summary import rmse as rmse
from ._summary import summarize as summarize
from ._evaluate import evaluate as evaluate

# Identification from measured data
from ._identify import IdentifyResult as IdentifyResult
from ._identify import identify as identify
from ._identify import measured_trajectory as measured_trajectory

# Linearisation and the open pidtune
from ._linearize import StateSpace as StateSpace
from ._linearize import freqresp as freqresp
from ._linearize import linearize as linearize
from ._linearize import mode_plant as mode_plant
from ._linearize import pid_freqresp as pid_freqresp
from ._linearize import siso_freqresp as siso_freqresp
from ._linearize import tf2ss as tf2ss
from ._pidtune import PID as PID
from ._pidtune import LoopMargins as LoopMargins
from ._pidtune import PidtuneInfo as PidtuneInfo
from ._pidtune import closed_loop_poles as closed_loop_poles
from ._pidtune import loop_margins as loop_margins
from ._pidtune import pidtune as pidtune
from ._pidtune import pidtune_modes as pidtune_modes

# Gradient tuning and sweeps (namespaces with more: jaxsim.tuning, jaxsim.sweep)
from . import tuning as tuning
from ._tuning import TuneResult as TuneResult
from ._tuning import tune as tune
from ._tuning import tune_gradient_free as tune_gradient_free
from ._tuning import tune_lbfgs as tune_lbfgs
from ._tuning import tune_levenberg_marquardt as tune_levenberg_marquardt
from . import sweep as sweep
from ._risk import risk_summary as risk_summary
from ._sweep_run import run_sweep as run_sweep
from ._sweep_spec import Sweep as Sweep
from ._sweep_store import SweepResult as SweepResult
from ._sweep_store import load_results as load_results

# Compiled programs kept on disk between processes (the command line does this itself)
from ._cache import enable_compilation_cache as enable_compilation_cache

try:
    __version__ = _metadata.version("jaxsim-backlash")
except _metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"


def _warn_if_unrelated_jaxsim_installed() -> None:
    """One warning where the unrelated ``jaxsim`` distribution shares this environment.

    That package (a multibody simulator) installs the same import package, ``jaxsim``: in
    one environment the second install replaces files of the first, and imports then mix
    the two.
    """
    try:
        other = _metadata.distribution("jaxsim")
    except _metadata.PackageNotFoundError:
        return
    import warnings

    warnings.warn(f"the unrelated 'jaxsim' distribution (version {other.version}) is installed beside "
                  "'jaxsim-backlash'; both install the package 'jaxsim', so one may have replaced files of "
                  "the other: keep one per environment (pip uninstall jaxsim, then reinstall jaxsim-backlash)",
                  RuntimeWarning, stacklevel=2)


_warn_if_unrelated_jaxsim_installed()
