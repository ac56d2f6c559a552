"""The simulator's stop: a solve or a run that could not go on, with its reason and history."""
from __future__ import annotations

from typing import Callable, Optional

__all__ = ["SimulationError", "PassageError"]


class SimulationError(RuntimeError):
    """A coupled solve or a run that stopped; ``reason`` is a short key, ``history`` the iteration log.

    Reasons: ``"inverted cell element"``, ``"inverted fluid element"``,
    ``"cell touches wall"``, ``"Newton diverged"``, ``"continuation step too
    small"``, ``"not enough memory"``, and for passages ``"time step too
    small"``, ``"too many steps"``, ``"distorted surface element"``,
    ``"settling did not become stationary"``. ``partial`` is the
    :class:`~rtdc_analysis.sim.result.SimulationResult` of what was computed
    before the stop (flagged ``complete=False``), where there is one.
    """

    def __init__(self, message: str, reason: str, history: Optional[list] = None,
                 residual_history: Optional[list] = None, partial=None):
        self.reason = reason
        self.history = list(history or [])
        self.residual_history = list(residual_history or [])
        self.partial = partial
        #: a stopped stationary continuation: its last converged state and the modulus [Pa] it belongs to
        self.partial_state = None
        self.partial_emodulus_pa = None
        hist = ", ".join(f"{r:.2e}" for r in self.residual_history)
        super().__init__(f"{message} [{reason}]" + (f"; residual history: [{hist}]" if hist else ""))

    def attach_partial(self, build: Callable) -> None:
        """Set ``partial`` = ``build(state, (E reached [Pa], reason, message))`` when the stopped
        continuation has a last converged state (a scene driver's result builder)."""
        if self.partial_state is not None:
            self.partial = build(self.partial_state, (self.partial_emodulus_pa, self.reason, str(self)))


class PassageError(SimulationError):
    """A transient passage that stopped; ``partial`` holds the states up to the stop."""
