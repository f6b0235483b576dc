"""Reusable Qt/VTK views of ReflectLab models (they listen, models emit)."""
