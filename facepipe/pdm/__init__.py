"""The paper's §3.1 steps 2–3 and §3.2: Procrustes, PCA, the iterated PDM, the identity,
expression and texture models and the model file.

- :mod:`~facepipe.pdm.procrustes`: generalised Procrustes (rigid; scale kept, see there).
- :mod:`~facepipe.pdm.pca`: PCA by SVD, fitting b, generalisation/specificity/compactness.
- :mod:`~facepipe.pdm.iterate`: the iterated PDM (crude PDM, fit, constrained re-registration, fill).
- :mod:`~facepipe.pdm.model`: identity and expression models, the converter to a RenderModel.
- :mod:`~facepipe.pdm.texture`: UVs, lighting normalisation, texture maps and their PCA.
- :mod:`~facepipe.pdm.modelfile`: ``.npz`` and the statismo/scalismo HDF5 layout.
"""

from facepipe.pdm.model import FaceModel, to_render_model
from facepipe.pdm.modelfile import load_model, save_h5, save_npz
from facepipe.pdm.pca import PCAModel, fit_pca
from facepipe.pdm.procrustes import generalized_procrustes

__all__ = ["FaceModel", "to_render_model", "load_model", "save_h5", "save_npz", "PCAModel", "fit_pca",
           "generalized_procrustes"]
