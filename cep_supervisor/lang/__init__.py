"""The model language: syntax, type checking into the IR, and loading model files.

    from cep_supervisor.lang import load_model
    model = load_model("hri_disassembly")   # a built-in model by name, or a path

Imports nothing else of the package: the engine and the service build on it.
"""

from .loader import (
    Diagnostic,
    ModelError,
    builtin_models,
    compile_model,
    load_model,
    resolve_model_path,
)
from .model import Condition, Correction, Element, Model, Observation, Shaping, Solution

__all__ = [
    "Condition",
    "Correction",
    "Diagnostic",
    "Element",
    "Model",
    "ModelError",
    "Observation",
    "Shaping",
    "Solution",
    "builtin_models",
    "compile_model",
    "load_model",
    "resolve_model_path",
]
