"""Sample dataset: simulated raw laser scans and photos with ground truth, built from ICT-FaceKit.

Modules: ``closure`` (eye caps, mouth closure/interior), ``albedo`` (James texture
transferred onto the ICT UV layout, per-person variation), ``scanner`` (virtual
triangulation scanner, on ``facepipe.render.depth_and_ids``), ``scans`` (one dataset item
end to end), ``prototype`` (the registration prototype), ``images`` (synthetic
photographs), ``gallery`` (figure of raw scans), ``npz`` (byte-reproducible npz files).
The ICT model is read by ``facepipe.io.ict``; the real scans and photos are converted by
``facepipe.real``. Nothing in cleanup/, register/, pdm/ or fit/ imports this package.
"""
