"""Synthetic cross-view benchmark generator (``asa-synth``).

A world (a procedural city, or a real GeoTIFF as flat ground) is rendered at each location as one
north-up satellite tile and several oblique drone views, and written in the University-1652 layout with
exact WGS-84 geotags. Modules: ``world`` / ``city`` / ``blocks`` / ``block_kinds`` / ``paint`` build
procedural worlds, ``raster`` wraps GeoTIFFs, ``camera`` / ``render`` / ``extrude`` draw views, ``writer`` /
``cli`` write sets. The package depends on the rest of the project only through the geotag table's columns
(``model.geotags``).
"""

from synth.camera import Camera, Look, View, drone_views, look_at, satellite_camera, satellite_view
from synth.geo import LocalFrame, footprint_geojson
from synth.render import render_view
from synth.scene import TILE_FOOTPRINT_M, GroundPatch, Location, SynthError
from synth.world import World, build_world
from synth.writer import SynthConfig, generate, load_world, location_files

__all__ = [
    "TILE_FOOTPRINT_M",
    "Camera",
    "GroundPatch",
    "LocalFrame",
    "Location",
    "Look",
    "SynthConfig",
    "SynthError",
    "View",
    "World",
    "build_world",
    "drone_views",
    "footprint_geojson",
    "generate",
    "load_world",
    "location_files",
    "look_at",
    "render_view",
    "satellite_camera",
    "satellite_view",
]
