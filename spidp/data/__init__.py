"""Shipped data: robot models and their collision spheres."""
