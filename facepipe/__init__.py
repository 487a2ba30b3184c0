"""facepipe: raw face scans to a 3D face appearance model, fitted to photographs.

Subpackages: ``io`` (file formats), ``render`` (OpenCL rasterizer, shading and
analytic Jacobian), ``synth`` (simulated scans and photos with ground truth),
``stages`` (the pipeline's stage entry points), ``bench`` (benchmarks).
The runner (``facepipe.runner``) executes the stages declared in ``stages/*.toml``.
"""

from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
KERNEL_DIR = PROJECT_ROOT / "kernels"
DATA_DIR = PROJECT_ROOT / "data"

__version__ = "0.1.0"
