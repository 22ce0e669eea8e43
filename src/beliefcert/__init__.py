"""beliefcert: certificate-based belief-space control for reach-avoid POMDPs.

Implements the layered architecture of Vahs, Verhagen & Tumova, "Safety-critical Control
Under Partial Observability: Reach-Avoid POMDP meets Belief Space Control": a
continuous-discrete particle-filter belief with a conformal uncertainty measure R_eps, a
state-based reference controller, a learned belief control Lyapunov function (BCLF) for
information gathering and a belief control barrier function (BCBF) safety filter.

Quick start::

    import beliefcert as bc
    problem = bc.make("lightdark")
    traj = bc.simulate(problem, "ref", seed=0)
    print(traj.metrics)
"""
from __future__ import annotations

__version__ = "0.1.0"

from .belief import ParticleBelief, UpdateInfo
from .conformal import (conformal_quantile, in_belief_goal, localization_radius,
                        localization_scores, top_p, uncertainty)
from .errors import (BeliefCertError, CheckpointError, InvalidParameterError, NonFiniteError,
                     ProblemDefinitionError, UnknownNameError)
from .evaluate import EvaluationResult, episode_seeds, evaluate
from .problem import ReachAvoidProblem, check_problem, em_step
from .problems import make, names as env_names, register
from .spec import EnvSpec
from .sim import EpisodeMetrics, Trajectory, simulate

R_eps = uncertainty  #: the paper's name for the uncertainty measure R_eps(b) = eps_hat - eps

__all__ = [
    "ParticleBelief", "UpdateInfo", "conformal_quantile", "in_belief_goal", "localization_radius",
    "localization_scores", "top_p", "uncertainty", "R_eps", "BeliefCertError", "CheckpointError",
    "InvalidParameterError", "NonFiniteError", "ProblemDefinitionError", "UnknownNameError",
    "EvaluationResult", "episode_seeds", "evaluate", "ReachAvoidProblem", "check_problem",
    "em_step", "make", "env_names", "register", "EnvSpec", "EpisodeMetrics", "Trajectory", "simulate", "__version__",
]
