"""SB3 integration of rl-roa: a transition recorder and the RoA training callback.

Classes
-------
TransitionRecorder
    ``gymnasium.Wrapper`` recording true state transitions into a bounded ring buffer.
RoACallback
    ``stable_baselines3`` callback logging the regions of attraction of the current policy.
StopTrainingOnCoverage
    ``callback_on_new_best`` of ``RoACallback``: stops once the certified coverage is reached.
RoAAnalysisWarning
    Warned (and counted) when an analysis fails during training.

The helpers behind them live in their modules: :mod:`~rl_roa.callbacks.closed_loop` (the
policy as a closed-loop map), :mod:`~rl_roa.callbacks.policy` (a saved SB3 policy as a
controller), :mod:`~rl_roa.callbacks.recorder`, :mod:`~rl_roa.callbacks.selection` (policy
fingerprints, package versions) and :mod:`~rl_roa.callbacks.training` (the SAC training
script's library).
"""

from rl_roa.callbacks.recorder import TransitionRecorder
from rl_roa.callbacks.roa_callback import RoAAnalysisWarning, RoACallback
from rl_roa.callbacks.selection import StopTrainingOnCoverage

__all__ = ["RoAAnalysisWarning", "RoACallback", "StopTrainingOnCoverage", "TransitionRecorder"]
