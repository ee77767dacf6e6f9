"""The compiled executor: each model's whole tick as one native loop over the batch, generated
from its plan (`codegen.py`), compiled by numba (`executor.py`), with the numpy executor's
semantics and state columns (`runtime.py` holds what the generated code calls)."""
