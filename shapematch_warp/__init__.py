"""shapematch-warp: batched meshless deformation by shape matching on NVIDIA Warp.

Müller, Heidelberger, Teschner, Gross: "Meshless deformations based on shape
matching", SIGGRAPH 2005. Many objects of different meshes and models advance
together, one launch per stage of a substep, on Warp's CPU device or on CUDA,
and each run is written out as a USD animation.

Example:
    >>> import shapematch_warp as sm
    >>> scene = sm.load_scene("scenes/three_shapes.toml")
    >>> summary = sm.run_scene(scene, "three_shapes.usd", frames=60)
"""

from .builder import Clusters, Material, ModelBuilder, Plasticity
from .errors import OutputError, SceneError, ShapematchError, SimulationError
from .model import Contacts, Ground, Model, State
from .run import RunSummary, run_scene
from .scene import Scene
from .scene_file import load_scene, parse_scene
from .solver import Diagnostics, Solver
from .usd import UsdAnimationWriter

__all__ = [
    "Clusters",
    "Contacts",
    "Diagnostics",
    "Ground",
    "Material",
    "Model",
    "ModelBuilder",
    "OutputError",
    "Plasticity",
    "RunSummary",
    "Scene",
    "SceneError",
    "ShapematchError",
    "SimulationError",
    "Solver",
    "State",
    "UsdAnimationWriter",
    "load_scene",
    "parse_scene",
    "run_scene",
]
__version__ = "0.1.0"
