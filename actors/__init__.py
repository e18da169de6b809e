"""Actors: thin async shells around the pure algorithms (installed as ``capsule_actors.actors``)."""
