"""The laptop side: PVP4Real on stable-baselines3, buffers, the training service, evaluation.

`PVP4Real` is loaded on first use (`from pvp4real.learner import PVP4Real`), so importing this package
stays cheap (no torch or SB3) for code that only needs a submodule.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pvp4real.learner.algorithm import PVP4Real

__all__ = ["PVP4Real"]


def __getattr__(name: str) -> Any:
    if name == "PVP4Real":
        from pvp4real.learner.algorithm import PVP4Real

        return PVP4Real
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
