"""Perception: the crack CNN and fault localisation from the captured images."""
