"""Constrained online POMDP planners used as baselines (Section "Baselines").

CPOMCPOW and CPFT-DPW (Jamgochian, Corso & Kochenderfer, ICAPS 2023) maximise the expected
discounted reward subject to an expected discounted cost budget, with dual ascent on a
Lagrange multiplier.  They plan on a `GenerativeModel` view of any problem (discrete
actions, planning step dt, reward = negative distance to the goal set plus the anchors'
terminal rewards, cost = indicator of the unsafe set): the generic model built from the
problem's contract, or a compiled kernel the problem declares (Lightdark, Antenna), with the
settings the problem declares (`PlannerSettings`) or the defaults.  They act as the
information layer of a `ControlStack` on the same outer particle filter as every other
controller.

    from beliefcert import make
    from beliefcert.planners import generative_model, plan_cpomcpow, SearchConfig
    model = generative_model(make("lightdark"), dt=0.1)
"""
from __future__ import annotations

from .cpft_dpw import make_cpft_dpw, plan_cpft_dpw
from .cpomcpow import make_cpomcpow, plan_cpomcpow
from .generative import GenerativeModel, Transition, generative_model, two_path_model
from .generic import GenericDynamics
from .policy import TreePlanner
from .settings import (DeclaresPlannerKernel, DeclaresPlannerSettings, DeclaresUnsafeDepth,
                       PlannerKernel, PlannerSettings, planner_settings)
from .tree import PlanInfo, SearchConfig, effective_depth, update_budget

__all__ = ["GenerativeModel", "Transition", "generative_model", "two_path_model",
           "GenericDynamics", "PlannerSettings", "PlannerKernel", "planner_settings",
           "DeclaresPlannerSettings", "DeclaresPlannerKernel", "DeclaresUnsafeDepth",
           "PlanInfo", "SearchConfig", "effective_depth", "update_budget", "TreePlanner",
           "plan_cpomcpow", "plan_cpft_dpw", "make_cpomcpow", "make_cpft_dpw"]
