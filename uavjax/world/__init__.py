"""The world: buildings and cracks (scene), obstacles, and the facade's appearance."""
