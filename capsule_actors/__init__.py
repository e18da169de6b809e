"""capsule-actors: software for robot-assisted lens-capsule cleaning.

Layers (imports point one way): pure algorithms in ``capsule_actors`` modules
(numpy/scipy only) <- the runtime (``capsule_actors.runtime``) <- actors
(``capsule_actors.actors``) <- drivers (``capsule_actors.drivers``).
See docs/architecture.md.
"""

__version__ = "0.1.0"
