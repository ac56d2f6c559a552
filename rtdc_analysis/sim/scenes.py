"""The scenes behind :func:`rtdc_analysis.sim.simulate` (seed §3.2–3.4).

``"stationary"``: the shape a cell reaches deep inside the narrow channel
(what a Young's-modulus look-up table records; §3.4: it does not depend on
the cell's viscosity), :mod:`.stationary`. ``"inflow"`` and ``"outflow"``: the
transient passage through the channel inlet and outlet, :mod:`.passage`.
"""
from __future__ import annotations

from typing import Optional, Union

from rtdc_analysis.sim.inputs import SCENE_KINDS, Scene, scene_from_keywords
from rtdc_analysis.sim.result import SimulationResult

__all__ = ["simulate", "SCENES"]

SCENES = SCENE_KINDS


def simulate(scene: Union[str, Scene], radius_um: Optional[float] = None, emodulus_pa: Optional[float] = None,
             viscosity_pa_s: Optional[float] = None, geometry: str = "axisymmetric", *, on_failure: str = "raise",
             progress=None, **keywords) -> SimulationResult:
    """Simulate a cell in an RT-DC channel.

    Parameters
    ----------
    scene
        A :class:`~rtdc_analysis.sim.inputs.Scene`, or its kind —
        ``"stationary"``, ``"inflow"``, ``"outflow"`` — with the flat keywords
        of :func:`~rtdc_analysis.sim.inputs.scene_from_keywords`.
    radius_um, emodulus_pa, viscosity_pa_s
        The cell: undeformed radius [µm], Young's modulus E [Pa] (neo-Hookean,
        μ = E/3), viscosity η_c [Pa s] (Kelvin–Voigt, τ = η_c/E, (3.7); the
        passages need it, the stationary shape does not depend on it).
    geometry
        ``"axisymmetric"`` (a pipe of the equivalent radius) or ``"square3d"``
        (the square channel in 3D, quarter domain; stationary scene).
    on_failure
        Passages: ``"raise"`` (:class:`~rtdc_analysis.sim.errors.PassageError`
        with ``.partial``) or ``"return"`` (the partial result, flagged
        ``complete=False``).
    progress
        ``True`` prints a line per step; passages also take a callable of
        {x_um, x_start_um, x_end_um, t_s, dt_s, steps}.
    """
    if isinstance(scene, Scene):
        if radius_um is not None or emodulus_pa is not None or viscosity_pa_s is not None or keywords:
            raise TypeError("give either a Scene or the flat keywords, not both")
    else:
        if scene not in SCENES:
            from rtdc_analysis.errors import InputError

            raise InputError(f"unknown scene {scene!r}; choose one of {SCENES}")
        if radius_um is None or emodulus_pa is None:
            raise TypeError("simulate() needs radius_um and emodulus_pa")
        scene = scene_from_keywords(scene, radius_um, emodulus_pa, viscosity_pa_s, geometry, **keywords)
    if scene.kind == "stationary":
        from rtdc_analysis.sim.stationary import simulate_stationary

        return simulate_stationary(scene, progress=bool(progress))
    from rtdc_analysis.sim.passage import simulate_passage

    return simulate_passage(scene, on_failure=on_failure, progress=progress)
