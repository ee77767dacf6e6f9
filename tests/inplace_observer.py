"""A Python observer that works on its field in place (tests/test_plain_states.py): observers
get arrays they may write into, whichever path decoded the state."""

import numpy as np


def centred(fields, n):
    v = fields["v"]
    v -= v.mean(axis=-1, keepdims=True)
    return {"Spread": np.abs(v).max(axis=-1)}


centred.properties = ("Spread",)
