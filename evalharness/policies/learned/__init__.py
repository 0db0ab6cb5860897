"""Reference learned policies: a small flow-matching action expert with Baseline, Early Fusion
and Late Fusion variants (PyTorch, CPU).

This is a small-scale stand-in for the study's architectures (GR00T-N1.5's action expert with
VGGT geometric tokens fused by gated cross-attention), built so that noise fixing, checkpoint
sweeps and variance studies run on a real learned, stochastic policy on a laptop CPU. It is not
GR00T and not VGGT: observation "tokens" are computed from Meta-World's simulator state (a
depth-less camera projection for the "visual" tokens, 3D positions with optional
reconstruction noise for the "geometric" ones). Real GR00T-class models plug in through the same
Policy interface.

torch is an optional dependency (``pip install 'evalharness[learned]'``); without it the
plugins are listed as unavailable with that hint.
"""

from __future__ import annotations

import importlib.util

TORCH_HINT = "needs PyTorch: pip install 'evalharness[learned]'"


def torch_missing() -> str | None:
    """The install hint when torch is not importable, else None."""
    return None if importlib.util.find_spec("torch") is not None else TORCH_HINT
