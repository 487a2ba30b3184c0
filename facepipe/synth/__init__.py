"""Sample dataset: simulated raw laser scans and photos with ground truth, built from ICT-FaceKit.

Modules: ``ict`` (model loader, mm), ``closure`` (eye caps, mouth closure/interior),
``albedo`` (James texture transferred onto the ICT UV layout, per-person variation),
``raster`` (range-image rasterization), ``scanner`` (virtual triangulation scanner),
``scans`` (one dataset item end to end), ``prototype`` (the registration prototype),
``images`` (synthetic photographs), ``gallery`` (figure of raw scans),
``real`` (conversion of the bundled real scans and photos).
"""
