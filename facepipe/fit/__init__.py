"""Fitting the face model to photographs (paper §3.3 "Fitting the model" and §4 "Results").

* ``model``: the fit's model (render model + 68-landmark linear model + priors), built from
  the ICT-FaceKit arrays today (``load_fit_model``).
* ``objective``: ``r = I_model(p) - I_sample`` in the chosen bands over a fixed support,
  a 2D landmark term and Mahalanobis priors, with the normal equations from the
  renderer's analytic Jacobian or from central differences.
* ``contour``: the jaw landmarks 0-16 on the face's visible outline (iBUG's convention) by
  landmark marching (Zhu et al. 2015), used by the landmark term and ``landmarks2d``.
* ``lm``: Levenberg-Marquardt (accept/reject, scaled parameters, bounds) and the plain
  ``gauss_newton_step`` (moved here from the renderer).
* ``init``: automatic initialisation (2D landmarks, or a coarse search) and the light search.
* ``crop``, ``bands``: the working crop around the face, the image bands.
* ``fit``: ``fit_image`` — the schedule (pose → identity → light → texture and
  expression) on a Gaussian pyramid; ``output``: params.json, landmarks.pts, overlay,
  EXR render/residual and the cost plot.
"""

from facepipe.fit.fit import FitConfig, FitResult, fit_image
from facepipe.fit.lm import gauss_newton_step, levenberg_marquardt
from facepipe.fit.model import FitModel, fit_model_from_ict, load_fit_model

__all__ = ["FitConfig", "FitResult", "fit_image", "gauss_newton_step", "levenberg_marquardt", "FitModel",
           "fit_model_from_ict", "load_fit_model"]
