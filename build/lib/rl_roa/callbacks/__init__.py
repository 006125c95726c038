"""SB3 integration of rl-roa: a transition recorder and the RoA training callback.

Classes
-------
TransitionRecorder
    ``gymnasium.Wrapper`` recording true state transitions into a bounded ring buffer.
RoACallback
    ``stable_baselines3`` callback logging the regions of attraction of the current policy.
ClosedLoopMap, PolicyFunction
    The current policy closed with an env's batched dynamics, as a time-``tau`` map.
StopTrainingOnCoverage
    ``callback_on_new_best`` of ``RoACallback``: stops once the certified coverage is reached.
"""

from rl_roa.callbacks.closed_loop import (
    ClosedLoopMap,
    PolicyFunction,
    resolve_system,
    system_grid,
)
from rl_roa.callbacks.policy import policy_controller
from rl_roa.callbacks.recorder import TransitionRecorder, transitions_to_trajectories
from rl_roa.callbacks.roa_callback import (
    RoAAnalysisWarning,
    RoACallback,
    simulated_ground_truth,
)
from rl_roa.callbacks.selection import StopTrainingOnCoverage, package_versions, policy_sha256

__all__ = [
    "ClosedLoopMap",
    "PolicyFunction",
    "RoAAnalysisWarning",
    "RoACallback",
    "StopTrainingOnCoverage",
    "TransitionRecorder",
    "package_versions",
    "policy_controller",
    "policy_sha256",
    "resolve_system",
    "simulated_ground_truth",
    "system_grid",
    "transitions_to_trajectories",
]
