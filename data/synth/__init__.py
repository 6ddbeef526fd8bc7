"""Synthetic RGB-D indoor scenes rendered with Open3D's RaycastingScene.

Modules, in data-flow order:
    geometry    triangle-soup primitives with texture coordinates
    textures    procedural + scikit-image photo textures, the mip-mapped atlas
    layout      random rooms with furniture, objects, pictures, lights
    trajectory  smooth hand-held camera paths looking at the furniture
    camera      intrinsics and OpenCV-convention rays
    shading     Lambertian lights + ambient, exposure, tone curve
    sensor      Kinect-like depth noise / holes, colour noise / blur
    render      the ray-cast renderer
    writer      scenes -> 7-Scenes raw layout on disk
"""

from m23d.data.synth.camera import intrinsics_for_size
from m23d.data.synth.sensor import ColourSensorConfig, DepthSensorConfig
from m23d.data.synth.trajectory import TrajectoryConfig
from m23d.data.synth.writer import SynthConfig, build_scene, render_scene, scene_seeds, synthesize

__all__ = [
    "SynthConfig",
    "DepthSensorConfig",
    "ColourSensorConfig",
    "TrajectoryConfig",
    "intrinsics_for_size",
    "build_scene",
    "render_scene",
    "scene_seeds",
    "synthesize",
]
