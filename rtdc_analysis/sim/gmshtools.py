"""The one gmsh session helper: start gmsh where needed, one model, clean up (all meshes of :mod:`.sim`)."""
from __future__ import annotations

from contextlib import contextmanager

__all__ = ["gmsh_session", "gmsh_model"]


@contextmanager
def gmsh_session():
    """An initialised, silent gmsh; finalised on exit if it was started here.

    Not interruptible: gmsh must not install signal handlers in worker processes.
    """
    import gmsh

    started = not gmsh.isInitialized()
    if started:
        gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        yield gmsh
    finally:
        if started:
            gmsh.finalize()


@contextmanager
def gmsh_model(name: str):
    """A fresh gmsh model ``name`` in a :func:`gmsh_session`, removed on exit."""
    with gmsh_session() as gmsh:
        gmsh.model.add(name)
        try:
            yield gmsh
        finally:
            gmsh.model.remove()
