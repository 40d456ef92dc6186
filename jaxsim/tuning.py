"""Gain tuning through the closed loop, and its baselines.

The public namespace of ``jaxsim._tuning`` and ``jaxsim._margins``:

* tuners, all returning a ``TuneResult`` with a ``TuneHistory`` of the same columns:
  ``tune`` (any optax optimiser, reverse or forward mode), ``tune_lbfgs`` (L-BFGS with a
  zoom line search), ``tune_levenberg_marquardt`` (Gauss-Newton with damping on the
  tracking residuals, forward-mode Jacobian), ``tune_gradient_free`` (Nelder-Mead,
  random search, CMA-ES);
* the loss builders (``make_loss``, ``make_residuals``, ``per_plant_loss``,
  ``value_and_grad_fn``) and the free-gain map (``gain_mask``, ``make_gain_map``,
  ``GainMap``);
* the differentiable loop margins of the robustness constraint (``margin_plants``,
  ``mode_margins``, ``margin_penalty``, ``nominal_params``).

See docs/tuning.md.
"""

from ._margins import MarginPlants as MarginPlants
from ._margins import SmoothMargins as SmoothMargins
from ._margins import margin_penalty as margin_penalty
from ._margins import margin_plants as margin_plants
from ._margins import mode_margins as mode_margins
from ._margins import nominal_params as nominal_params
from ._tuning import GAIN_NAMES as GAIN_NAMES
from ._tuning import GRADIENT_FREE_METHODS as GRADIENT_FREE_METHODS
from ._tuning import GRADIENT_MODES as GRADIENT_MODES
from ._tuning import PARAMETERIZATIONS as PARAMETERIZATIONS
from ._tuning import RISKS as RISKS
from ._tuning import GainMap as GainMap
from ._tuning import LossTerms as LossTerms
from ._tuning import TuneHistory as TuneHistory
from ._tuning import TuneResult as TuneResult
from ._tuning import forward_run_time as forward_run_time
from ._tuning import gain_mask as gain_mask
from ._tuning import make_gain_map as make_gain_map
from ._tuning import make_loss as make_loss
from ._tuning import make_residuals as make_residuals
from ._tuning import per_plant_loss as per_plant_loss
from ._tuning import tune as tune
from ._tuning import tune_gradient_free as tune_gradient_free
from ._tuning import tune_lbfgs as tune_lbfgs
from ._tuning import tune_levenberg_marquardt as tune_levenberg_marquardt
from ._tuning import value_and_grad_fn as value_and_grad_fn
