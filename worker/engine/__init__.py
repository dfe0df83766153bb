"""The caustic design engine: a pure library (no HTTP, no Redis).

At the top only what the service, the command and the worker call: ``design`` (the entry
point), ``params``, ``images``, ``tag`` and ``files``. The rest by role, one subpackage each:
``geometry`` (sizes, shapes, mesh, cache), ``render`` (the renderers and their backend),
``pipeline`` (plan, start, optimisation, cost and ETA), ``fabrication`` (printers, mold,
print files, walls, recipe) and ``checks`` (figures, alignment, verification).
``tests/test_imports.py`` holds it to that. Nothing is imported here.
"""
