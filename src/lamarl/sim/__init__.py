"""Batched disk-robot physics: contacts, walls, integration. Knows no task and no policy."""

from lamarl.sim.physics import PhysicsConfig, contact_forces, integrate, wall_forces

__all__ = ["PhysicsConfig", "contact_forces", "integrate", "wall_forces"]
