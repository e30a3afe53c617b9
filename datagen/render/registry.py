"""Renderer backends by name, without importing any of them until asked.

A backend is named here as ``"module:Class"``; the module is imported only when that backend is made,
so the interface (``datagen.render.base``) imports no backend and no backend imports the registry: no
circle. To add a renderer, implement ``Renderer.render`` in a module of its own and add one line below.
"""

from __future__ import annotations

import importlib

from datagen.render.base import Renderer

#: name -> "module:Class"; "blender" is the reference (Cycles, CPU), "pyrender" the fast one (OSMesa).
BACKENDS: dict[str, str] = {
    "blender": "datagen.blender.renderer:BlenderRenderer",
    "pyrender": "datagen.render.pyrender_backend:PyrenderRenderer",
}


def make_renderer(name: str, **kwargs) -> Renderer:
    """A backend instance by name (kwargs go to its constructor)."""
    try:
        target = BACKENDS[name]
    except KeyError:
        raise ValueError(f"make_renderer: unknown backend {name!r}, expected one of {tuple(BACKENDS)}") from None
    module, _, cls = target.partition(":")
    return getattr(importlib.import_module(module), cls)(**kwargs)
