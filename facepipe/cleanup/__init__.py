"""Scan cleanup: the paper's section 2 ("Shapes acquired are edited, surrounding points are
deleted, holes filled, and the polygonal mesh between lips are separated"), automatic.

From a raw scan and its landmarks to one clean face surface in millimetres, in the scan's
own frame: :func:`clean_scan` (steps in :mod:`facepipe.cleanup.pipeline`).
"""

from facepipe.cleanup.pipeline import CleanResult, CleanupParams, clean_scan

__all__ = ["clean_scan", "CleanupParams", "CleanResult"]
