"""ReflectLab application shell (main window, wizard, workers, settings).

The GUI is a client of :mod:`reflectlab.core`; nothing here computes a result
that a script could not compute through the core API.
"""
