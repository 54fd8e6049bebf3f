"""The axis regressor's training task: ``model`` (ResNet34 + 6D head), ``task`` (``PoseTask``,
``PoseConfig``), ``losses``, ``evaluate``, ``export`` (its ONNX section of ``models.json``) and
``cli`` (``colibri-train pose`` / ``eval pose``)."""
