"""Visualisation with Rerun: the run recording (``run.rrd``) and viewers. The only package importing rerun.

``rerun`` loads lazily, inside the functions that need it.
"""

from bslam.viz.inspect import recording_contents
from bslam.viz.recording import CASE_PALETTE, ENTITY_PATHS, FusedTrack, build_blueprint, write_recording
from bslam.viz.viewer import serve_web, view

__all__ = ["CASE_PALETTE", "ENTITY_PATHS", "FusedTrack", "build_blueprint", "write_recording", "serve_web", "view",
           "recording_contents"]
