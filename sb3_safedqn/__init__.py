"""sb3-safedqn."""
