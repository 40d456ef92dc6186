"""Gain tuning by gradient descent through the closed loop (optax), and its baselines.

The public namespace of ``jaxsim._tuning``: ``tune`` (any optax optimiser, reverse or
forward mode), ``tune_gradient_free`` (Nelder-Mead, random search), the loss builders
(``make_loss``, ``per_plant_loss``, ``value_and_grad_fn``) and the free-gain map
(``gain_mask``, ``make_gain_map``, ``GainMap``). See docs/tuning.md.
"""

from ._tuning import GAIN_NAMES as GAIN_NAMES
from ._tuning import GRADIENT_MODES as GRADIENT_MODES
from ._tuning import PARAMETERIZATIONS as PARAMETERIZATIONS
from ._tuning import RISKS as RISKS
from ._tuning import GainMap as GainMap
from ._tuning import LossTerms as LossTerms
from ._tuning import TuneHistory as TuneHistory
from ._tuning import TuneResult as TuneResult
from ._tuning import gain_mask as gain_mask
from ._tuning import make_gain_map as make_gain_map
from ._tuning import make_loss as make_loss
from ._tuning import per_plant_loss as per_plant_loss
from ._tuning import tune as tune
from ._tuning import tune_gradient_free as tune_gradient_free
from ._tuning import value_and_grad_fn as value_and_grad_fn
