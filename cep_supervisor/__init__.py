"""cep-supervisor: a constraint-based CEP supervisor giving RL agents evaluative and corrective
feedback (SPEC 1).

    import cep_supervisor as cep
    model = cep.load_model("hri_disassembly")        # a built-in model, or a path
    sup = cep.Supervisor(model, n_envs=64)
    fb = sup.step(fields, step=steps, episode=episodes)
    fb.reward, fb.has_reward, fb.terminate, fb.hint, fb.correction, fb.fired(0), fb.events()
"""

from .engine import Supervisor
from .feedback import Event, Feedback
from .kernels import EvaluationError
from .model import Model, ModelError, builtin_models, compile_model, load_model

__all__ = [
    "Event",
    "EvaluationError",
    "Feedback",
    "Model",
    "ModelError",
    "Supervisor",
    "builtin_models",
    "compile_model",
    "load_model",
]
__version__ = "0.1.0"
