"""The engine: a model's plan and its evaluation over a batch of environments.

    from cep_supervisor.engine import Supervisor
    sup = Supervisor(model, n_envs=64)
    fb = sup.step(fields, step=steps, episode=episodes)

`plan.py` (the plan a model compiles to, and its state layout), `state.py` (the columns),
`executor.py` (the numpy executor) with the three levels `observe.py`, `interpret.py`,
`diagnose.py` and their `kernels.py` over `tick.py`'s context, `trajectory.py` (Arc, Fuzzy),
`feedback.py` (what a tick answers), `supervisor.py` (the entry point). Imports the language
wing, never the service.
"""

from .feedback import Event, Feedback, apply_correction
from .kernels import EvaluationError
from .plan import Plan, build_plan
from .supervisor import Supervisor

__all__ = [
    "EvaluationError",
    "Event",
    "Feedback",
    "Plan",
    "Supervisor",
    "apply_correction",
    "build_plan",
]
