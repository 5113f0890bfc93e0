"""nacbase: the foundation layer every nacmosaic package may use, and which imports none of them.

Errors (one-line messages), atomic output, progress bars, pixel <-> map conversion and raster
opening. Kept apart so that ``synth`` and ``training`` use the same helpers without depending on
the application.
"""
