"""cep-supervisor: a constraint-based supervisor that gives reinforcement-learning agents
evaluative and corrective feedback (docs/language.md, docs/architecture.md).

    import cep_supervisor as cep
    model = cep.load_model("hri_disassembly")        # a built-in model, or a path
    sup = cep.Supervisor(model, n_envs=64)
    fb = sup.step(fields, step=steps, episode=episodes)
    fb.reward, fb.has_reward, fb.terminate, fb.hint, fb.correction, fb.fired(0), fb.events()

Three wings: `lang` (the model language), `engine` (its evaluation over a batch of
environments), `service` (the wire protocol, the daemon, its client, recordings, replay and
the timeline). `SupervisorWrapper` (Gymnasium) and `SupervisorClient` (Zenoh) are imported on
first use. With Gymnasium installed, importing the package registers the reference task's
environment, `cep_supervisor/HriDisassembly-v0` (its entry point only: nothing of the
simulation is imported until an environment is made).
"""

from importlib import import_module
from importlib.util import find_spec

from .engine import EvaluationError, Event, Feedback, Supervisor
from .lang import Model, ModelError, builtin_models, compile_model, load_model

__all__ = [
    "Event",
    "EvaluationError",
    "Feedback",
    "Model",
    "ModelError",
    "Supervisor",
    "SupervisorClient",
    "SupervisorWrapper",
    "builtin_models",
    "compile_model",
    "load_model",
]
__version__ = "0.1.0"

HRI_ENV_ID = "cep_supervisor/HriDisassembly-v0"
_LAZY = {
    "SupervisorWrapper": "cep_supervisor.policies.wrapper",  # needs gymnasium
    "SupervisorClient": "cep_supervisor.service.client",  # needs zenoh (a core dependency)
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'cep_supervisor' has no attribute {name!r}")


def _register_environments() -> None:
    """Record the reference task's environment with Gymnasium, if it is installed."""
    if find_spec("gymnasium") is None:
        return
    import gymnasium

    if HRI_ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=HRI_ENV_ID,
            entry_point="cep_supervisor.adapters.sim.env:HriDisassemblyEnv",
            vector_entry_point="cep_supervisor.adapters.sim.env:HriDisassemblyVectorEnv",
            disable_env_checker=False,
        )


_register_environments()
