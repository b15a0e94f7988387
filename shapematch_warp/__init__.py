"""shapematch-warp: batched meshless deformation by shape matching on NVIDIA Warp.

Müller, Heidelberger, Teschner, Gross: "Meshless deformations based on shape
matching", SIGGRAPH 2005. Many objects of different meshes and models advance
together, one launch per substep, on Warp's CPU device or on CUDA.
"""

from .builder import Material, ModelBuilder
from .model import Ground, Model, State
from .solver import Diagnostics, Solver

__all__ = ["Diagnostics", "Ground", "Material", "Model", "ModelBuilder", "Solver", "State"]
__version__ = "0.1.0"
