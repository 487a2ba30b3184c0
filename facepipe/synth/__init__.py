"""Sample dataset: simulated raw laser scans and photos with ground truth, built from ICT-FaceKit.

Modules: ``ict`` (model loader, mm), ``closure`` (eye caps, mouth closure/interior),
``albedo`` (James texture transferred onto the ICT UV layout, per-person variation),
``scanner`` (virtual triangulation scanner, on ``facepipe.render.depth_and_ids``),
``scans`` (one dataset item end to end), ``prototype`` (the registration prototype),
``images`` (synthetic photographs), ``gallery`` (figure of raw scans),
``real`` (conversion of the bundled real scans and photos).
"""
