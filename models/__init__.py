"""Grasp-primitive and softness models on imported recordings."""
